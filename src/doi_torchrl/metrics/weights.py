"""Diagnostics of importance weights η (ratios d/d_O over the offline data, eq. 12).

Weights are ``[N]`` or ``[N, Z]`` (one column per skill); statistics are per column.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "effective_sample_size",
    "eta_l1_distance",
    "kl_estimate",
    "max_weight",
    "pairwise_eta_l1",
    "weight_diagnostics",
]


def _as_columns(weights: torch.Tensor, name: str = "weights") -> torch.Tensor:
    if weights.ndim == 1:
        weights = weights.unsqueeze(-1)
    if weights.ndim != 2 or weights.shape[0] == 0:
        raise ValueError(f"{name} must be [N] or [N, Z] with N > 0, got {tuple(weights.shape)}")
    return weights


def pairwise_eta_l1(eta: torch.Tensor) -> torch.Tensor:
    """``E_{D_O}|η_zi − η_zj|`` for every pair of skills, ``[Z, Z]`` (zero diagonal).

    ``eta`` ``[N, Z]``: self-normalised weights (mean 1 per column) evaluated on D_O.
    """
    eta = _as_columns(eta, "eta")
    return (eta.unsqueeze(-1) - eta.unsqueeze(-2)).abs().mean(0)


def eta_l1_distance(eta: torch.Tensor) -> torch.Tensor:
    """Mean over skill pairs i < j of ``E_{D_O}|η_zi − η_zj|`` (paper Fig. 2b), a scalar.

    0 when all skills share one ratio, at most 2 for mean-1 weights (disjoint supports); 0 for a
    single skill.
    """
    eta = _as_columns(eta, "eta")
    z = eta.shape[-1]
    if z < 2:
        return eta.new_zeros(())
    d = pairwise_eta_l1(eta)
    return d.sum() / (z * (z - 1))


def kl_estimate(log_eta: torch.Tensor, log_eta_expert: torch.Tensor) -> torch.Tensor:
    """Lemma 3.4's ``φ_z = E_{D_O}[η_z (log η_z − log η_Ẽ)]`` per column, ``[Z]``.

    ``log_eta`` ``[N, Z]`` may be unnormalised (it is self-normalised here with a logsumexp);
    ``log_eta_expert`` ``[N, 1]`` (or ``[N]``) is the whole-dataset normalised log η_Ẽ.
    """
    log_eta = _as_columns(log_eta, "log_eta")
    log_eta_expert = _as_columns(log_eta_expert, "log_eta_expert")
    log_eta = log_eta - (torch.logsumexp(log_eta, 0, keepdim=True) - math.log(log_eta.shape[0]))
    eta = log_eta.exp()
    return (eta * (log_eta - log_eta_expert)).mean(0)


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Kish's effective sample size as a fraction, ``(Σw)² / Σw² / N`` per column ``[Z]``.

    1 for uniform weights, ``1/N`` when one sample holds all the mass; 0 for all-zero columns.
    """
    w = _as_columns(weights).to(torch.get_default_dtype()).clamp_min(0)
    n = w.shape[0]
    num = w.sum(0).pow(2)
    den = w.pow(2).sum(0)
    return torch.where(den > 0, num / den.clamp_min(1e-300) / n, torch.zeros_like(num))


def max_weight(weights: torch.Tensor) -> torch.Tensor:
    """Largest self-normalised weight ``max w / mean w`` per column ``[Z]`` (N at worst)."""
    w = _as_columns(weights).clamp_min(0)
    mean = w.mean(0)
    return torch.where(mean > 0, w.max(0).values / mean.clamp_min(1e-300), torch.zeros_like(mean))


def weight_diagnostics(weights: torch.Tensor, prefix: str = "") -> dict[str, float]:
    """Per-skill ESS fraction and max weight as a flat dict of Python floats for loggers.

    Keys: ``{prefix}ess/<z>``, ``{prefix}max_weight/<z>``, ``{prefix}ess_min`` and, with several
    columns, ``{prefix}eta_l1``.
    """
    w = _as_columns(weights)
    ess = effective_sample_size(w)
    mx = max_weight(w)
    out: dict[str, float] = {}
    for z in range(w.shape[-1]):
        out[f"{prefix}ess/{z}"] = float(ess[z])
        out[f"{prefix}max_weight/{z}"] = float(mx[z])
    out[f"{prefix}ess_min"] = float(ess.min())
    if w.shape[-1] > 1:
        normalised = w / w.mean(0, keepdim=True).clamp_min(1e-300)
        out[f"{prefix}eta_l1"] = float(eta_l1_distance(normalised))
    return out
