"""Stateless numerics of the DICE-family losses (docs/algorithm.md, "Execution order").

Bellman residual ``e = R + γ (1 - terminated) V(s') - V(s)``; KL dual (eq. 11)
``(1-γ) E_{μ0}[V(s0)] + log E_{D_O}[exp(e)]``; ratios (eq. 12) ``η = exp(e) / E_{D_O}[exp(e)]``.
Every log-mean-exp is a ``logsumexp``, never a raw ``exp``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

__all__ = ["bellman_residual", "dual_loss", "log_mean_exp"]

DIVERGENCES = ("kl", "chi2")

#: DOI's floors on log η_Ẽ (reward and φ_z) and on log q̄(z|s) (docs/algorithm.md, "Pitfalls").
EXPERT_LOG_WEIGHT_FLOOR = -20.0
LOG_Q_FLOOR = math.log(1e-3)


def log_mean_exp(
    x: torch.Tensor, dim: int | tuple[int, ...] = 0, keepdim: bool = False
) -> torch.Tensor:
    """``log(mean(exp(x)))`` along ``dim``, computed with ``logsumexp`` (no overflow)."""
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    n = 1
    for d in dims:
        n *= x.shape[d]
    return torch.logsumexp(x, dim=dims, keepdim=keepdim) - math.log(n)


def bellman_residual(
    reward: torch.Tensor,
    value: torch.Tensor,
    next_value: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``e = R + γ (1 - terminated) V(s') - V(s)``; inputs broadcast (``[B, Z]`` values with a
    ``[B, 1]`` reward give ``[B, Z]``); the gradient flows through V(s) and V(s')."""
    not_done = 1.0 - terminated.to(value.dtype)
    return reward + gamma * not_done * next_value - value


def dual_loss(
    residual: torch.Tensor,
    initial_value: torch.Tensor,
    gamma: float,
    divergence: str = "kl",
) -> torch.Tensor:
    """The SMODICE / DOI dual averaged over dim 0: KL ``(1-γ) E[V(s0)] + log E[exp(e)]``, χ²
    ``(1-γ) E[V(s0)] + E[f*(e)]`` with ``f*(y) = ½ relu(y + 1)² - ½``. ``[B, Z]`` inputs give one
    scalar per column, ``[Z]`` (independent problems: sum them for one step)."""
    if divergence not in DIVERGENCES:
        raise ValueError(f"divergence must be one of {DIVERGENCES}, got {divergence!r}")
    init_term = (1.0 - gamma) * initial_value.mean(0)
    if divergence == "kl":
        return init_term + log_mean_exp(residual, dim=0)
    return init_term + (0.5 * torch.relu(residual + 1.0).pow(2) - 0.5).mean(0)


def self_normalized_weights(log_weights: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """``exp(log_w) / mean(exp(log_w))`` along ``dim`` (mean 1); all ``-inf`` gives 0, not NaN."""
    lme = log_mean_exp(log_weights, dim=dim, keepdim=True)
    lme = torch.where(torch.isfinite(lme), lme, torch.zeros_like(lme))
    return torch.exp(log_weights - lme)


def normalize_log_weights(chunks: Iterable[torch.Tensor]) -> list[torch.Tensor]:
    """``log η`` per chunk with ``mean(exp(log η)) == 1`` over all chunks (one logsumexp)."""
    chunks = list(chunks)
    if not chunks:
        raise ValueError("normalize_log_weights got no chunks")
    n = sum(c.shape[0] for c in chunks)
    if n == 0:
        raise ValueError("normalize_log_weights got only empty chunks")
    per_chunk = torch.stack([torch.logsumexp(c.reshape(c.shape[0], -1), dim=0) for c in chunks])
    total = torch.logsumexp(per_chunk, dim=0) - math.log(n)
    if not torch.isfinite(total).all():
        raise ValueError("normalize_log_weights: every log-weight is -inf (no mass anywhere)")
    return [
        c - total.reshape((1,) * (c.ndim - 1) + (-1,)) if c.ndim > 1 else c - total for c in chunks
    ]


def state_values(
    value_network: TensorDictModule,
    params: TensorDictParams,
    tensordict: TensorDictBase,
    sub_batches: Sequence[NestedKey],
    *,
    value_key: NestedKey,
    num_values: int,
    who: str,
) -> tuple[torch.Tensor, ...]:
    """V ``[B, num_values]`` at the root and under each of ``sub_batches``, from ONE forward
    pass on their concatenation (gradient to ``params``; ``tensordict`` is not written to).
    Refuses a batch that is not flat, a missing sub-batch or in_key, a sub-batch of another size
    and a value of another shape, naming ``who`` and the key."""
    if tensordict.batch_dims != 1:
        raise ValueError(
            f"{who}: expected a flat batch [B], got batch size {list(tensordict.batch_size)}"
        )
    keys = list(value_network.in_keys)
    parts = []
    for name in (None, *sub_batches):
        sub = tensordict if name is None else tensordict.get(name, None)
        where = "at the root" if name is None else f"under {name!r}"
        if sub is None:
            raise KeyError(
                f"{who}: batch is missing the sub-batch {name!r}; present: "
                f"{sorted(map(str, tensordict.keys()))}"
            )
        missing = [k for k in keys if sub.get(k, None) is None]
        if missing:
            raise KeyError(f"{who}: the value network's in_keys {missing} are missing {where}")
        if sub.batch_size != tensordict.batch_size:
            raise ValueError(
                f"{who}: sub-batch {name!r} has batch size {list(sub.batch_size)}, the root "
                f"{list(tensordict.batch_size)} (sample it with the same size)"
            )
        parts.append(sub.select(*keys))
    b = tensordict.shape[0]
    with params.to_module(value_network, preserve_module_state=False):
        value = value_network(torch.cat(parts, 0)).get(value_key)
    if value.shape != (len(parts) * b, num_values):
        raise ValueError(
            f"{who}: the value network's {value_key!r} has shape {list(value.shape[1:])} per row, "
            f"expected [{num_values}]"
        )
    return tuple(value[i * b : (i + 1) * b] for i in range(len(parts)))
