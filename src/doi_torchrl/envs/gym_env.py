"""Gymnasium version of the SOLO12 walk task: ``gymnasium.make("doi_torchrl/Solo12Walk-v0")``.

Registered when :mod:`doi_torchrl.envs` is imported. Observations are a ``spaces.Dict`` of the
named keys (``OBSERVATION_KEYS``, ``"phase"`` with ``phase_clock=True``, ``"base_pos"``; float32)
and ``"step_count"`` (int64, shape (1,)); with ``flat_observation=True`` a ``spaces.Box`` (D,)
float32 holding the concatenation of ``OBSERVATION_KEYS`` (the TorchRL env's ``"observation"``)
instead, with the named keys in ``info``. Falls end an episode as ``terminated``, the time
limit (``episode_length`` steps) as ``truncated``; no extra ``TimeLimit`` wrapper is registered.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _features as F
from ._config import Solo12Config
from ._sim import BatchedSolo12

__all__ = ["GYM_ID", "Solo12GymEnv", "register_gymnasium"]

GYM_ID = "doi_torchrl/Solo12Walk-v0"


class Solo12GymEnv(gymnasium.Env):
    """SOLO12 walking as a single gymnasium env (options: :class:`Solo12Config`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        render_mode: str | None = None,
        flat_observation: bool = False,
        width: int = 320,
        height: int = 240,
        **options: Any,
    ) -> None:
        self.config = Solo12Config.from_options(**options)
        self.sim = BatchedSolo12(1, self.config)
        self.flat_observation = flat_observation
        self.render_mode = render_mode
        self._size = (width, height)
        self.metadata = dict(self.metadata, render_fps=round(1.0 / self.config.control_dt))
        self.observation_keys = self.sim.observation_keys
        self.action_space = spaces.Box(-1.0, 1.0, shape=(12,), dtype=np.float32)
        if flat_observation:
            self.observation_space = spaces.Box(
                -np.inf, np.inf, shape=(self.sim.obs_dim,), dtype=np.float32
            )
        else:
            obs = {
                k: spaces.Box(-np.inf, np.inf, shape=(F.FEATURE_SIZES[k],), dtype=np.float32)
                for k in self.observation_keys + ("base_pos",)
            }
            obs["step_count"] = spaces.Box(0, np.iinfo(np.int64).max, shape=(1,), dtype=np.int64)
            self.observation_space = spaces.Dict(obs)

    def _obs(self) -> tuple[Any, dict[str, Any], bool]:
        values, slices, fell = self.sim.observe()
        named = {k: values[0, sl] for k, sl in slices.items() if k != "observation"}
        named["step_count"] = self.sim.step_count[:1].copy()
        if self.flat_observation:
            return values[0, slices["observation"]], named, bool(fell[0])
        return named, {}, bool(fell[0])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        self.sim.reset()
        obs, info, _ = self._obs()
        return obs, info

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (12,):
            raise ValueError(
                f"Solo12GymEnv.step: 'action' must have shape (12,), got {action.shape}"
            )
        if not np.isfinite(action).all():
            raise ValueError("Solo12GymEnv.step: 'action' has non-finite values (NaN/inf)")
        self.sim.step(action[None])
        obs, info, fell = self._obs()
        reward = float(self.sim.reward()[0])
        truncated = bool(self.sim.step_count[0] >= self.config.episode_length) and not fell
        return obs, reward, fell, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        width, height = self._size
        return self.sim.render(0, "track", width=width, height=height)

    def close(self) -> None:
        self.sim.close()


def register_gymnasium() -> None:
    """Register :data:`GYM_ID` (idempotent)."""
    if GYM_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ID, entry_point="doi_torchrl.envs.gym_env:Solo12GymEnv")
