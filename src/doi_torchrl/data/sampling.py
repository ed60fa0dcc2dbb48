"""Sampling transitions (plus an ``"initial"`` sub-batch) straight from a dataset's TensorDict.

:class:`TransitionSampler` wraps the dataset's (memory-mapped) TensorDict in TorchRL's
``TensorStorage`` without copying it and draws batches with a ``TensorDictReplayBuffer``; a
second buffer over the same data uses :class:`SubsetSampler` to draw episode-start rows
(``is_init``) for the ``"initial"`` sub-batch (s0 ~ μ0 of the dual objectives, eq. 11).
Only the sampled rows are read from disk. Both buffers share one ``torch.Generator``, so a seed
fixes the whole sequence of batches.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    RandomSampler,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from doi_torchrl.device import resolve_device

__all__ = ["SubsetSampler", "TransitionSampler"]


class SubsetSampler(Sampler):
    """A TorchRL sampler drawing uniformly, with replacement, from a fixed set of row indices."""

    def __init__(self, indices: torch.Tensor) -> None:
        super().__init__()
        indices = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        if indices.numel() == 0:
            raise ValueError("SubsetSampler needs at least one index")
        self.indices = indices

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        pick = torch.randint(self.indices.numel(), (batch_size,), generator=self._rng)
        return self.indices[pick], {}

    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:  # stateless apart from the indices
        ...

    def loads(self, path: Any) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return


class TransitionSampler:
    """Batches ``[B]`` of transitions with an independently sampled ``"initial"`` sub-batch ``[B]``.

    Args:
        td: the dataset's TensorDict (batch ``[N]``), typically memory-mapped; never copied.
        batch_size: B.
        initial_indices: row indices of episode starts (``is_init``).
        initial_keys: the keys copied into ``"initial"`` (the observation keys).
        device: where batches are moved (default: ``"cuda"`` if available, else ``"cpu"``).
        seed: seeds the sampler's ``torch.Generator`` (default: drawn from torch's global RNG,
            so ``torch.manual_seed`` makes it reproducible too).
        keys: the keys to sample (default: all); fewer keys read less from disk.
        with_initial: add the ``"initial"`` sub-batch.
        replacement: sample with replacement (default) or epoch-wise without replacement.

    Each batch also holds ``"index"`` (the sampled row numbers, TorchRL's replay-buffer
    convention), useful to look rows up in the dataset. ``sample()`` returns one batch;
    iterating yields batches forever (use ``itertools.islice``). The sampler fixes the set of
    keys when it is built: create it after adding entries such as ``expert_log_weight``.
    Rows are read from the memory map on demand (the first touches of a cold file cost page
    faults; once the pages are cached, sampling runs as fast as from an in-memory TensorDict).
    """

    def __init__(
        self,
        td: TensorDictBase,
        batch_size: int,
        *,
        initial_indices: torch.Tensor | None = None,
        initial_keys: Sequence[NestedKey] = ("observation",),
        device: torch.device | str | None = None,
        seed: int | None = None,
        keys: Sequence[NestedKey] | None = None,
        with_initial: bool = True,
        replacement: bool = True,
    ) -> None:
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.device = resolve_device(device)
        self.batch_size = batch_size
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self.generator = torch.Generator().manual_seed(seed)
        data = td if keys is None else td.select(*keys, strict=True)
        self.storage_td = data
        sampler = RandomSampler() if replacement else SamplerWithoutReplacement(drop_last=False)
        self._buffer = TensorDictReplayBuffer(
            storage=TensorStorage(data),
            sampler=sampler,
            batch_size=batch_size,
            generator=self.generator,
        )
        self._initial: TensorDictReplayBuffer | None = None
        if with_initial:
            if initial_indices is None or len(initial_indices) == 0:
                raise ValueError("with_initial=True needs episode-start rows (is_init)")
            self._initial = TensorDictReplayBuffer(
                storage=TensorStorage(td.select(*initial_keys, strict=True)),
                sampler=SubsetSampler(initial_indices),
                batch_size=batch_size,
                generator=self.generator,
            )

    def sample(self) -> TensorDictBase:
        """One batch ``[B]`` on ``self.device`` (``"initial"`` included if requested)."""
        batch = self._buffer.sample()
        if self._initial is not None:
            initial = self._initial.sample()
            initial = initial.exclude("index")
            batch.set("initial", initial)
        return batch.to(self.device, non_blocking=True)

    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            yield self.sample()
