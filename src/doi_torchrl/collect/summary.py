"""Look at a collected dataset: a per-source table and a summary plot.

:func:`source_table` computes, per source of the card, the share and count of transitions,
episodes, mean forward velocity ``v_x`` (base frame), mean base height and the fall rate
(episodes that end ``terminated`` / episodes). :func:`format_table` prints it;
:func:`plot_summary` saves base-height and ``v_x`` histograms by source (matplotlib, Agg).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.plotting import pyplot, save_figure

__all__ = ["format_table", "plot_summary", "source_table"]


def _column(data: TensorDictBase, key: str, index: int) -> torch.Tensor:
    return data.get(key)[:, index].to(torch.float64)


def source_table(
    data: TensorDictBase, source_names: Sequence[str], warmup: Sequence[int] | None = None
) -> list[dict[str, Any]]:
    """One row per source: name, fraction, transitions, episodes, mean_vx, mean_height,
    fall_rate (and warmup_fraction when ``warmup`` counts are given).

    ``data`` needs ``source`` (or is one source), ``base_linvel``, ``base_height``,
    ``is_init`` and ``("next", "terminated")``.
    """
    n = data.shape[0]
    k = len(source_names)
    if "source" in data.keys():
        src = data.get("source").reshape(-1)
    else:
        src = torch.zeros(n, dtype=torch.int64)
    count = torch.bincount(src, minlength=k).to(torch.float64)
    vx = torch.zeros(k, dtype=torch.float64).index_add_(0, src, _column(data, "base_linvel", 0))
    h = torch.zeros(k, dtype=torch.float64).index_add_(0, src, _column(data, "base_height", 0))
    init = data.get("is_init").reshape(-1)
    term = data.get(("next", "terminated")).reshape(-1)
    episodes = torch.bincount(src[init], minlength=k)
    falls = torch.bincount(src[term], minlength=k)
    rows = []
    for i, name in enumerate(source_names):
        c = float(count[i])
        row = {
            "name": name,
            "fraction": c / n if n else 0.0,
            "transitions": int(c),
            "episodes": int(episodes[i]),
            "mean_vx": float(vx[i] / c) if c else float("nan"),
            "mean_height": float(h[i] / c) if c else float("nan"),
            "fall_rate": float(falls[i]) / int(episodes[i]) if episodes[i] else float("nan"),
        }
        if warmup is not None:
            row["warmup_fraction"] = float(warmup[i]) / c if c else 0.0
        rows.append(row)
    return rows


def format_table(rows: Sequence[dict[str, Any]], title: str = "") -> str:
    """A fixed-width text table of :func:`source_table`'s rows."""
    has_warm = any("warmup_fraction" in r for r in rows)
    head = f"{'source':<14}{'fraction':>9}{'transitions':>12}{'episodes':>9}"
    head += f"{'mean v_x':>9}{'mean h':>8}{'fall rate':>10}"
    head += f"{'warm-up':>8}" if has_warm else ""
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    for r in rows:
        line = (
            f"{r['name']:<14}{r['fraction']:>9.4f}{r['transitions']:>12d}{r['episodes']:>9d}"
            f"{r['mean_vx']:>9.3f}{r['mean_height']:>8.3f}{r['fall_rate']:>10.3f}"
        )
        if has_warm:
            line += f"{r.get('warmup_fraction', 0.0):>8.3f}"
        lines.append(line)
    return "\n".join(lines)


def plot_summary(
    data: TensorDictBase,
    source_names: Sequence[str],
    path: str | os.PathLike,
    title: str = "",
) -> None:
    """Save histograms of base height and ``v_x`` by source to ``path`` (PNG, atomically)."""
    plt = pyplot()

    n = data.shape[0]
    src = data.get("source").reshape(-1) if "source" in data.keys() else torch.zeros(n).long()
    height = data.get("base_height")[:, 0].float()
    vx = data.get("base_linvel")[:, 0].float()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    bins_h = torch.linspace(0.0, max(0.4, float(height.max())), 61).numpy()
    lo, hi = float(vx.quantile(0.001)), float(vx.quantile(0.999))
    bins_v = torch.linspace(min(lo, -0.5), max(hi, 1.5), 61).numpy()
    cmap = plt.get_cmap("tab10" if len(source_names) <= 10 else "tab20")
    for i, name in enumerate(source_names):
        mask = src == i
        if not bool(mask.any()):
            continue
        style = {"histtype": "step", "density": True, "color": cmap(i % cmap.N), "label": name}
        if name == "expert":
            style.update(color="black", linewidth=2)
        axes[0].hist(height[mask].numpy(), bins=bins_h, **style)
        axes[1].hist(vx[mask].numpy(), bins=bins_v, **style)
    axes[0].set_xlabel("base height (m)")
    axes[1].set_xlabel("forward velocity v_x (m/s, base frame)")
    for ax in axes:
        ax.set_ylabel("density")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle(title or f"{n} transitions")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
