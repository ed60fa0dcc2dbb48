"""Plot an ε sweep of ``recipes/doi_solo12.py``: the paper's Fig. 2b, 3 and 4 and a table.

    python recipes/plot_sweep.py multirun/doi_solo12/epsilon=0,0.5,1,2,4-seed=0,1,2
    python recipes/plot_sweep.py outputs/doi_solo12/quick --out plots/quick --wandb

Every folder under the given directories holding a ``metrics.json`` is a run (Hydra multirun
jobs, the default ``outputs/doi_solo12/<preset>/eps<ε>-...`` tree, any ``out_dir``; W&B run
folders with ``wandb-summary.json`` + ``config.yaml`` and no ``metrics.json`` above them too).
Runs are grouped by ε (per preset, |Z| and α); error bars are mean ± std over seeds. Written to
``--out`` (default ``<first dir>/plots``): ``fig2b_eta_l1.png``, ``fig3_online.png``,
``fig4_training.png``, ``skills_height_vs_return.png``, ``table.md`` and ``summary.json``.
``--wandb`` logs them to a W&B run (offline unless ``WANDB_MODE`` / ``WANDB_API_KEY`` say
otherwise). The logic lives in :mod:`doi_torchrl.analysis`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from doi_torchrl.analysis import log_to_wandb, write_sweep_report
from doi_torchrl.io import ReadBackError


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Plot an ε sweep of recipes/doi_solo12.py (paper Fig. 2b, 3, 4).",
    )
    parser.add_argument("dirs", nargs="+", help="directories searched recursively for runs")
    parser.add_argument("--out", default=None, help="output folder (default: <first dir>/plots)")
    parser.add_argument("--wandb", action="store_true", help="log the figures to a W&B run")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the CLI on ``argv`` (default ``sys.argv[1:]``); returns the summary dict.

    Raises :class:`~doi_torchrl.io.ReadBackError` when no run is found or a run's file
    lacks a required key.
    """
    args = parse_args(argv)
    summary = write_sweep_report(args.dirs, args.out)
    print(summary["table"])
    print(f"{summary['num_runs']} runs -> {summary['out']}")
    for path in summary["figures"].values():
        print(f"  {path}")
    if args.wandb:
        print(f"W&B run: {log_to_wandb(summary)}")
    return summary


if __name__ == "__main__":
    try:
        main()
    except ReadBackError as err:
        sys.exit(f"plot_sweep: {err}")
