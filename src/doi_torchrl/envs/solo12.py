"""SOLO12 quadruped domain for dm_control, shaped like ``dm_control.suite.quadruped``.

``load("walk", **options)`` returns a :class:`dm_control.rl.control.Environment` whose physics is
the SOLO12 model built at run time from the ``example-robot-data`` URDF (see
``doi_torchrl.envs._model``) and whose task is :class:`Walk`: track a forward velocity command
of 1 m/s. Observations are the named keys of ``OBSERVATION_KEYS`` (plus ``"phase"`` with
``phase_clock=True``), ``"base_pos"`` and ``"step_count"``; the reward and the fall test are the
same functions the batched TorchRL env uses. A fall ends the episode with discount 0
(terminated); the time limit with discount 1 (truncated).
"""

from __future__ import annotations

import collections
from typing import Any

import numpy as np
from dm_control import mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from . import _features as F
from ._config import JOINT_NAMES, Solo12Config
from ._model import build_model, stance_joint_angles
from ._sim import sample_initial_states

__all__ = ["SUITE_TASKS", "Physics", "Walk", "load"]

SUITE_TASKS = ("walk",)


class Physics(mujoco.Physics):
    """SOLO12 physics with named feature accessors (the task's observation pieces)."""

    def _features(self) -> dict[str, np.ndarray]:
        feats = F.features(self.data.qpos[None], self.data.qvel[None])
        return {k: v[0] for k, v in feats.items()}

    def base_height(self) -> float:
        """Height of the base above the floor (m)."""
        return float(self.data.qpos[2])

    def base_pos(self) -> np.ndarray:
        """World position of the base (m)."""
        return self.data.qpos[0:3].copy()

    def base_linvel(self) -> np.ndarray:
        """Base linear velocity in the base frame (m/s)."""
        return self._features()["base_linvel"]

    def base_angvel(self) -> np.ndarray:
        """Base angular velocity in the base frame (rad/s)."""
        return self.data.qvel[3:6].copy()

    def gravity(self) -> np.ndarray:
        """Unit gravity vector in the base frame."""
        return self._features()["gravity"]

    def heading(self) -> np.ndarray:
        """(cos yaw, sin yaw) of the base."""
        return self._features()["heading"]

    def joint_pos(self) -> np.ndarray:
        """Joint angles (rad) in ``JOINT_NAMES`` order."""
        return self.named.data.qpos[list(JOINT_NAMES)].copy()

    def joint_vel(self) -> np.ndarray:
        """Joint velocities (rad/s) in ``JOINT_NAMES`` order."""
        return self.named.data.qvel[list(JOINT_NAMES)].copy()

    def torso_upright(self) -> float:
        """Cosine of the body's tilt (1 when level)."""
        return float(-self.gravity()[2])


class Walk(base.Task):
    """Walk forward at ``config.command_vx`` (m/s) on flat ground.

    Actions in [-1, 1]^12 set the position targets ``stance + action_scale * action``.
    """

    def __init__(self, config: Solo12Config | None = None, random: Any = None) -> None:
        super().__init__(random=random)
        self.config = config or Solo12Config()
        self._stance = stance_joint_angles(self.config.stance_angle)
        self._last_action = np.zeros(12)
        self._target = self._stance.copy()
        self._nominal: dict[str, np.ndarray] | None = None

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((12,), np.float64, -1.0, 1.0, name="action")

    def initialize_episode(self, physics: Physics) -> None:
        cfg, model = self.config, physics.model
        if self._nominal is None:
            self._nominal = {
                "friction": np.array(model.geom_friction[:, 0]),
                "mass": np.array(model.body_mass),
            }
        if cfg.friction_range is not None:
            model.geom_friction[:, 0] = self._nominal["friction"] * self.random.uniform(
                *cfg.friction_range
            )
        if cfg.added_mass_range is not None:
            base_id = physics.model.name2id("base_link", "body")
            model.body_mass[base_id] = self._nominal["mass"][base_id] + self.random.uniform(
                *cfg.added_mass_range
            )
        qpos, qvel = sample_initial_states(model.ptr, cfg, self.random, 1)
        with physics.reset_context():
            physics.data.qpos[:] = qpos[0]
            physics.data.qvel[:] = qvel[0]
            physics.data.ctrl[:] = self._stance
        self._last_action = np.zeros(12)
        self._target = self._stance.copy()
        super().initialize_episode(physics)

    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        target = self._stance + self.config.action_scale * action
        lag = self.config.lag_substeps
        if lag:  # the previous target holds for the lag; the env runs the remaining substeps
            physics.set_control(self._target)
            physics.step(lag)
        physics.set_control(target)
        self._target = target
        self._last_action = action

    def step_count(self, physics: Physics) -> int:
        return int(round(physics.time() / self.config.control_dt))

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        cfg = self.config
        feats = physics._features()
        obs = collections.OrderedDict()
        for key in F.OBSERVATION_KEYS:
            value = self._last_action if key == "last_action" else feats[key]
            obs[key] = np.asarray(value, dtype=np.float64).copy()
        if cfg.obs_noise_std > 0:
            for key in F.NOISY_KEYS:
                obs[key] = obs[key] + self.random.normal(0.0, cfg.obs_noise_std, obs[key].shape)
        count = self.step_count(physics)
        if cfg.phase_clock:
            obs["phase"] = F.phase_clock(np.array([count]), cfg)[0]
        obs["base_pos"] = feats["base_pos"].copy()
        obs["step_count"] = np.array([count], dtype=np.int64)
        return obs

    def get_reward(self, physics: Physics) -> float:
        feats = physics._features()
        return float(
            F.tracking_reward(feats["base_linvel"][None], feats["base_angvel"][None], self.config)[
                0
            ]
        )

    def get_termination(self, physics: Physics) -> float | None:
        feats = physics._features()
        fell = F.fallen(feats["base_height"][None], feats["gravity"][None], self.config)[0]
        return 0.0 if fell or not np.isfinite(physics.data.qpos).all() else None


def load(
    task: str = "walk",
    *,
    random: Any = None,
    environment_kwargs: dict[str, Any] | None = None,
    **options: Any,
) -> control.Environment:
    """The SOLO12 dm_control environment.

    Args:
        task: ``"walk"`` (the only task).
        random: seed or ``np.random.RandomState`` of the task (initial states, randomisation).
        environment_kwargs: extra keywords of :class:`dm_control.rl.control.Environment`.
        **options: task options, the fields of :class:`~doi_torchrl.envs.Solo12Config`.
    """
    if task not in SUITE_TASKS:
        raise ValueError(f"unknown SOLO12 task {task!r}; available: {SUITE_TASKS}")
    config = Solo12Config.from_options(**options)
    physics = Physics.from_model(wrapper.MjModel(build_model(config)))
    n_sub = config.n_substeps - config.lag_substeps
    kwargs = dict(environment_kwargs or {})
    kwargs.setdefault("n_sub_steps", n_sub)
    # the lagged substeps run inside Walk.before_step, so the env's own step is n_sub long
    # (episode_length - 0.5) steps: the env ends at step_count >= limit, robust to rounding
    kwargs.setdefault("time_limit", (config.episode_length - 0.5) * n_sub * config.sim_dt)
    return control.Environment(physics, Walk(config, random=random), **kwargs)
