"""The whole sweep report: figures, ``table.md`` and ``summary.json`` in one folder
(:func:`write_sweep_report`), and optionally a W&B run holding them (:func:`log_to_wandb`)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from doi_torchrl.analysis.aggregate import group_runs
from doi_torchrl.analysis.figures import FIGURES
from doi_torchrl.analysis.runs import METRIC_COLUMNS, discover_runs
from doi_torchrl.analysis.tables import markdown_table, summary
from doi_torchrl.io import atomic_write_json, atomic_write_text
from doi_torchrl.pipeline.runs import wandb_configured

__all__ = ["log_to_wandb", "write_sweep_report"]


def write_sweep_report(
    dirs: Sequence[str | os.PathLike], out: str | os.PathLike | None = None
) -> dict[str, Any]:
    """Discover the runs under ``dirs``, write the four figures, ``table.md`` and
    ``summary.json`` into ``out`` (default ``<dirs[0]>/plots``).

    Returns the summary (also holding the table text under ``"table"`` and the folder under
    ``"out"``).
    """
    dirs = [Path(d) for d in dirs]
    runs = discover_runs(dirs)
    groups = group_runs(runs)
    out = Path(out) if out is not None else dirs[0] / "plots"
    figures = {name: fn(groups, out / file) for name, (file, fn) in FIGURES.items()}
    table = markdown_table(groups)
    atomic_write_text(table, out / "table.md")
    report = summary(groups, dirs, figures)
    atomic_write_json(report, out / "summary.json")
    report["table"] = table
    report["out"] = str(out)
    return report


def _wandb_mode() -> str:
    """The recipes' rule (:func:`doi_torchrl.pipeline.runs.wandb_configured`): online only when
    the user set W&B up, offline otherwise."""
    return "online" if wandb_configured() else "offline"


def log_to_wandb(summary: Mapping[str, Any], *, project: str = "doi-torchrl") -> str:
    """Log the report's figures and table to a W&B run: online when W&B is set up
    (``WANDB_MODE=online``, an API key in the environment or from ``wandb login``), offline
    otherwise. Returns the run's local directory."""
    mode = _wandb_mode()
    import wandb

    run = wandb.init(
        project=project,
        job_type="plot_sweep",
        mode=mode,
        dir=summary["out"],
        config={"dirs": summary["dirs"], "num_runs": summary["num_runs"]},
    )
    try:
        run.log({name: wandb.Image(path) for name, path in summary["figures"].items()})
        columns = ["preset", "num_skills", "diversity_scale", "epsilon", "num_seeds"]
        columns += [f"{k}_{s}" for k, _, _ in METRIC_COLUMNS for s in ("mean", "std")]
        rows = [
            [g["preset"], g["num_skills"], g["diversity_scale"], g["epsilon"], len(g["seeds"])]
            + [g[k][s] for k, _, _ in METRIC_COLUMNS for s in ("mean", "std")]
            for g in summary["groups"]
        ]
        run.log({"sweep_table": wandb.Table(columns=columns, data=rows)})
        return str(getattr(run, "dir", "") or "")
    finally:
        run.finish()
