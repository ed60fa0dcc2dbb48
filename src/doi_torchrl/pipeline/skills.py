"""Stages 3-4 of the DOI pipeline: DOI (Algorithm 1's loop) and skill-policy extraction.

DOI runs as ratios only (``actor_network=None``): its output is η_z(s, a) for every transition
of D_O. The skill policy is then fitted once to those fixed weights
(:mod:`doi_torchrl.trainers.extraction`, Lemma 3.2), which is both cheaper than fitting π during
the alternation and robust to the early, still-symmetric weights.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.data.task_data import DOI_KEYS, TaskData, with_absorbing
from doi_torchrl.metrics import eta_l1_distance, kl_estimate, weight_diagnostics
from doi_torchrl.metrics.behavior import behavior_diagnostics
from doi_torchrl.models import make_skill_discriminator, make_value_network
from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.functional import EXPERT_LOG_WEIGHT_FLOOR, normalize_log_weights
from doi_torchrl.pipeline.expert import absorbing_mass, source_mass

__all__ = [
    "build_doi_loss",
    "dataset_skill_log_weights",
    "doi_loss_from_config",
    "skill_weight_report",
]


def build_doi_loss(
    data: TaskData,
    *,
    num_skills: int,
    epsilon: float,
    gamma: float,
    diversity_scale: float,
    ensemble_size: int,
    info_gain_coef: float,
    fixed_multiplier: float | None,
    hidden: tuple[int, ...],
    disc_hidden: tuple[int, ...],
    seed: int = 0,
) -> DOILoss:
    """V_z (one network, |Z| outputs) and q(z|s) on ``"skill_features"``; no actor.

    With absorbing states V_z reads the flag, and so does q(z|s) (the last entry of
    ``"skill_features"``): s_abs is a state of the augmented MDP like any other, so q learns
    which skills reach it (Lemma 3.3's q(z|s_abs) ∝ η_z(s_abs)) rather than being held uniform
    there, and the value pass solves the augmented MDP's own dual."""
    torch.manual_seed(seed)
    value = make_value_network(
        data.obs_dim,
        num_skills,
        stats=data.observation_stats,
        hidden=hidden,
        absorbing_key=data.absorbing_key,
    )
    q_dim = data.offline_td["skill_features"].shape[-1]
    discriminator = make_skill_discriminator(q_dim, num_skills, hidden=disc_hidden)
    return DOILoss(
        value,
        None,
        discriminator,
        num_skills=num_skills,
        epsilon=epsilon,
        gamma=gamma,
        diversity_scale=diversity_scale,
        ensemble_size=ensemble_size,
        info_gain_coef=info_gain_coef,
        fixed_multiplier=fixed_multiplier,
    )


def doi_loss_from_config(data: TaskData, cfg: Any) -> DOILoss:
    """:func:`build_doi_loss` with the settings of a run's typed config (a recipe's
    ``DOIRecipeConfig`` / ``DOISolo12Config``): the loss a run trains and a study reloads."""
    return build_doi_loss(
        data,
        num_skills=cfg.num_skills,
        epsilon=cfg.epsilon,
        gamma=cfg.gamma,
        diversity_scale=cfg.diversity_scale,
        ensemble_size=cfg.ensemble_size,
        info_gain_coef=cfg.info_gain_coef,
        fixed_multiplier=cfg.fixed_multiplier,
        hidden=tuple(cfg.preset.hidden),
        disc_hidden=tuple(cfg.preset.disc_hidden),
        seed=cfg.seed,
    )


@torch.no_grad()
def dataset_skill_log_weights(
    loss: DOILoss, td: TensorDictBase, *, device: Any = "cpu", chunk_size: int = DEFAULT_CHUNK_SIZE
) -> torch.Tensor:
    """log η_z ``[N, Z]`` over the whole of D_O, each column normalised with one logsumexp
    (``mean(exp(.)) == 1`` per skill). A working copy with absorbing states gives
    ``[N + K, Z]`` (its flags are read too), normalised over all its rows."""
    loss = loss.to(device)
    chunks = []
    for chunk in td.select(*with_absorbing(DOI_KEYS, td)).split(chunk_size):
        chunks.append(loss.log_weights(chunk.to(device)).cpu())
    return torch.cat(normalize_log_weights(chunks))


def skill_weight_report(
    log_eta: torch.Tensor, log_eta_expert: torch.Tensor, data: TaskData
) -> dict[str, Any]:
    """Whole-dataset offline metrics: η ℓ1 distance, φ_z (Lemma 3.4), ESS, mass by source, and
    per skill the mass by behaviour and before falls and the weighted mean base height
    (:func:`~doi_torchrl.metrics.behavior.behavior_diagnostics`).

    With absorbing states (``log_eta`` ``[N + K, Z]``) φ_z is the dual's, over all rows; every
    per-transition entry reads D_O's N transitions with η_z renormalised on them (mean 1), and
    ``eta_mass_absorbing`` ``[Z]`` is each skill's share on the s_abs rows."""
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
        # eta_mass_by_behavior (labelled data only), eta_mass_before_fall, weighted_data_height
        **behavior_diagnostics(eta, data.offline.td),
    }
    absorbing = absorbing_mass(log_eta.exp(), data)
    if absorbing is not None:
        report["eta_mass_absorbing"] = absorbing
    if not all(math.isfinite(x) for x in report["kl_estimate_dataset"]):
        raise FloatingPointError("non-finite whole-dataset KL estimate")
    return report
