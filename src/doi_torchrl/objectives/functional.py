"""Stateless numerics shared by the DICE-family losses.

Every log-mean-exp goes through :func:`log_mean_exp` (a ``logsumexp``), never a raw ``exp``;
importance weights are produced from log-weights by self-normalisation. :func:`state_values` is
the one value pass of :class:`~doi_torchrl.objectives.SMODICELoss` and
:class:`~doi_torchrl.objectives.DOILoss`; :data:`EXPERT_LOG_WEIGHT_FLOOR` and
:data:`LOG_Q_FLOOR` are DOI's two reward floors (docs/algorithm.md, "Pitfalls").

Notation (paper §3, eq. 11-12): for a transition (s, a, s') with reward R and a value function V,
the Bellman residual is ``e = R + γ (1 - terminated) V(s') - V(s)``. The KL dual (eq. 11) is
``(1-γ) E_{μ0}[V(s0)] + log E_{D_O}[exp(e)]`` and its primal ratios (eq. 12) are
``η = softmax(e)`` over D_O, i.e. ``exp(e) / E_{D_O}[exp(e)]``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

__all__ = [
    "DIVERGENCES",
    "EXPERT_LOG_WEIGHT_FLOOR",
    "LOG_Q_FLOOR",
    "bellman_residual",
    "chi2_conjugate",
    "dual_loss",
    "log_mean_exp",
    "normalize_log_weights",
    "self_normalized_weights",
    "state_values",
]

DIVERGENCES = ("kl", "chi2")

#: Floor on log η_Ẽ (the SMODICE expert log-ratio) wherever DOI reads it: in the reward (eq. 14)
#: and in φ_z. ``exp(-20) ≈ 2e-9``: rows the expert never visits stay finite.
EXPERT_LOG_WEIGHT_FLOOR = -20.0
#: Floor on log q̄(z|s) in DOI's diversity reward (``log 1e-3``): the reward cannot reach −∞ where
#: the skill discriminator gives q̄ → 0 (docs/algorithm.md, "Pitfalls").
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
    """``e = R + γ (1 - terminated) V(s') - V(s)`` (the exponent of eq. 11 and 12).

    ``terminated`` transitions bootstrap to value 0; on data passed through
    :func:`doi_torchrl.data.add_absorbing_states` nothing is terminated (termination enters an
    absorbing state with a value of its own, docs/algorithm.md, "Pitfalls"). All inputs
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
    """V on the root of ``tensordict`` and on each named sub-batch, from ONE forward pass.

    The value network's in_keys are selected at the root and under each of ``sub_batches``
    (e.g. ``("next", "initial")`` for V(s), V(s'), V(s0)), concatenated to ``[(1 + K)·B]`` and
    passed once through ``value_network`` with ``params`` (gradient flows to them); the user's
    tensordict is not written to. Returns ``1 + K`` tensors ``[B, num_values]``. Raises naming
    ``who`` and the key when the batch is not flat ``[B]``, a sub-batch or an in_key is missing,
    a sub-batch has another batch size, or the network writes another shape at ``value_key``.
    """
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
