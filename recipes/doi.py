"""Diverse Offline Imitation on any task, end to end.

    python recipes/doi.py                                        # SOLO12, quick preset
    python recipes/doi.py task=solo12 preset=tiny epsilon=2 logger=none
    python recipes/doi.py task=minari task.offline=<D_O id> task.expert=<D_E id> \
        task.expert_features=[0,1] task.skill_features=[0,1] preset=tiny
    python recipes/doi.py task=pointmaze epsilon=1 num_skills=2   # the maze with two routes
    python recipes/doi.py -m epsilon=0,1,2,4 seed=0,1           # Hydra multirun

Stages (Algorithm 1 of the paper; docs/algorithm.md, "Execution order"), the same for every task
(src/doi_torchrl/tasks/: the datasets, the projections Π, the env and the task's evaluation):
  0. datasets D_E (expert states) and D_O (offline transitions), with the projections Π
  1. state discriminator c(s) on the expert projection           -> SMODICE reward R_E
  2. SMODICE value V_E -> log η_Ẽ(s, a) for every transition of D_O (cached: ε-independent)
  3. DOI: V_z, q(z|s), μ_z alternating (eq. 11-14) -> η_z(s, a) for every transition
  4. skill policies π(a|s, z) by weighted BC on η_z (Lemma 3.2)
  5. evaluation in the task's env: return % of the expert, the task's own metrics
     (evaluate=false: none, for data without an env; metrics.json holds the offline metrics)
  6. outputs in out_dir: metrics.json, plots, videos, checkpoints, exported policies

``recipes/doi_solo12.py`` is this recipe with task=solo12 (its own default folders).
The configuration is typed (src/doi_torchrl/config.py, DOIRecipeConfig and TaskConfig; config in
recipes/config/doi/, tasks in its task/, presets in its preset/): a value of the wrong type or
out of range is refused, naming the key, before anything is written. One run works in an
out_dir at a time (an OS lock); re-running the same config there resumes it (a finished run is
kept as it is; data that changed since is refused), a different one is refused unless
overwrite=true (doi_torchrl.pipeline.runs: open_run_dir, check_datasets).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.config import DOIRecipeConfig, note_multirun, validate_config
from doi_torchrl.data.layout import EXPERT_LOG_WEIGHT
from doi_torchrl.data.sampling import TransitionSampler
from doi_torchrl.io import atomic_save_torch, load_torch
from doi_torchrl.metrics import RunHistory, RunMetrics
from doi_torchrl.metrics.behavior import HEIGHT_KEY, column_diagnostics, weighted_rank
from doi_torchrl.pipeline import (
    build_doi_loss,
    dataset_skill_log_weights,
    export_policies,
    plot_source_mass,
    plot_training,
    print_run_summary,
    skill_weight_report,
)
from doi_torchrl.pipeline.expert import EXPERT_BEHAVIOR_KEYS, train_expert_ratios
from doi_torchrl.pipeline.runs import (
    check_datasets,
    close_logger,
    finished_metrics,
    log_files,
    make_logger,
    open_run_dir,
    resolve_device,
    run_signature,
)
from doi_torchrl.pipeline.stages import make_skill_actor, train_policy
from doi_torchrl.progress import setup_console
from doi_torchrl.tasks import Task, task_class
from doi_torchrl.tasks.base import Evaluation
from doi_torchrl.threads import apply_thread_policy
from doi_torchrl.trainers import DOITrainer

setup_console()  # in a log file: one line per warning (before @hydra.main, which may warn)


def task_name(cfg: DOIRecipeConfig | DictConfig) -> str:
    task = getattr(cfg, "task", None)
    return "solo12" if task is None else task.name


def default_out_dir(cfg: DOIRecipeConfig | DictConfig) -> Path:
    try:  # Hydra multirun: one directory per job
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        if hc.mode == RunMode.MULTIRUN:
            return Path(hc.sweep.dir) / hc.sweep.subdir
    except (ImportError, ValueError):
        pass
    name = f"eps{cfg.epsilon}-z{cfg.num_skills}-a{cfg.diversity_scale}-s{cfg.seed}"
    root = Path("outputs") / f"doi_{task_name(cfg)}"
    offline = getattr(getattr(cfg, "task", None), "offline", None)
    if task_name(cfg) == "minari" and offline:  # one folder per dataset pair
        expert = str(cfg.task.expert).replace("/", "_")
        root = root / f"{str(offline).replace('/', '_')}--{expert}"
    return root / cfg.preset.name / name


def make_task(cfg: DOIRecipeConfig, device) -> Task:
    """The task ``cfg.task.name`` from the pieces of the config it reads: the task's keys, the
    data keys (``data_dir``, ``data_seed``, ``expert_features``), the preset, q(z|s)'s Π and the
    evaluation's sizes and seeds."""
    evaluation = Evaluation.of(cfg.preset, gamma=cfg.gamma, seed=cfg.seed, epsilon=cfg.epsilon)
    return task_class(task_name(cfg))(
        cfg.task,
        cfg,  # its DataConfig
        cfg.preset,
        evaluation,
        skill_features=cfg.skill_features,
        device=device,
        progress=cfg.progress,
        evaluate=cfg.evaluate,
    )


# ----------------------------------------------------------------------------------- the job
def run(dict_cfg: DictConfig) -> dict:
    cfg: DOIRecipeConfig = validate_config(dict_cfg)  # ranges checked before anything is written
    task_class(task_name(cfg))  # a registered task
    device = resolve_device(cfg.device)
    # CPU threads: the given count, else the cores free for this run (÷ a parallel launcher's jobs)
    threads = apply_thread_policy(cfg.num_threads)
    print(f"torch CPU threads: {threads}")
    torch.manual_seed(cfg.seed)
    signature = run_signature(dict_cfg)
    if task_name(cfg) == "solo12":  # the signature SOLO12 runs had before there were tasks
        signature.pop("task", None)
    out_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg)
    lock, resumed = open_run_dir(out_dir, signature, cfg.overwrite)
    with lock:  # this process alone works in out_dir until the run ends, however it ends
        return _run(cfg, out_dir, resumed, signature, device)


def _run(cfg: DOIRecipeConfig, out_dir: Path, resumed: bool, signature: dict, device) -> dict:
    P = cfg.preset
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        timings[name] = round(time.perf_counter() - t0 - sum(timings.values()), 2)

    # 0-2. datasets and projections Π; expert classifier c(s) and SMODICE log η_Ẽ (cached)
    task = make_task(cfg, device)
    datasets = {"D_E": task.expert_path, "D_O": task.offline_path}
    resumed = check_datasets(
        out_dir, datasets, resumed, overwrite=cfg.overwrite, signature=signature
    )
    finished = finished_metrics(out_dir, cfg.evaluate) if resumed else None
    if finished is not None:  # a finished run is not redone: its files stay as they are
        print(f"the run in {out_dir} is finished: its metrics.json and exports are kept")
        print_summary(finished, out_dir, task)
        return finished
    logger = make_logger(cfg, out_dir, signature)
    data = task.data(absorbing_states=cfg.absorbing_states)  # the working copy with Π
    ratios = train_expert_ratios(  # c(s) -> R_E -> SMODICE's V_E -> log η_Ẽ (cached)
        data,
        P,
        gamma=cfg.gamma,
        seed=cfg.data_seed,
        device=device,
        cache_dir=task.cache_dir,
        logger=logger,
        progress=cfg.progress,
    )
    data.offline_td.set(EXPERT_LOG_WEIGHT, ratios.log_weights)
    lap("data_and_expert_ratios")

    # 3. DOI: alternating phases over V_z, q(z|s), μ_z
    loss = build_doi_loss(data, cfg, P, gamma=cfg.gamma, seed=cfg.seed)
    sampler = TransitionSampler(
        data.offline_td,
        P.batch_size,
        keys=data.doi_keys,
        initial_indices=data.initial_indices,
        initial_keys=data.initial_keys,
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
    if resumed and policy_file.exists():
        actor = make_skill_actor(data, cfg.num_skills, P.hidden, cfg.extraction).to(device)
        actor.load_state_dict(load_torch(policy_file, "skill policy", map_location=device))
    else:
        actor = train_policy(
            data,
            log_eta,
            P,
            cfg.extraction,
            device=device,
            seed=cfg.seed,
            logger=logger,
            progress=cfg.progress,
        )
        atomic_save_torch(actor.state_dict(), policy_file)
    lap("policy_extraction")

    # 5. evaluation in the task's env (SOLO12: every skill at once, the expert gait beside it)
    evaluation = task.evaluate(data, actor, cfg.num_skills, device) if cfg.evaluate else None
    lap("evaluation")

    # 6. outputs
    ev = dict(evaluation.metrics) if evaluation else _not_evaluated(cfg.num_skills)
    for z, skill in enumerate(ev["per_skill"]):  # where each skill's η_z goes in D_O
        skill.update(column_diagnostics(offline, z))
    heights = data.transitions_td.get(HEIGHT_KEY, None)
    if heights is not None and all("base_height" in s for s in ev["per_skill"]):
        # where each policy stands among its weights' data (D_O's own rows)
        eta = log_eta[: data.transitions_td.shape[0]].exp()
        ranks = weighted_rank(eta, heights, [s["base_height"] for s in ev["per_skill"]])
        for skill, rank in zip(ev["per_skill"], ranks, strict=True):
            skill["policy_height_rank"] = rank
    known = ("sf_l2_distance", "return_pct_expert", "base_height_std", "expert_return", "per_skill")
    record = RunMetrics(  # keys the task does not report (None) stay out of metrics.json
        epsilon=cfg.epsilon,
        num_skills=cfg.num_skills,
        diversity_scale=cfg.diversity_scale,
        seed=cfg.seed,
        preset=P.name,
        eta_l1_distance=offline["eta_l1_distance"],
        sf_l2_distance=ev.get("sf_l2_distance"),
        return_pct_expert=ev["return_pct_expert"],
        base_height_std=ev.get("base_height_std"),
        kl_estimate=offline["kl_estimate_dataset"],
        kl_estimate_batch=history["kl_estimate"][-1],
        multiplier=[float(x) for x in loss.multiplier.detach().cpu()],
        expert_return=ev.get("expert_return"),
        per_skill=ev["per_skill"],
        eta_mass_by_source=offline["eta_mass_by_source"],
        expert_eta_mass_by_source=ratios.info["eta_mass_by_source"],
        expert_ratios={
            k: v
            for k, v in ratios.info.items()
            if k != "eta_mass_by_source" and k not in EXPERT_BEHAVIOR_KEYS
        },
        weights=offline["weights"],
        features={
            "expert_classifier": _spec_json(task.expert_features, cfg.expert_features),
            "skill_discriminator": _spec_json(task.skill_features, cfg.skill_features),
        },
        extraction=dataclasses.asdict(cfg.extraction),
        device=str(device),
        expert_eta_mass_by_behavior=ratios.info.get("expert_eta_mass_by_behavior"),
        expert_eta_mass_before_fall=ratios.info.get("expert_eta_mass_before_fall"),
        expert_eta_mass_absorbing=ratios.info.get("expert_eta_mass_absorbing"),
        extra={k: v for k, v in ev.items() if k not in known},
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
    videos: dict[str, Path] = {}
    if evaluation is not None:
        task_plots, videos = task.pictures(data, actor, cfg.num_skills, out_dir, evaluation)
        plots.update(task_plots)
    export_policies(
        actor,
        cfg.num_skills,
        data.obs_dim,
        out_dir / "policies",
        {
            "observation_keys": list(data.offline.observation_keys),
            "env_options": data.env_options,
            **task.export_info,
            "usage": "torch.export.load('skill_<z>.pt2').module()(observation[B, obs_dim])",
        },
    )
    lap("outputs")
    record.timings_s = timings
    record.total_time_s = round(time.perf_counter() - t0, 2)
    record.write(out_dir / "metrics.json")
    metrics = record.to_dict()
    if logger is not None:
        scalars = {"eta_l1_distance": float(metrics["eta_l1_distance"])}
        scalars.update(evaluation.scalars if evaluation else {})
        for key, value in scalars.items():
            logger.log_scalar(f"eval/{key}", value, step=trainer.iteration)
        log_files(logger, plots, videos)
        close_logger(logger)
    print_summary(metrics, out_dir, task)
    return metrics


def _not_evaluated(num_skills: int) -> dict:
    """The evaluation's entries of ``metrics.json`` for a run with ``evaluate=false``."""
    skills = [{"skill": z, "return_pct_expert": None} for z in range(num_skills)]
    return {"return_pct_expert": None, "per_skill": skills}


def _spec_json(spec, configured) -> list:
    """A projection as metrics.json records it: as configured where the task took it from the
    top-level keys (SOLO12), else as ``[key, indices | null]`` pairs."""
    pairs = [[k, None if i is None else list(i)] for k, i in spec]
    as_configured = [[k, None if i is None else list(i)] for k, i in configured]
    return configured if pairs == as_configured else pairs


def print_summary(metrics: dict, out_dir: Path, task: Task) -> None:
    header = (
        f"DOI on {task.title or task.name}: ε = {metrics['epsilon']}, "
        f"|Z| = {metrics['num_skills']}, α = {metrics['diversity_scale']}"
    )
    print_run_summary(header, out_dir, task.summary_lines(metrics), metrics)


@hydra.main(config_path="config/doi", config_name="doi", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = run(cfg)
    return metrics["return_pct_expert"]


if __name__ == "__main__":
    note_multirun(sys.argv[1:])  # names a sweep's folders from its overrides
    main()
