"""Sweep analysis (``recipes/plot_sweep.py``): :mod:`~doi_torchrl.analysis.runs` finds and loads
the runs of an ε sweep, :mod:`~doi_torchrl.analysis.report` groups them over seeds and writes the
table, ``summary.json`` and the paper's figures, optionally to W&B."""

from doi_torchrl.analysis.report import log_to_wandb, write_sweep_report

__all__ = ["log_to_wandb", "write_sweep_report"]
