"""Where the weights go in D_O: for weights ``[N, K]`` over its N transitions (η_Ẽ: K = 1, η_z:
K = |Z|), each column normalised to mass 1, each column's share per behaviour (the
``"behavior"`` label, :data:`~doi_torchrl.data.layout.BEHAVIORS`), its share shortly before a
fall, and its weighted mean and rank of a per-transition quantity (the base height)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.layout import BEHAVIOR, BEHAVIORS, EPISODE, TERMINATED

__all__ = ["HEIGHT_KEY", "column_diagnostics", "weighted_rank"]

#: A transition is "before a fall" when its episode terminates at most this many steps after the
#: transition's first state (the terminating transition itself is 1 step before).
FALL_HORIZON = 25
#: The per-transition base height (m) of the first state.
HEIGHT_KEY = "base_height"


def _columns(weights: torch.Tensor, n: int | None = None) -> torch.Tensor:
    """``weights`` as a finite, non-negative ``[N, K]`` float64 matrix, columns summing to 1."""
    w = torch.as_tensor(weights)
    if w.dim() == 1:
        w = w.unsqueeze(-1)
    if w.dim() != 2 or (n is not None and w.shape[0] != n):
        want = "[N, K]" if n is None else f"[{n}, K]"
        raise ValueError(f"weights must have shape {want}, got {list(w.shape)}")
    w = w.double()
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError("weights must be finite and non-negative")
    total = w.sum(0)
    if bool((total <= 0).any()):
        raise ValueError("every weight column must have a positive sum")
    return w / total


def _labels(values: torch.Tensor, n: int, key: str) -> torch.Tensor:
    v = torch.as_tensor(values).reshape(-1)
    if v.shape[0] != n:
        raise ValueError(f"{key!r} must have {n} entries (one per transition), got {v.shape[0]}")
    return v


def _finite(v: torch.Tensor, what: str = "values") -> torch.Tensor:
    if not bool(torch.isfinite(v).all()):
        raise ValueError(f"{what} must be finite")
    return v


def mass_by_behavior(
    weights: torch.Tensor, behavior: torch.Tensor, names: Sequence[str] = BEHAVIORS
) -> dict[str, list[float]]:
    """Each column's share per behaviour, ``{name: [K]}`` (every name, in order), for
    ``behavior`` ``[N]`` int indices into ``names``."""
    w = _columns(weights)
    b = _labels(behavior, w.shape[0], BEHAVIOR).long()
    if b.numel() and (int(b.min()) < 0 or int(b.max()) >= len(names)):
        raise ValueError(
            f"{BEHAVIOR!r} values must index {tuple(names)}, got [{int(b.min())}, {int(b.max())}]"
        )
    return {name: w[b == i].sum(0).tolist() for i, name in enumerate(names)}


def before_fall_mask(
    episode: torch.Tensor, terminated: torch.Tensor, horizon: int = FALL_HORIZON
) -> torch.Tensor:
    """``[N]`` bool: the transitions whose episode (``episode`` ``[N]``, contiguous ids) ends in
    a termination (``terminated`` ``[N]`` or ``[N, 1]`` on its last transition) at most
    ``horizon`` steps after their first state."""
    ep = torch.as_tensor(episode).reshape(-1).long()
    n = ep.shape[0]
    term = _labels(terminated, n, "terminated").bool()
    if n == 0:
        return torch.zeros(0, dtype=torch.bool)
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = ep[1:] != ep[:-1]
    ends = last.nonzero().squeeze(-1)
    lengths = ends - torch.cat([ends.new_zeros(1), ends[:-1] + 1]) + 1
    steps = torch.repeat_interleave(ends, lengths) - torch.arange(n) + 1  # to the termination
    falls = torch.repeat_interleave(term[ends], lengths)
    return falls & (steps >= 1) & (steps <= horizon)


def mass_before_fall(
    weights: torch.Tensor,
    episode: torch.Tensor,
    terminated: torch.Tensor,
    horizon: int = FALL_HORIZON,
) -> list[float]:
    """Each column's share on the transitions of :func:`before_fall_mask`, ``[K]``."""
    w = _columns(weights)
    mask = before_fall_mask(_labels(episode, w.shape[0], EPISODE), terminated, horizon)
    return w[mask].sum(0).tolist()


def weighted_mean(weights: torch.Tensor, values: torch.Tensor) -> list[float]:
    """Each column's weighted mean of ``values`` ``[N]`` or ``[N, 1]``, ``[K]``."""
    w = _columns(weights)
    v = _finite(_labels(values, w.shape[0], "values").double())
    return (w * v.unsqueeze(-1)).sum(0).tolist()


def weighted_rank(weights: torch.Tensor, values: torch.Tensor, at: Sequence[float]) -> list[float]:
    """Each column's share on the transitions with ``values <= at[k]``, ``[K]`` (``values``
    ``[N]`` or ``[N, 1]``, ``at`` one value per column): 0.5 is the column's weighted median;
    near 0 or 1, ``at[k]`` lies outside most of the column's data."""
    w = _columns(weights)
    v = _labels(values, w.shape[0], "values").double()
    at = torch.as_tensor(at, dtype=torch.float64).reshape(-1)
    if at.shape[0] != w.shape[1]:
        raise ValueError(f"at must hold one value per column ({w.shape[1]}), got {at.shape[0]}")
    _finite(torch.cat([v, at]), "values and at")
    return (w * (v.unsqueeze(-1) <= at).double()).sum(0).tolist()


def behavior_diagnostics(
    weights: torch.Tensor, td: TensorDictBase, *, height_key: str | None = HEIGHT_KEY
) -> dict[str, Any]:
    """``{"eta_mass_by_behavior": {name: [K]}, "eta_mass_before_fall": [K],
    "weighted_data_height": [K]}`` for weights ``[N, K]`` over the rows of ``td`` (its
    ``"episode"``, ``("next", "terminated")`` and, where present, ``"behavior"`` and
    ``height_key``); an entry whose key the data lacks is left out, the height also for
    ``height_key=None``."""
    w = _columns(weights, td.batch_size[0])
    out: dict[str, Any] = {}
    keys = set(td.keys(True, True))
    if BEHAVIOR in keys:
        out["eta_mass_by_behavior"] = mass_by_behavior(w, td.get(BEHAVIOR))
    out["eta_mass_before_fall"] = mass_before_fall(w, td.get(EPISODE), td.get(TERMINATED))
    if height_key is not None and height_key in keys:
        out["weighted_data_height"] = weighted_mean(w, td.get(height_key))
    return out


def column_diagnostics(diagnostics: dict[str, Any], k: int) -> dict[str, Any]:
    """Column ``k`` (one skill) of :func:`behavior_diagnostics`' result, and of
    ``"eta_mass_absorbing"`` where a report adds it: each entry ``diagnostics`` has."""
    out: dict[str, Any] = {}
    if "eta_mass_by_behavior" in diagnostics:
        out["eta_mass_by_behavior"] = {
            name: v[k] for name, v in diagnostics["eta_mass_by_behavior"].items()
        }
    for key in ("eta_mass_before_fall", "weighted_data_height", "eta_mass_absorbing"):
        if key in diagnostics:
            out[key] = diagnostics[key][k]
    return out
