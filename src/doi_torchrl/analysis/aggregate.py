"""Aggregating runs over seeds: :class:`SweepGroup` and :func:`group_runs`.

Runs are grouped by *setting* (preset, |Z|, α) and then by ε; each group reports mean ± std
over its seeds (sample standard deviation, ``ddof=1``; 0 for a single seed). Skill indices are
arbitrary across seeds, so per-skill heights are aggregated *sorted*: the k-th height is the
mean over seeds of each run's k-th lowest skill height (docs/algorithm.md,
"Evaluation protocol").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from doi_torchrl.analysis.runs import RunRecord, _setting_key

__all__ = [
    "SweepGroup",
    "aligned_history",
    "group_runs",
    "mean_std",
    "setting_label",
    "settings",
]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``; 0 for a single value)."""
    x = np.asarray(values, dtype=float)
    return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0


@dataclass
class SweepGroup:
    """The runs of one (setting, ε): every seed."""

    setting: tuple
    epsilon: float
    runs: list[RunRecord]

    @property
    def seeds(self) -> list[int]:
        """The seeds of the group's runs, in run order."""
        return [r.seed for r in self.runs]

    def stat(self, key: str) -> tuple[float, float]:
        """Mean and sample std (ddof=1; 0 for one seed) of a final metric over seeds (NaN when
        a run does not report it)."""
        return mean_std([r.metrics[key] for r in self.runs])

    def sorted_heights(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std over seeds of the k-th lowest skill height (metres), k = 0..Z-1, over
        the runs that report skill heights (empty arrays when none does)."""
        h = np.array([sorted(r.skill_heights) for r in self.runs if r.skill_heights])
        if h.size == 0:
            return np.zeros(0), np.zeros(0)
        std = h.std(axis=0, ddof=1) if len(h) > 1 else np.zeros(h.shape[1])
        return h.mean(axis=0), std


def group_runs(runs: Sequence[RunRecord]) -> list[SweepGroup]:
    """Runs grouped by (setting, ε), in sorted order."""
    groups: dict[tuple, SweepGroup] = {}
    for r in runs:
        key = (r.setting, r.epsilon)
        groups.setdefault(key, SweepGroup(r.setting, r.epsilon, [])).runs.append(r)
    return sorted(groups.values(), key=lambda g: (_setting_key(g.setting), g.epsilon))


def settings(groups: Sequence[SweepGroup]) -> list[tuple]:
    """The distinct settings of ``groups``, in order of appearance."""
    out: list[tuple] = []
    for g in groups:
        if g.setting not in out:
            out.append(g.setting)
    return out


def setting_label(setting: tuple) -> str:
    """``"tiny, |Z|=3, α=10"`` for a ``(preset, num_skills, diversity_scale)`` setting."""
    preset, z, alpha = setting
    parts = [str(preset)] if preset is not None else []
    parts.append(f"|Z|={z}")
    if alpha is not None:
        parts.append(f"α={alpha:g}")
    return ", ".join(parts)


def aligned_history(
    runs: Sequence[RunRecord], key: str, offset: float
) -> tuple[np.ndarray, np.ndarray]:
    """Iteration grid ``[T]`` and values ``[T, runs × Z]`` of ``history[key] − offset`` (``key``
    ``"multiplier"`` or ``"kl_estimate"``); runs logged on other grids are linearly interpolated
    onto the first run's grid (clipped to the common range). Every run must have a history."""
    grids = [r.history["iteration"] for r in runs]
    if all(len(g) == len(grids[0]) and np.array_equal(g, grids[0]) for g in grids):
        grid = grids[0]
        cols = [r.history[key] for r in runs]
    else:
        lo, hi = max(g.min() for g in grids), min(g.max() for g in grids)
        grid = grids[0][(grids[0] >= lo) & (grids[0] <= hi)]
        cols = [
            np.stack([np.interp(grid, r.history["iteration"], c) for c in r.history[key].T], 1)
            for r in runs
        ]
    return grid, np.concatenate(cols, axis=1) - offset
