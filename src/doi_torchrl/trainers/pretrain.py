"""The whole-dataset ``expert_log_weight`` log η_Ẽ of a trained SMODICE value
(:func:`precompute_expert_log_weights`), the input DOI's losses read."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.objectives.smodice import dataset_log_weights

__all__ = ["precompute_expert_log_weights"]


def precompute_expert_log_weights(
    smodice_loss: torch.nn.Module,
    dataset_td: TensorDictBase,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    device: torch.device | str | None = None,
    key: str = "expert_log_weight",
    write: bool = True,
) -> torch.Tensor:
    """log η_Ẽ ``[N, 1]`` for every transition, normalised over the whole dataset
    (``mean(exp(.)) == 1``), also stored as ``key`` in ``dataset_td`` with ``write``. Raises if
    a value is not finite (DOI needs the KL SMODICE)."""
    log_w = dataset_log_weights(smodice_loss, dataset_td, chunk_size=chunk_size, device=device)
    if log_w.shape != (dataset_td.shape[0], 1):
        raise ValueError(
            f"precompute_expert_log_weights: got shape {tuple(log_w.shape)}, expected "
            f"[{dataset_td.shape[0]}, 1]"
        )
    if not torch.isfinite(log_w).all():
        bad = int((~torch.isfinite(log_w)).sum())
        raise ValueError(
            f"precompute_expert_log_weights: {bad} non-finite log-weights (χ² SMODICE gives "
            f"-inf where η = 0; DOI needs the KL divergence)"
        )
    if write:
        dataset_td.set(key, log_w.to(dataset_td.device) if dataset_td.device else log_w)
    return log_w
