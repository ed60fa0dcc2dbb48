"""Pre-computation for DOI: :func:`train_loss` (the state discriminator, SMODICE's value) and
the whole-dataset ``expert_log_weight`` (:func:`precompute_expert_log_weights`)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.device import resolve_device
from doi_torchrl.objectives.smodice import dataset_log_weights
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = ["precompute_expert_log_weights", "train_loss"]


def train_loss(
    loss: torch.nn.Module,
    sampler: Any,
    steps: int,
    *,
    lr: float = 3e-4,
    weight_decay: float = 0.0,
    logger: Any = None,
    log_every: int = 100,
    log_prefix: str = "train",
    device: torch.device | str | None = None,
    progress: bool = True,
    desc: str = "train",
) -> dict[str, list[float]]:
    """Minimise the sum of the ``loss_*`` entries of ``loss(sampler.sample())`` with Adam for
    ``steps`` steps on ``device`` (``None``/``"auto"``: CUDA when available); metrics are logged
    (``{log_prefix}/{name}``) every ``log_every`` steps and at the last, and returned as a history.
    """
    device = resolve_device(device)
    loss = loss.to(device)
    params = [p for p in loss.parameters() if p.requires_grad]
    if not params:
        raise ValueError("train_loss: the loss has no trainable parameters")
    optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)

    def update(step: int) -> TensorDictBase:
        out = loss(sampler.sample().to(device))
        return optimize(out, [optimizer], who="train_loss", where=f"step {step}")

    return train_loop(
        update,
        steps,
        logger=logger,
        prefix=log_prefix,
        log_every=log_every,
        desc=desc,
        progress=progress,
    )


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
