"""Synthetic finished runs (``metrics.json``, ``config.json``, ``history.json``) for the sweep
tools' tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

Z = 3  # skills of the synthetic runs


def run_metrics(eps: float, seed: int) -> dict:
    """Deterministic, plausible numbers of one run (diversity grows with ε)."""
    rng = np.random.default_rng(int(100 * eps) + seed)
    heights = 0.24 + 0.02 * eps * rng.uniform(-1, 1, Z)
    returns = 90.0 - 10 * eps + rng.uniform(-5, 5, Z)
    per_skill = [
        {
            "skill": z,
            "return_pct_expert": float(returns[z]),
            "forward_velocity": 0.5,
            "world_velocity": 0.45,
            "base_height": float(heights[z]),
            "falls": 0,
            "episode_length": 200.0,
        }
        for z in range(Z)
    ]
    return {
        "epsilon": eps,
        "num_skills": Z,
        "diversity_scale": 10.0,
        "seed": seed,
        "preset": "tiny",
        "eta_l1_distance": float(0.3 * eps + rng.uniform(0, 0.1)),
        "sf_l2_distance": float(0.5 * eps + rng.uniform(0, 0.2)),
        "return_pct_expert": float(returns.mean()),
        "base_height_std": float(heights.std()),
        "kl_estimate": [float(eps + 0.1 * rng.normal()) for _ in range(Z)],
        "kl_estimate_batch": [float(eps) for _ in range(Z)],
        "multiplier": [float(rng.uniform(0.2, 0.8)) for _ in range(Z)],
        "expert_return": 150.0,
        "per_skill": per_skill,
        "eta_mass_by_source": {"expert": [0.6] * Z, "random": [0.4] * Z},
        "expert_eta_mass_by_source": {"expert": [0.7], "random": [0.3]},
        "timings_s": {"doi": 1.0},
        "total_time_s": 2.0,
    }


def run_history(eps: float, seed: int, iterations: int = 6) -> dict:
    it = list(range(1, iterations + 1))
    lam = [[1.0 / (1 + t + z + seed) for z in range(Z)] for t in it]
    phi = [[eps + 1.0 / (t + z + 1) for z in range(Z)] for t in it]
    return {
        "iteration": it,
        "multiplier": lam,
        "kl_estimate": phi,
        "eta_l1": [0.1 * t for t in it],
        "loss_value": [1.0 / t for t in it],
    }


def write_run(folder: Path, eps: float, seed: int, history: bool = True) -> dict:
    folder.mkdir(parents=True)
    m = run_metrics(eps, seed)
    (folder / "metrics.json").write_text(json.dumps(m))
    (folder / "config.json").write_text(
        json.dumps({"epsilon": eps, "seed": seed, "preset": {"name": "tiny"}})
    )
    if history:
        (folder / "history.json").write_text(json.dumps(run_history(eps, seed)))
    return m
