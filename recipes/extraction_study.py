"""What dropout in policy extraction buys, on finished DOI runs (same η_z, same seeds).

    python recipes/extraction_study.py outputs/sweeps/quick/*-eps1.0-z3-s* [--dropout 0 0.3] \
        [--out table.md]

For every run directory (a finished ``recipes/doi_solo12.py`` run), the DOI checkpoint gives
η_z(s, a) over D_O; for each ``extraction.dropout`` p given (default 0, 0.1, 0.3 and 0.5) the
study fits fresh skill policies to those fixed weights (Lemma 3.2) with the recipe's own stages
(``recipes/doi.py``: ``fit_expert_ratios``, ``fit_policy``; this version's extraction settings
otherwise) and evaluates them in Solo12Env like the recipe.

Reported per p: mean return % of the expert, span and std of the skills' mean base heights,
falls, and how well each skill's height follows its η-weighted data height (correlation, mean
absolute error, and each policy's rank among its weights' data heights): the extraction is where
skills that differ in η_z can end up alike, and skills with the same η_z apart
(docs/algorithm.md, "Pitfalls"). The variants measured before the extraction was decided (means
of several fits, iterate averaging, larger batches, observation noise) are in docs/RESULTS.md
with the commit that reruns them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from doi import GRADIENT_PENALTY, fit_expert_ratios, fit_policy  # this folder's recipe

from doi_torchrl.config import DOIRecipeConfig, ExtractionConfig, TaskConfig, validate_config
from doi_torchrl.data.layout import EXPERT_LOG_WEIGHT
from doi_torchrl.io import atomic_write_json, atomic_write_text, load_torch, read_json
from doi_torchrl.metrics.behavior import weighted_rank
from doi_torchrl.pipeline import ExpertRatioCache, build_doi_loss, dataset_skill_log_weights
from doi_torchrl.pipeline.runs import resolve_device
from doi_torchrl.tasks.base import Evaluation
from doi_torchrl.tasks.solo12 import Solo12Task

#: the dropout rates the study fits by default (0: plain weighted BC; 0.3: the recipe's default)
DEFAULT_DROPOUT = (0.0, 0.1, 0.3, 0.5)


def study_run(run_dir: Path, rates: list[float], device) -> list[dict]:
    signature = read_json(run_dir / "config.json", "run config")
    # a run recorded before the option existed was trained without absorbing states
    signature.setdefault("absorbing_states", False)
    # extraction settings of an earlier version are not this version's: take this one's
    signature["extraction"] = {
        k: v
        for k, v in signature.get("extraction", {}).items()
        if k in {f.name for f in dataclasses.fields(ExtractionConfig)}
    }
    # the alternation's actor phase of earlier versions was never used (always 0 steps)
    signature.get("preset", {}).get("steps_per_phase", {}).pop("actor", None)
    cfg: DOIRecipeConfig = validate_config({**signature, "progress": False}, DOIRecipeConfig)
    evaluation = Evaluation.of(cfg.preset, gamma=cfg.gamma, seed=cfg.seed, epsilon=cfg.epsilon)
    task = Solo12Task(
        TaskConfig(),
        cfg,
        cfg.preset,
        evaluation,
        skill_features=cfg.skill_features,
        device=device,
        progress=cfg.progress,
    )
    data = task.data(absorbing_states=cfg.absorbing_states)
    cache = ExpertRatioCache(
        data,
        cfg.preset,
        gamma=cfg.gamma,
        seed=cfg.data_seed,
        gradient_penalty=GRADIENT_PENALTY,
        device=device,
        cache_dir=task.cache_dir,
    )
    ratios = cache.load() or cache.save(
        fit_expert_ratios(
            data, cfg.preset, gamma=cfg.gamma, seed=cfg.data_seed, device=device, progress=False
        )
    )
    data.offline_td.set(EXPERT_LOG_WEIGHT, ratios.log_weights)
    loss = build_doi_loss(data, cfg, cfg.preset, gamma=cfg.gamma, seed=cfg.seed)
    state = load_torch(
        run_dir / "checkpoints" / "checkpoint.pt",
        "DOI checkpoint",
        map_location="cpu",
        weights_only=False,
    )
    loss.load_state_dict(state["modules"]["loss"])
    log_eta = dataset_skill_log_weights(loss, data.offline_td, device=device)
    n = data.transitions_td.shape[0]  # D_O's transitions (then any absorbing-state rows)
    eta = log_eta[:n].exp()
    height = data.transitions_td["base_height"].reshape(-1, 1)
    data_heights = (eta * height).sum(0) / eta.sum(0)
    rows = []
    for rate in rates:
        extraction = dataclasses.replace(cfg.extraction, dropout=float(rate))
        actor = fit_policy(
            data, log_eta, cfg.preset, extraction, seed=int(cfg.seed), device=device, progress=False
        )
        result = task.evaluate(data, actor, cfg.num_skills, device).metrics
        heights = torch.tensor([s["base_height"] for s in result["per_skill"]])
        corr = torch.corrcoef(torch.stack([heights, data_heights.float()]))[0, 1]
        rows.append(
            {
                "run": run_dir.name,
                "seed": int(cfg.seed),
                "epsilon": float(cfg.epsilon),
                "dropout": float(rate),
                "return_pct_expert": result["return_pct_expert"],
                "height_span_cm": 100 * float(heights.max() - heights.min()),
                "base_height_std_cm": 100 * result["base_height_std"],
                "falls": sum(s["falls"] for s in result["per_skill"]),
                "height_corr_with_weights": float(corr),
                "height_abs_error_cm": 100 * float((heights - data_heights).abs().mean()),
                "skill_heights": heights.tolist(),
                "weighted_data_heights": data_heights.tolist(),
                "policy_height_ranks": weighted_rank(eta, height, heights.tolist()),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    cols = [
        "return_pct_expert",
        "height_span_cm",
        "base_height_std_cm",
        "falls",
        "height_corr_with_weights",
        "height_abs_error_cm",
    ]
    lines = ["| dropout | runs | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name in dict.fromkeys(r["dropout"] for r in rows):
        sel = [r for r in rows if r["dropout"] == name]
        cells = []
        for c in cols:
            v = torch.tensor([float(r[c]) for r in sel])
            cells.append(
                f"{v.mean():.2f} ± {v.std(unbiased=False):.2f}"
                if len(sel) > 1
                else f"{v.mean():.2f}"
            )
        lines.append(f"| {name} | {len(sel)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished doi_solo12 run directories")
    parser.add_argument(
        "--dropout",
        nargs="+",
        type=float,
        default=list(DEFAULT_DROPOUT),
        help="extraction.dropout rates to fit",
    )
    parser.add_argument("--out", type=Path, default=None, help="markdown table (and .json)")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    for run in args.runs:
        if not (run / "checkpoints" / "checkpoint.pt").is_file():
            sys.exit(f"extraction_study: {run} holds no DOI checkpoint (checkpoints/checkpoint.pt)")
    rows = []
    for run in args.runs:
        rows += study_run(run, args.dropout, device)
    text = table(rows)
    print(text)
    if args.out is not None:
        atomic_write_text(text + "\n", args.out)
        atomic_write_json(rows, args.out.with_suffix(".json"))
    return text


if __name__ == "__main__":
    main()
