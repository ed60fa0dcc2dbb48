"""The sweep table: ε × seeds as markdown (:func:`markdown_table`) and as JSON
(:func:`summary`)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from doi_torchrl.analysis.aggregate import SweepGroup, setting_label, settings
from doi_torchrl.analysis.runs import METRIC_COLUMNS, RunRecord

__all__ = ["markdown_table", "summary"]


def _fmt(mean: float, std: float, digits: int) -> str:
    if not math.isfinite(mean):  # not reported by these runs (e.g. SOLO12's body quantities)
        return "–"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_table(groups: Sequence[SweepGroup]) -> str:
    """ε × seeds as a markdown table: mean ± std over seeds of every final metric."""
    multi = len(settings(groups)) > 1
    head = ["setting"] if multi else []
    head += ["ε", "seeds"] + [h for _, h, _ in METRIC_COLUMNS] + ["skill heights cm (sorted)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in groups:
        row = [setting_label(g.setting)] if multi else []
        row += [f"{g.epsilon:g}", ", ".join(str(s) for s in g.seeds)]
        for key, _, factor in METRIC_COLUMNS:
            mean, std = g.stat(key)
            row.append(_fmt(factor * mean, factor * std, 1 if key == "return_pct_expert" else 3))
        h_mean, _ = g.sorted_heights()
        row.append(" / ".join(f"{100 * h:.1f}" for h in h_mean) or "–")
        lines.append("| " + " | ".join(row) + " |")
    if not multi and groups:
        lines.append("")
        lines.append(f"Setting: {setting_label(groups[0].setting)}.")
    lines.append(
        "Mean ± std over seeds (sample std). Skill heights: mean over seeds of each "
        "run's sorted per-skill mean base height."
    )
    return "\n".join(lines) + "\n"


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _run_entry(r: RunRecord) -> dict[str, Any]:
    return {
        "path": str(r.path),
        "source": r.source,
        "epsilon": r.epsilon,
        "seed": r.seed,
        "num_skills": r.num_skills,
        "diversity_scale": r.diversity_scale,
        "preset": r.preset,
        **{k: _finite(v) for k, v in r.metrics.items()},
        "skill_heights": r.skill_heights,
        "skill_returns": r.skill_returns,
        "multiplier": r.multiplier,
        "kl_estimate": r.kl_estimate,
        "has_history": r.history is not None,
    }


def summary(
    groups: Sequence[SweepGroup],
    dirs: Sequence[str | os.PathLike],
    figures: Mapping[str, str | os.PathLike],
) -> dict[str, Any]:
    """The sweep as JSON (``summary.json``): per group the seeds, mean/std of each metric
    (non-finite values as ``null``), sorted skill heights and every run."""
    out_groups = []
    for g in groups:
        entry: dict[str, Any] = {
            "preset": g.setting[0],
            "num_skills": g.setting[1],
            "diversity_scale": g.setting[2],
            "epsilon": g.epsilon,
            "seeds": g.seeds,
        }
        for key, _, _ in METRIC_COLUMNS:
            mean, std = g.stat(key)
            entry[key] = {"mean": _finite(mean), "std": _finite(std)}
        h_mean, h_std = g.sorted_heights()
        entry["skill_heights_sorted"] = {"mean": h_mean.tolist(), "std": h_std.tolist()}
        entry["runs"] = [_run_entry(r) for r in g.runs]
        out_groups.append(entry)
    return {
        "dirs": [str(Path(d)) for d in dirs],
        "num_runs": sum(len(g.runs) for g in groups),
        "std": "sample standard deviation over seeds (ddof=1), 0 for one seed",
        "figures": {k: str(v) for k, v in figures.items()},
        "groups": out_groups,
    }
