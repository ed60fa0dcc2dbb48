"""SMODICE baseline on SOLO12: one policy imitating the expert's state occupancy.

    python recipes/smodice_solo12.py                      # quick preset
    python recipes/smodice_solo12.py preset=tiny logger=none

Imitation from expert *states* only and a mostly random D_O (Ma et al. 2022; the paper's eq. 4):
  1. state discriminator c(s) on (v_x, v_y, ω_z)        -> reward R_E = log c/(1-c)
  2. SMODICE value V_E (KL dual, eq. 11)                  -> η_Ẽ(s, a) for every transition
  3. weighted BC on η_Ẽ (the DOI recipe's extraction with |Z| = 1)
  4. evaluation in Solo12Env: return as % of the scripted expert's, with the same initial states.
It shares the data, the cached expert ratios and the presets with recipes/doi_solo12.py.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.envs import Solo12Env, TrotGait
from doi_torchrl.evaluation import evaluate_skills
from doi_torchrl.models import make_actor
from doi_torchrl.pipeline import (
    atomic_write_json,
    export_policies,
    load_solo12_data,
    plot_source_mass,
    train_expert_ratios,
    write_skill_videos,
)
from doi_torchrl.pipeline.runs import log_files, make_logger, prepare_out_dir, resolve_device
from doi_torchrl.trainers import atomic_save
from doi_torchrl.trainers.extraction import SkillWeightedSampler, extract_policy

_NON_RESULT_KEYS = ("logger", "progress", "overwrite", "out_dir", "device", "wandb_project")


def run(cfg: DictConfig) -> dict:
    P = cfg.preset
    if not 0.0 <= float(cfg.gamma) < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {cfg.gamma!r}")
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    signature = {
        k: v
        for k, v in OmegaConf.to_container(cfg, resolve=True).items()
        if k not in _NON_RESULT_KEYS
    }
    out_dir = Path(cfg.out_dir or f"outputs/smodice_solo12/{P.name}/s{cfg.seed}")
    resumed = prepare_out_dir(out_dir, signature, bool(cfg.overwrite))
    data_dir = Path(cfg.data_dir or f"outputs/data/solo12-{P.data_preset}-s{cfg.data_seed}")
    logger = make_logger(cfg, out_dir, signature)
    t0 = time.perf_counter()

    # 1-2. expert classifier and SMODICE ratios (shared cache with the DOI recipe)
    data = load_solo12_data(
        data_dir,
        preset=P.data_preset,
        seed=cfg.data_seed,
        expert_features=[tuple(x) for x in cfg.expert_features],
        skill_features=[],
        progress=cfg.progress,
    )
    ratios = train_expert_ratios(
        data,
        batch_size=P.batch_size,
        disc_steps=P.state_disc_steps,
        smodice_steps=P.smodice_steps,
        gamma=cfg.gamma,
        hidden=tuple(P.hidden),
        disc_hidden=tuple(P.disc_hidden),
        lr=P.lr,
        seed=cfg.data_seed,
        device=device,
        cache_dir=data_dir / "cache",
        logger=logger,
        progress=cfg.progress,
    )

    # 3. weighted BC on η_Ẽ (one "skill")
    actor = make_actor(
        data.obs_dim, data.action_dim, 1, stats=data.observation_stats, hidden=tuple(P.hidden)
    ).to(device)
    policy_file = out_dir / "checkpoints" / "policy.pt"
    if resumed and policy_file.exists():
        actor.load_state_dict(torch.load(policy_file, map_location=device))
    else:
        sampler = SkillWeightedSampler(
            data.offline_td,
            ratios.log_weights,
            P.batch_size,
            keys=["observation", "action"],
            seed=cfg.seed,
            device=device,
        )
        extract_policy(actor, sampler, P.bc_steps, lr=P.lr, progress=cfg.progress, logger=logger)
        atomic_save(actor.state_dict(), policy_file)

    # 4. evaluation against the scripted expert from the same initial states
    def make_env(n: int, seed: int) -> Solo12Env:
        return Solo12Env(n, device=device, seed=seed, **data.env_options)

    result = evaluate_skills(
        make_env,
        actor,
        1,
        TrotGait(),
        rollouts=P.eval_rollouts,
        steps=P.eval_steps,
        sf_stats=data.sf_stats,
        gamma=cfg.gamma,
        seed=10_000 + cfg.seed,
    )
    skill = result.per_skill[0]
    metrics = {
        "seed": cfg.seed,
        "preset": P.name,
        "return_pct_expert": result.return_pct_expert,
        "expert_return": result.expert_return,
        "forward_velocity": skill["forward_velocity"],
        "world_velocity": skill["world_velocity"],
        "base_height": skill["base_height"],
        "falls": skill["falls"],
        "expert_ratios": ratios.info,
        "device": str(device),
    }
    plots = {
        "eta_by_source": plot_source_mass(
            ratios.info["eta_mass_by_source"],
            out_dir / "plots" / "eta_by_source.png",
            title="SMODICE expert ratios η_Ẽ over D_O by source",
        )
    }
    videos = {}
    if P.video_steps > 0:
        paths = write_skill_videos(
            make_env, actor, 1, out_dir / "videos", steps=P.video_steps, seed=20_000 + cfg.seed
        )
        videos = {"video/policy": paths[0]}
    export_policies(
        actor,
        1,
        data.obs_dim,
        out_dir / "policies",
        {"observation_keys": list(data.offline.observation_keys), "env_options": data.env_options},
    )
    metrics["total_time_s"] = round(time.perf_counter() - t0, 2)
    atomic_write_json(metrics, out_dir / "metrics.json")
    if logger is not None:
        logger.log_scalar("eval/return_pct_expert", result.return_pct_expert, step=0)
        log_files(logger, plots, videos)
    print(
        f"\nSMODICE on SOLO12 -> {out_dir}\n  return {result.return_pct_expert:.1f}% of expert, "
        f"v_x {skill['forward_velocity']:.3f} m/s, world {skill['world_velocity']:.3f} m/s, "
        f"height {skill['base_height']:.3f} m, falls {skill['falls']}, "
        f"time {metrics['total_time_s']:.0f} s"
    )
    return metrics


@hydra.main(config_path="config/solo12", config_name="smodice_solo12", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
