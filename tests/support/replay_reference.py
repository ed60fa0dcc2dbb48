"""The batches ``TransitionSampler`` drew through TorchRL's replay buffers before it drew its
rows itself: the reference its fast path is checked against (``tests/unit/test_fast_paths.py``)
and timed against (``benchmarks/step_overhead.py``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler


class IndexSubsetSampler(Sampler):
    """The replaced sampler of the ``"initial"`` rows: uniform over fixed row indices."""

    def __init__(self, indices: torch.Tensor) -> None:
        super().__init__()
        self.indices = indices

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        pick = torch.randint(self.indices.numel(), (batch_size,), generator=self._rng)
        return self.indices[pick], {}

    def _empty(self) -> None: ...

    def dumps(self, path: Any) -> None: ...

    def loads(self, path: Any) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None: ...


def replay_buffer_sampler(
    td: TensorDictBase,
    batch_size: int,
    *,
    seed: int,
    keys: Sequence | None = None,
    initial: torch.Tensor | None = None,
    initial_keys: Sequence = (),
) -> Callable[[], TensorDictBase]:
    """``sample()`` of the replay-buffer way: ``keys`` of ``td`` (all by default) drawn
    uniformly, plus, with ``initial`` row indices, an ``"initial"`` sub-batch of
    ``initial_keys`` drawn from them; one generator seeded ``seed`` for both."""
    gen = torch.Generator().manual_seed(seed)
    data = td if keys is None else td.select(*keys, strict=True)
    main = TensorDictReplayBuffer(
        storage=TensorStorage(data), sampler=RandomSampler(), batch_size=batch_size, generator=gen
    )
    starts = None
    if initial is not None:
        starts = TensorDictReplayBuffer(
            storage=TensorStorage(td.select(*initial_keys, strict=True)),
            sampler=IndexSubsetSampler(initial),
            batch_size=batch_size,
            generator=gen,
        )

    def sample() -> TensorDictBase:
        batch = main.sample()
        if starts is not None:
            batch.set("initial", starts.sample().exclude("index"))
        return batch

    return sample
