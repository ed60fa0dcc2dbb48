"""DOI's tensor metrics: diagnostics of the importance weights η (ratios d/d_O over the offline
data, eq. 12; ``[N]`` or ``[N, Z]``, statistics per column), successor features (paper §6,
Fig. 3a) and the return as % of the expert's."""

from __future__ import annotations

import math

import torch

__all__ = [
    "effective_sample_size",
    "eta_l1_distance",
    "kl_estimate",
    "return_percent_of_expert",
    "successor_feature_distance",
    "successor_features",
]


def _as_columns(weights: torch.Tensor, name: str = "weights") -> torch.Tensor:
    if weights.ndim == 1:
        weights = weights.unsqueeze(-1)
    if weights.ndim != 2 or weights.shape[0] == 0:
        raise ValueError(f"{name} must be [N] or [N, Z] with N > 0, got {tuple(weights.shape)}")
    return weights


def _mean_pairwise(d: torch.Tensor, z: int) -> torch.Tensor:
    """The mean over pairs i < j of a symmetric ``[Z, Z]`` distance with a zero diagonal."""
    return d.sum() / (z * (z - 1))


def eta_l1_distance(eta: torch.Tensor) -> torch.Tensor:
    """Mean over skill pairs of ``E_{D_O}|η_zi − η_zj|`` (paper Fig. 2b) for ``eta`` ``[N, Z]``
    (self-normalised, mean 1 per column): 0 when the skills share one ratio, 2 for disjoint
    supports, 0 for a single skill."""
    eta = _as_columns(eta, "eta")
    z = eta.shape[-1]
    if z < 2:
        return eta.new_zeros(())
    return _mean_pairwise((eta.unsqueeze(-1) - eta.unsqueeze(-2)).abs().mean(0), z)


def kl_estimate(log_eta: torch.Tensor, log_eta_expert: torch.Tensor) -> torch.Tensor:
    """Lemma 3.4's ``φ_z = E_{D_O}[η_z (log η_z − log η_Ẽ)]`` per column, ``[Z]``: ``log_eta``
    ``[N, Z]`` may be unnormalised (it is self-normalised here); ``log_eta_expert`` ``[N, 1]``
    is the whole-dataset normalised log η_Ẽ."""
    log_eta = _as_columns(log_eta, "log_eta")
    log_eta_expert = _as_columns(log_eta_expert, "log_eta_expert")
    log_eta = log_eta - (torch.logsumexp(log_eta, 0, keepdim=True) - math.log(log_eta.shape[0]))
    return (log_eta.exp() * (log_eta - log_eta_expert)).mean(0)


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Kish's effective sample size as a fraction, ``(Σw)² / Σw² / N`` per column ``[Z]``: 1 for
    uniform weights, ``1/N`` when one sample holds all the mass, 0 for all-zero columns."""
    w = _as_columns(weights).to(torch.get_default_dtype()).clamp_min(0)
    num = w.sum(0).pow(2)
    den = w.pow(2).sum(0)
    return torch.where(den > 0, num / den.clamp_min(1e-300) / w.shape[0], torch.zeros_like(num))


def weight_diagnostics(weights: torch.Tensor, prefix: str = "") -> dict[str, float]:
    """For loggers, per column z: ``{prefix}ess/<z>`` (:func:`effective_sample_size`) and
    ``{prefix}max_weight/<z>`` (``max w / mean w``, N at worst); ``{prefix}ess_min`` and, with
    several columns, ``{prefix}eta_l1``."""
    w = _as_columns(weights)
    ess = effective_sample_size(w)
    clamped = w.clamp_min(0)
    mean = clamped.mean(0)
    mx = torch.where(
        mean > 0, clamped.max(0).values / mean.clamp_min(1e-300), torch.zeros_like(mean)
    )
    out: dict[str, float] = {}
    for z in range(w.shape[-1]):
        out[f"{prefix}ess/{z}"] = float(ess[z])
        out[f"{prefix}max_weight/{z}"] = float(mx[z])
    out[f"{prefix}ess_min"] = float(ess.min())
    if w.shape[-1] > 1:
        normalised = w / w.mean(0, keepdim=True).clamp_min(1e-300)
        out[f"{prefix}eta_l1"] = float(eta_l1_distance(normalised))
    return out


def successor_features(
    features: torch.Tensor, gamma: float, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Monte-Carlo successor features ``(1 − γ) mean_r Σ_t γ^t φ(s_t)``, ``[..., F]``, of
    ``features`` ``[..., R, T, F]`` (R rollouts of T steps; leading dims such as skills kept);
    steps where the optional ``valid`` ``[..., R, T]`` is false (after an episode ended)
    contribute 0."""
    if features.ndim < 3:
        raise ValueError(f"features must be [..., R, T, F], got {tuple(features.shape)}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    disc = gamma ** torch.arange(features.shape[-2], dtype=features.dtype, device=features.device)
    weighted = features * disc.unsqueeze(-1)
    if valid is not None:
        if valid.shape != features.shape[:-1]:
            raise ValueError(
                f"valid must have shape {tuple(features.shape[:-1])}, got {tuple(valid.shape)}"
            )
        weighted = weighted * valid.unsqueeze(-1).to(features.dtype)
    return (1.0 - gamma) * weighted.sum(-2).mean(-2)


def successor_feature_distance(psi: torch.Tensor) -> torch.Tensor:
    """Mean over skill pairs of ``‖ψ_zi − ψ_zj‖₂`` for ``psi`` ``[Z, F]``; 0 for Z = 1."""
    if psi.ndim != 2:
        raise ValueError(f"psi must be [Z, F], got {tuple(psi.shape)}")
    z = psi.shape[0]
    if z < 2:
        return psi.new_zeros(())
    return _mean_pairwise(torch.cdist(psi.unsqueeze(0), psi.unsqueeze(0)).squeeze(0), z)


def return_percent_of_expert(
    returns: torch.Tensor, expert_return: float | torch.Tensor
) -> torch.Tensor:
    """``100 · returns / expert_return`` (elementwise); the expert return must be non-zero."""
    expert = torch.as_tensor(expert_return, dtype=returns.dtype, device=returns.device)
    if (expert == 0).any():
        raise ValueError("expert_return must be non-zero")
    return 100.0 * returns / expert
