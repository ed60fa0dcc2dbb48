"""Contiguous chunks of a dataset (views of the memory-mapped data, no copy), for whole-dataset
quantities that do not fit one batch."""

from __future__ import annotations

from collections.abc import Iterator

from tensordict import TensorDictBase

DEFAULT_CHUNK_SIZE = 65536


def chunks(td: TensorDictBase, chunk_size: int = DEFAULT_CHUNK_SIZE) -> Iterator[TensorDictBase]:
    """Yield ``td[i : i + chunk_size]`` for consecutive ``i`` (the last chunk may be shorter);
    ``td`` has one batch dimension. Nothing is read until a chunk's entries are used."""
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    for start in range(0, td.shape[0], chunk_size):
        yield td[start : start + chunk_size]
