"""Iterate a dataset in contiguous chunks (views of the memory-mapped data, no copy).

Used for whole-dataset quantities that do not fit one batch: normalisation statistics,
validation, and the whole-dataset log-weight normalisation of SMODICE / DOI.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from tensordict import TensorDictBase

from doi_torchrl.progress import progress_bar

if TYPE_CHECKING:
    from .dataset import OfflineDataset

__all__ = ["DEFAULT_CHUNK_SIZE", "chunks"]

DEFAULT_CHUNK_SIZE = 65536


def chunks(
    data: TensorDictBase | OfflineDataset,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    *,
    progress: bool = False,
    desc: str = "chunks",
) -> Iterator[TensorDictBase]:
    """Yield ``data[i : i + chunk_size]`` for consecutive ``i`` (the last chunk may be shorter).

    ``data`` is a TensorDict with one batch dimension or an :class:`OfflineDataset`. Slices of a
    memory-mapped TensorDict are views: nothing is read until a chunk's entries are used.
    ``progress=True`` shows a progress bar (:func:`doi_torchrl.progress.progress_bar`).
    """
    td = data if isinstance(data, TensorDictBase) else data.td
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    n = td.shape[0]
    starts = range(0, n, chunk_size)
    if progress:
        starts = progress_bar(starts, desc=desc, total=len(starts))
    for start in starts:
        yield td[start : start + chunk_size]
