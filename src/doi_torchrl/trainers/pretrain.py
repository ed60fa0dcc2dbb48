"""Pre-computation for DOI (Algorithm 1's first lines): the state discriminator, SMODICE's expert
ratios and the whole-dataset ``expert_log_weight`` key, each through ``train_loop``
(``doi_torchrl.trainers.loop``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.device import resolve_device
from doi_torchrl.objectives.smodice import dataset_log_weights
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = [
    "precompute_expert_log_weights",
    "train_loss",
    "train_smodice",
    "train_state_discriminator",
]


def train_loss(
    loss: torch.nn.Module,
    sampler: Any,
    steps: int,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 3e-4,
    weight_decay: float = 0.0,
    transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
    logger: Any = None,
    log_every: int = 100,
    log_prefix: str = "train",
    device: torch.device | str | None = None,
    progress: bool = True,
    desc: str = "train",
) -> dict[str, list[float]]:
    """Minimise the sum of every ``loss_*`` entry of ``loss(batch)`` for ``steps`` steps.

    Each step draws ``sampler.sample()``, moves it to ``device`` (``None``/``"auto"``: CUDA when
    available), applies ``transform`` (e.g. writing the SMODICE reward from a trained
    discriminator) and takes one optimiser step (Adam with ``lr``/``weight_decay`` unless
    ``optimizer`` is given). Scalar outputs are logged every ``log_every`` steps and at the last
    (``{log_prefix}/{name}``, step numbers from 0) and returned as a history dict.
    """
    device = resolve_device(device)
    loss = loss.to(device)
    if optimizer is None:
        params = [p for p in loss.parameters() if p.requires_grad]
        if not params:
            raise ValueError("train_loss: the loss has no trainable parameters")
        optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)

    def update(step: int) -> TensorDictBase:
        batch = sampler.sample().to(device)
        if transform is not None:
            batch = transform(batch)
        return optimize(loss(batch), [optimizer], who="train_loss", where=f"step {step}")

    return train_loop(
        update,
        steps,
        logger=logger,
        prefix=log_prefix,
        log_every=log_every,
        desc=desc,
        progress=progress,
    )


def train_state_discriminator(
    loss: torch.nn.Module, sampler: Any, steps: int, lr: float = 3e-4, **kwargs: Any
) -> dict[str, list[float]]:
    """Train a ``StateDiscriminatorLoss`` (BCE + gradient penalty) for ``steps`` steps.

    ``sampler.sample()`` must return a batch with ``"expert"`` and ``"offline"`` sub-tensordicts
    of the same size. Other keywords go to :func:`train_loss`.
    """
    kwargs.setdefault("desc", "state discriminator")
    kwargs.setdefault("log_prefix", "state_discriminator")
    return train_loss(loss, sampler, steps, lr=lr, **kwargs)


def train_smodice(
    loss: torch.nn.Module,
    sampler: Any,
    steps: int,
    lr: float = 3e-4,
    *,
    weight_decay: float = 0.0,
    **kwargs: Any,
) -> dict[str, list[float]]:
    """Train an ``SMODICELoss`` (the expert ratios' value function V_E) for ``steps`` steps.

    The batch needs the SMODICE reward at ``("next", "reward")`` (or wherever
    ``loss.set_keys(reward=...)`` points); pass ``transform`` to compute it on the fly from a
    state discriminator. ``weight_decay`` 1e-4 reproduces the official SMODICE optimiser.
    """
    kwargs.setdefault("desc", "SMODICE")
    kwargs.setdefault("log_prefix", "smodice")
    return train_loss(loss, sampler, steps, lr=lr, weight_decay=weight_decay, **kwargs)


def precompute_expert_log_weights(
    smodice_loss: torch.nn.Module,
    dataset_td: TensorDictBase,
    *,
    transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    device: torch.device | str | None = None,
    key: str = "expert_log_weight",
    write: bool = True,
) -> torch.Tensor:
    """log η_Ẽ ``[N, 1]`` for every transition of the offline data, whole-dataset normalised.

    Uses ``doi_torchrl.objectives.smodice.dataset_log_weights`` (chunked ``log_weights`` and one
    logsumexp over all chunks, so ``mean(exp(log η_Ẽ)) == 1`` over D_O). With ``write=True`` the
    result is also stored as ``key`` in ``dataset_td`` (``set`` on a memory-mapped TensorDict
    writes to its storage; an ``OfflineDataset`` should use its own ``set`` instead).
    Raises if any value is not finite (DOI's reward needs finite log η_Ẽ: use the KL SMODICE).
    """
    log_w = dataset_log_weights(
        smodice_loss, dataset_td, chunk_size=chunk_size, device=device, transform=transform
    )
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
