"""Stages shared by ``recipes/doi.py`` (every task), ``recipes/smodice_solo12.py`` and
``recipes/extraction_study.py``, on the typed config (:mod:`doi_torchrl.config`).

They build exactly the same data and expert ratios for one task (so the recipes share one
expert-ratio cache), the same policy network and extraction, and evaluate in the same env with
the same seeds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Any

import torch

from doi_torchrl.config import ExtractionConfig
from doi_torchrl.models import make_actor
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
    :data:`~doi_torchrl.collect.CACHE_MARKER`) and may write to; for a folder of the user's or a
    read-only cache, a folder under
    :data:`EXTERNAL_EXPERT_CACHE` named after the folder's resolved path and its cards' sizes and
    modification times, so a user's data folder is never written to."""
    from doi_torchrl.collect import CACHE_MARKER

    data_dir = Path(data_dir)
    if (data_dir / CACHE_MARKER).exists() and os.access(data_dir, os.W_OK):
        return data_dir / "cache"  # (a read-only cache is treated as the user's folder)
    stamp = [str(data_dir.resolve())]
    # hidden folders are staging or replaced copies of a dataset, not datasets
    for card in sorted(c for c in data_dir.glob("*/metadata.json") if c.parent.name[0] != "."):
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
    cfg: Any, data: TaskData, num_skills: int, extraction: ExtractionConfig
) -> torch.nn.Module:
    """The skill policy π(a|s, z) that extraction fits: one network per skill
    (``make_actor(per_skill=True, dropout=extraction.dropout)``) on the full observation, or on
    the task's ``policy_observation`` indices, with the preset's hidden widths; in ``eval()``
    mode (no dropout: how it acts)."""
    task = getattr(data, "task", None)
    obs_indices = None
    if task is not None and task.policy_observation is not None:
        obs_indices = [int(i) for i in task.policy_observation]
    return make_actor(
        data.obs_dim,
        data.action_dim,
        num_skills,
        stats=data.observation_stats,
        hidden=tuple(cfg.preset.hidden),
        obs_indices=obs_indices,
        per_skill=True,
        dropout=extraction.dropout,
    ).eval()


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
    ``extraction`` says, on all of D_O. ``log_weights`` may hold the working copy's s_abs rows
    after D_O's N transitions (``[N + K, Z]``): BC reads rows ``[:N]``, renormalised over them
    (the s_abs rows have no action to imitate). ``seed`` sets the initialisation, the dropout
    masks and the sampler's stream. Returns the actor in ``eval()`` mode."""
    from doi_torchrl.trainers.extraction import SkillWeightedSampler, extract_policy

    transitions = data.transitions_td
    log_weights = log_weights[: transitions.shape[0]]
    torch.manual_seed(seed)
    actor = actor_from_config(cfg, data, log_weights.shape[1], extraction).to(device)
    sampler = SkillWeightedSampler(
        transitions,
        log_weights,
        cfg.preset.batch_size,
        keys=["observation", "action"],
        temperature=extraction.temperature,
        seed=seed,
        device=device,
    )
    actor.train()  # dropout while fitting
    extract_policy(
        actor,
        sampler,
        cfg.preset.bc_steps,
        lr=cfg.preset.lr,
        progress=cfg.progress,
        logger=logger,
    )
    return actor.eval()


def evaluate_from_config(
    cfg: Any, data: TaskData, actor: torch.nn.Module, num_skills: int, device: torch.device
):
    """SOLO12's evaluation (:func:`doi_torchrl.tasks.solo12.evaluate_solo12`) in the env the data
    was collected in, against the scripted reference gait: ``(EvaluationResult, make_env)``."""
    from doi_torchrl.tasks.solo12 import evaluate_solo12, solo12_make_env

    make_env = solo12_make_env(data.env_options, device)
    return evaluate_solo12(cfg, data, actor, num_skills, make_env), make_env
