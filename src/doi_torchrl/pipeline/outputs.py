"""What a pipeline run leaves in its ``out_dir`` (plots, exported policies), written atomically."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doi_torchrl.io import atomic_save_program, atomic_write_json
from doi_torchrl.models import DeployablePolicy
from doi_torchrl.plotting import pyplot, save_figure

__all__ = ["export_policies", "plot_source_mass", "plot_training", "print_run_summary"]


def plot_source_mass(
    mass: Mapping[str, Sequence[float]],
    path: str | os.PathLike,
    *,
    expert_mass: Mapping[str, Sequence[float]] | None = None,
    title: str = "",
) -> Path:
    """Bar chart: share of each skill's η_z (and the expert's η_Ẽ) over D_O per group
    (``{source or behaviour: [Z]}``)."""
    plt = pyplot()
    names = list(mass)
    values = np.array([mass[n] for n in names])  # [sources, Z]
    columns = [f"skill {z}" for z in range(values.shape[1])]
    if expert_mass is not None:
        values = np.concatenate([np.array([expert_mass[n] for n in names]), values], axis=1)
        columns = ["expert η_Ẽ", *columns]
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(names) * len(columns) / 2), 3.5))
    width = 0.8 / len(columns)
    x = np.arange(len(names))
    for j, col in enumerate(columns):
        ax.bar(x + j * width, values[:, j], width, label=col)
    ax.set_xticks(x + 0.4 - width / 2, names, rotation=30, ha="right")
    ax.set_ylabel("share of the weight")
    ax.set_title(title or "η over D_O by data source")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_training(
    history: Mapping[str, list], epsilon: float, path: str | os.PathLike, title: str = ""
) -> Path:
    """σ(μ_z) and φ_z − ε over DOI iterations (paper Fig. 4)."""
    plt = pyplot()
    it = np.asarray(history.get("iteration", []))
    lam = np.asarray(history.get("multiplier", []))
    phi = np.asarray(history.get("kl_estimate", []))
    fig, axes = plt.subplots(1, 3 if "eta_l1" in history else 2, figsize=(12, 3.2))
    if len(it):
        for z in range(lam.shape[1]):
            axes[0].plot(it, lam[:, z], label=f"skill {z}")
            axes[1].plot(it, phi[:, z] - epsilon, label=f"skill {z}")
    axes[0].set_ylabel("σ(μ_z)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_ylabel("φ_z − ε")
    if len(axes) == 3:
        axes[2].plot(it, history["eta_l1"])
        axes[2].set_ylabel("η ℓ1 distance (batch)")
    for ax in axes:
        ax.set_xlabel("DOI iteration")
    axes[0].legend(fontsize=8)
    fig.suptitle(title or f"DOI training, ε = {epsilon}")
    return save_figure(fig, path)


def export_policies(
    actor, num_skills: int, obs_dim: int, out_dir: str | os.PathLike, info: Mapping[str, Any]
) -> list[Path]:
    """Each skill's deterministic policy ``observation -> action`` (standardisation inside) as a
    ``torch.export`` program ``skill_<z>.pt2`` (load: :func:`doi_torchrl.models.load_policy`),
    plus ``policies.json``. The program casts to float32 and raises ``RuntimeError`` on NaN/inf."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    example = torch.zeros(2, obs_dim)  # float32
    batch = {0: torch.export.Dim.DYNAMIC}  # any batch size
    for z in range(num_skills):
        module = DeployablePolicy(actor, z, num_skills).to("cpu")  # holds copies
        program = torch.export.export(module, (example,), dynamic_shapes=(batch,))
        path = out_dir / f"skill_{z}.pt2"
        atomic_save_program(program, path)
        paths.append(path)
    input_spec = {
        "shape": ["B", obs_dim],
        "dtype": "float32 (any other real dtype, e.g. float64, is cast to float32 inside)",
        "non_finite": "refused: a NaN or inf entry raises RuntimeError",
    }
    atomic_write_json(
        {"num_skills": num_skills, "obs_dim": obs_dim, "input": input_spec, **info},
        out_dir / "policies.json",
    )
    return paths


def print_run_summary(header: str, out_dir: str | os.PathLike, lines: Sequence[str], metrics):
    """Print ``header`` and the run folder, ``lines`` indented, then the run's and stages' times."""
    print(f"\n{header}  ->  {out_dir}")
    for line in lines:
        print(f"  {line}")
    timings = f"  {metrics['timings_s']}" if metrics.get("timings_s") else ""
    print(f"  time {metrics['total_time_s']:.0f} s{timings}")
