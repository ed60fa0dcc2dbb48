"""Stages shared by ``recipes/doi.py`` (every task), ``recipes/smodice_solo12.py`` and
``recipes/extraction_study.py``, on the typed config (:mod:`doi_torchrl.config`).

They build exactly the same data and expert ratios for one task (so the recipes share one
expert-ratio cache), the same policy network and extraction, and evaluate in the same env with
the same seeds.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import torch

from doi_torchrl.config import ExtractionConfig
from doi_torchrl.models import ActorAverage, _actor_net, make_actor
from doi_torchrl.pipeline.data import TaskData, build_task_data
from doi_torchrl.pipeline.expert import ExpertRatios, train_expert_ratios

__all__ = [
    "actor_from_config",
    "task_data",
    "data_dir_from_config",
    "expert_cache_dir",
    "evaluate_from_config",
    "expert_stage",
    "train_policy",
]


def data_dir_from_config(cfg: Any) -> Path:
    """``cfg.data_dir`` or the shared cache ``outputs/data/solo12-<data preset>-s<data_seed>``."""
    from doi_torchrl.tasks.solo12 import default_data_dir

    return Path(cfg.data_dir or default_data_dir(cfg.preset.data_preset, cfg.data_seed))


#: Where expert ratios of datasets in a user's own ``data_dir`` are cached (that folder is only
#: ever read); the project's own data caches keep theirs in ``<data_dir>/cache``.
EXTERNAL_EXPERT_CACHE = Path("outputs") / "cache" / "expert_ratios"


def expert_cache_dir(data_dir: Path) -> Path:
    """``<data_dir>/cache`` for a data cache the project made (it holds
    :data:`~doi_torchrl.collect.CACHE_MARKER`); for a folder of the user's, a folder under
    :data:`EXTERNAL_EXPERT_CACHE` named after the folder's resolved path and its cards' sizes and
    modification times, so a user's data folder is never written to."""
    from doi_torchrl.collect import CACHE_MARKER

    data_dir = Path(data_dir)
    if (data_dir / CACHE_MARKER).exists():
        return data_dir / "cache"
    stamp = [str(data_dir.resolve())]
    for card in sorted(data_dir.glob("*/metadata.json")):
        st = card.stat()
        stamp.append(f"{card.parent.name}:{st.st_size}:{st.st_mtime_ns}")
    return EXTERNAL_EXPERT_CACHE / hashlib.sha256("|".join(stamp).encode()).hexdigest()[:16]


def task_data(task: Any, *, absorbing_states: bool = False) -> TaskData:
    """The working copy of a :class:`~doi_torchrl.tasks.Task`'s datasets (with its statistics);
    ``absorbing_states``: as :func:`~doi_torchrl.pipeline.data.build_task_data`."""
    data = build_task_data(
        task.expert,
        task.offline,
        task.expert_features,
        task.skill_features,
        keep_keys=task.keep_keys,
        env_options=dict(task.env_options),
        expert_path=task.expert_path,
        offline_path=task.offline_path,
        absorbing_states=absorbing_states,
    )
    data.task = task
    if task.stats is not None:
        task.stats(data)
    return data


def expert_stage(
    cfg: Any,
    device: torch.device,
    logger: Any = None,
    *,
    skill_features: bool = True,
    task: Any = None,
) -> tuple[TaskData, ExpertRatios]:
    """The task's datasets with the projections Π (with absorbing states where D_O terminates,
    unless ``cfg.absorbing_states`` is false), then c(s) and SMODICE's log η_Ẽ (cached in the
    task's ``cache_dir``), written into the offline working copy as ``"expert_log_weight"``.

    ``task``: a :class:`~doi_torchrl.tasks.Task` (default: the SOLO12 task of ``cfg``)."""
    if task is None:
        from doi_torchrl.tasks.solo12 import solo12_task

        task = solo12_task(cfg, device, skill_features=skill_features)
    elif not skill_features:
        task = dataclasses.replace(task, skill_features=[])
    p = cfg.preset
    data = task_data(task, absorbing_states=cfg.absorbing_states)
    ratios = train_expert_ratios(
        data,
        batch_size=p.batch_size,
        disc_steps=p.state_disc_steps,
        smodice_steps=p.smodice_steps,
        gamma=cfg.gamma,
        hidden=tuple(p.hidden),
        disc_hidden=tuple(p.disc_hidden),
        lr=p.lr,
        seed=cfg.data_seed,
        device=device,
        cache_dir=task.cache_dir,
        logger=logger,
        progress=cfg.progress,
    )
    data.offline_td.set("expert_log_weight", ratios.log_weights)
    return data, ratios


def actor_from_config(
    cfg: Any,
    data: TaskData,
    num_skills: int,
    *,
    phase_clock: bool = True,
    components: int = 1,
    per_skill: bool = False,
    extraction: ExtractionConfig | None = None,
    member: bool = False,
) -> torch.nn.Module:
    """π(a|s, z) on the full observation, on the task's ``policy_observation`` indices, or
    without the trailing gait-phase clock; a ``components``-Gaussian mixture head if > 1; one
    network per skill with ``per_skill``. ``extraction`` (an :class:`ExtractionConfig`) gives
    those three settings instead (the network that config trains, e.g. to load its weights);
    with ``extraction.combine="average"`` that is an :class:`~doi_torchrl.models.ActorAverage`
    of ``extraction.select`` such actors (``member=True``: one of them, as BC fits it)."""
    if extraction is not None:
        phase_clock = extraction.phase_clock
        components = extraction.components
        per_skill = extraction.per_skill_networks
        if not member and extraction.combine == "average" and extraction.select > 1:
            return ActorAverage(
                [
                    actor_from_config(cfg, data, num_skills, extraction=extraction, member=True)
                    for _ in range(extraction.select)
                ]
            )
    obs_indices = None
    task = getattr(data, "task", None)
    if task is not None and task.policy_observation is not None:
        obs_indices = [int(i) for i in task.policy_observation]
    elif not phase_clock and "phase" in data.offline.observation_keys:
        if data.offline.observation_keys[-1] != "phase":
            raise ValueError("the gait-phase clock must be the last observation key to drop it")
        obs_indices = list(range(data.obs_dim - 2))
    return make_actor(
        data.obs_dim,
        data.action_dim,
        num_skills,
        stats=data.observation_stats,
        hidden=tuple(cfg.preset.hidden),
        obs_indices=obs_indices,
        components=components,
        per_skill=per_skill,
    )


def train_policy(
    cfg: Any,
    data: TaskData,
    log_weights: torch.Tensor,
    device: torch.device,
    extraction: ExtractionConfig,
    *,
    seed: int = 0,
    logger: Any = None,
) -> torch.nn.Module:
    """Weighted BC of a fresh π(a|s, z) on fixed log-weights ``[N, Z]`` (Lemma 3.2), as
    ``extraction`` says. ``log_weights`` may hold the working copy's s_abs rows after D_O's N
    transitions (``[N + K, Z]``): BC reads rows ``[:N]``, renormalised over them.

    ``extraction.select > 1``: fit ``select`` policies (seeds ``seed + 1000 k``) on a random
    ``1 − held_out`` of D_O and score each by its held-out η-weighted log-likelihood
    (:func:`~doi_torchrl.trainers.extraction.held_out_log_likelihood`). ``extraction.combine``:
    ``"best"`` keeps the highest-scoring one (model selection with offline data only), for each
    skill separately with ``extraction.per_skill_networks`` (its own held-out term
    ``E[η_z log π(a|s, z)]``, since the skills' networks share nothing); ``"average"`` keeps them
    all as an :class:`~doi_torchrl.models.ActorAverage` (each skill acts by the mean of its
    candidates' deterministic actions). Either way the scores are ``actor.selection_scores``.
    """
    from doi_torchrl.trainers.extraction import held_out_log_likelihood

    # D_O's transitions only: the s_abs rows of a working copy with absorbing states have no
    # action to imitate (weight 0, never sampled)
    transitions = data.transitions_td
    log_weights = log_weights[: transitions.shape[0]]
    select, held_out = extraction.select, extraction.held_out
    if select <= 1:
        return _fit_policies(cfg, data, log_weights, device, extraction, [seed], logger)[0]
    gen = torch.Generator().manual_seed(seed)
    held = torch.rand(log_weights.shape[0], generator=gen) < held_out
    rows = held.nonzero().squeeze(1)
    train_weights = log_weights.masked_fill(held.unsqueeze(1), float("-inf"))
    per_skill = extraction.per_skill_networks
    seeds = [seed + 1000 * k for k in range(select)]
    candidates = _fit_policies(cfg, data, train_weights, device, extraction, seeds, logger)
    scores = [
        held_out_log_likelihood(
            actor, transitions, log_weights, rows, device=device, per_skill=per_skill
        )
        for actor in candidates
    ]
    if extraction.combine == "average":  # a deep ensemble of every candidate
        actor = ActorAverage(candidates)
    else:
        actor = best_candidate(candidates, scores)
    actor.selection_scores = scores  # held-out log-likelihood of every candidate (per skill)
    return actor


def best_candidate(candidates: list, scores: list) -> torch.nn.Module:
    """The highest-scoring of ``candidates`` (actors of :func:`train_policy`'s fits, ``scores``
    their held-out log-likelihoods). Per-skill scores (lists, one network per skill): for each
    skill its best candidate's member, gathered in the first candidate (which is modified)."""
    select = len(candidates)
    if not isinstance(scores[0], list):  # one network for all skills: keep the best candidate
        return candidates[max(range(select), key=lambda k: scores[k])]
    best = candidates[0]  # independent networks: each skill keeps its best candidate's member
    body = _skill_networks(best)
    for z in range(len(scores[0])):
        k = max(range(select), key=lambda k, z=z: scores[k][z])
        body.copy_member(z, _skill_networks(candidates[k]))
    return best


def _skill_networks(actor: torch.nn.Module):
    """The :class:`~doi_torchrl.models.SkillEnsembleMLP` of an actor built with one network per
    skill (``actor_from_config(..., per_skill=True)``)."""
    return _actor_net(actor).body


def _fit_policies(cfg, data, log_weights, device, extraction: ExtractionConfig, seeds, logger):
    """One BC fit per seed: the seed sets the fit's initialisation (and its sampler's stream).
    With one network per skill in ``"sample"`` mode all fits train at once, as one stack of
    F·Z networks fed F·B rows a step (``SkillWeightedSampler(fits=F)``), each fit's own B rows
    through its own networks: F fits for the Python overhead of one. Otherwise one at a time."""
    from doi_torchrl.trainers.extraction import SkillWeightedSampler, extract_policy

    crn = extraction.common_random_numbers
    num_skills = log_weights.shape[1]
    actors = []
    for seed in seeds:  # each fit's initialisation, as a fit of its own would start
        torch.manual_seed(seed)
        actor = actor_from_config(cfg, data, num_skills, extraction=extraction, member=True)
        if crn and extraction.per_skill_networks:  # one initialisation for every skill
            _skill_networks(actor).broadcast_member(0)
        actors.append(actor.to(device))
    together = extraction.per_skill_networks and extraction.mode == "sample" and len(seeds) > 1
    pairs = zip(actors, seeds, strict=True)
    groups = [(actors, seeds[0])] if together else [([actor], s) for actor, s in pairs]
    for group, seed in groups:
        fits = len(group)
        if fits == 1:
            trained = group[0]
        else:  # network f·Z + z of the stack is fit f's network of skill z
            trained = actor_from_config(
                cfg, data, fits * num_skills, extraction=extraction, member=True
            ).to(device)
            for f, actor in enumerate(group):
                _skill_networks(trained).copy_members(
                    _skill_networks(actor), f * num_skills, 0, num_skills
                )
        sampler = SkillWeightedSampler(
            data.transitions_td,
            log_weights,
            cfg.preset.batch_size,
            keys=["observation", "action"],
            mode=extraction.mode,
            temperature=extraction.temperature,
            seed=seed,
            device=device,
            common_random_numbers=crn,
            fits=fits,
        )
        extract_policy(
            trained,
            sampler,
            cfg.preset.bc_steps,
            lr=cfg.preset.lr,
            lr_schedule=extraction.lr_schedule,
            progress=cfg.progress,
            averaging=extraction.averaging,
            ema_decay=extraction.ema_decay,
            swa_start=extraction.swa_start,
            logger=logger,
        )
        if fits > 1:
            for f, actor in enumerate(group):
                _skill_networks(actor).copy_members(
                    _skill_networks(trained), 0, f * num_skills, num_skills
                )
    return actors


def evaluate_from_config(
    cfg: Any, data: TaskData, actor: torch.nn.Module, num_skills: int, device: torch.device
):
    """SOLO12's evaluation (:func:`doi_torchrl.tasks.solo12.evaluate_solo12`) in the env the data
    was collected in, against the scripted reference gait: ``(EvaluationResult, make_env)``."""
    from doi_torchrl.tasks.solo12 import evaluate_solo12, solo12_make_env

    make_env = solo12_make_env(data.env_options, device)
    return evaluate_solo12(cfg, data, actor, num_skills, make_env), make_env
