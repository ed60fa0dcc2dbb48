"""The sweep's figures (paper §6; docs/algorithm.md, "Evaluation protocol").

- Fig. 2b, offline diversity: the η ℓ1 distance ``mean_{i<j} E_{D_O}|η_zi − η_zj|`` vs ε;
- Fig. 3, online diversity and task: successor-feature ℓ2 distance, return % of the expert and
  the std over skills of the mean base height std_z(h) (cm) vs ε;
- Fig. 4, training: σ(μ_z) (the bounded multiplier of eq. 14) and φ_z − ε (φ_z the KL
  estimate of Lemma 3.4) over DOI iterations, mean over skills and seeds ± their std;
- skills: every skill's mean base height vs its return %, colour per ε, marker per seed.

Error bars are mean ± sample std over seeds. Every figure is saved atomically.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from doi_torchrl.analysis.aggregate import SweepGroup, aligned_history, setting_label, settings
from doi_torchrl.analysis.runs import METRIC_COLUMNS
from doi_torchrl.plotting import pyplot, save_figure

__all__ = [
    "FIGURES",
    "plot_eta_l1",
    "plot_height_vs_return",
    "plot_online",
    "plot_training_curves",
]


def _errorbar_vs_epsilon(ax, groups: Sequence[SweepGroup], key: str, factor: float) -> None:
    all_settings = settings(groups)
    for setting in all_settings:
        sel = [g for g in groups if g.setting == setting]
        eps = [g.epsilon for g in sel]
        stats = np.array([g.stat(key) for g in sel]) * factor
        label = setting_label(setting) if len(all_settings) > 1 else None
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
    if len(all_settings) > 1:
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
        if all(not np.isfinite(g.stat(key)[0]) for g in groups):
            ax.text(0.5, 0.5, "not reported by these runs", ha="center", transform=ax.transAxes)
    fig.suptitle("Online diversity and task performance (Fig. 3), mean ± std over seeds")
    return save_figure(fig, Path(path))


def plot_training_curves(groups: Sequence[SweepGroup], path: str | os.PathLike) -> Path:
    """Fig. 4: σ(μ_z) and φ_z − ε over DOI iterations, one colour per ε; the line is the mean
    over skills and seeds, the band ± their std. Runs without ``history.json`` are left out."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    all_settings = settings(groups)
    eps_values = sorted({g.epsilon for g in groups})
    cmap = plt.get_cmap("viridis")
    colour = {e: cmap(i / max(1, len(eps_values) - 1)) for i, e in enumerate(eps_values)}
    styles = ["-", "--", ":", "-."]
    drawn = 0
    for g in groups:
        runs = [r for r in g.runs if r.history is not None and len(r.history["iteration"])]
        if not runs:
            continue
        style = styles[all_settings.index(g.setting) % len(styles)]
        label = f"ε = {g.epsilon:g} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
        if len(all_settings) > 1:
            label += f", {setting_label(g.setting)}"
        for ax, key, offset in ((axes[0], "multiplier", 0.0), (axes[1], "kl_estimate", g.epsilon)):
            it, values = aligned_history(runs, key, offset)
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
    all_settings = settings(groups)
    fig, axes = plt.subplots(
        1, len(all_settings), figsize=(5.5 * len(all_settings), 4), squeeze=False
    )
    eps_values = sorted({g.epsilon for g in groups})
    seeds = sorted({s for g in groups for s in g.seeds})
    cmap = plt.get_cmap("viridis")
    colour = {e: cmap(i / max(1, len(eps_values) - 1)) for i, e in enumerate(eps_values)}
    markers = "osD^vP*Xh<>p"
    marker = {s: markers[i % len(markers)] for i, s in enumerate(seeds)}
    for ax, setting in zip(axes[0], all_settings, strict=True):
        for g in (g for g in groups if g.setting == setting):
            for r in (r for r in g.runs if r.skill_heights):  # runs that report heights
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
        if len(all_settings) > 1:
            ax.set_title(setting_label(setting))
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=colour[e], marker="o", ls="", label=f"ε = {e:g}") for e in eps_values
    ] + [Line2D([], [], color="grey", marker=marker[s], ls="", label=f"seed {s}") for s in seeds]
    axes[0][0].legend(handles=handles, fontsize=8)
    fig.suptitle("Skills: base height vs return")
    return save_figure(fig, Path(path))


#: The report's figures: name -> (file name, plotting function).
FIGURES = {
    "fig2b_eta_l1": ("fig2b_eta_l1.png", plot_eta_l1),
    "fig3_online": ("fig3_online.png", plot_online),
    "fig4_training": ("fig4_training.png", plot_training_curves),
    "skills_height_vs_return": ("skills_height_vs_return.png", plot_height_vs_return),
}
