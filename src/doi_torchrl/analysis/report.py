"""The sweep report: runs grouped by (preset, |Z|, α) and ε, mean ± sample std (``ddof=1``; 0
for one seed) over seeds in ``table.md`` and ``summary.json``, and the figures (docs/algorithm.md,
"Evaluation protocol"): Fig. 2b (η ℓ1 vs ε), Fig. 3 (SF ℓ2, return %, std_z(h) vs ε), Fig. 4
(σ(μ_z), φ_z − ε over DOI iterations) and every skill's height vs its return. Skill indices are
arbitrary across seeds: the k-th height is the mean over seeds of each run's k-th lowest."""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from doi_torchrl.analysis.runs import METRIC_COLUMNS, RunRecord, discover_runs, setting_key
from doi_torchrl.io import atomic_write_json, atomic_write_text
from doi_torchrl.pipeline.runs import wandb_configured
from doi_torchrl.plotting import pyplot, save_figure

__all__ = ["log_to_wandb", "write_sweep_report"]


# ------------------------------------------------------------------------------- grouping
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
        """Mean and std over seeds of a final metric (NaN when a run does not report it)."""
        x = np.array([r.metrics[key] for r in self.runs], dtype=float)
        return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0

    def sorted_heights(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std over seeds of the k-th lowest skill height (m), over the runs that
        report skill heights (empty arrays when none does)."""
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
    return sorted(groups.values(), key=lambda g: (setting_key(g.setting), g.epsilon))


def _settings(groups: Sequence[SweepGroup]) -> list[tuple]:
    """The distinct settings of ``groups``, in order of appearance."""
    return list(dict.fromkeys(g.setting for g in groups))


def _setting_label(setting: tuple) -> str:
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
    """Iteration grid ``[T]`` and values ``[T, runs × Z]`` of ``history[key] − offset``; runs
    logged on other grids are interpolated onto the first run's (clipped to the common range)."""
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


# ---------------------------------------------------------------------- table and summary
def _fmt(mean: float, std: float, digits: int) -> str:
    if not math.isfinite(mean):  # not reported by these runs (e.g. SOLO12's body quantities)
        return "–"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _markdown_table(groups: Sequence[SweepGroup]) -> str:
    """ε × seeds as a markdown table: mean ± std over seeds of every final metric."""
    multi = len(_settings(groups)) > 1
    head = ["setting"] if multi else []
    head += ["ε", "seeds"] + [h for _, h, _ in METRIC_COLUMNS] + ["skill heights cm (sorted)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in groups:
        row = [_setting_label(g.setting)] if multi else []
        row += [f"{g.epsilon:g}", ", ".join(str(s) for s in g.seeds)]
        for key, _, factor in METRIC_COLUMNS:
            mean, std = g.stat(key)
            row.append(_fmt(factor * mean, factor * std, 1 if key == "return_pct_expert" else 3))
        h_mean, _ = g.sorted_heights()
        row.append(" / ".join(f"{100 * h:.1f}" for h in h_mean) or "–")
        lines.append("| " + " | ".join(row) + " |")
    if not multi and groups:
        lines += ["", f"Setting: {_setting_label(groups[0].setting)}."]
    lines.append(
        "Mean ± std over seeds (sample std). Skill heights: mean over seeds of each "
        "run's sorted per-skill mean base height."
    )
    return "\n".join(lines) + "\n"


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _run_entry(r: RunRecord) -> dict[str, Any]:
    settings = ("source", "epsilon", "seed", "num_skills", "diversity_scale", "preset")
    lists = ("skill_heights", "skill_returns", "multiplier", "kl_estimate")
    return {
        "path": str(r.path),
        **{k: getattr(r, k) for k in settings},
        **{k: _finite(v) for k, v in r.metrics.items()},
        **{k: getattr(r, k) for k in lists},
        "has_history": r.history is not None,
    }


def _summary(
    groups: Sequence[SweepGroup],
    dirs: Sequence[str | os.PathLike],
    figures: Mapping[str, str | os.PathLike],
) -> dict[str, Any]:
    """The sweep as JSON (``summary.json``): per group the seeds, mean/std of each metric
    (non-finite values as ``null``), sorted skill heights and every run."""
    out_groups = []
    for g in groups:
        preset, num_skills, diversity_scale = g.setting
        entry: dict[str, Any] = {"preset": preset, "num_skills": num_skills}
        entry |= {"diversity_scale": diversity_scale, "epsilon": g.epsilon, "seeds": g.seeds}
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


# -------------------------------------------------------------------------------- figures
def _errorbar_vs_epsilon(ax, groups: Sequence[SweepGroup], key: str, factor: float) -> None:
    all_settings = _settings(groups)
    for setting in all_settings:
        sel = [g for g in groups if g.setting == setting]
        eps = [g.epsilon for g in sel]
        stats = np.array([g.stat(key) for g in sel]) * factor
        label = _setting_label(setting) if len(all_settings) > 1 else None
        ax.errorbar(eps, stats[:, 0], yerr=stats[:, 1], marker="o", capsize=4, label=label)
        for g in sel:  # every seed, faint
            ys = [factor * r.metrics[key] for r in g.runs]
            ax.scatter([g.epsilon] * len(ys), ys, s=10, color="grey", alpha=0.5, zorder=1)
    ax.set_xlabel("ε (KL budget)")
    ax.grid(alpha=0.3)
    if len(all_settings) > 1:
        ax.legend(fontsize=8)


def _eps_colours(plt: Any, groups: Sequence[SweepGroup]) -> dict[float, Any]:
    """One viridis colour per ε of ``groups``, in ε order."""
    eps = sorted({g.epsilon for g in groups})
    cmap = plt.get_cmap("viridis")
    return {e: cmap(i / max(1, len(eps) - 1)) for i, e in enumerate(eps)}


def _plot_eta_l1(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 2b."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    _errorbar_vs_epsilon(ax, groups, "eta_l1_distance", 1.0)
    ax.set_ylabel("η ℓ1 distance (mean over skill pairs)")
    ax.set_title("Offline diversity (Fig. 2b)")
    return save_figure(fig, Path(path))


def _plot_online(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 3."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    ylabels = ("successor-feature ℓ2 distance", "return (% of expert)", "std_z(h)  (cm)")
    for ax, (key, _, factor), ylabel in zip(axes, METRIC_COLUMNS[1:], ylabels, strict=True):
        _errorbar_vs_epsilon(ax, groups, key, factor)
        ax.set_ylabel(ylabel)
        if all(not np.isfinite(g.stat(key)[0]) for g in groups):
            ax.text(0.5, 0.5, "not reported by these runs", ha="center", transform=ax.transAxes)
    fig.suptitle("Online diversity and task performance (Fig. 3), mean ± std over seeds")
    return save_figure(fig, Path(path))


def _plot_training_curves(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 4 (runs without ``history.json`` left out)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    all_settings = _settings(groups)
    colour = _eps_colours(plt, groups)
    styles = ["-", "--", ":", "-."]
    drawn = 0
    for g in groups:
        runs = [r for r in g.runs if r.history is not None and len(r.history["iteration"])]
        if not runs:
            continue
        style = styles[all_settings.index(g.setting) % len(styles)]
        label = f"ε = {g.epsilon:g} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
        if len(all_settings) > 1:
            label += f", {_setting_label(g.setting)}"
        for ax, key, offset in ((axes[0], "multiplier", 0.0), (axes[1], "kl_estimate", g.epsilon)):
            it, values = aligned_history(runs, key, offset)
            with warnings.catch_warnings():  # an all-NaN iteration stays NaN (not drawn)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(values, axis=1), np.nanstd(values, axis=1)
            ax.plot(it, mean, style, color=colour[g.epsilon], label=label)
            ax.fill_between(it, mean - std, mean + std, color=colour[g.epsilon], alpha=0.2, lw=0)
        drawn += 1
    axes[0].set(ylabel="σ(μ_z)", ylim=(-0.02, 1.02))
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_ylabel("φ_z − ε")
    for ax in axes:
        ax.set_xlabel("DOI iteration")
        ax.grid(alpha=0.3)
    if drawn:
        axes[0].legend(fontsize=8)
    else:
        axes[0].text(0.5, 0.5, "no history.json found", ha="center", transform=axes[0].transAxes)
    fig.suptitle("Multipliers and KL constraints over training (Fig. 4): mean over skills, seeds")
    return save_figure(fig, Path(path))


def _plot_height_vs_return(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Skill heights vs returns, one panel per setting."""
    plt = pyplot()
    all_settings = _settings(groups)
    fig, axes = plt.subplots(
        1, len(all_settings), figsize=(5.5 * len(all_settings), 4), squeeze=False
    )
    colour = _eps_colours(plt, groups)
    seeds = sorted({s for g in groups for s in g.seeds})
    markers = "osD^vP*Xh<>p"
    marker = {s: markers[i % len(markers)] for i, s in enumerate(seeds)}
    edges = {"edgecolors": "k", "linewidths": 0.4}
    for ax, setting in zip(axes[0], all_settings, strict=True):
        for g in (g for g in groups if g.setting == setting):
            for r in (r for r in g.runs if r.skill_heights):  # runs that report heights
                x, y = 100 * np.asarray(r.skill_heights), r.skill_returns
                ax.scatter(x, y, color=colour[g.epsilon], marker=marker[r.seed], s=36, **edges)
        ax.set(xlabel="skill mean base height (cm)", ylabel="skill return (% of expert)")
        ax.grid(alpha=0.3)
        if len(all_settings) > 1:
            ax.set_title(_setting_label(setting))
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=c, marker="o", ls="", label=f"ε = {e:g}") for e, c in colour.items()
    ] + [Line2D([], [], color="grey", marker=marker[s], ls="", label=f"seed {s}") for s in seeds]
    axes[0][0].legend(handles=handles, fontsize=8)
    fig.suptitle("Skills: base height vs return")
    return save_figure(fig, Path(path))


# --------------------------------------------------------------------------------- report
def write_sweep_report(
    dirs: Sequence[str | os.PathLike], out: str | os.PathLike | None = None
) -> dict[str, Any]:
    """Discover the runs under ``dirs``; write the four figures, ``table.md`` and
    ``summary.json`` into ``out`` (default ``<dirs[0]>/plots``). Returns the summary, with the
    table's text under ``"table"`` and the folder under ``"out"``."""
    dirs = [Path(d) for d in dirs]
    runs = discover_runs(dirs)
    groups = group_runs(runs)
    out = Path(out) if out is not None else dirs[0] / "plots"
    names = ("fig2b_eta_l1", "fig3_online", "fig4_training", "skills_height_vs_return")
    plots = (_plot_eta_l1, _plot_online, _plot_training_curves, _plot_height_vs_return)
    figures = {n: plot(groups, out / f"{n}.png") for n, plot in zip(names, plots, strict=True)}
    table = _markdown_table(groups)
    atomic_write_text(table, out / "table.md")
    report = _summary(groups, dirs, figures)
    atomic_write_json(report, out / "summary.json")
    report["table"] = table
    report["out"] = str(out)
    return report


def log_to_wandb(summary: Mapping[str, Any], *, project: str = "doi-torchrl") -> str:
    """Log the report's figures and table to a W&B run (online when W&B is set up, offline
    otherwise); returns the run's local directory."""
    mode = "online" if wandb_configured() else "offline"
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
