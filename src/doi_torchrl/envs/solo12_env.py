"""Batched TorchRL env of the SOLO12 walk task: N MuJoCo simulations in one process.

One ``MjModel`` and N simulation states stepped in C by :class:`mujoco.batch.Batch` (no
``ParallelEnv``, no subprocesses); observations are computed for all N at once with numpy and
handed to torch without copies, so the per-step Python/TensorDict overhead stays small
(``benchmarks/env_throughput.py`` measures it against a raw ``mj_step`` loop).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from doi_torchrl.device import resolve_device

from . import _features as F
from ._config import JOINT_NAMES, Solo12Config
from ._sim import BatchedSolo12

__all__ = ["Solo12Env"]


class Solo12Env(EnvBase):
    """SOLO12 walking at a 1 m/s forward command, as a batched TorchRL env (batch size [N]).

    Args:
        num_envs: N, the number of simulations stepped together.
        device: where the tensordicts live (default: ``"cuda"`` if available, else ``"cpu"``);
            physics runs on the CPU.
        seed: seed of the resets, domain randomisation and observation noise
            (:meth:`set_seed` reseeds).
        num_threads: threads of the MuJoCo batch (results are identical at any count).
        **options: task options, the fields of :class:`~doi_torchrl.envs.Solo12Config`
            (``kp``, ``kd``, ``torque_limit``, ``action_scale``, ``episode_length``,
            ``friction_range``, ``phase_clock``, ...).

    Tensordict entries (all with leading batch dim N):

    - ``"action"`` [N, 12] in [-1, 1]: joint targets ``stance + action_scale * action``
      (JOINT_NAMES order: FL, FR, HL, HR x HAA, HFE, KFE). Out-of-range actions are clipped;
      a wrong shape or a non-finite value raises ``ValueError``.
    - observations: the keys of :attr:`observation_keys` (float32; see
      ``doi_torchrl.envs._features.OBSERVATION_KEYS`` for units and frames), their
      concatenation ``"observation"`` [N, D] in that order (D = 48, 50 with the phase clock),
      ``"base_pos"`` [N, 3] (world position, not in ``"observation"``) and ``"step_count"``
      [N, 1] int64 (control steps since the episode's reset).
    - ``("next", "reward")`` [N, 1]: velocity tracking reward in (0, 1].
    - ``("next", "terminated")`` [N, 1] bool: a fall; ``("next", "truncated")``: the time
      limit (``episode_length`` steps; never ``terminated``); ``"done"`` = either.

    Partial resets follow TorchRL: ``env.reset(td)`` with a ``"_reset"`` [N, 1] mask resets
    only the masked envs (``step_count`` restarts at 0 there); the others keep their state.
    """

    #: Observation keys concatenated into ``"observation"`` (without the phase clock).
    observation_keys: tuple[str, ...] = F.OBSERVATION_KEYS
    joint_names: tuple[str, ...] = JOINT_NAMES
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
        self.sim = BatchedSolo12(self.num_envs, config, seed=seed, num_threads=num_threads)
        self.observation_keys = self.sim.observation_keys
        self._cpu = torch.device(self.device).type == "cpu"
        self._split_keys = self.observation_keys + ("base_pos",)
        self._split_sizes = [F.FEATURE_SIZES[k] for k in self._split_keys]
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)
        self.sim.reset()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        obs = {
            key: Unbounded(shape=(n, F.FEATURE_SIZES[key]), dtype=torch.float32, device=dev)
            for key in self.observation_keys + ("base_pos",)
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

    # ------------------------------------------------------------------ core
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
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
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

    # ------------------------------------------------------------------ extras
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
