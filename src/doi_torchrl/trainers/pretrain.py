"""Pre-computation for DOI (Algorithm 1's first lines): the state discriminator, SMODICE's expert
ratios and the whole-dataset ``expert_log_weight`` key. Plain loops with tqdm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.trainers.doi import default_device

__all__ = [
    "precompute_expert_log_weights",
    "train_loss",
    "train_smodice",
    "train_state_discriminator",
]

_FILE = "doi_torchrl/trainers/pretrain.py"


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

    Each step draws ``sampler.sample()``, moves it to ``device``, applies ``transform`` (e.g.
    writing the SMODICE reward from a trained discriminator) and takes one optimiser step (Adam
    with ``lr``/``weight_decay`` unless ``optimizer`` is given). Scalar outputs are logged every
    ``log_every`` steps (``{log_prefix}/{name}``) and returned as a history dict.
    """
    device = torch.device(device) if device is not None else default_device()
    loss = loss.to(device)
    if optimizer is None:
        params = [p for p in loss.parameters() if p.requires_grad]
        if not params:
            raise ValueError(f"train_loss: the loss has no trainable parameters ({_FILE})")
        optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    history: dict[str, list[float]] = {"step": []}
    for step in tqdm(range(steps), desc=desc, disable=not progress, dynamic_ncols=True):
        batch = sampler.sample().to(device)
        if transform is not None:
            batch = transform(batch)
        out = loss(batch)
        names = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss")]
        if not names:
            raise ValueError(f"train_loss: the loss returned no 'loss*' entries ({_FILE})")
        total = sum(out.get(k) for k in names)
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"train_loss: non-finite loss {[(k, float(out.get(k))) for k in names]} at step "
                f"{step} ({_FILE})"
            )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if step % log_every == 0 or step == steps - 1:
            history["step"].append(step)
            for key, value in out.items():
                if isinstance(key, str) and value.ndim == 0:
                    v = float(value.detach())
                    history.setdefault(key, []).append(v)
                    if logger is not None:
                        logger.log_scalar(f"{log_prefix}/{key}", v, step=step)
    return history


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
    from doi_torchrl.objectives.smodice import dataset_log_weights

    log_w = dataset_log_weights(
        smodice_loss, dataset_td, chunk_size=chunk_size, device=device, transform=transform
    )
    if log_w.shape != (dataset_td.shape[0], 1):
        raise ValueError(
            f"precompute_expert_log_weights: got shape {tuple(log_w.shape)}, expected "
            f"[{dataset_td.shape[0]}, 1] ({_FILE})"
        )
    if not torch.isfinite(log_w).all():
        bad = int((~torch.isfinite(log_w)).sum())
        raise ValueError(
            f"precompute_expert_log_weights: {bad} non-finite log-weights (χ² SMODICE gives "
            f"-inf where η = 0; DOI needs the KL divergence) ({_FILE})"
        )
    if write:
        dataset_td.set(key, log_w.to(dataset_td.device) if dataset_td.device else log_w)
    return log_w
