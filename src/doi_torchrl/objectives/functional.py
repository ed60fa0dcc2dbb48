"""Stateless numerics shared by the DICE-family losses.

Every log-mean-exp goes through :func:`log_mean_exp` (a ``logsumexp``), never a raw ``exp``;
importance weights are produced from log-weights by self-normalisation.

Notation (paper §3, eq. 11-12): for a transition (s, a, s') with reward R and a value function V,
the Bellman residual is ``e = R + γ (1 - terminated) V(s') - V(s)``. The KL dual (eq. 11) is
``(1-γ) E_{μ0}[V(s0)] + log E_{D_O}[exp(e)]`` and its primal ratios (eq. 12) are
``η = softmax(e)`` over D_O, i.e. ``exp(e) / E_{D_O}[exp(e)]``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

__all__ = [
    "DIVERGENCES",
    "bellman_residual",
    "chi2_conjugate",
    "dual_loss",
    "log_mean_exp",
    "normalize_log_weights",
    "self_normalized_weights",
]

DIVERGENCES = ("kl", "chi2")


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
    """``e = R + γ (1 - terminated) V(s') - V(s)`` (the exponent of eq. 11 and 12).

    ``terminated`` transitions enter an absorbing state of value 0 (no bootstrap). All inputs
    broadcast; with per-skill values ``[B, Z]`` and a per-transition reward ``[B, 1]`` the result
    is ``[B, Z]``. The gradient flows through both ``V(s)`` and ``V(s')`` (the exact dual needs it).
    """
    not_done = 1.0 - terminated.to(value.dtype)
    return reward + gamma * not_done * next_value - value


def chi2_conjugate(y: torch.Tensor) -> torch.Tensor:
    """Fenchel conjugate of ``f(x) = ½(x-1)²`` restricted to ``x ≥ 0``.

    ``f*(y) = ½·relu(y + 1)² - ½``: ``½y² + y`` for ``y ≥ -1`` and ``-½`` below. Its derivative
    ``relu(y + 1)`` is the primal ratio η.
    """
    return 0.5 * torch.relu(y + 1.0).pow(2) - 0.5


def dual_loss(
    residual: torch.Tensor,
    initial_value: torch.Tensor,
    gamma: float,
    divergence: str = "kl",
) -> torch.Tensor:
    """The SMODICE / DOI dual objective, averaged over the batch (dim 0).

    KL (eq. 11): ``(1-γ) E[V(s0)] + log E[exp(e)]``.
    χ²: ``(1-γ) E[V(s0)] + E[f*(e)]`` with :func:`chi2_conjugate`.

    With a trailing skill dimension (``[B, Z]``) one scalar is returned per column, shape ``[Z]``;
    sum them for one optimiser step (the columns are independent problems).
    """
    if divergence not in DIVERGENCES:
        raise ValueError(f"divergence must be one of {DIVERGENCES}, got {divergence!r}")
    init_term = (1.0 - gamma) * initial_value.mean(0)
    if divergence == "kl":
        return init_term + log_mean_exp(residual, dim=0)
    return init_term + chi2_conjugate(residual).mean(0)


def self_normalized_weights(log_weights: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """``exp(log_w) / mean(exp(log_w))`` along ``dim``: mean 1, computed in log space.

    ``-inf`` entries give weight 0. If every entry is ``-inf`` the weights are all 0 (never NaN).
    """
    lme = log_mean_exp(log_weights, dim=dim, keepdim=True)
    lme = torch.where(torch.isfinite(lme), lme, torch.zeros_like(lme))
    return torch.exp(log_weights - lme)


def normalize_log_weights(chunks: Iterable[torch.Tensor]) -> list[torch.Tensor]:
    """Normalise log-weights over a whole dataset given in chunks, with one logsumexp.

    Returns ``log η`` per chunk such that ``mean(exp(log η)) == 1`` over the concatenation of all
    chunks (the self-normalised whole-dataset weights that DOI stores as ``expert_log_weight``).
    The chunks are held as given (typically ``[N_i, 1]`` CPU tensors produced chunk by chunk).
    """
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
