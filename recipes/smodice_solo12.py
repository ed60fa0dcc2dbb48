"""SMODICE baseline on SOLO12: one policy imitating the expert's state occupancy.

    python recipes/smodice_solo12.py                      # quick preset
    python recipes/smodice_solo12.py preset=tiny logger=none

Imitation from expert *states* only and a mostly random D_O (Ma et al. 2022; the paper's eq. 4):
  1. state discriminator c(s) on (v_x, v_y, ω_z)        -> reward R_E = log c/(1-c)
  2. SMODICE value V_E (KL dual, eq. 11)                  -> η_Ẽ(s, a) for every transition
  3. weighted BC on η_Ẽ: the DOI recipe's extraction with |Z| = 1 (``extraction.*``: one
     network fitted with dropout, a cosine learning rate)
  4. evaluation in Solo12Env: return as % of the scripted expert's, with the same initial states.
It shares the data, the cached expert ratios and the presets with recipes/doi_solo12.py.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.config import SMODICESolo12Config, TaskConfig, note_multirun, validate_config
from doi_torchrl.io import atomic_save_torch, load_torch
from doi_torchrl.metrics import SMODICERunMetrics
from doi_torchrl.pipeline import export_policies, plot_source_mass, print_run_summary
from doi_torchrl.pipeline.expert import EXPERT_BEHAVIOR_KEYS, train_expert_ratios
from doi_torchrl.pipeline.runs import (
    check_datasets,
    close_logger,
    log_files,
    make_logger,
    open_run_dir,
    resolve_device,
    run_signature,
)
from doi_torchrl.pipeline.stages import make_skill_actor, train_policy
from doi_torchrl.progress import setup_console
from doi_torchrl.tasks.base import Evaluation
from doi_torchrl.tasks.solo12 import Solo12Task, write_skill_videos
from doi_torchrl.threads import apply_thread_policy

setup_console()  # in a log file: one line per warning (before @hydra.main, which may warn)


def run(dict_cfg: DictConfig) -> dict:
    cfg: SMODICESolo12Config = validate_config(dict_cfg)  # before anything is written
    device = resolve_device(cfg.device)
    # CPU threads: the given count, else the cores free for this run (÷ a parallel launcher's jobs)
    threads = apply_thread_policy(cfg.num_threads)
    print(f"torch CPU threads: {threads}")
    torch.manual_seed(cfg.seed)
    signature = run_signature(dict_cfg)
    out_dir = Path(cfg.out_dir or f"outputs/smodice_solo12/{cfg.preset.name}/s{cfg.seed}")
    lock, resumed = open_run_dir(out_dir, signature, cfg.overwrite)
    with lock:  # this process alone works in out_dir until the run ends, however it ends
        return _run(cfg, out_dir, resumed, signature, device)


def _run(cfg: SMODICESolo12Config, out_dir: Path, resumed: bool, signature: dict, device) -> dict:
    P = cfg.preset
    logger = make_logger(cfg, out_dir, signature)
    t0 = time.perf_counter()

    # 1-2. expert classifier and SMODICE ratios (shared cache with the DOI recipe)
    evaluation = Evaluation.of(P, gamma=cfg.gamma, seed=cfg.seed)
    task = Solo12Task(TaskConfig(), cfg, P, evaluation, device=device, progress=cfg.progress)
    data = task.data(absorbing_states=cfg.absorbing_states, skill_features=False)
    ratios = train_expert_ratios(
        data,
        P,
        gamma=cfg.gamma,
        seed=cfg.data_seed,
        device=device,
        cache_dir=task.cache_dir,
        logger=logger,
        progress=cfg.progress,
    )
    datasets = {"D_E": data.expert_path, "D_O": data.offline_path}
    resumed = check_datasets(
        out_dir, datasets, resumed, overwrite=cfg.overwrite, signature=signature
    )

    # 3. weighted BC on η_Ẽ (one "skill")
    policy_file = out_dir / "checkpoints" / "policy.pt"
    if resumed and policy_file.exists():
        actor = make_skill_actor(data, 1, P.hidden, cfg.extraction).to(device)
        actor.load_state_dict(load_torch(policy_file, "policy", map_location=device))
    else:
        actor = train_policy(
            data,
            ratios.log_weights,
            P,
            cfg.extraction,
            device=device,
            seed=cfg.seed,
            logger=logger,
            progress=cfg.progress,
        )
        atomic_save_torch(actor.state_dict(), policy_file)

    # 4. evaluation against the scripted expert from the same initial states
    result = task.evaluate(data, actor, 1, device).metrics
    skill = result["per_skill"][0]
    record = SMODICERunMetrics(
        seed=cfg.seed,
        preset=P.name,
        return_pct_expert=result["return_pct_expert"],
        expert_return=result["expert_return"],
        forward_velocity=skill["forward_velocity"],
        world_velocity=skill["world_velocity"],
        base_height=skill["base_height"],
        falls=skill["falls"],
        expert_ratios={k: v for k, v in ratios.info.items() if k not in EXPERT_BEHAVIOR_KEYS},
        device=str(device),
        expert_eta_mass_by_behavior=ratios.info.get("expert_eta_mass_by_behavior"),
        expert_eta_mass_before_fall=ratios.info.get("expert_eta_mass_before_fall"),
        expert_eta_mass_absorbing=ratios.info.get("expert_eta_mass_absorbing"),
    )
    plots = {
        "eta_by_source": plot_source_mass(
            ratios.info["eta_mass_by_source"],
            out_dir / "plots" / "eta_by_source.png",
            title="SMODICE expert ratios η_Ẽ over D_O by source",
        )
    }
    if "expert_eta_mass_by_behavior" in ratios.info:  # data collected with behaviour labels
        plots["eta_by_behavior"] = plot_source_mass(
            ratios.info["expert_eta_mass_by_behavior"],
            out_dir / "plots" / "eta_by_behavior.png",
            title="SMODICE expert ratios η_Ẽ over D_O by behaviour",
        )
    videos = {}
    if P.video_steps > 0:
        paths = write_skill_videos(
            task.make_env,
            actor,
            1,
            out_dir / "videos",
            steps=P.video_steps,
            seed=task.evaluation.video_seed,
        )
        videos = {"video/policy": paths[0]}
    export_policies(
        actor,
        1,
        data.obs_dim,
        out_dir / "policies",
        {"observation_keys": list(data.offline.observation_keys), "env_options": data.env_options},
    )
    record.total_time_s = round(time.perf_counter() - t0, 2)
    record.write(out_dir / "metrics.json")
    metrics = record.to_dict()
    if logger is not None:
        logger.log_scalar("eval/return_pct_expert", result["return_pct_expert"], step=0)
        log_files(logger, plots, videos)
        close_logger(logger)
    print_run_summary(
        "SMODICE on SOLO12",
        out_dir,
        [
            f"return {result['return_pct_expert']:.1f}% of expert, "
            f"v_x {skill['forward_velocity']:.3f} m/s, world {skill['world_velocity']:.3f} m/s, "
            f"height {skill['base_height']:.3f} m, falls {skill['falls']}"
        ],
        metrics,
    )
    return metrics


@hydra.main(config_path="config/doi", config_name="smodice_solo12", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    note_multirun(sys.argv[1:])  # names a sweep's folders from its overrides
    main()
