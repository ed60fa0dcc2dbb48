"""Stage 4 of the DOI pipeline, shared by the recipes: the skill policy and its extraction."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from doi_torchrl.config import ExtractionConfig, PresetConfig
from doi_torchrl.data.sampling import SkillWeightedSampler
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.models import make_actor
from doi_torchrl.trainers.extraction import extract_policy

__all__ = ["make_skill_actor", "train_policy"]


def make_skill_actor(
    data: TaskData, num_skills: int, hidden: Sequence[int], extraction: ExtractionConfig
) -> torch.nn.Module:
    """π(a|s, z), one network per skill on the task's ``policy_observation`` (default: all of
    it), in ``eval()`` mode (no dropout: how it acts)."""
    obs = data.policy_observation
    obs_indices = None if obs is None else [int(i) for i in obs]
    return make_actor(
        data.obs_dim,
        data.action_dim,
        num_skills,
        stats=data.observation_stats,
        hidden=tuple(hidden),
        obs_indices=obs_indices,
        per_skill=True,
        dropout=extraction.dropout,
    ).eval()


def train_policy(
    data: TaskData,
    log_weights: torch.Tensor,
    preset: PresetConfig,
    extraction: ExtractionConfig,
    *,
    device: torch.device | str = "cpu",
    seed: int = 0,
    logger: Any = None,
    progress: bool = True,
) -> torch.nn.Module:
    """Weighted BC of a fresh π(a|s, z) on fixed log-weights ``[N, Z]`` (Lemma 3.2; s_abs rows
    after ``N`` are left out), seeded by ``seed``; returns the actor in ``eval()`` mode."""
    transitions = data.transitions_td
    log_weights = log_weights[: transitions.shape[0]]
    torch.manual_seed(seed)
    actor = make_skill_actor(data, log_weights.shape[1], preset.hidden, extraction).to(device)
    sampler = SkillWeightedSampler(
        transitions,
        log_weights,
        preset.batch_size,
        keys=["observation", "action"],
        temperature=extraction.temperature,
        seed=seed,
        device=device,
    )
    actor.train()  # dropout while fitting
    extract_policy(actor, sampler, preset.bc_steps, lr=preset.lr, progress=progress, logger=logger)
    return actor.eval()
