"""Where the weights go, by behaviour: pure tensor functions over a dataset's transitions.

For weights ``[N, K]`` over the N transitions of D_O (η_Ẽ with K = 1, or η_z with K = |Z|),
each column normalised to mass 1:

* :func:`mass_by_behavior`: ``{name: [K]}``, each column's share on each behaviour of
  :data:`~doi_torchrl.data.layout.BEHAVIORS` (the per-transition ``"behavior"`` label);
* :func:`mass_before_fall`: ``[K]``, each column's share on the transitions at most
  :data:`FALL_HORIZON` steps before a termination (:func:`before_fall_mask`);
* :func:`weighted_mean`: ``[K]``, each column's weighted mean of a per-transition quantity
  (e.g. the base height of the skill's data);
* :func:`weighted_rank`: ``[K]``, each column's share on the transitions whose quantity is at
  most a given value (where a skill's policy stands in its data's distribution: the base height
  of a policy whose weights mix gaits of several heights is one of them, not their mean);
* :func:`behavior_diagnostics`: the three for one dataset, as the recipes report them, and
  :func:`column_diagnostics`: one column (skill) of that.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.layout import BEHAVIOR, BEHAVIORS, EPISODE, TERMINATED

__all__ = [
    "FALL_HORIZON",
    "HEIGHT_KEY",
    "before_fall_mask",
    "behavior_diagnostics",
    "column_diagnostics",
    "mass_before_fall",
    "mass_by_behavior",
    "steps_to_termination",
    "weighted_mean",
    "weighted_rank",
]

#: A transition counts as "before a fall" when its episode terminates at most this many steps
#: after the transition's first state (the terminating transition itself is 1 step before).
FALL_HORIZON = 25
#: The per-transition base height (m) of the first state.
HEIGHT_KEY = "base_height"


def _columns(weights: torch.Tensor, n: int | None = None) -> torch.Tensor:
    """``weights`` as a finite, non-negative ``[N, K]`` float64 matrix, each column summing
    to 1."""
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


def mass_by_behavior(
    weights: torch.Tensor, behavior: torch.Tensor, names: Sequence[str] = BEHAVIORS
) -> dict[str, list[float]]:
    """Each column's share of its mass per behaviour: ``weights`` ``[N, K]``, ``behavior``
    ``[N]`` int (an index into ``names``) → ``{name: [K]}`` (every name, in order)."""
    w = _columns(weights)
    b = _labels(behavior, w.shape[0], BEHAVIOR).long()
    if b.numel() and (int(b.min()) < 0 or int(b.max()) >= len(names)):
        raise ValueError(
            f"{BEHAVIOR!r} values must index {tuple(names)}, got [{int(b.min())}, {int(b.max())}]"
        )
    return {name: w[b == i].sum(0).tolist() for i, name in enumerate(names)}


def steps_to_termination(episode: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """``[N]`` int64: for each transition of an episode that ends in a termination, how many
    steps after its first state the episode terminates (1 for the terminating transition,
    2 for the one before, ...); ``-1`` in episodes that do not terminate.

    ``episode`` ``[N]`` holds contiguous episode ids; an episode terminates when its last
    transition has ``terminated`` set (``[N]`` or ``[N, 1]``).
    """
    ep = torch.as_tensor(episode).reshape(-1).long()
    n = ep.shape[0]
    term = _labels(terminated, n, "terminated").bool()
    out = torch.full((n,), -1, dtype=torch.int64)
    if n == 0:
        return out
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = ep[1:] != ep[:-1]
    ends = last.nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    lengths = ends - starts + 1
    end_of = torch.repeat_interleave(ends, lengths)
    ends_in_fall = torch.repeat_interleave(term[ends], lengths)
    idx = torch.arange(n)
    return torch.where(ends_in_fall, end_of - idx + 1, out)


def before_fall_mask(
    episode: torch.Tensor, terminated: torch.Tensor, horizon: int = FALL_HORIZON
) -> torch.Tensor:
    """``[N]`` bool: the transitions whose episode terminates at most ``horizon`` steps after
    their first state (see :func:`steps_to_termination`)."""
    steps = steps_to_termination(episode, terminated)
    return (steps >= 1) & (steps <= horizon)


def mass_before_fall(
    weights: torch.Tensor,
    episode: torch.Tensor,
    terminated: torch.Tensor,
    horizon: int = FALL_HORIZON,
) -> list[float]:
    """Each column's share of its mass on the transitions of :func:`before_fall_mask`: ``[K]``."""
    w = _columns(weights)
    mask = before_fall_mask(_labels(episode, w.shape[0], EPISODE), terminated, horizon)
    return w[mask].sum(0).tolist()


def weighted_mean(weights: torch.Tensor, values: torch.Tensor) -> list[float]:
    """Each column's weighted mean of a per-transition scalar ``values`` (``[N]`` or
    ``[N, 1]``): ``[K]``."""
    w = _columns(weights)
    v = _labels(values, w.shape[0], "values").double()
    if not bool(torch.isfinite(v).all()):
        raise ValueError("values must be finite")
    return (w * v.unsqueeze(-1)).sum(0).tolist()


def weighted_rank(weights: torch.Tensor, values: torch.Tensor, at: Sequence[float]) -> list[float]:
    """Each column's share of its mass on the transitions with ``values <= at[k]``: ``[K]``
    (``values`` ``[N]`` or ``[N, 1]``, ``at`` one value per column). 0.5 is the column's weighted
    median; near 0 or 1, ``at[k]`` lies outside most of the column's data."""
    w = _columns(weights)
    v = _labels(values, w.shape[0], "values").double()
    at = torch.as_tensor(at, dtype=torch.float64).reshape(-1)
    if at.shape[0] != w.shape[1]:
        raise ValueError(f"at must hold one value per column ({w.shape[1]}), got {at.shape[0]}")
    if not (bool(torch.isfinite(v).all()) and bool(torch.isfinite(at).all())):
        raise ValueError("values and at must be finite")
    return (w * (v.unsqueeze(-1) <= at).double()).sum(0).tolist()


def behavior_diagnostics(
    weights: torch.Tensor, td: TensorDictBase, *, height_key: str | None = HEIGHT_KEY
) -> dict[str, Any]:
    """``{"eta_mass_by_behavior": {name: [K]}, "eta_mass_before_fall": [K],
    "weighted_data_height": [K]}`` for weights ``[N, K]`` over the rows of ``td``.

    ``td`` holds the dataset's ``"episode"`` and ``("next", "terminated")``, and, where
    present, ``"behavior"`` and ``height_key``; an entry whose key the data lacks (e.g. data
    collected without behaviour labels) is left out. ``height_key=None`` leaves out the height.
    """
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
    """Column ``k`` of :func:`behavior_diagnostics`' result (one skill's entries):
    ``{"eta_mass_by_behavior": {name: share}, "eta_mass_before_fall": share,
    "weighted_data_height": m}`` and ``"eta_mass_absorbing"`` (the share on absorbing-state
    rows, where a report adds it), each only where ``diagnostics`` has it."""
    out: dict[str, Any] = {}
    if "eta_mass_by_behavior" in diagnostics:
        out["eta_mass_by_behavior"] = {
            name: v[k] for name, v in diagnostics["eta_mass_by_behavior"].items()
        }
    for key in ("eta_mass_before_fall", "weighted_data_height", "eta_mass_absorbing"):
        if key in diagnostics:
            out[key] = diagnostics[key][k]
    return out
