"""Stages shared by ``recipes/doi.py`` (every task), ``recipes/smodice_solo12.py`` and
``recipes/extraction_study.py``, on the typed config (:mod:`doi_torchrl.config`).

They build exactly the same data and expert ratios for one task (so the recipes share one
expert-ratio cache) and the same policy network and extraction. A stage reads the task only
through the working copy it builds (:class:`~doi_torchrl.data.task_data.TaskData`).
"""

from __future__ import annotations

from typing import Any

import torch

from doi_torchrl.config import ExtractionConfig
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.models import make_actor
from doi_torchrl.pipeline.expert import ExpertRatios, train_expert_ratios
from doi_torchrl.trainers.extraction import SkillWeightedSampler, extract_policy

__all__ = ["actor_from_config", "expert_stage", "train_policy"]


def expert_stage(
    cfg: Any,
    device: torch.device,
    task: Any,
    logger: Any = None,
    *,
    skill_features: bool = True,
) -> tuple[TaskData, ExpertRatios]:
    """``task``'s working copy with the projections Π (:meth:`~doi_torchrl.tasks.Task.data`;
    absorbing states where D_O terminates, unless ``cfg.absorbing_states`` is false; no skill
    projection with ``skill_features=False``), then c(s) and SMODICE's log η_Ẽ (cached in the
    task's ``cache_dir``), written into the offline working copy as ``"expert_log_weight"``."""
    p = cfg.preset
    data = task.data(absorbing_states=cfg.absorbing_states, skill_features=skill_features)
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
    obs_indices = None
    if data.policy_observation is not None:
        obs_indices = [int(i) for i in data.policy_observation]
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
