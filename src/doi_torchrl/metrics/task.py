"""Task metrics: returns relative to the expert and per-skill spread (paper §6, Fig. 3b)."""

from __future__ import annotations

import torch

__all__ = ["return_percent_of_expert", "skill_spread", "task_metrics"]


def return_percent_of_expert(
    returns: torch.Tensor, expert_return: float | torch.Tensor
) -> torch.Tensor:
    """``100 · returns / expert_return`` (elementwise); the expert return must be non-zero."""
    expert = torch.as_tensor(expert_return, dtype=returns.dtype, device=returns.device)
    if (expert == 0).any():
        raise ValueError("expert_return must be non-zero")
    return 100.0 * returns / expert


def skill_spread(values: torch.Tensor) -> torch.Tensor:
    """Standard deviation over skills of per-skill means, e.g. std_z(mean base height).

    ``values`` is ``[Z, ...]`` (per-skill samples); the mean is over the trailing dims and the
    std (population, ``correction=0``) over skills. 0 for a single skill.
    """
    if values.ndim == 0:
        raise ValueError("values must have a leading skill dimension")
    means = values.reshape(values.shape[0], -1).mean(-1)
    return means.std(correction=0)


def task_metrics(
    returns: torch.Tensor, expert_return: float | torch.Tensor, prefix: str = ""
) -> dict[str, float]:
    """Per-skill and mean return as % of the expert, for loggers.

    ``returns`` is ``[Z, R]`` (R episodes per skill) or ``[Z]``. Keys:
    ``{prefix}return_pct/<z>``, ``{prefix}return_pct_mean``, ``{prefix}return_pct_min``.
    """
    r = returns.reshape(returns.shape[0], -1).to(torch.get_default_dtype()).mean(-1)
    pct = return_percent_of_expert(r, expert_return)
    out = {f"{prefix}return_pct/{z}": float(pct[z]) for z in range(pct.shape[0])}
    out[f"{prefix}return_pct_mean"] = float(pct.mean())
    out[f"{prefix}return_pct_min"] = float(pct.min())
    return out
