"""Online diversity: Monte-Carlo successor features of the initial state (paper §6, Fig. 3a).

``ψ_z = (1 − γ) mean_rollouts Σ_t γ^t φ(s_t)``, one vector per skill; diversity is the mean
pairwise ``‖ψ_zi − ψ_zj‖₂``. Features φ are e.g. base height, vertical velocity, roll and pitch
rates standardised with D_O's statistics (docs/algorithm.md, "Evaluation protocol").
"""

from __future__ import annotations

import torch

__all__ = ["successor_feature_distance", "successor_features"]


def successor_features(
    features: torch.Tensor, gamma: float, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Discounted feature sums ``(1 − γ) mean_r Σ_t γ^t φ(s_t)``.

    Args:
        features: ``[..., R, T, F]`` features of R rollouts of T steps (leading dims, e.g. a
            skill dimension, are kept).
        gamma: discount in [0, 1).
        valid: optional ``[..., R, T]`` bool mask; steps after an episode ended are ``False``
            and contribute 0 (an absorbing state with zero features).

    Returns:
        ``[..., F]``.
    """
    if features.ndim < 3:
        raise ValueError(f"features must be [..., R, T, F], got {tuple(features.shape)}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    t = features.shape[-2]
    disc = gamma ** torch.arange(t, dtype=features.dtype, device=features.device)
    weighted = features * disc.unsqueeze(-1)
    if valid is not None:
        if valid.shape != features.shape[:-1]:
            raise ValueError(
                f"valid must have shape {tuple(features.shape[:-1])}, got {tuple(valid.shape)}"
            )
        weighted = weighted * valid.unsqueeze(-1).to(features.dtype)
    return (1.0 - gamma) * weighted.sum(-2).mean(-2)


def successor_feature_distance(psi: torch.Tensor) -> torch.Tensor:
    """Mean over skill pairs i < j of ``‖ψ_zi − ψ_zj‖₂``; ``psi`` is ``[Z, F]``; 0 for Z = 1."""
    if psi.ndim != 2:
        raise ValueError(f"psi must be [Z, F], got {tuple(psi.shape)}")
    z = psi.shape[0]
    if z < 2:
        return psi.new_zeros(())
    d = torch.cdist(psi.unsqueeze(0), psi.unsqueeze(0)).squeeze(0)
    return d.sum() / (z * (z - 1))
