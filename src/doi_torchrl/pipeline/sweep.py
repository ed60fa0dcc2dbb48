"""Collect the runs of an ε sweep of ``recipes/doi_solo12.py`` and draw the paper's figures.

A *run* is any folder holding a ``metrics.json`` written by the DOI recipe (a Hydra multirun job
``multirun/doi_solo12/<date>/<job>-eps<ε>-z<Z>-s<seed>/``, a default
``outputs/doi_solo12/<preset>/eps<ε>-z<Z>-a<α>-s<seed>/``, or any other ``out_dir``), with its
``history.json`` beside it when present. A W&B run folder with no ``metrics.json`` above it
(``wandb/[offline-]run-*/files/`` holding ``wandb-summary.json`` and ``config.yaml``, as a synced
run leaves them) is read from the scalars the recipe logs (``eval/*``, ``train/multiplier/<z>``,
``train/kl_estimate/<z>``); it has no per-iteration history, so it is left out of Fig. 4.
Folders whose ``metrics.json`` holds none of DOI's keys (e.g. the single-policy SMODICE recipe)
are skipped with a note; a DOI ``metrics.json`` missing a required key is an error.

Runs are grouped by *setting* (preset, |Z|, α) and then by ε; each group reports mean ± std
over its seeds (sample standard deviation, ``ddof=1``; 0 for a single seed). Figures
(paper §6):

- Fig. 2b, offline diversity: the η ℓ1 distance ``mean_{i<j} E_{D_O}|η_zi − η_zj|`` vs ε;
- Fig. 3, online diversity and task: successor-feature ℓ2 distance, return % of the expert and
  the std over skills of the mean base height std_z(h) (cm) vs ε;
- Fig. 4, training: σ(μ_z) (the bounded multiplier of eq. 14) and φ_z − ε (φ_z the KL
  estimate of Lemma 3.4) over DOI iterations, mean over skills and seeds ± their std;
- skills: every skill's mean base height vs its return %, colour per ε, marker per seed.

Skill indices are arbitrary across seeds, so per-skill heights are aggregated *sorted*: the
table's k-th height is the mean over seeds of each run's k-th lowest skill height.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from doi_torchrl.io import atomic_write_json, atomic_write_text
from doi_torchrl.plotting import pyplot, save_figure

__all__ = [
    "METRIC_COLUMNS",
    "REQUIRED_METRICS",
    "RunRecord",
    "SweepError",
    "SweepGroup",
    "discover_runs",
    "group_runs",
    "load_run",
    "load_wandb_run",
    "log_to_wandb",
    "markdown_table",
    "plot_eta_l1",
    "plot_height_vs_return",
    "plot_online",
    "plot_training_curves",
    "write_sweep_report",
]

# keys a DOI metrics.json must hold (written by recipes/doi_solo12.py)
REQUIRED_METRICS = (
    "epsilon",
    "num_skills",
    "seed",
    "eta_l1_distance",
    "sf_l2_distance",
    "return_pct_expert",
    "base_height_std",
    "per_skill",
)
_DOI_MARKERS = ("epsilon", "num_skills", "eta_l1_distance")
_PER_SKILL_KEYS = ("base_height", "return_pct_expert")
_HISTORY_KEYS = ("iteration", "multiplier", "kl_estimate")
# (metric key, table header, factor applied for display)
METRIC_COLUMNS = (
    ("eta_l1_distance", "η ℓ1", 1.0),
    ("sf_l2_distance", "SF ℓ2", 1.0),
    ("return_pct_expert", "return % expert", 1.0),
    ("base_height_std", "std_z(h) cm", 100.0),
)
_WANDB_EVAL = ("eta_l1_distance", "sf_l2_distance", "return_pct_expert", "base_height_std")


class SweepError(ValueError):
    """A sweep that cannot be plotted: no runs, or a run file missing a key / of a bad shape."""


@dataclass
class RunRecord:
    """One DOI run: its settings, final metrics and (when present) its training history."""

    path: Path
    source: str  # "metrics.json" or "wandb"
    epsilon: float
    num_skills: int
    seed: int
    diversity_scale: float | None
    preset: str | None
    metrics: dict[str, float]  # the four METRIC_COLUMNS keys
    skill_heights: list[float]  # metres, skill order
    skill_returns: list[float]  # % of the expert, skill order
    multiplier: list[float] = field(default_factory=list)  # final σ(μ_z)
    kl_estimate: list[float] = field(default_factory=list)  # final φ_z
    history: dict[str, np.ndarray] | None = None  # iteration [T], multiplier/kl_estimate [T, Z]

    @property
    def setting(self) -> tuple:
        return (self.preset, self.num_skills, self.diversity_scale)


@dataclass
class SweepGroup:
    """The runs of one (setting, ε): every seed."""

    setting: tuple
    epsilon: float
    runs: list[RunRecord]

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    def stat(self, key: str) -> tuple[float, float]:
        """Mean and sample std (ddof=1; 0 for one seed) of a final metric over seeds."""
        return _mean_std([r.metrics[key] for r in self.runs])

    def sorted_heights(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std over seeds of the k-th lowest skill height (metres), k = 0..Z-1."""
        h = np.array([sorted(r.skill_heights) for r in self.runs])  # [seeds, Z]
        std = h.std(axis=0, ddof=1) if len(h) > 1 else np.zeros(h.shape[1])
        return h.mean(axis=0), std


# ------------------------------------------------------------------------------------ loading
def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    x = np.asarray(values, dtype=float)
    return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SweepError(f"{path}: not valid JSON ({err})") from err


def _number(value: Any, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SweepError(f"{path}: key {key!r} must be a number, got {value!r}")
    return float(value)


def _vector(value: Any, path: Path, key: str, length: int) -> list[float]:
    if not isinstance(value, list) or len(value) != length:
        got = len(value) if isinstance(value, list) else type(value).__name__
        raise SweepError(f"{path}: key {key!r} must be a list of {length} numbers, got {got}")
    return [_number(v, path, f"{key}[{i}]") for i, v in enumerate(value)]


def _load_history(path: Path, num_skills: int) -> dict[str, np.ndarray]:
    raw = _read_json(path)
    for key in _HISTORY_KEYS:
        if key not in raw:
            raise SweepError(f"{path}: missing key {key!r} (has {sorted(raw)})")
    it = np.asarray(raw["iteration"], dtype=float)
    out = {"iteration": it}
    for key in ("multiplier", "kl_estimate"):
        arr = np.asarray(raw[key], dtype=float)
        if arr.ndim != 2 or arr.shape != (len(it), num_skills):
            raise SweepError(
                f"{path}: key {key!r} must have shape [iterations={len(it)}, "
                f"num_skills={num_skills}], got {list(arr.shape)}"
            )
        out[key] = arr
    return out


def load_run(run_dir: str | os.PathLike) -> RunRecord | None:
    """Read ``run_dir/metrics.json`` (and ``history.json`` when present).

    Returns ``None`` for a ``metrics.json`` that is not a DOI run's (none of ``epsilon``,
    ``num_skills``, ``eta_l1_distance``); raises :class:`SweepError` naming the file and key when
    a DOI run's file lacks a key of :data:`REQUIRED_METRICS` or has a bad value.
    """
    run_dir = Path(run_dir)
    path = run_dir / "metrics.json"
    m = _read_json(path)
    if not isinstance(m, dict):
        raise SweepError(f"{path}: expected a JSON object, got {type(m).__name__}")
    if not any(k in m for k in _DOI_MARKERS):
        return None
    for key in REQUIRED_METRICS:
        if key not in m:
            raise SweepError(f"{path}: missing required key {key!r}")
    z = int(_number(m["num_skills"], path, "num_skills"))
    per_skill = m["per_skill"]
    if not isinstance(per_skill, list) or len(per_skill) != z:
        got = len(per_skill) if isinstance(per_skill, list) else type(per_skill).__name__
        raise SweepError(f"{path}: key 'per_skill' must list num_skills={z} skills, got {got}")
    for i, s in enumerate(per_skill):
        for key in _PER_SKILL_KEYS:
            if not isinstance(s, dict) or key not in s:
                raise SweepError(f"{path}: missing required key 'per_skill[{i}].{key}'")
    config_file = run_dir / "config.json"
    config = _read_json(config_file) if config_file.exists() else {}
    alpha = m.get("diversity_scale", config.get("diversity_scale"))
    preset = m.get("preset", config.get("preset"))
    if isinstance(preset, dict):
        preset = preset.get("name")
    history_file = run_dir / "history.json"
    return RunRecord(
        path=run_dir,
        source="metrics.json",
        epsilon=_number(m["epsilon"], path, "epsilon"),
        num_skills=z,
        seed=int(_number(m["seed"], path, "seed")),
        diversity_scale=None if alpha is None else float(alpha),
        preset=None if preset is None else str(preset),
        metrics={k: _number(m[k], path, k) for k, _, _ in METRIC_COLUMNS},
        skill_heights=[_number(s["base_height"], path, "per_skill.base_height") for s in per_skill],
        skill_returns=[
            _number(s["return_pct_expert"], path, "per_skill.return_pct_expert") for s in per_skill
        ],
        multiplier=_vector(m["multiplier"], path, "multiplier", z) if "multiplier" in m else [],
        kl_estimate=_vector(m["kl_estimate"], path, "kl_estimate", z) if "kl_estimate" in m else [],
        history=_load_history(history_file, z) if history_file.exists() else None,
    )


def _wandb_config(path: Path) -> dict[str, Any]:
    import yaml

    raw = yaml.safe_load(path.read_text()) or {}
    # W&B stores each key as {"value": v} (older versions add "desc")
    return {
        k: (v["value"] if isinstance(v, dict) and "value" in v else v)
        for k, v in raw.items()
        if not str(k).startswith("_")
    }


def load_wandb_run(files_dir: str | os.PathLike) -> RunRecord | None:
    """Read a W&B run's ``files/wandb-summary.json`` + ``files/config.yaml``.

    The final scalars come from the summary (``eval/<metric>``, ``eval/<metric>/<z>``,
    ``train/multiplier/<z>``, ``train/kl_estimate/<z>``); the settings from the config (the
    recipe logs its resolved config). ``None`` when the config is not a DOI run's.
    """
    files_dir = Path(files_dir)
    summary_file, config_file = files_dir / "wandb-summary.json", files_dir / "config.yaml"
    config = _wandb_config(config_file)
    if "epsilon" not in config or "num_skills" not in config:
        return None
    if "seed" not in config:
        raise SweepError(f"{config_file}: missing required key 'seed'")
    summary = _read_json(summary_file)
    z = int(_number(config["num_skills"], config_file, "num_skills"))

    def get(key: str) -> float:
        if key not in summary:
            raise SweepError(f"{summary_file}: missing required key {key!r}")
        return _number(summary[key], summary_file, key)

    def per(prefix: str, required: bool = True) -> list[float]:
        if not required and f"{prefix}/0" not in summary:
            return []
        return [get(f"{prefix}/{i}") for i in range(z)]

    preset = config.get("preset")
    alpha = config.get("diversity_scale")
    return RunRecord(
        path=files_dir.parent,
        source="wandb",
        epsilon=_number(config["epsilon"], config_file, "epsilon"),
        num_skills=z,
        seed=int(_number(config["seed"], config_file, "seed")),
        diversity_scale=None if alpha is None else float(alpha),
        preset=str(preset.get("name") if isinstance(preset, dict) else preset)
        if preset is not None
        else None,
        metrics={k: get(f"eval/{k}") for k in _WANDB_EVAL},
        skill_heights=per("eval/base_height"),
        skill_returns=per("eval/return_pct_expert"),
        multiplier=per("train/multiplier", required=False),
        kl_estimate=per("train/kl_estimate", required=False),
        history=None,
    )


def discover_runs(dirs: Iterable[str | os.PathLike], *, verbose: bool = True) -> list[RunRecord]:
    """Every DOI run under ``dirs`` (recursively), sorted by setting, ε, seed and path.

    A folder with ``metrics.json`` is a run; a W&B run folder counts only when no folder above
    it (up to the searched directory) is a run. The same folder reached twice counts once.
    Raises :class:`SweepError` when a directory is missing or no run is found.
    """
    dirs = [Path(d) for d in dirs]
    if not dirs:
        raise SweepError("no directories given")
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise SweepError(f"not a directory: {', '.join(missing)}")
    found: dict[Path, RunRecord] = {}
    skipped: list[Path] = []
    run_dirs: set[Path] = set()
    for d in dirs:
        for metrics_file in sorted(d.rglob("metrics.json")):
            run_dir = metrics_file.parent.resolve()
            run_dirs.add(run_dir)
            if run_dir in found:
                continue
            record = load_run(metrics_file.parent)
            if record is None:
                skipped.append(metrics_file)
            else:
                found[run_dir] = record
    for d in dirs:
        for summary in sorted(d.rglob("wandb-summary.json")):
            files_dir = summary.parent
            if files_dir.name != "files" or not (files_dir / "config.yaml").exists():
                continue
            key = files_dir.parent.resolve()
            if key in found or any(p in run_dirs for p in key.parents):
                continue
            record = load_wandb_run(files_dir)
            if record is None:
                skipped.append(summary)
            else:
                found[key] = record
    if verbose and skipped:
        print(f"skipped {len(skipped)} non-DOI result file(s): " + ", ".join(map(str, skipped)))
    if not found:
        raise SweepError(
            "no DOI runs (folders with metrics.json, or W&B runs with wandb-summary.json) under "
            + ", ".join(str(d) for d in dirs)
        )
    return sorted(
        found.values(), key=lambda r: (_setting_key(r.setting), r.epsilon, r.seed, str(r.path))
    )


def _setting_key(setting: tuple) -> tuple:
    return tuple((v is None, "" if v is None else v) for v in setting)


def group_runs(runs: Sequence[RunRecord]) -> list[SweepGroup]:
    """Runs grouped by (setting, ε), in sorted order."""
    groups: dict[tuple, SweepGroup] = {}
    for r in runs:
        key = (r.setting, r.epsilon)
        groups.setdefault(key, SweepGroup(r.setting, r.epsilon, [])).runs.append(r)
    return sorted(groups.values(), key=lambda g: (_setting_key(g.setting), g.epsilon))


def _settings(groups: Sequence[SweepGroup]) -> list[tuple]:
    out: list[tuple] = []
    for g in groups:
        if g.setting not in out:
            out.append(g.setting)
    return out


def _setting_label(setting: tuple) -> str:
    preset, z, alpha = setting
    parts = [str(preset)] if preset is not None else []
    parts.append(f"|Z|={z}")
    if alpha is not None:
        parts.append(f"α={alpha:g}")
    return ", ".join(parts)


# ----------------------------------------------------------------------------------- the table
def _fmt(mean: float, std: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_table(groups: Sequence[SweepGroup]) -> str:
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
        row.append(" / ".join(f"{100 * h:.1f}" for h in h_mean))
        lines.append("| " + " | ".join(row) + " |")
    if not multi and groups:
        lines.append("")
        lines.append(f"Setting: {_setting_label(groups[0].setting)}.")
    lines.append(
        "Mean ± std over seeds (sample std). Skill heights: mean over seeds of each "
        "run's sorted per-skill mean base height."
    )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------- the figures
def _errorbar_vs_epsilon(ax, groups: Sequence[SweepGroup], key: str, factor: float) -> None:
    settings = _settings(groups)
    for setting in settings:
        sel = [g for g in groups if g.setting == setting]
        eps = [g.epsilon for g in sel]
        stats = np.array([g.stat(key) for g in sel]) * factor
        label = _setting_label(setting) if len(settings) > 1 else None
        ax.errorbar(eps, stats[:, 0], yerr=stats[:, 1], marker="o", capsize=4, label=label)
        for g in sel:  # every seed, faint
            ax.scatter(
                [g.epsilon] * len(g.runs),
                [factor * r.metrics[key] for r in g.runs],
                s=10,
                color="grey",
                alpha=0.5,
                zorder=1,
            )
    ax.set_xlabel("ε (KL budget)")
    ax.grid(alpha=0.3)
    if len(settings) > 1:
        ax.legend(fontsize=8)


def plot_eta_l1(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 2b: offline diversity (η ℓ1 distance) vs ε, mean ± std over seeds."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    _errorbar_vs_epsilon(ax, groups, "eta_l1_distance", 1.0)
    ax.set_ylabel("η ℓ1 distance (mean over skill pairs)")
    ax.set_title("Offline diversity (Fig. 2b)")
    return save_figure(fig, Path(path))


def plot_online(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 3: SF ℓ2 distance, return % of the expert and std_z(h) (cm) vs ε."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for ax, (key, _, factor), ylabel in zip(
        axes,
        METRIC_COLUMNS[1:],
        ("successor-feature ℓ2 distance", "return (% of expert)", "std_z(h)  (cm)"),
        strict=True,
    ):
        _errorbar_vs_epsilon(ax, groups, key, factor)
        ax.set_ylabel(ylabel)
    fig.suptitle("Online diversity and task performance (Fig. 3), mean ± std over seeds")
    return save_figure(fig, Path(path))


def _aligned(runs: Sequence[RunRecord], key: str, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Iteration grid [T] and values [T, runs × Z] of ``history[key] − offset``; runs on other
    grids are linearly interpolated onto the first run's grid (clipped to the common range)."""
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


def plot_training_curves(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 4: σ(μ_z) and φ_z − ε over DOI iterations, one colour per ε; the line is the mean
    over skills and seeds, the band ± their std. Runs without ``history.json`` are left out."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    settings = _settings(groups)
    eps_values = sorted({g.epsilon for g in groups})
    cmap = plt.get_cmap("viridis")
    colour = {e: cmap(i / max(1, len(eps_values) - 1)) for i, e in enumerate(eps_values)}
    styles = ["-", "--", ":", "-."]
    drawn = 0
    for g in groups:
        runs = [r for r in g.runs if r.history is not None and len(r.history["iteration"])]
        if not runs:
            continue
        style = styles[settings.index(g.setting) % len(styles)]
        label = f"ε = {g.epsilon:g} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
        if len(settings) > 1:
            label += f", {_setting_label(g.setting)}"
        for ax, key, offset in ((axes[0], "multiplier", 0.0), (axes[1], "kl_estimate", g.epsilon)):
            it, values = _aligned(runs, key, offset)
            with warnings.catch_warnings():  # an all-NaN iteration stays NaN (not drawn)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(values, axis=1), np.nanstd(values, axis=1)
            ax.plot(it, mean, style, color=colour[g.epsilon], label=label)
            ax.fill_between(it, mean - std, mean + std, color=colour[g.epsilon], alpha=0.2, lw=0)
        drawn += 1
    axes[0].set_ylabel("σ(μ_z)")
    axes[0].set_ylim(-0.02, 1.02)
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


def plot_height_vs_return(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Every skill's mean base height (cm, x) vs its return % of the expert (y): colour per ε,
    marker per seed; one panel per setting."""
    plt = pyplot()
    settings = _settings(groups)
    fig, axes = plt.subplots(1, len(settings), figsize=(5.5 * len(settings), 4), squeeze=False)
    eps_values = sorted({g.epsilon for g in groups})
    seeds = sorted({s for g in groups for s in g.seeds})
    cmap = plt.get_cmap("viridis")
    colour = {e: cmap(i / max(1, len(eps_values) - 1)) for i, e in enumerate(eps_values)}
    markers = "osD^vP*Xh<>p"
    marker = {s: markers[i % len(markers)] for i, s in enumerate(seeds)}
    for ax, setting in zip(axes[0], settings, strict=True):
        for g in (g for g in groups if g.setting == setting):
            for r in g.runs:
                ax.scatter(
                    100 * np.asarray(r.skill_heights),
                    r.skill_returns,
                    color=colour[g.epsilon],
                    marker=marker[r.seed],
                    s=36,
                    edgecolors="k",
                    linewidths=0.4,
                )
        ax.set_xlabel("skill mean base height (cm)")
        ax.set_ylabel("skill return (% of expert)")
        ax.grid(alpha=0.3)
        if len(settings) > 1:
            ax.set_title(_setting_label(setting))
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=colour[e], marker="o", ls="", label=f"ε = {e:g}") for e in eps_values
    ] + [Line2D([], [], color="grey", marker=marker[s], ls="", label=f"seed {s}") for s in seeds]
    axes[0][0].legend(handles=handles, fontsize=8)
    fig.suptitle("Skills: base height vs return")
    return save_figure(fig, Path(path))


# ------------------------------------------------------------------------------- the whole report
FIGURES = {
    "fig2b_eta_l1": ("fig2b_eta_l1.png", plot_eta_l1),
    "fig3_online": ("fig3_online.png", plot_online),
    "fig4_training": ("fig4_training.png", plot_training_curves),
    "skills_height_vs_return": ("skills_height_vs_return.png", plot_height_vs_return),
}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _summary(groups: Sequence[SweepGroup], dirs: Sequence[Path], figures: Mapping) -> dict:
    def run_entry(r: RunRecord) -> dict:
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
        entry["runs"] = [run_entry(r) for r in g.runs]
        out_groups.append(entry)
    return {
        "dirs": [str(d) for d in dirs],
        "num_runs": sum(len(g.runs) for g in groups),
        "std": "sample standard deviation over seeds (ddof=1), 0 for one seed",
        "figures": {k: str(v) for k, v in figures.items()},
        "groups": out_groups,
    }


def write_sweep_report(
    dirs: Sequence[str | os.PathLike], out: str | os.PathLike | None = None
) -> dict[str, Any]:
    """Discover the runs under ``dirs``, write the four figures, ``table.md`` and
    ``summary.json`` into ``out`` (default ``<dirs[0]>/plots``).

    Returns the summary (also holding the table text under ``"table"``).
    """
    dirs = [Path(d) for d in dirs]
    runs = discover_runs(dirs)
    groups = group_runs(runs)
    out = Path(out) if out is not None else dirs[0] / "plots"
    figures = {name: fn(groups, out / file) for name, (file, fn) in FIGURES.items()}
    table = markdown_table(groups)
    atomic_write_text(table, out / "table.md")
    summary = _summary(groups, dirs, figures)
    atomic_write_json(summary, out / "summary.json")
    summary["table"] = table
    summary["out"] = str(out)
    return summary


def log_to_wandb(summary: Mapping[str, Any], *, project: str = "doi-torchrl") -> str:
    """Log the report's figures and table to a W&B run; offline unless ``WANDB_MODE`` says
    otherwise or ``WANDB_API_KEY`` is set (then online). Returns the run's local directory."""
    import wandb

    mode = os.environ.get("WANDB_MODE") or (
        "online" if os.environ.get("WANDB_API_KEY") else "offline"
    )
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
