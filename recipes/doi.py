"""Diverse Offline Imitation on any task, end to end; with ``method=smodice``, its baseline.

    python recipes/doi.py                                        # SOLO12, quick preset
    python recipes/doi.py task=solo12 preset=tiny epsilon=2 logger=none
    python recipes/doi.py method=smodice                         # SMODICE: one policy on η_Ẽ
    python recipes/doi.py task=minari task.offline=<D_O id> task.expert=<D_E id> \
        task.expert_features=[0,1] task.skill_features=[0,1] preset=tiny
    python recipes/doi.py task=pointmaze epsilon=1 num_skills=2   # the maze with two routes
    python recipes/doi.py -m epsilon=0,1,2,4 seed=0,1           # Hydra multirun

``recipes/doi_solo12.py`` is this file (a link to it): its default task is SOLO12.

Stages (Algorithm 1 of the paper; docs/algorithm.md, "Execution order"), the same for every task
(src/doi_torchrl/tasks/: the datasets, the projections Π, the env and the task's evaluation);
each is a loss, a sampler and an optimiser built here and an update closure run by ``train_loop``:
  0. datasets D_E (expert states) and D_O (offline transitions), with the projections Π
  1. state discriminator c(s) on the expert projection           -> SMODICE reward R_E
  2. SMODICE value V_E -> log η_Ẽ(s, a) for every transition of D_O (cached: ε-independent)
  3. DOI: V_z, q(z|s), μ_z alternating (eq. 11-14) -> η_z(s, a) for every transition
     (method=smodice: none; its one policy imitates η_Ẽ)
  4. skill policies π(a|s, z) by weighted BC on η_z (Lemma 3.2)
  5. evaluation in the task's env: return % of the expert, the task's own metrics
     (evaluate=false: none, for data without an env; metrics.json holds the offline metrics)
  6. outputs in out_dir: metrics.json, plots, videos, checkpoints, exported policies

The configuration is typed (src/doi_torchrl/config.py, DOIRecipeConfig and TaskConfig; config in
recipes/config/doi/, tasks in its task/, presets in its preset/, the method in its method/): a
value of the wrong type or out of range is refused, naming the key, before anything is written.
One run works in an out_dir at a time (an OS lock); re-running the same config there resumes it
(DOI from its last checkpoint; a finished run is kept as it is; data that changed since is
refused), a different one is refused unless overwrite=true (doi_torchrl.pipeline.runs).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

os.environ.setdefault("MUJOCO_GL", "egl")

from doi_torchrl.config import (
    NON_RESULT_KEYS,
    DOIConfig,
    DOIRecipeConfig,
    ExtractionConfig,
    PresetConfig,
    note_multirun,
    validate_config,
)
from doi_torchrl.data.layout import EXPERT_LOG_WEIGHT
from doi_torchrl.data.sampling import PairedSampler, SkillWeightedSampler, TransitionSampler
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.io import atomic_save_torch, load_torch
from doi_torchrl.metrics import RunHistory, RunMetrics
from doi_torchrl.metrics.behavior import HEIGHT_KEY, column_diagnostics, weighted_rank
from doi_torchrl.models import make_state_discriminator, make_value_network
from doi_torchrl.objectives import DOILoss, SMODICELoss, StateDiscriminatorLoss, WeightedBCLoss
from doi_torchrl.objectives.doi import TERMS
from doi_torchrl.pipeline import (
    ExpertRatioCache,
    ExpertRatios,
    build_doi_loss,
    dataset_skill_log_weights,
    expert_reward,
    export_policies,
    make_skill_actor,
    plot_source_mass,
    plot_training,
    print_run_summary,
    skill_weight_report,
)
from doi_torchrl.pipeline.expert import EXPERT_BEHAVIOR_KEYS
from doi_torchrl.pipeline.runs import (
    check_datasets,
    close_logger,
    finished_metrics,
    flush_denormals,
    log_files,
    make_logger,
    open_run_dir,
    resolve_device,
)
from doi_torchrl.progress import setup_console
from doi_torchrl.tasks import Task, task_class
from doi_torchrl.tasks.base import Evaluation
from doi_torchrl.threads import apply_thread_policy
from doi_torchrl.trainers import (
    Checkpoint,
    compiled,
    optimize,
    precompute_expert_log_weights,
    train_loop,
)

setup_console()  # in a log file: one line per warning (before @hydra.main, which may warn)

#: WGAN-GP weight of c(s)'s gradient penalty (Algorithm 1, pre-compute).
GRADIENT_PENALTY = 10.0
#: Adam's weight decay on V_E and V_z: the official SMODICE optimiser's.
VALUE_WEIGHT_DECAY = 1e-4
#: c(s), SMODICE and weighted BC save their loop's state after every tenth of their steps
CHECKPOINTS_PER_STAGE = 10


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
    if cfg.method == "smodice":
        return Path("outputs") / f"smodice_{task_name(cfg)}" / cfg.preset.name / f"s{cfg.seed}"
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
    epsilon = 0.0 if cfg.method == "smodice" else cfg.epsilon  # (titles the pictures)
    evaluation = Evaluation.of(cfg.preset, gamma=cfg.gamma, seed=cfg.seed, epsilon=epsilon)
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


def run_signature(dict_cfg: DictConfig) -> dict:
    """What ``config.json`` records: the resolved config minus the keys that leave the results
    alone; SOLO12's DOI runs without ``task`` and ``method``, and eager runs without ``compile``,
    as they had before these existed."""
    resolved = OmegaConf.to_container(dict_cfg, resolve=True)
    signature = {k: v for k, v in resolved.items() if k not in NON_RESULT_KEYS}
    if signature.get("method") == "doi":
        signature.pop("method")
    if signature.get("compile") is False:
        signature.pop("compile")
    if signature.get("task", {}).get("name") == "solo12":
        signature.pop("task")
    return signature


# ----------------------------------------------------------------------------------- the job
def run(dict_cfg: DictConfig) -> dict:
    cfg: DOIRecipeConfig = validate_config(dict_cfg)  # ranges checked before anything is written
    task_class(task_name(cfg))  # a registered task
    device = resolve_device(cfg.device)
    flush_denormals()  # subnormal weights and moments would slow the CPU's arithmetic many times
    # CPU threads: the given count, else the cores free for this run (÷ a parallel launcher's jobs)
    threads = apply_thread_policy(cfg.num_threads)
    print(f"torch CPU threads: {threads}")
    torch.manual_seed(cfg.seed)
    signature = run_signature(dict_cfg)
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

    # 0. datasets and projections Π (the working copy), checked against the run folder's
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
    data = task.data(absorbing_states=cfg.absorbing_states, skill_features=cfg.method == "doi")

    # 1-2. c(s) -> R_E -> SMODICE's V_E -> log η_Ẽ, cached under all it depends on (not ε)
    cache = ExpertRatioCache(
        data,
        P,
        gamma=cfg.gamma,
        seed=cfg.data_seed,
        gradient_penalty=GRADIENT_PENALTY,
        device=device,
        cache_dir=task.cache_dir,
        compile=cfg.compile,
    )
    ratios = cache.load() or cache.save(
        fit_expert_ratios(
            data,
            P,
            gamma=cfg.gamma,
            seed=cfg.data_seed,
            device=device,
            logger=logger,
            progress=cfg.progress,
            compile=cfg.compile,
            checkpoints=out_dir / "checkpoints",
            resume=resumed,
        )
    )
    data.offline_td.set(EXPERT_LOG_WEIGHT, ratios.log_weights)
    lap("data_and_expert_ratios")

    # 3. DOI: alternating phases over V_z, q(z|s), μ_z -> log η_z; SMODICE's one "skill": η_Ẽ
    loss, history = None, None
    if cfg.method == "doi":
        checkpoint = out_dir / "checkpoints" / "checkpoint.pt"
        loss, history = fit_doi(
            data,
            cfg,  # its DOIConfig
            P,
            gamma=cfg.gamma,
            seed=cfg.seed,
            device=device,
            logger=logger,
            progress=cfg.progress,
            checkpoint=checkpoint,
            resume=resumed,
            compile=cfg.compile,
        )
        log_eta = dataset_skill_log_weights(loss, data.offline_td, device=device)
        lap("doi")
    else:
        log_eta = ratios.log_weights

    # 4. skill policies by weighted BC on the fixed η_z
    policy_file = out_dir / "checkpoints" / "policy.pt"
    if resumed and policy_file.exists():
        actor = make_skill_actor(data, cfg.num_skills, P.hidden, cfg.extraction).to(device)
        actor.load_state_dict(load_torch(policy_file, "skill policy", map_location=device))
    else:
        actor = fit_policy(
            data,
            log_eta,
            P,
            cfg.extraction,
            seed=cfg.seed,
            device=device,
            logger=logger,
            progress=cfg.progress,
            checkpoint=out_dir / "checkpoints" / "policy_fit.pt",
            resume=resumed,
        )
        atomic_save_torch(actor.state_dict(), policy_file)
    lap("policy_extraction")

    # 5. evaluation in the task's env (SOLO12: every skill at once, the expert gait beside it)
    evaluation = task.evaluate(data, actor, cfg.num_skills, device) if cfg.evaluate else None
    lap("evaluation")

    # 6. outputs
    record = write_outputs(
        cfg, out_dir, task, data, ratios, log_eta, loss, history, actor, evaluation, logger, device
    )
    lap("outputs")
    record.timings_s = timings
    record.total_time_s = round(time.perf_counter() - t0, 2)
    record.write(out_dir / "metrics.json")
    metrics = record.to_dict()
    print_summary(metrics, out_dir, task)
    return metrics


# -------------------------------------------------------------------------------- the stages
def fit_expert_ratios(
    data: TaskData,
    P: PresetConfig,
    *,
    gamma: float,
    seed: int,
    device: torch.device | str = "cpu",
    logger=None,
    progress: bool = True,
    compile: bool = False,
    checkpoints: Path | None = None,
    resume: bool = False,
) -> ExpertRatios:
    """Stages 1-2: c(s), expert vs offline states on ``"expert_features"`` (WGAN-GP penalty),
    then SMODICE's V_E (KL dual, eq. 11) on R_E = logit c(s); returns whole-dataset log η_Ẽ.
    Sizes are ``P``'s, the networks and samplers seeded from ``seed``; ``compile``: SMODICE's
    loss (forward and backward) through ``torch.compile`` (c(s) stays eager: its gradient
    penalty's double backward does not compile, and the rest gains nothing). With
    ``checkpoints`` (a folder), each loop saves its state there every tenth of its steps
    (``state_discriminator.pt``, ``smodice.pt``); with ``resume``, continues from them exactly."""
    td = data.offline_td
    torch.manual_seed(seed)

    # 1. state discriminator c(s)
    disc = make_state_discriminator(td["expert_features"].shape[-1], hidden=tuple(P.disc_hidden))
    disc_loss = StateDiscriminatorLoss(disc, gradient_penalty=GRADIENT_PENALTY).to(device)
    feats = ["expert_features"]
    pairs = PairedSampler(
        TransitionSampler(
            data.expert_td, P.batch_size, keys=feats, with_initial=False, seed=seed, device=device
        ),
        TransitionSampler(
            td, P.batch_size, keys=feats, with_initial=False, seed=seed + 1, device=device
        ),
    )
    # foreach: the multi-tensor Adam, on the CPU the same numbers as the default loop, fewer calls
    disc_optim = torch.optim.Adam(disc_loss.parameters(), lr=P.lr, foreach=True)
    disc_resume = checkpointed(
        None if checkpoints is None else checkpoints / "state_discriminator.pt",
        resume,
        "state discriminator",
        P.state_disc_steps,
        modules={"loss": disc_loss},
        optimizers={"discriminator": disc_optim},
        generators={"expert": pairs.expert.generator, "offline": pairs.offline.generator},
    )

    def disc_update(step: int):
        out = disc_loss(pairs.sample())
        return optimize(out, [disc_optim], who="state discriminator", where=f"step {step}")

    disc_history = train_loop(
        disc_update,
        P.state_disc_steps,
        logger=logger,
        prefix="state_discriminator",
        desc="state discriminator",
        progress=progress,
        **disc_resume,
    )
    reward = expert_reward(disc, td, device)
    td.set(("next", "smodice_reward"), reward)  # R_E(s) of the transition's first state

    # 2. SMODICE's V_E (eq. 11-12 with R = R_E)
    value = make_value_network(
        data.obs_dim,
        1,
        stats=data.observation_stats,
        hidden=tuple(P.hidden),
        absorbing_key=data.absorbing_key,
    )
    smodice = SMODICELoss(value, divergence="kl", gamma=gamma).to(device)
    smodice.set_keys(reward="smodice_reward")
    keys = [*data.value_keys, ("next", "smodice_reward")]
    sampler = TransitionSampler(
        td,
        P.batch_size,
        keys=keys,
        initial_indices=data.initial_indices,
        initial_keys=data.initial_keys,
        seed=seed + 2,
        device=device,
    )
    smodice_optim = torch.optim.Adam(
        smodice.parameters(), lr=P.lr, weight_decay=VALUE_WEIGHT_DECAY, foreach=True
    )

    smodice_forward = compiled(smodice, enabled=compile, what="SMODICE")
    smodice_resume = checkpointed(
        None if checkpoints is None else checkpoints / "smodice.pt",
        resume,
        "SMODICE",
        P.smodice_steps,
        modules={"loss": smodice},
        optimizers={"value": smodice_optim},
        generators={"sampler": sampler.generator},
    )

    def smodice_update(step: int):
        out = smodice_forward(sampler.sample())
        return optimize(out, [smodice_optim], who="SMODICE", where=f"step {step}")

    smodice_history = train_loop(
        smodice_update,
        P.smodice_steps,
        logger=logger,
        prefix="smodice",
        desc="SMODICE",
        progress=progress,
        **smodice_resume,
    )
    log_weights = precompute_expert_log_weights(
        smodice, td.select(*keys), device=device, write=False
    )
    td.del_(("next", "smodice_reward"))
    return ExpertRatios.of(
        log_weights,
        reward,
        data,
        discriminator_history=disc_history,
        smodice_history=smodice_history,
    )


def fit_doi(
    data: TaskData,
    doi: DOIConfig,
    P: PresetConfig,
    *,
    gamma: float,
    seed: int,
    device: torch.device | str = "cpu",
    logger=None,
    progress: bool = True,
    checkpoint: Path,
    resume: bool = False,
    compile: bool = False,
) -> tuple[DOILoss, dict[str, list]]:
    """Stage 3, Algorithm 1, on ``data.offline_td`` with its ``expert_log_weight``: each
    iteration runs a few Adam steps of each phase on fresh batches (V_z: eq. 11 with R_z of
    eq. 14; q(z|s): Lemma 3.3; μ_z: the KL constraint), saving ``checkpoint`` every
    ``P.checkpoint_every`` iterations and at the end; with ``resume``, continues from it
    exactly; ``compile``: each phase's loss through ``torch.compile``. Returns the loss and the
    history."""
    loss = build_doi_loss(data, doi, P, gamma=gamma, seed=seed).to(device)
    sampler = TransitionSampler(
        data.offline_td,
        P.batch_size,
        keys=data.doi_keys,
        initial_indices=data.initial_indices,
        initial_keys=data.initial_keys,
        seed=seed,
        device=device,
    )
    rates = {"value": P.lr, "discriminator": P.skill_disc_lr, "multiplier": P.multiplier_lr}
    optimizers = {  # one Adam per phase with parameters (a fixed multiplier has none)
        term: torch.optim.Adam(
            params,
            lr=rates[term],
            weight_decay=VALUE_WEIGHT_DECAY if term == "value" else 0.0,
            foreach=True,
        )
        for term, params in loss.module_parameters().items()
        if params
    }
    phases = [(t, getattr(P.steps_per_phase, t)) for t in TERMS if t in optimizers]
    phase_loss = {  # the loss of one phase's terms
        term: compiled(partial(loss.compute, terms=(term,)), enabled=compile, what=f"DOI {term}")
        for term, _ in phases
    }
    doi_resume = checkpointed(
        checkpoint,
        resume,
        "DOI",
        P.doi_iterations,
        every=P.checkpoint_every,
        unit="iteration",
        modules={"loss": loss},
        optimizers=optimizers,
        generators={"sampler": sampler.generator},
    )

    def doi_iteration(step: int) -> dict[str, torch.Tensor]:
        """One iteration; its metrics: the metadata (φ_z, λ_z, η ℓ1, ...) of its first step,
        before any update, and each phase's last ``loss_<term>``."""
        metrics: dict[str, torch.Tensor] = {}
        for term, steps in phases:
            for _ in range(steps):
                out = optimize(
                    phase_loss[term](sampler.sample()),
                    [optimizers[term]],
                    who="DOI",
                    where=f"iteration {step + 1}",
                    hint="check the batch (expert_log_weight, actions at the bounds) and the "
                    "learning rates",
                )
                if not metrics:
                    metrics.update((k, v) for k, v in out.items() if not k.startswith("loss_"))
            if steps:
                metrics[f"loss_{term}"] = out.get(f"loss_{term}")
        return metrics

    history = train_loop(
        doi_iteration,
        P.doi_iterations,
        first=1,
        count="iteration",
        logger=logger,
        prefix="train",
        log_every=1,
        desc="DOI",
        progress=progress,
        postfix=doi_postfix,
        **doi_resume,
    )
    return loss, history


def doi_postfix(metrics: dict[str, torch.Tensor]) -> dict[str, str]:
    """The DOI bar's φ_z, λ_z (means over skills) and η ℓ1 on the batch."""
    return {
        "phi": f"{float(metrics['kl_estimate'].float().mean()):.3f}",
        "lam": f"{float(metrics['multiplier'].float().mean()):.3f}",
        "l1": f"{float(metrics['eta_l1']):.3f}",
    }


def fit_policy(
    data: TaskData,
    log_weights: torch.Tensor,
    P: PresetConfig,
    extraction: ExtractionConfig,
    *,
    seed: int,
    device: torch.device | str = "cpu",
    logger=None,
    progress: bool = True,
    checkpoint: Path | None = None,
    resume: bool = False,
) -> torch.nn.Module:
    """Stage 4, Lemma 3.2: weighted BC of a fresh π(a|s, z) (one network per skill, dropout
    while fitting) on the fixed log-weights ``[N, Z]`` of D_O's transitions (the s_abs rows
    after them are not transitions), with fused Adam cosine-annealed from ``preset.lr`` to 0;
    returns the actor in ``eval()`` mode. Never compiled: with dropout a compiled step is slower.
    With ``checkpoint``, saves the fit's state there every tenth of its steps; with ``resume``,
    continues from it exactly."""
    transitions = data.transitions_td
    torch.manual_seed(seed)
    actor = make_skill_actor(data, log_weights.shape[1], P.hidden, extraction).to(device)
    sampler = SkillWeightedSampler(  # B/|Z| rows per skill, drawn ∝ η_z^τ
        transitions,
        log_weights[: transitions.shape[0]],
        P.batch_size,
        keys=["observation", "action"],
        temperature=extraction.temperature,
        seed=seed,
        device=device,
    )
    actor.train()  # dropout while fitting
    bc_loss = WeightedBCLoss(actor).to(device)
    optimizer = torch.optim.Adam(bc_loss.parameters(), lr=P.lr, fused=True)  # 3x faster on CPU
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(P.bc_steps, 1))
    bc_resume = checkpointed(
        checkpoint,
        resume,
        "policy extraction",
        P.bc_steps,
        modules={"actor": actor},
        optimizers={"actor": optimizer},
        schedulers={"actor": schedule},
        generators={"sampler": sampler.generator},
    )

    def bc_update(step: int) -> dict[str, torch.Tensor]:
        rate = optimizer.param_groups[0]["lr"]  # this step's learning rate
        out = bc_loss(sampler.sample())
        out = optimize(out, [optimizer], who="policy extraction", where=f"step {step}")
        schedule.step()
        return {"loss_actor": out["loss_actor"], "lr": torch.tensor(rate)}

    train_loop(
        bc_update,
        P.bc_steps,
        logger=logger,
        prefix="extraction",
        desc="policy extraction",
        progress=progress,
        **bc_resume,
    )
    return actor.eval()


def checkpointed(
    path: Path | None,
    resume: bool,
    what: str,
    steps: int,
    *,
    every: int | None = None,
    unit: str = "step",
    **state,
) -> dict:
    """:func:`train_loop`'s ``start``, ``history`` and ``after_step`` for a stage loop whose
    :class:`Checkpoint` (``state``: its modules, optimisers, schedulers, generators) is saved to
    ``path`` after every ``every`` steps (default ``steps // CHECKPOINTS_PER_STAGE``) and after
    the last, and loaded first when ``resume`` (``"<what> resumed at <unit> <k>/<steps>"``);
    without ``path``, none (the loop starts at 0 and saves nothing)."""
    if path is None:
        return {}
    checkpoint = Checkpoint(path, **state)
    if resume and checkpoint.load():
        print(f"{what} resumed at {unit} {checkpoint.step}/{steps}")
    every = max(1, steps // CHECKPOINTS_PER_STAGE if every is None else every)

    def save(done: int) -> None:
        if done % every == 0 or done == steps:
            checkpoint.save(done)

    return {"start": checkpoint.step, "history": checkpoint.history, "after_step": save}


# ------------------------------------------------------------------------------- the outputs
def write_outputs(
    cfg: DOIRecipeConfig,
    out_dir: Path,
    task: Task,
    data: TaskData,
    ratios: ExpertRatios,
    log_eta: torch.Tensor,
    loss: DOILoss | None,
    history: dict[str, list] | None,
    actor: torch.nn.Module,
    evaluation,
    logger,
    device,
) -> RunMetrics:
    """Stage 6: the plots, ``history.json`` (DOI), the task's pictures and videos, the exported
    policies and the logger's last entries; returns the run's ``metrics.json`` record (the
    caller adds the timings and writes it)."""
    offline = skill_weight_report(log_eta, ratios.log_weights, data)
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
    smodice = cfg.method == "smodice"
    record = RunMetrics(  # keys the task does not report (None) stay out of metrics.json
        epsilon=0.0 if smodice else cfg.epsilon,
        num_skills=cfg.num_skills,
        diversity_scale=None if smodice else cfg.diversity_scale,
        seed=cfg.seed,
        preset=cfg.preset.name,
        method="smodice" if smodice else None,
        eta_l1_distance=offline["eta_l1_distance"],
        sf_l2_distance=ev.get("sf_l2_distance"),
        return_pct_expert=ev["return_pct_expert"],
        base_height_std=ev.get("base_height_std"),
        kl_estimate=offline["kl_estimate_dataset"],
        kl_estimate_batch=None if history is None else history["kl_estimate"][-1],
        multiplier=None if loss is None else [float(x) for x in loss.multiplier.detach().cpu()],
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
    what = "η_Ẽ (SMODICE)" if smodice else "η_z"
    title = f"{what} over D_O by {{}}" + ("" if smodice else f" (ε = {cfg.epsilon})")
    expert_mass = None if smodice else ratios.info["eta_mass_by_source"]
    plots = {
        "eta_by_source": plot_source_mass(
            offline["eta_mass_by_source"],
            out_dir / "plots" / "eta_by_source.png",
            expert_mass=expert_mass,
            title=title.format("source"),
        )
    }
    if "eta_mass_by_behavior" in offline:  # data collected with behaviour labels
        plots["eta_by_behavior"] = plot_source_mass(
            offline["eta_mass_by_behavior"],
            out_dir / "plots" / "eta_by_behavior.png",
            expert_mass=None if smodice else ratios.info.get("expert_eta_mass_by_behavior"),
            title=title.format("behaviour"),
        )
    if history is not None:
        plots["training"] = plot_training(history, cfg.epsilon, out_dir / "plots" / "training.png")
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
    if logger is not None:
        scalars = {"eta_l1_distance": float(record.eta_l1_distance)}
        scalars.update(evaluation.scalars if evaluation else {})
        step = 0 if history is None else history["iteration"][-1]
        for key, value in scalars.items():
            logger.log_scalar(f"eval/{key}", value, step=step)
        log_files(logger, plots, videos)
        close_logger(logger)
    return record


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
        f"SMODICE on {task.title or task.name}: one policy on η_Ẽ"
        if metrics.get("method") == "smodice"
        else f"DOI on {task.title or task.name}: ε = {metrics['epsilon']}, "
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
