"""Diverse Offline Imitation on the SOLO12 quadruped, end to end.

    python recipes/doi_solo12.py                                 # quick preset (CPU minutes)
    python recipes/doi_solo12.py preset=tiny epsilon=2 logger=none
    python recipes/doi_solo12.py -m epsilon=0,1,2,4 seed=0,1     # Hydra multirun

Stages (Algorithm 1 of the paper; docs/algorithm.md, "Execution order"):
  0. datasets D_E (expert states) and D_O (offline transitions), collected into a cache if absent
  1. state discriminator c(s) on the projection (v_x, v_y, ω_z)  -> SMODICE reward R_E
  2. SMODICE value V_E -> log η_Ẽ(s, a) for every transition of D_O (cached: ε-independent)
  3. DOI: V_z, q(z|s), μ_z alternating (eq. 11-14) -> η_z(s, a) for every transition
  4. skill policies π(a|s, z) by weighted BC on η_z (Lemma 3.2)
  5. evaluation in the batched Solo12Env: return % of the expert, heights, successor features
  6. outputs in out_dir: metrics.json, plots, a video per skill, checkpoints, exported policies

The configuration is typed (src/doi_torchrl/config.py, DOISolo12Config; presets in
recipes/config/solo12/preset/): a value of the wrong type or out of range is refused, naming the
key, before anything is written. One run works in an out_dir at a time (an OS lock); re-running
the same config there resumes it, a different one is refused unless overwrite=true
(doi_torchrl.pipeline.runs.open_run_dir has the rule).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.config import DOISolo12Config, validate_config
from doi_torchrl.data.sampling import TransitionSampler
from doi_torchrl.io import atomic_save_torch, atomic_write_json, load_torch, read_json
from doi_torchrl.metrics import RunHistory, RunMetrics
from doi_torchrl.metrics.behavior import column_diagnostics
from doi_torchrl.pipeline import (
    build_doi_loss,
    dataset_skill_log_weights,
    export_policies,
    plot_source_mass,
    plot_training,
    skill_weight_report,
    write_skill_videos,
)
from doi_torchrl.pipeline.config import (
    actor_from_config,
    evaluate_from_config,
    expert_stage,
    train_policy,
)
from doi_torchrl.pipeline.expert import EXPERT_BEHAVIOR_KEYS
from doi_torchrl.pipeline.runs import (
    close_logger,
    log_files,
    make_logger,
    open_run_dir,
    resolve_device,
    run_signature,
)
from doi_torchrl.pipeline.skills import DOI_KEYS
from doi_torchrl.trainers import DOITrainer


def default_out_dir(cfg: DOISolo12Config | DictConfig) -> Path:
    try:  # Hydra multirun: one directory per job
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        if hc.mode == RunMode.MULTIRUN:
            return Path(hc.sweep.dir) / hc.sweep.subdir
    except (ImportError, ValueError):
        pass
    name = f"eps{cfg.epsilon}-z{cfg.num_skills}-a{cfg.diversity_scale}-s{cfg.seed}"
    return Path("outputs") / "doi_solo12" / cfg.preset.name / name


# ----------------------------------------------------------------------------------- the job
def run(dict_cfg: DictConfig) -> dict:
    cfg: DOISolo12Config = validate_config(dict_cfg)  # ranges checked before anything is written
    device = resolve_device(cfg.device)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    signature = run_signature(dict_cfg)
    out_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg)
    lock, resumed = open_run_dir(out_dir, signature, cfg.overwrite)
    with lock:  # this process alone works in out_dir until the run ends, however it ends
        return _run(cfg, out_dir, resumed, signature, device)


def _run(cfg: DOISolo12Config, out_dir: Path, resumed: bool, signature: dict, device) -> dict:
    P = cfg.preset
    logger = make_logger(cfg, out_dir, signature)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        timings[name] = round(time.perf_counter() - t0 - sum(timings.values()), 2)

    # 0-2. datasets and projections Π; expert classifier c(s) and SMODICE log η_Ẽ (cached)
    data, ratios = expert_stage(cfg, device, logger)
    lap("data_and_expert_ratios")

    # 3. DOI: alternating phases over V_z, q(z|s), μ_z
    loss = build_doi_loss(
        data,
        num_skills=cfg.num_skills,
        epsilon=cfg.epsilon,
        gamma=cfg.gamma,
        diversity_scale=cfg.diversity_scale,
        ensemble_size=cfg.ensemble_size,
        info_gain_coef=cfg.info_gain_coef,
        fixed_multiplier=cfg.fixed_multiplier,
        hidden=tuple(P.hidden),
        disc_hidden=tuple(P.disc_hidden),
        seed=cfg.seed,
    )
    sampler = TransitionSampler(
        data.offline_td,
        P.batch_size,
        keys=list(DOI_KEYS),
        initial_indices=data.initial_indices,
        initial_keys=["observation"],
        seed=cfg.seed,
        device=device,
    )
    steps = P.steps_per_phase
    trainer = DOITrainer(
        loss,
        sampler,
        lrs={"value": P.lr, "discriminator": P.skill_disc_lr, "multiplier": P.multiplier_lr},
        value_weight_decay=1e-4,
        steps_per_phase=(steps.value, steps.discriminator, steps.multiplier, steps.actor),
        logger=logger,
        checkpoint_dir=out_dir / "checkpoints",
        checkpoint_every=P.checkpoint_every,
        device=device,
    )
    if resumed and trainer.load_checkpoint():
        print(f"DOI resumed at iteration {trainer.iteration}/{P.doi_iterations}")
    history = trainer.train(P.doi_iterations, progress=cfg.progress)
    log_eta = dataset_skill_log_weights(loss, data.offline_td, device=device)
    offline = skill_weight_report(log_eta, ratios.log_weights, data)
    lap("doi")

    # 4. skill policies by weighted BC on the fixed η_z
    policy_file = out_dir / "checkpoints" / "policy.pt"
    selection_file = out_dir / "checkpoints" / "policy_selection.json"
    if resumed and policy_file.exists():
        actor = actor_from_config(cfg, data, cfg.num_skills, phase_clock=cfg.extraction.phase_clock)
        actor = actor.to(device)
        actor.load_state_dict(load_torch(policy_file, "skill policy", map_location=device))
        if selection_file.exists():
            actor.selection_scores = read_json(selection_file, "policy selection scores")
    else:
        actor = train_policy(
            cfg, data, log_eta, device, cfg.extraction, seed=cfg.seed, logger=logger
        )
        atomic_write_json(getattr(actor, "selection_scores", None), selection_file)
        atomic_save_torch(actor.state_dict(), policy_file)
    lap("policy_extraction")

    # 5. evaluation: every skill at once in one batched env, the expert gait beside it
    result, make_env = evaluate_from_config(cfg, data, actor, cfg.num_skills, device)
    lap("evaluation")

    # 6. outputs
    for z, skill in enumerate(result.per_skill):  # where each skill's η_z goes in D_O
        skill.update(column_diagnostics(offline, z))
    record = RunMetrics(
        epsilon=cfg.epsilon,
        num_skills=cfg.num_skills,
        diversity_scale=cfg.diversity_scale,
        seed=cfg.seed,
        preset=P.name,
        eta_l1_distance=offline["eta_l1_distance"],
        sf_l2_distance=result.sf_l2_distance,
        return_pct_expert=result.return_pct_expert,
        base_height_std=result.base_height_std,
        kl_estimate=offline["kl_estimate_dataset"],
        kl_estimate_batch=history["kl_estimate"][-1],
        multiplier=[float(x) for x in loss.multiplier.detach().cpu()],
        expert_return=result.expert_return,
        per_skill=result.per_skill,
        eta_mass_by_source=offline["eta_mass_by_source"],
        expert_eta_mass_by_source=ratios.info["eta_mass_by_source"],
        expert_ratios={
            k: v
            for k, v in ratios.info.items()
            if k != "eta_mass_by_source" and k not in EXPERT_BEHAVIOR_KEYS
        },
        weights=offline["weights"],
        features={
            "expert_classifier": cfg.expert_features,
            "skill_discriminator": cfg.skill_features,
        },
        extraction={
            **dataclasses.asdict(cfg.extraction),
            "selection_scores": getattr(actor, "selection_scores", None),
        },
        device=str(device),
        expert_eta_mass_by_behavior=ratios.info.get("expert_eta_mass_by_behavior"),
        expert_eta_mass_before_fall=ratios.info.get("expert_eta_mass_before_fall"),
    )
    plots = {
        "eta_by_source": plot_source_mass(
            offline["eta_mass_by_source"],
            out_dir / "plots" / "eta_by_source.png",
            expert_mass=ratios.info["eta_mass_by_source"],
            title=f"η_z over D_O by source (ε = {cfg.epsilon})",
        ),
        "training": plot_training(history, cfg.epsilon, out_dir / "plots" / "training.png"),
    }
    if "eta_mass_by_behavior" in offline:  # data collected with behaviour labels
        plots["eta_by_behavior"] = plot_source_mass(
            offline["eta_mass_by_behavior"],
            out_dir / "plots" / "eta_by_behavior.png",
            expert_mass=ratios.info.get("expert_eta_mass_by_behavior"),
            title=f"η_z over D_O by behaviour (ε = {cfg.epsilon})",
        )
    RunHistory.from_dict(history, num_skills=cfg.num_skills).write(out_dir / "history.json")
    videos = {}
    if P.video_steps > 0:
        paths = write_skill_videos(
            make_env,
            actor,
            cfg.num_skills,
            out_dir / "videos",
            steps=P.video_steps,
            seed=20_000 + cfg.seed,
        )
        videos = {f"video/skill_{z}": p for z, p in enumerate(paths)}
    export_policies(
        actor,
        cfg.num_skills,
        data.obs_dim,
        out_dir / "policies",
        {
            "observation_keys": list(data.offline.observation_keys),
            "env_options": data.env_options,
            "action": "joint targets = stance + action_scale * action, action in [-1, 1]",
            "usage": "torch.export.load('skill_<z>.pt2').module()(observation[B, obs_dim])",
        },
    )
    lap("outputs")
    record.timings_s = timings
    record.total_time_s = round(time.perf_counter() - t0, 2)
    record.write(out_dir / "metrics.json")
    metrics = record.to_dict()
    if logger is not None:
        for key in ("eta_l1_distance", "sf_l2_distance", "return_pct_expert", "base_height_std"):
            logger.log_scalar(f"eval/{key}", float(metrics[key]), step=trainer.iteration)
        for s in result.per_skill:
            for key in ("return_pct_expert", "base_height", "forward_velocity", "world_velocity"):
                logger.log_scalar(f"eval/{key}/{s['skill']}", float(s[key]), step=trainer.iteration)
        log_files(logger, plots, videos)
        close_logger(logger)
    print_summary(metrics, out_dir)
    return metrics


def print_summary(metrics: dict, out_dir: Path) -> None:
    print(
        f"\nDOI on SOLO12: ε = {metrics['epsilon']}, |Z| = {metrics['num_skills']}, "
        f"α = {metrics['diversity_scale']}  ->  {out_dir}"
    )
    print(
        f"  η ℓ1 distance {metrics['eta_l1_distance']:.3f}   SF ℓ2 {metrics['sf_l2_distance']:.3f}"
        f"   return {metrics['return_pct_expert']:.1f}% of expert   std_z(height) "
        f"{100 * metrics['base_height_std']:.2f} cm"
    )
    print("  skill  return%  height(m)  v_x(m/s)  world v(m/s)  falls   φ_z    σ(μ_z)")
    for s, phi, lam in zip(
        metrics["per_skill"], metrics["kl_estimate"], metrics["multiplier"], strict=True
    ):
        print(
            f"  {s['skill']:>5}  {s['return_pct_expert']:7.1f}  {s['base_height']:9.3f}  "
            f"{s['forward_velocity']:8.3f}  {s['world_velocity']:12.3f}  {s['falls']:5d}  "
            f"{phi:5.2f}  {lam:6.3f}"
        )
    print(f"  time {metrics['total_time_s']:.0f} s  {metrics['timings_s']}")


@hydra.main(config_path="config/solo12", config_name="doi_solo12", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = run(cfg)
    return metrics["return_pct_expert"]


if __name__ == "__main__":
    main()
