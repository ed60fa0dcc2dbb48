"""What each policy-extraction choice buys, on finished DOI runs (same η_z, same seeds).

    python recipes/extraction_study.py outputs/sweeps/quick/*-eps1.0-z3-s* [--out table.md]

For every run directory (a finished ``recipes/doi_solo12.py`` run), the DOI checkpoint gives
η_z(s, a) over D_O; each variant below then fits fresh skill policies to those fixed weights
(Lemma 3.2) and evaluates them in Solo12Env exactly like the recipe:

* ``single_fit``: one BC run at a constant learning rate, rows drawn ∝ η_z (weight-proportional
  sampling), one network per skill (batched), the gait-phase clock in the input;
* ``weighted_loss``: uniform rows, loss −η_z log π (the textbook estimator);
* ``no_phase_clock``: ``single_fit`` without the clock features;
* ``tempered_0.5``: rows ∝ η_z^0.5 (lower variance, biased towards D_O);
* ``mixture_3``: ``single_fit`` with a 3-component Tanh-Gaussian mixture head (deterministic
  action: the most probable component's mean);
* ``bc_steps_x2``: ``single_fit`` with twice the preset's BC steps;
* ``shared_network``: ``single_fit`` with one network reading the one-hot skill;
* ``shared_best_of_3``: ``shared_network`` with three BC seeds on 90% of D_O, the one with the
  highest held-out η-weighted log-likelihood kept;
* ``crn_best_of_3``: ``best_of_3`` with common random numbers across skills
  (``extraction.common_random_numbers``): the skills' networks start from one initialisation and
  their rows come from shared uniforms (inverse CDF of each skill's η_z), so skills with
  identical weights get identical policies;
* ``best_of_3`` (``extraction.select=3 combine=best lr_schedule=constant``): three BC seeds on
  90% of D_O, and for each skill the candidate with the highest held-out
  ``E[η_z log π(a|s, z)]`` kept (offline data only; the skills' networks are independent, so the
  choice is per skill);
* ``average_of_3``: the same three fits, kept together (``extraction.combine=average``): every
  skill acts by the mean of its three candidates' deterministic actions (a deep ensemble);
* ``cosine_best_of_3`` / ``cosine_average_of_3``: ``best_of_3`` / ``average_of_3`` with the BC
  learning rate annealed to 0 (``extraction.lr_schedule=cosine``);
* ``cosine_average_of_5`` / ``cosine_average_of_8`` / ``cosine_average_of_16``:
  ``cosine_average_of_3`` with five / eight / sixteen fits (``extraction.select=5`` / ``8`` /
  ``16``); ``cosine_average_of_16`` is the recipe's default;
* iterate averaging of one fit (``extraction.averaging``): ``ema`` (an exponential moving average
  of the parameters, decay 0.999, evaluated on the averaged copy; constant rate), ``ema_cosine``,
  ``swa_cosine_tail`` (the plain mean of the iterates over the second half of a cosine rate),
  ``crn_ema`` (with common random numbers);
* a larger batch: ``cosine_batch_x4`` / ``ema_batch_x4`` / ``crn_ema_batch_x4`` (2048 rows a
  step, the same number of steps);
* cheaper ensembles: ``cosine_average_of_4`` / ``ema_average_of_4`` (four fits),
  ``average_of_16_steps_1500`` / ``average_of_16_steps_750`` / ``average_of_8_steps_3000``
  (fewer steps), ``average_of_16_batch_128`` (129 rows a step);
* observation noise: ``noise_0.1`` / ``noise_0.3`` / ``noise_0.5`` / ``noise_0.75`` /
  ``noise_1.0`` (one cosine-rate fit whose BC observations get Gaussian noise of that many times
  each feature's std over D_O),
  ``ema_noise_0.1`` / ``ema_noise_0.3`` (with the EMA), ``crn_noise_0.3`` / ``crn_noise_0.5``
  (with common random numbers: one initialisation for every skill, and every skill's rows and
  noise from one draw per slot), ``noise_0.3_average_of_4`` / ``noise_0.5_average_of_4`` (the
  mean of four noisy fits);
* dropout: ``dropout_0.1`` / ``dropout_0.3`` / ``dropout_0.5`` (one cosine-rate fit with dropout
  of that rate on its hidden units while fitting, none when acting).

Reported per variant: mean return % of the expert, span and std of the skills' mean base heights,
falls, and how well each skill's height follows its η-weighted data height (correlation, mean
absolute error, and each policy's rank among its weights' data heights): the extraction is where
skills that differ in η_z can end up alike (docs/algorithm.md, "Pitfalls").
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
from pathlib import Path

import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.config import DOISolo12Config, ExtractionConfig, validate_config
from doi_torchrl.io import atomic_write_json, atomic_write_text, load_torch, read_json
from doi_torchrl.metrics.behavior import weighted_rank
from doi_torchrl.pipeline import dataset_skill_log_weights, doi_loss_from_config
from doi_torchrl.pipeline.config import (
    best_candidate,
    evaluate_from_config,
    expert_stage,
    train_policy,
)
from doi_torchrl.pipeline.runs import resolve_device

VARIANTS = {
    "single_fit": {},
    "weighted_loss": {"mode": "weighted"},
    "no_phase_clock": {"phase_clock": False},
    "tempered_0.5": {"temperature": 0.5},
    "mixture_3": {"components": 3},
    "bc_steps_x2": {"preset.bc_steps": 12000},
    "shared_network": {"per_skill_networks": False},
    "shared_best_of_3": {"per_skill_networks": False, "select": 3},
    "crn_best_of_3": {"select": 3, "common_random_numbers": True},
    "best_of_3": {"select": 3},
    "average_of_3": {"select": 3, "combine": "average"},
    "cosine_best_of_3": {"select": 3, "lr_schedule": "cosine"},
    "cosine_average_of_3": {"select": 3, "combine": "average", "lr_schedule": "cosine"},
    "cosine_average_of_5": {"select": 5, "combine": "average", "lr_schedule": "cosine"},
    "cosine_average_of_8": {"select": 8, "combine": "average", "lr_schedule": "cosine"},
    "ema": {"averaging": "ema"},
    "ema_cosine": {"averaging": "ema", "lr_schedule": "cosine"},
    "swa_cosine_tail": {"averaging": "swa", "lr_schedule": "cosine"},
    "cosine_single": {"lr_schedule": "cosine"},
    "cosine_batch_x4": {"lr_schedule": "cosine", "preset.batch_size": 2048},
    "ema_batch_x4": {"averaging": "ema", "preset.batch_size": 2048},
    "crn_ema": {"averaging": "ema", "common_random_numbers": True},
    "crn_ema_batch_x4": {
        "averaging": "ema",
        "common_random_numbers": True,
        "preset.batch_size": 2048,
    },
    "cosine_average_of_4": {"select": 4, "combine": "average", "lr_schedule": "cosine"},
    "ema_average_of_4": {"select": 4, "combine": "average", "averaging": "ema"},
    "average_of_16_steps_1500": {
        "select": 16,
        "combine": "average",
        "lr_schedule": "cosine",
        "preset.bc_steps": 1500,
    },
    "average_of_8_steps_3000": {
        "select": 8,
        "combine": "average",
        "lr_schedule": "cosine",
        "preset.bc_steps": 3000,
    },
    "average_of_16_batch_128": {
        "select": 16,
        "combine": "average",
        "lr_schedule": "cosine",
        "preset.batch_size": 129,
    },
    "average_of_16_steps_750": {
        "select": 16,
        "combine": "average",
        "lr_schedule": "cosine",
        "preset.bc_steps": 750,
    },
    "noise_0.1": {"lr_schedule": "cosine", "obs_noise": 0.1},
    "noise_0.3": {"lr_schedule": "cosine", "obs_noise": 0.3},
    "noise_0.5": {"lr_schedule": "cosine", "obs_noise": 0.5},
    "noise_0.75": {"lr_schedule": "cosine", "obs_noise": 0.75},
    "noise_1.0": {"lr_schedule": "cosine", "obs_noise": 1.0},
    "crn_noise_0.3": {"lr_schedule": "cosine", "common_random_numbers": True, "obs_noise": 0.3},
    "crn_noise_0.5": {"lr_schedule": "cosine", "common_random_numbers": True, "obs_noise": 0.5},
    "noise_0.3_average_of_4": {
        "select": 4,
        "combine": "average",
        "lr_schedule": "cosine",
        "obs_noise": 0.3,
    },
    "noise_0.5_average_of_4": {
        "select": 4,
        "combine": "average",
        "lr_schedule": "cosine",
        "obs_noise": 0.5,
    },
    "dropout_0.1": {"lr_schedule": "cosine", "dropout": 0.1},
    "dropout_0.3": {"lr_schedule": "cosine", "dropout": 0.3},
    "dropout_0.5": {"lr_schedule": "cosine", "dropout": 0.5},
    "ema_noise_0.1": {"averaging": "ema", "obs_noise": 0.1},
    "ema_noise_0.3": {"averaging": "ema", "obs_noise": 0.3},
    # the recipe default
    "cosine_average_of_16": {"select": 16, "combine": "average", "lr_schedule": "cosine"},
}


#: every variant changes this single fit (one BC run on all of D_O, constant learning rate)
SINGLE_FIT = ExtractionConfig(select=1, combine="best", lr_schedule="constant")


def fit(cfg, data, log_eta, device, seed: int, variant: dict, fits: dict | None = None):
    """``variant``: ExtractionConfig fields, and ``preset.<field>`` entries for the preset.

    ``fits`` caches the candidates of every ``select > 1`` fit, so that the variants that only
    combine the same candidates differently (``best_of_3``, ``average_of_3``) share one fit."""
    variant = dict(variant)
    dropout = variant.pop("dropout", 0.0)
    if dropout:
        from doi_torchrl.models import SkillEnsembleMLP

        SkillEnsembleMLP.train_dropout = dropout
        try:
            return fit(cfg, data, log_eta, device, seed, variant, fits)
        finally:
            SkillEnsembleMLP.train_dropout = 0.0
    noise = variant.pop("obs_noise", 0.0)
    if noise:
        from doi_torchrl.trainers import extraction as _ex

        std = data.transitions_td["observation"].float().std(0)
        plain = _ex.SkillWeightedSampler.sample

        def noisy(self, plain=plain, std=std):
            batch = plain(self)
            obs = batch["observation"]
            if getattr(self, "common_random_numbers", False):  # one draw per slot, all skills
                block = torch.randn(
                    self.fits, 1, self.per_skill, obs.shape[-1], generator=self.generator
                ).expand(self.fits, self.num_skills, self.per_skill, obs.shape[-1])
                eps = block.reshape(obs.shape).to(obs.device)
            else:
                eps = torch.randn(obs.shape, generator=self.generator).to(obs.device)
            batch.set("observation", obs + noise * std.to(obs.device) * eps)
            return batch

        _ex.SkillWeightedSampler.sample = noisy
        try:
            return fit(cfg, data, log_eta, device, seed, variant, fits)
        finally:
            _ex.SkillWeightedSampler.sample = plain
    preset = {k.removeprefix("preset."): v for k, v in variant.items() if k.startswith("preset.")}
    fields = {k: v for k, v in variant.items() if not k.startswith("preset.")}
    extraction = dataclasses.replace(SINGLE_FIT, **fields)
    if preset:
        cfg = dataclasses.replace(cfg, preset=dataclasses.replace(cfg.preset, **preset))
    if extraction.select > 1:  # fit the candidates once, as an ensemble, then combine them
        ensemble = dataclasses.replace(extraction, combine="average")
        key = repr((ensemble, cfg.preset))
        fits = {} if fits is None else fits
        if key not in fits:
            fits[key] = train_policy(cfg, data, log_eta, device, ensemble, seed=seed)
        cached = fits[key]
        scores = cached.selection_scores
        if extraction.combine == "average":
            actor = cached
        else:  # best_candidate writes into its first candidate: work on copies
            actor = best_candidate(copy.deepcopy(list(cached.members)), scores)
    else:
        actor = train_policy(cfg, data, log_eta, device, extraction, seed=seed)
        scores = None
    return actor, ({"held_out_log_likelihood": scores} if scores else {})


def study_run(run_dir: Path, variants: dict, device) -> list[dict]:
    signature = read_json(run_dir / "config.json", "run config")
    # a run recorded before the option existed was trained without absorbing states
    signature.setdefault("absorbing_states", False)
    cfg: DOISolo12Config = validate_config({**signature, "progress": False}, DOISolo12Config)
    data, ratios = expert_stage(cfg, device)
    loss = doi_loss_from_config(data, cfg)
    state = load_torch(
        run_dir / "checkpoints" / "checkpoint.pt",
        "DOI checkpoint",
        map_location="cpu",
        weights_only=False,
    )
    loss.load_state_dict(state["loss"])
    log_eta = dataset_skill_log_weights(loss, data.offline_td, device=device)
    n = data.transitions_td.shape[0]  # D_O's transitions (then any absorbing-state rows)
    eta = log_eta[:n].exp()
    height = data.transitions_td["base_height"].reshape(-1, 1)
    data_heights = (eta * height).sum(0) / eta.sum(0)
    rows, fits = [], {}
    for name, variant in variants.items():
        actor, extra = fit(cfg, data, log_eta, device, int(cfg.seed), variant, fits)
        result, _ = evaluate_from_config(cfg, data, actor, cfg.num_skills, device)
        heights = torch.tensor([s["base_height"] for s in result.per_skill])
        corr = torch.corrcoef(torch.stack([heights, data_heights.float()]))[0, 1]
        rows.append(
            {
                "run": run_dir.name,
                "seed": int(cfg.seed),
                "epsilon": float(cfg.epsilon),
                "variant": name,
                "return_pct_expert": result.return_pct_expert,
                "height_span_cm": 100 * float(heights.max() - heights.min()),
                "base_height_std_cm": 100 * result.base_height_std,
                "falls": sum(s["falls"] for s in result.per_skill),
                "height_corr_with_weights": float(corr),
                "height_abs_error_cm": 100 * float((heights - data_heights).abs().mean()),
                "skill_heights": heights.tolist(),
                "weighted_data_heights": data_heights.tolist(),
                "policy_height_ranks": weighted_rank(eta, height, heights.tolist()),
                **extra,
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
    lines = ["| variant | runs | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name in dict.fromkeys(r["variant"] for r in rows):
        sel = [r for r in rows if r["variant"] == name]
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
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--out", type=Path, default=None, help="markdown table (and .json)")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    for run in args.runs:
        if not (run / "checkpoints" / "checkpoint.pt").is_file():
            sys.exit(f"extraction_study: {run} holds no DOI checkpoint (checkpoints/checkpoint.pt)")
    rows = []
    for run in args.runs:
        rows += study_run(run, {k: VARIANTS[k] for k in args.variants}, device)
    text = table(rows)
    print(text)
    if args.out is not None:
        atomic_write_text(text + "\n", args.out)
        atomic_write_json(rows, args.out.with_suffix(".json"))
    return text


if __name__ == "__main__":
    main()
