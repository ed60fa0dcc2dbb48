"""Observation-normalisation statistics: per-feature mean and population std, floored."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .chunking import DEFAULT_CHUNK_SIZE, chunks

DEFAULT_MIN_STD = 1e-6


def mean_std(
    x: torch.Tensor, min_std: float = DEFAULT_MIN_STD
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and population std (floored at ``min_std``) over the rows of ``x``, in ``x``'s dtype:
    what the training pipeline standardises with. :func:`compute_normalization` (the card's
    statistics) agrees with it to about one float32 ulp, not bit for bit."""
    return x.mean(0), x.std(0, unbiased=False).clamp_min(min_std)


def compute_normalization(
    td: TensorDictBase, keys: Sequence[NestedKey], *, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> dict[NestedKey, tuple[torch.Tensor, torch.Tensor]]:
    """Per key ``(mean, std)`` float32 (the key's feature shape) over all rows of ``td``, in chunks
    with float64 accumulation (Chan's parallel update); std floored at ``DEFAULT_MIN_STD``."""
    count = 0
    mean: dict[NestedKey, torch.Tensor] = {}
    m2: dict[NestedKey, torch.Tensor] = {}
    for chunk in chunks(td, chunk_size):
        n_b = chunk.shape[0]
        for key in keys:
            x = chunk.get(key).to(torch.float64)
            mean_b = x.mean(0)
            m2_b = (x - mean_b).pow(2).sum(0)
            if key not in mean:
                mean[key], m2[key] = mean_b, m2_b
                continue
            delta = mean_b - mean[key]
            total = count + n_b
            mean[key] = mean[key] + delta * (n_b / total)
            m2[key] = m2[key] + m2_b + delta.pow(2) * (count * n_b / total)
        count += n_b
    if count == 0:
        raise ValueError("cannot compute normalisation statistics of an empty dataset")
    return {
        key: (
            mean[key].to(torch.float32),
            (m2[key] / count).sqrt().clamp_min(DEFAULT_MIN_STD).to(torch.float32),
        )
        for key in keys
    }
