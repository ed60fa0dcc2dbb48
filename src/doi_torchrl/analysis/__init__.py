"""Sweep analysis: collect the runs of an ε sweep and draw the paper's figures.

Split by concern:

* :mod:`~doi_torchrl.analysis.runs` — finding and loading runs (``metrics.json`` and
  ``history.json`` through :class:`~doi_torchrl.metrics.RunMetrics` /
  :class:`~doi_torchrl.metrics.RunHistory`, or a W&B run's summary);
* :mod:`~doi_torchrl.analysis.aggregate` — grouping by (setting, ε), statistics over seeds;
* :mod:`~doi_torchrl.analysis.tables` — the markdown table and ``summary.json``;
* :mod:`~doi_torchrl.analysis.figures` — Fig. 2b, 3, 4 and the per-skill scatter;
* :mod:`~doi_torchrl.analysis.report` — all of it into one folder, optionally to W&B.

``recipes/plot_sweep.py`` is the command line.
"""

from doi_torchrl.analysis.aggregate import (
    SweepGroup,
    aligned_history,
    group_runs,
    mean_std,
    setting_label,
)
from doi_torchrl.analysis.figures import (
    FIGURES,
    plot_eta_l1,
    plot_height_vs_return,
    plot_online,
    plot_training_curves,
)
from doi_torchrl.analysis.report import log_to_wandb, write_sweep_report
from doi_torchrl.analysis.runs import (
    METRIC_COLUMNS,
    REQUIRED_METRICS,
    RunRecord,
    SweepError,
    discover_runs,
    load_run,
    load_wandb_run,
)
from doi_torchrl.analysis.tables import markdown_table, summary

__all__ = [
    "FIGURES",
    "METRIC_COLUMNS",
    "REQUIRED_METRICS",
    "RunRecord",
    "SweepError",
    "SweepGroup",
    "aligned_history",
    "discover_runs",
    "group_runs",
    "load_run",
    "load_wandb_run",
    "log_to_wandb",
    "markdown_table",
    "mean_std",
    "plot_eta_l1",
    "plot_height_vs_return",
    "plot_online",
    "plot_training_curves",
    "setting_label",
    "summary",
    "write_sweep_report",
]
