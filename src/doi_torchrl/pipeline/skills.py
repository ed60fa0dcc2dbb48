"""The skills of the recipe's stages 3-4: DOI's loss as ratios only (no actor,
:func:`build_doi_loss`), η_z(s, a) for every transition of D_O (:func:`dataset_skill_log_weights`)
and their report (:func:`skill_weight_report`), and the skill policy π(a|s, z) fitted to them
afterwards (:func:`make_skill_actor`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.config import DOIConfig, ExtractionConfig, PresetConfig
from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.data.task_data import DOI_KEYS, TaskData, with_absorbing
from doi_torchrl.metrics import eta_l1_distance, kl_estimate, weight_diagnostics
from doi_torchrl.metrics.behavior import behavior_diagnostics
from doi_torchrl.models import make_actor, make_skill_discriminator, make_value_network
from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.functional import EXPERT_LOG_WEIGHT_FLOOR, normalize_log_weights
from doi_torchrl.pipeline.expert import absorbing_mass, source_mass

__all__ = [
    "build_doi_loss",
    "dataset_skill_log_weights",
    "make_skill_actor",
    "skill_weight_report",
]


def build_doi_loss(
    data: TaskData, doi: DOIConfig, preset: PresetConfig, *, gamma: float, seed: int = 0
) -> DOILoss:
    """V_z (|Z| outputs, ``preset.hidden``) and q(z|s) on ``"skill_features"``
    (``preset.disc_hidden``, whose last entry is the absorbing flag when there is one) with
    ``doi``'s settings, no actor, initialised from ``seed``."""
    torch.manual_seed(seed)
    value = make_value_network(
        data.obs_dim,
        doi.num_skills,
        stats=data.observation_stats,
        hidden=tuple(preset.hidden),
        absorbing_key=data.absorbing_key,
    )
    q_dim = data.offline_td["skill_features"].shape[-1]
    discriminator = make_skill_discriminator(
        q_dim, doi.num_skills, hidden=tuple(preset.disc_hidden)
    )
    return DOILoss(
        value,
        None,
        discriminator,
        num_skills=doi.num_skills,
        epsilon=doi.epsilon,
        gamma=gamma,
        diversity_scale=doi.diversity_scale,
        ensemble_size=doi.ensemble_size,
        info_gain_coef=doi.info_gain_coef,
        fixed_multiplier=doi.fixed_multiplier,
    )


@torch.no_grad()
def dataset_skill_log_weights(
    loss: DOILoss, td: TensorDictBase, *, device: Any = "cpu", chunk_size: int = DEFAULT_CHUNK_SIZE
) -> torch.Tensor:
    """log η_z ``[N, Z]`` (``[N + K, Z]`` with absorbing states) over the whole of ``td``, each
    column normalised with one logsumexp (``mean(exp(.)) == 1``)."""
    loss = loss.to(device)
    parts = td.select(*with_absorbing(DOI_KEYS, td)).split(chunk_size)
    return torch.cat(normalize_log_weights([loss.log_weights(c.to(device)).cpu() for c in parts]))


def skill_weight_report(
    log_eta: torch.Tensor, log_eta_expert: torch.Tensor, data: TaskData
) -> dict[str, Any]:
    """Whole-dataset metrics: η ℓ1, φ_z (Lemma 3.4, over all rows), ESS, mass by source and
    behaviour (:func:`~doi_torchrl.metrics.behavior.behavior_diagnostics`) over D_O's N
    transitions (η_z renormalised on them), and ``eta_mass_absorbing`` with absorbing states."""
    n = data.transitions_td.shape[0]
    phi = kl_estimate(log_eta, log_eta_expert.clamp_min(EXPERT_LOG_WEIGHT_FLOOR))
    if data.absorbing:
        eta = torch.cat(normalize_log_weights([log_eta[:n]])).exp()
    else:
        eta = log_eta.exp()
    report = {
        "eta_l1_distance": float(eta_l1_distance(eta)),
        "kl_estimate_dataset": [float(x) for x in phi],
        "eta_mass_by_source": source_mass(eta, data.transitions_td["source"], data.source_names),
        "weights": weight_diagnostics(eta),
        **behavior_diagnostics(eta, data.offline.td),
    }
    absorbing = absorbing_mass(log_eta.exp(), data)
    if absorbing is not None:
        report["eta_mass_absorbing"] = absorbing
    if not all(math.isfinite(x) for x in report["kl_estimate_dataset"]):
        raise FloatingPointError("non-finite whole-dataset KL estimate")
    return report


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
