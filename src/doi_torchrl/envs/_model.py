"""The SOLO12 MuJoCo model, built at run time from the URDF of the installed
``example-robot-data`` wheel (found through :mod:`importlib.metadata`; docs/algorithm.md, "SOLO12
facts"): absolute mesh paths, mesh collisions dropped, a floating base; then primitive
collisions (a base box, knee and foot spheres), 12 PD position actuators, a floor, a light, the
tracking camera ``"track"`` and a ``"stance"`` keyframe.
"""

from __future__ import annotations

import copy
import functools
import importlib.metadata
import pathlib
import re

import mujoco
import numpy as np

from ._config import JOINT_NAMES, LEG_NAMES, Solo12Config

__all__ = ["build_model", "stance_qpos"]

FOOT_RADIUS = 0.016
KNEE_RADIUS = 0.018
THIGH_LENGTH = 0.16
SHANK_LENGTH = 0.16
#: Half sizes of the base collision box (m), inside the base mesh's outline.
BASE_BOX_HALF = (0.20, 0.075, 0.025)
_URDF_SUFFIX = "example-robot-data/robots/solo_description/robots/solo12.urdf"


@functools.cache
def _urdf_path() -> pathlib.Path:
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise ModuleNotFoundError(
            "the SOLO12 model needs the 'example-robot-data' package (pip install "
            "example-robot-data); it ships robots/solo_description/robots/solo12.urdf"
        ) from err
    for file in dist.files or ():
        if str(file).replace("\\", "/").endswith(_URDF_SUFFIX):
            path = pathlib.Path(dist.locate_file(file))
            if path.is_file():
                return path
    raise FileNotFoundError(
        f"'example-robot-data' {dist.version} is installed but has no file ending in "
        f"{_URDF_SUFFIX!r}"
    )


def _urdf_text() -> str:
    """The SOLO12 URDF with absolute mesh paths, visuals only and a floating base."""
    path = _urdf_path()
    share = str(path)[: -len(_URDF_SUFFIX)]  # .../share/
    text = path.read_text()
    text = text.replace("package://", share)
    text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
    header = (
        '<mujoco><compiler strippath="false" discardvisual="false" fusestatic="false"/></mujoco>\n'
        '<link name="world"/>\n'
        '<joint name="root" type="floating"><parent link="world"/><child link="base_link"/>'
        "</joint>\n"
    )
    marker = '<link name="base_link">'
    if marker not in text:
        raise ValueError(f"{path}: no {marker!r} element; unexpected SOLO12 URDF layout")
    return text.replace(marker, header + marker, 1)


def stance_joint_angles(stance_angle: float) -> np.ndarray:
    """Default joint angles [12]: front HFE = +q, KFE = -2q; hind HFE = -q, KFE = +2q."""
    q = stance_angle
    front = [0.0, q, -2.0 * q]
    hind = [0.0, -q, 2.0 * q]
    return np.array(front + front + hind + hind, dtype=np.float64)


def stance_qpos(stance_angle: float) -> np.ndarray:
    """Full qpos [19] of the stance: the feet spheres on the floor, identity orientation."""
    qpos = np.zeros(19)
    qpos[2] = (THIGH_LENGTH + SHANK_LENGTH) * float(np.cos(stance_angle)) + FOOT_RADIUS
    qpos[3] = 1.0
    qpos[7:] = stance_joint_angles(stance_angle)
    return qpos


@functools.lru_cache(maxsize=16)
def _compiled(config: Solo12Config) -> mujoco.MjModel:
    """The compiled model: floor, collisions, actuators and camera."""
    spec = mujoco.MjSpec.from_string(_urdf_text())
    spec.modelname = "solo12"
    spec.option.timestep = config.sim_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.quality.shadowsize = 0

    # floor, light, sky
    grid = spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.2, 0.3, 0.4],
        rgb2=[0.1, 0.2, 0.3],
        width=300,
        height=300,
        mark=mujoco.mjtMark.mjMARK_EDGE,
        markrgb=[0.5, 0.5, 0.5],
    )
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.4, 0.6, 0.8],
        rgb2=[0.0, 0.0, 0.0],
        width=512,
        height=512,
    )
    mat = spec.add_material(name="grid", texrepeat=[1.0, 1.0], texuniform=True, reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = grid.name
    world = spec.worldbody
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 0.05],
        material="grid",
        friction=[1.0, 0.005, 0.0001],
        contype=1,
        conaffinity=1,
        group=0,
    )
    world.add_light(
        name="sun",
        pos=[0, 0, 3],
        dir=[0, 0, -1],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        castshadow=0,
    )

    # the robot: collisions (contype 1, conaffinity 0: floor contacts only, no self-collisions)
    def collision(body: mujoco.MjsBody, name: str, **kwargs) -> None:
        body.add_geom(
            name=name,
            contype=1,
            conaffinity=0,
            group=3,
            friction=[1.0, 0.005, 0.0001],
            rgba=[0.9, 0.4, 0.1, 0.5],
            density=0.0,
            **kwargs,
        )

    base = spec.body("base_link")
    collision(base, "base_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(BASE_BOX_HALF))
    base.add_site(name="imu", pos=[0, 0, 0], size=[0.01, 0.01, 0.01])
    base.add_camera(
        name="track",
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
        pos=[0.0, -1.1, 0.35],
        xyaxes=[1, 0, 0, 0, 0.3, 1],
        fovy=45,
    )
    for leg in LEG_NAMES:
        collision(
            spec.body(f"{leg}_LOWER_LEG"),
            f"{leg}_knee",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[KNEE_RADIUS, 0, 0],
        )
        foot = spec.body(f"{leg}_FOOT")
        collision(foot, f"{leg}_foot", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[FOOT_RADIUS, 0, 0])
        foot.add_site(name=f"{leg}_foot", size=[0.005, 0.005, 0.005])

    # joints and PD actuators: tau = kp (target - q) - kd qdot, clipped to the torque limit
    for name in JOINT_NAMES:
        joint = spec.joint(name)
        joint.armature = config.armature
        joint.damping = [config.joint_damping, 0.0, 0.0]
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=config.kp, kv=config.kd)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-config.torque_limit, config.torque_limit]

    qpos = stance_qpos(config.stance_angle)
    spec.add_key(name="stance", qpos=qpos.tolist(), ctrl=qpos[7:].tolist())
    return spec.compile()


def build_model(config: Solo12Config | None = None) -> mujoco.MjModel:
    """A fresh compiled :class:`mujoco.MjModel` (a copy of a cached compile per config)."""
    return copy.copy(_compiled(config or Solo12Config()))
