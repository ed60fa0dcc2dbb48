"""SOLO12 quadruped domain for dm_control, shaped like ``dm_control.suite.quadruped``.

``load("walk", **options)`` returns a :class:`dm_control.rl.control.Environment` on the SOLO12
model (``doi_torchrl.envs._model``) whose task, :class:`Walk`, tracks a 1 m/s forward command.
Observations: the keys of ``OBSERVATION_KEYS`` (plus ``"phase"`` with ``phase_clock=True``),
``"base_pos"`` and ``"step_count"``; reward and fall test are the batched env's functions. A fall
ends the episode with discount 0 (terminated), the time limit with discount 1 (truncated).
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

from . import _sim as F
from ._config import Solo12Config
from ._model import build_model, stance_joint_angles

__all__ = ["load"]


def _features(physics: mujoco.Physics) -> dict[str, np.ndarray]:
    feats = F.features(physics.data.qpos[None], physics.data.qvel[None])
    return {k: v[0] for k, v in feats.items()}


class Walk(base.Task):
    """Walk forward at ``config.command_vx`` (m/s) on flat ground; actions in [-1, 1]^12 set
    the position targets ``stance + action_scale * action``."""

    def __init__(self, config: Solo12Config | None = None, random: Any = None) -> None:
        super().__init__(random=random)
        self.config = config or Solo12Config()
        self._stance = stance_joint_angles(self.config.stance_angle)
        self._last_action = np.zeros(12)
        self._target = self._stance.copy()
        self._nominal: dict[str, np.ndarray] | None = None

    def action_spec(self, physics: mujoco.Physics) -> specs.BoundedArray:
        return specs.BoundedArray((12,), np.float64, -1.0, 1.0, name="action")

    def initialize_episode(self, physics: mujoco.Physics) -> None:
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
        qpos, qvel = F.sample_initial_states(model.ptr, cfg, self.random, 1)
        with physics.reset_context():
            physics.data.qpos[:] = qpos[0]
            physics.data.qvel[:] = qvel[0]
            physics.data.ctrl[:] = self._stance
        self._last_action = np.zeros(12)
        self._target = self._stance.copy()
        super().initialize_episode(physics)

    def before_step(self, action: np.ndarray, physics: mujoco.Physics) -> None:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        target = self._stance + self.config.action_scale * action
        lag = self.config.lag_substeps
        if lag:  # the previous target holds for the lag; the env runs the remaining substeps
            physics.set_control(self._target)
            physics.step(lag)
        physics.set_control(target)
        self._target = target
        self._last_action = action

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        cfg = self.config
        feats = _features(physics)
        obs = collections.OrderedDict()
        for key in F.OBSERVATION_KEYS:
            value = self._last_action if key == "last_action" else feats[key]
            obs[key] = np.asarray(value, dtype=np.float64).copy()
        if cfg.obs_noise_std > 0:
            for key in F.NOISY_KEYS:
                obs[key] = obs[key] + self.random.normal(0.0, cfg.obs_noise_std, obs[key].shape)
        count = int(round(physics.time() / cfg.control_dt))
        if cfg.phase_clock:
            obs["phase"] = F.phase_clock(np.array([count]), cfg)[0]
        obs["base_pos"] = feats["base_pos"].copy()
        obs["step_count"] = np.array([count], dtype=np.int64)
        return obs

    def get_reward(self, physics: mujoco.Physics) -> float:
        f = _features(physics)
        reward = F.tracking_reward(f["base_linvel"][None], f["base_angvel"][None], self.config)
        return float(reward[0])

    def get_termination(self, physics: mujoco.Physics) -> float | None:
        feats = _features(physics)
        fell = F.fallen(feats["base_height"][None], feats["gravity"][None], self.config)[0]
        return 0.0 if fell or not np.isfinite(physics.data.qpos).all() else None


def load(
    task: str = "walk",
    *,
    random: Any = None,
    environment_kwargs: dict[str, Any] | None = None,
    **options: Any,
) -> control.Environment:
    """The SOLO12 dm_control environment of ``task`` (``"walk"``, the only one): ``random`` is
    the task's seed or ``np.random.RandomState``, ``environment_kwargs`` go to
    :class:`dm_control.rl.control.Environment`, ``options`` are :class:`Solo12Config` fields."""
    if task != "walk":
        raise ValueError(f"unknown SOLO12 task {task!r}; available: ('walk',)")
    config = Solo12Config.from_options(**options)
    physics = mujoco.Physics.from_model(wrapper.MjModel(build_model(config)))
    n_sub = config.n_substeps - config.lag_substeps
    kwargs = dict(environment_kwargs or {})
    kwargs.setdefault("n_sub_steps", n_sub)
    # the lagged substeps run inside Walk.before_step, so the env's own step is n_sub long
    # (episode_length - 0.5) steps: the env ends at step_count >= limit, robust to rounding
    kwargs.setdefault("time_limit", (config.episode_length - 0.5) * n_sub * config.sim_dt)
    return control.Environment(physics, Walk(config, random=random), **kwargs)
