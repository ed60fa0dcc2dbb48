"""The SOLO12 walk task as a batched TorchRL env, :class:`Solo12Env` (one process, observations
handed to torch without copies), and as the gymnasium env :data:`GYM_ID`: a ``spaces.Dict`` of the
named keys, ``"base_pos"`` and ``"step_count"`` (int64, (1,)), or with ``flat_observation=True``
the Box (D,) of ``"observation"`` (the named keys in ``info``); falls are ``terminated``, the
time limit ``truncated``."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from doi_torchrl.device import resolve_device

from . import _sim as F
from ._config import Solo12Config

__all__ = ["GYM_ID", "Solo12Env"]


class Solo12Env(EnvBase):
    """SOLO12 walking at a 1 m/s forward command, as a batched TorchRL env (batch size [N]).

    ``num_envs`` simulations; ``device`` of the tensordicts (default ``"cuda"`` if available;
    physics runs on the CPU); ``seed`` of the resets, randomisation and observation noise;
    ``num_threads`` of the MuJoCo batch (results identical at any count); ``options``: the
    fields of :class:`~doi_torchrl.envs.Solo12Config`. Entries (leading dim N):

    - ``"action"`` [N, 12] in [-1, 1] (clipped): joint targets ``stance + action_scale *
      action``, legs FL, FR, HL, HR x (HAA, HFE, KFE); a wrong shape or a non-finite value
      raises ``ValueError``.
    - the float32 :attr:`observation_keys` (``OBSERVATION_KEYS`` gives units and frames), their
      concatenation ``"observation"`` [N, D] (D = 48, 50 with the phase clock), ``"base_pos"``
      [N, 3] (world position) and ``"step_count"`` [N, 1] int64 (steps since the reset).
    - ``("next", "reward")`` [N, 1] in (0, 1]; ``"terminated"``: a fall; ``"truncated"``: the
      time limit (``episode_length`` steps, never ``terminated``); ``"done"``: either.

    ``env.reset(td)`` with a ``"_reset"`` [N, 1] mask resets only the masked envs.
    """

    #: Shadows EnvBase's property: the keys concatenated into ``"observation"``.
    observation_keys: tuple[str, ...] = F.OBSERVATION_KEYS
    batch_locked = True

    def __init__(
        self,
        num_envs: int = 1,
        device: Any = None,
        seed: int | None = None,
        *,
        num_threads: int = 1,
        **options: Any,
    ) -> None:
        device = resolve_device(device)
        config = Solo12Config.from_options(**options)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = config
        self.num_envs = int(num_envs)
        self.sim = F.BatchedSolo12(self.num_envs, config, seed=seed, num_threads=num_threads)
        self.observation_keys = self.sim.observation_keys
        self._cpu = torch.device(self.device).type == "cpu"
        self._split_keys = self.observation_keys + ("base_pos",)
        self._split_sizes = [F.FEATURE_SIZES[k] for k in self._split_keys]
        n, dev = self.num_envs, self.device
        obs = {
            key: Unbounded(shape=(n, F.FEATURE_SIZES[key]), dtype=torch.float32, device=dev)
            for key in self._split_keys
        }
        obs["observation"] = Unbounded(shape=(n, self.sim.obs_dim), dtype=torch.float32, device=dev)
        obs["step_count"] = Unbounded(shape=(n, 1), dtype=torch.int64, device=dev)
        self.observation_spec = Composite(obs, shape=(n,), device=dev)
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(n, 12), dtype=torch.float32, device=dev
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = {"dtype": torch.bool, "device": dev}
        self.done_spec = Composite(
            done=Bounded(0, 1, shape=(n, 1), **flag),
            terminated=Bounded(0, 1, shape=(n, 1), **flag),
            truncated=Bounded(0, 1, shape=(n, 1), **flag),
            shape=(n,),
            device=dev,
        )
        if seed is not None:
            self.set_seed(seed)
        self.sim.reset()

    def _observation_dict(self) -> tuple[dict[str, torch.Tensor], np.ndarray]:
        values, _, fell = self.sim.observe()
        flat = torch.from_numpy(values)
        # one split call for all the named views (keys are contiguous, in order)
        out = dict(zip(self._split_keys, flat.split(self._split_sizes, dim=1), strict=True))
        out["observation"] = flat[:, : self.sim.obs_dim]
        out["step_count"] = torch.from_numpy(self.sim.step_count.reshape(-1, 1).copy())
        return out, fell

    def _to_td(self, data: dict[str, torch.Tensor]) -> TensorDict:
        # the entries are fresh CPU tensors of the right shapes: skip TensorDict's checks
        td = TensorDict._new_unsafe(data, batch_size=self.batch_size)
        return td if self._cpu else td.to(self.device, non_blocking=True)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            self.sim.reset()
        else:
            mask = mask.reshape(self.num_envs).cpu().numpy()
            self.sim.reset(np.flatnonzero(mask))
        data, _ = self._observation_dict()
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        data.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._to_td(data)

    def _check_action(self, action: torch.Tensor | None) -> np.ndarray:
        if action is None:
            raise KeyError("Solo12Env.step: the tensordict has no 'action' entry [N, 12]")
        if tuple(action.shape) != (self.num_envs, 12):
            raise ValueError(
                f"Solo12Env.step: 'action' must have shape ({self.num_envs}, 12) "
                f"(num_envs, joints), got {tuple(action.shape)}"
            )
        a = action.detach()
        if not self._cpu:
            a = a.cpu()
        a = a.numpy().astype(np.float64)
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            raise ValueError(
                f"Solo12Env.step: 'action' {tuple(action.shape)} has non-finite values "
                f"(NaN/inf) in env(s) {bad[:8].tolist()}"
            )
        return a

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._check_action(tensordict.get("action", None))
        sim = self.sim
        sim.step(action)
        data, fell = self._observation_dict()
        truncated = (sim.step_count >= self.config.episode_length) & ~fell
        reward = sim.reward().astype(np.float32).reshape(-1, 1)
        data["reward"] = torch.from_numpy(reward)
        data["terminated"] = torch.from_numpy(fell.reshape(-1, 1))
        data["truncated"] = torch.from_numpy(truncated.reshape(-1, 1))
        data["done"] = torch.from_numpy((fell | truncated).reshape(-1, 1))
        return self._to_td(data)

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    def render(
        self, index: int = 0, camera: str | int = "track", width: int = 320, height: int = 240
    ) -> np.ndarray:
        """RGB frame ``[height, width, 3]`` uint8 of env ``index`` from camera ``camera``."""
        return self.sim.render(index=index, camera=camera, width=width, height=height)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sim.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # pragma: no cover - older signature
            super().close()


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
        self.sim = F.BatchedSolo12(1, self.config)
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
    if GYM_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ID, entry_point="doi_torchrl.envs.solo12_env:Solo12GymEnv")
