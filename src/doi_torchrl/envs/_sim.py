"""Numpy core of the SOLO12 walk task, shared by the three envs: the observation features,
reward and fall test of N states ``qpos [N, 19]``, ``qvel [N, 18]`` (free joint first: position,
quaternion w-x-y-z, world-frame linear and body-frame angular velocity; then the 12 joints), the
initial states, and :class:`BatchedSolo12`, N simulations of one model stepped in C by
:class:`mujoco.batch.Batch`."""

from __future__ import annotations

import math

import mujoco
import mujoco.batch
import numpy as np

from ._config import LEG_NAMES, REFERENCE_GAIT_FREQUENCY, Solo12Config
from ._model import build_model, stance_joint_angles
from .render import OffscreenRenderer

#: Observation keys, in the order of their concatenation into ``"observation"``.
#: ``"phase"`` (2) is appended when ``phase_clock=True``.
OBSERVATION_KEYS: tuple[str, ...] = (
    "base_height",  # [1] base z (m), world frame
    "gravity",  # [3] unit gravity vector in the base frame (0, 0, -1 when level)
    "base_linvel",  # [3] base linear velocity (m/s), base frame: (v_x, v_y, v_z)
    "base_angvel",  # [3] base angular velocity (rad/s), base frame: (w_x, w_y, w_z)
    "joint_pos",  # [12] joint angles (rad), JOINT_NAMES order
    "joint_vel",  # [12] joint velocities (rad/s)
    "heading",  # [2] (cos yaw, sin yaw) of the base's x axis in the world xy plane
    "last_action",  # [12] the previous action (in [-1, 1]; zeros after a reset)
)
#: Sizes of the observation keys, of ``"phase"`` and of ``"base_pos"`` (world position, m).
FEATURE_SIZES: dict[str, int] = dict(
    zip((*OBSERVATION_KEYS, "phase", "base_pos"), (1, 3, 3, 3, 12, 12, 2, 12, 2, 3), strict=True)
)
#: Physical features (the ones observation noise applies to).
NOISY_KEYS: tuple[str, ...] = OBSERVATION_KEYS[:6]


def column_slices(keys: tuple[str, ...]) -> dict[str, slice]:
    """The columns of each key in the concatenation of ``keys``."""
    slices, start = {}, 0
    for key in keys:
        slices[key] = slice(start, start + FEATURE_SIZES[key])
        start += FEATURE_SIZES[key]
    return slices


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def write_features(
    qpos: np.ndarray, qvel: np.ndarray, out: np.ndarray, slices: dict[str, slice]
) -> None:
    """Write the physical features (all observations but ``last_action`` / ``phase``, and
    ``base_pos`` if in ``slices``) of N states into the columns ``slices[key]`` of ``out``."""
    w = qpos[:, 3]
    x, y, z = qpos[:, 4], qpos[:, 5], qpos[:, 6]
    out[:, slices["base_height"]] = qpos[:, 2:3]
    g = out[:, slices["gravity"]]  # -R^T e_z = minus the world-z row of R
    g[:, 0] = 2.0 * (w * y - x * z)
    g[:, 1] = -2.0 * (y * z + w * x)
    g[:, 2] = 2.0 * (x * x + y * y) - 1.0
    # world -> base: v' = v - w t + u x t with t = 2 u x v (rotation by the inverse quaternion)
    u = qpos[:, 4:7]
    v = qvel[:, 0:3]
    t = 2.0 * _cross(u, v)
    out[:, slices["base_linvel"]] = v - w[:, None] * t + _cross(u, t)
    out[:, slices["base_angvel"]] = qvel[:, 3:6]
    out[:, slices["joint_pos"]] = qpos[:, 7:19]
    out[:, slices["joint_vel"]] = qvel[:, 6:18]
    hx = 1.0 - 2.0 * (y * y + z * z)  # R[0, 0], R[1, 0]: the body x axis in the world
    hy = 2.0 * (x * y + w * z)
    norm = np.sqrt(hx * hx + hy * hy)
    ok = norm > 1e-9
    h = out[:, slices["heading"]]
    h[:, 0] = np.where(ok, hx / np.where(ok, norm, 1.0), 1.0)
    h[:, 1] = np.where(ok, hy / np.where(ok, norm, 1.0), 0.0)
    if "base_pos" in slices:
        out[:, slices["base_pos"]] = qpos[:, 0:3]


def features(qpos: np.ndarray, qvel: np.ndarray) -> dict[str, np.ndarray]:
    """The physical features of N states as ``[N, d]`` float64 arrays."""
    slices = column_slices(NOISY_KEYS + ("heading", "base_pos"))
    out = np.empty((qpos.shape[0], slices["base_pos"].stop))
    write_features(qpos, qvel, out, slices)
    return {key: out[:, sl] for key, sl in slices.items()}


def phase_clock(step_count: np.ndarray, config: Solo12Config) -> np.ndarray:
    """(sin, cos)(2π f t) [N, 2] with t = step_count * control_dt (restarts with each episode)."""
    f = config.phase_frequency
    f = REFERENCE_GAIT_FREQUENCY if f is None else f
    angle = 2.0 * np.pi * f * config.control_dt * step_count.reshape(-1, 1)
    return np.concatenate([np.sin(angle), np.cos(angle)], axis=1)


def tracking_reward(
    base_linvel: np.ndarray, base_angvel: np.ndarray, config: Solo12Config
) -> np.ndarray:
    """Velocity-tracking reward [N]: the product of Gaussian kernels exp(-(err/σ)²) on
    v_x - command (σ_vx), v_y (σ_vy) and ω_z (σ_wz), all in the base frame; in (0, 1]."""
    ex = (base_linvel[:, 0] - config.command_vx) / config.sigma_vx
    ey = base_linvel[:, 1] / config.sigma_vy
    ez = base_angvel[:, 2] / config.sigma_wz
    return np.exp(-(ex * ex + ey * ey + ez * ez))


def fallen(base_height: np.ndarray, gravity: np.ndarray, config: Solo12Config) -> np.ndarray:
    """Fall test [N] bool: base below ``fall_height`` or tilted past ``fall_tilt_deg``
    (cos tilt = -gravity_z in the base frame)."""
    cos_tilt = math.cos(math.radians(config.fall_tilt_deg))
    return (base_height[:, 0] < config.fall_height) | (-gravity[:, 2] < cos_tilt)


_CONTACT_GEOMS = tuple(f"{leg}_{part}" for leg in LEG_NAMES for part in ("foot", "knee"))


def sample_initial_states(
    model: mujoco.MjModel,
    config: Solo12Config,
    rng: np.random.Generator | np.random.RandomState,
    n: int,
    scratch: mujoco.MjData | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Randomised initial states ``qpos [n, nq], qvel [n, nv]`` (the ``init_*`` noise options),
    the base lifted so that the lowest foot or knee sphere just touches the floor."""
    scratch = scratch if scratch is not None else mujoco.MjData(model)
    qpos = np.zeros((n, model.nq))
    qvel = np.zeros((n, model.nv))
    qpos[:, 7:] = stance_joint_angles(config.stance_angle) + rng.uniform(
        -config.init_joint_noise, config.init_joint_noise, size=(n, 12)
    )
    yaw = rng.uniform(-config.init_yaw_noise, config.init_yaw_noise, size=n)
    qpos[:, 3] = np.cos(yaw / 2)
    qpos[:, 6] = np.sin(yaw / 2)
    qvel[:, 0:3] = rng.normal(0.0, config.init_linvel_noise, size=(n, 3))
    qvel[:, 3:6] = rng.normal(0.0, config.init_angvel_noise, size=(n, 3))
    ids = np.array([model.geom(name).id for name in _CONTACT_GEOMS])
    radii = model.geom_size[ids, 0]
    for i in range(n):
        scratch.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, scratch)
        lowest = np.min(scratch.geom_xpos[ids, 2] - radii)
        qpos[i, 2] = -lowest + 1e-3
    return qpos, qvel


class BatchedSolo12:
    """N SOLO12 walk simulations stepped together (numpy in, numpy out); ``seed`` drives resets,
    randomisation and noise; results are identical at any ``num_threads``."""

    def __init__(
        self, num_envs: int, config: Solo12Config, seed: int | None = None, num_threads: int = 1
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.config = config
        self.model = build_model(config)
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread=num_threads)
        self.qpos = self.batch.bind("qpos")
        self.qvel = self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        self._scratch = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.stance = stance_joint_angles(config.stance_angle)
        self.step_count = np.zeros(num_envs, dtype=np.int64)
        self.last_action = np.zeros((num_envs, 12))
        self.target = np.tile(self.stance, (num_envs, 1))
        self.observation_keys: tuple[str, ...] = OBSERVATION_KEYS + (
            ("phase",) if config.phase_clock else ()
        )
        #: Columns of each key (and of ``"observation"``) in :meth:`observe`'s array.
        self.slices = column_slices(self.observation_keys + ("base_pos",))
        self.obs_dim = self.slices["base_pos"].start
        self.slices["observation"] = slice(0, self.obs_dim)
        self._n_noisy = sum(FEATURE_SIZES[k] for k in NOISY_KEYS)
        # randomisation: per-simulation model fields, nominal values kept
        self._base_body = self.model.body("base_link").id
        if config.friction_range is not None:
            self._friction = self.batch.expand("geom_friction")
            self._nominal_friction = self.model.geom_friction[:, 0].copy()
        if config.added_mass_range is not None:
            self._mass = self.batch.expand("body_mass")
            self._nominal_mass = float(self.model.body_mass[self._base_body])
        self._diverged = np.zeros(num_envs, dtype=bool)
        self._renderer = None
        self._render_data: mujoco.MjData | None = None

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, ids: np.ndarray | None = None) -> None:
        """Reset the simulations ``ids`` (all when None) to fresh randomised initial states."""
        ids = np.arange(self.num_envs) if ids is None else np.asarray(ids, dtype=np.int64)
        if ids.size == 0:
            return
        cfg = self.config
        if cfg.friction_range is not None:
            scale = self.rng.uniform(*cfg.friction_range, size=(ids.size, 1))
            self._friction[ids, :, 0] = self._nominal_friction[None, :] * scale
        if cfg.added_mass_range is not None:
            added = self.rng.uniform(*cfg.added_mass_range, size=ids.size)
            self._mass[ids, self._base_body] = self._nominal_mass + added
        qpos, qvel = sample_initial_states(self.model, cfg, self.rng, ids.size, self._scratch)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self.target[ids] = self.stance
        self.ctrl[ids] = self.stance
        self.step_count[ids] = 0
        self.last_action[ids] = 0.0
        self._diverged[ids] = False

    def step(self, action: np.ndarray) -> None:
        """Apply ``action [N, 12]`` (clipped to [-1, 1]) for one control period."""
        cfg = self.config
        action = np.clip(action, -1.0, 1.0)
        target = self.stance + cfg.action_scale * action
        lag = cfg.lag_substeps
        try:
            if lag:
                self.ctrl[:] = self.target
                self.batch.step(nstep=lag)
            self.ctrl[:] = target
            self.batch.step(nstep=cfg.n_substeps - lag)
        except mujoco.batch.SimulationError as err:  # pragma: no cover - unstable physics
            # those simulations kept their previous state; they end as falls (observe)
            self._diverged[np.asarray(err.ids)] = True
        self.target = target
        self.last_action = action
        self.step_count += 1

    def observe(self) -> tuple[np.ndarray, dict[str, slice], np.ndarray]:
        """``(values, slices, fell)``: a new float32 ``[N, obs_dim + 3]`` array of the
        observation keys in order then ``base_pos``, the :attr:`slices`, and the fall test of the
        noise-free state (non-finite states count as falls). Keeps the noise-free reward for
        :meth:`reward`."""
        cfg = self.config
        slices = self.slices
        out = np.empty((self.num_envs, self.obs_dim + 3), dtype=np.float32)
        write_features(self.qpos, self.qvel, out, slices)
        out[:, slices["last_action"]] = self.last_action
        if cfg.phase_clock:
            out[:, slices["phase"]] = phase_clock(self.step_count, cfg)
        fell = fallen(out[:, slices["base_height"]], out[:, slices["gravity"]], cfg)
        fell |= self._diverged
        finite = np.isfinite(out).all(axis=1)
        if not finite.all():  # pragma: no cover - diverged physics
            out[~finite] = 0.0
            fell |= ~finite
        self._reward = tracking_reward(
            out[:, slices["base_linvel"]], out[:, slices["base_angvel"]], cfg
        )
        if cfg.obs_noise_std > 0:
            n_noisy = self._n_noisy
            out[:, :n_noisy] += self.rng.normal(
                0.0, cfg.obs_noise_std, size=(self.num_envs, n_noisy)
            ).astype(np.float32)
        return out, slices, fell

    def reward(self) -> np.ndarray:
        """Tracking reward [N] of the state of the last :meth:`observe` (noise-free)."""
        return self._reward

    def render(
        self, index: int = 0, camera: str | int = "track", width: int = 320, height: int = 240
    ) -> np.ndarray:
        """RGB frame ``[height, width, 3]`` uint8 of simulation ``index`` seen by ``camera``."""
        if not 0 <= index < self.num_envs:
            raise IndexError(f"render index {index} out of range for {self.num_envs} envs")
        r = self._renderer
        if r is None or (r.height, r.width) != (height, width):
            if r is not None:
                r.close()
            self._renderer = r = OffscreenRenderer(self.model, width=width, height=height)
            self._render_data = mujoco.MjData(self.model)
        data = self._render_data
        data.qpos[:] = self.qpos[index]
        data.qvel[:] = self.qvel[index]
        mujoco.mj_forward(self.model, data)
        return r.render(self.model, data, camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
