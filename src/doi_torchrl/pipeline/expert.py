"""Stages 1-2 of the DOI pipeline: the state discriminator c(s) and SMODICE's expert ratios
log η_Ẽ(s, a) for every transition of D_O, cached under a key of all they depend on (not ε)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from doi_torchrl.config import PresetConfig
from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.data.sampling import PairedSampler, TransitionSampler
from doi_torchrl.data.stamp import dataset_stamp
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.device import numerics_signature
from doi_torchrl.io import atomic_save_torch, load_torch
from doi_torchrl.metrics.behavior import behavior_diagnostics
from doi_torchrl.models import make_state_discriminator, make_value_network
from doi_torchrl.objectives import SMODICELoss, StateDiscriminatorLoss
from doi_torchrl.threads import current_governor
from doi_torchrl.trainers import precompute_expert_log_weights, train_loss

__all__ = ["EXPERT_BEHAVIOR_KEYS", "ExpertRatios", "train_expert_ratios"]

#: R_E = log c/(1-c) is clipped to ±this before SMODICE (guards the dual's exp).
_REWARD_CLIP = 20.0


def _collection_hash(card: Any) -> str | None:
    collection = card.extra.get("collection")
    return collection.get("config_hash") if isinstance(collection, dict) else None


def _cache_key(data: TaskData, settings: dict[str, Any]) -> str:
    card, expert = data.offline.card, data.expert.card
    task = getattr(data, "task", None)  # the datasets' files, by content (data.stamp)
    refs = [getattr(task, "expert_path", None), getattr(task, "offline_path", None)]
    blob = json.dumps(
        {
            "offline": [card.num_transitions, card.seed, _collection_hash(card)],
            "expert": [expert.num_transitions, expert.seed, _collection_hash(expert)],
            "content": [dataset_stamp(r) if r is not None else None for r in refs],
            "settings": settings,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _thread_changes() -> int:
    """How often the thread policy changed torch's thread count (ratios computed across a
    change are not what the cache key's thread count computes)."""
    governor = current_governor()
    return 0 if governor is None else governor.changes


def source_mass(weights: torch.Tensor, source: torch.Tensor, names: list[str]) -> dict[str, Any]:
    """Share of the total weight per data source; ``weights`` ``[N, K]`` → ``{name: [K]}``."""
    total = weights.sum(0).clamp_min(1e-12)
    return {name: (weights[source == i].sum(0) / total).tolist() for i, name in enumerate(names)}


@dataclass
class ExpertRatios:
    """log η_Ẽ ``[N, 1]`` (whole-dataset normalised), the SMODICE reward ``[N, 1]`` and
    diagnostics (discriminator accuracy, η_Ẽ mass per data source)."""

    log_weights: torch.Tensor
    reward: torch.Tensor
    info: dict[str, Any]


def train_expert_ratios(
    data: TaskData,
    preset: PresetConfig,
    *,
    gamma: float,
    seed: int = 0,
    gradient_penalty: float = 10.0,
    device: torch.device | str = "cpu",
    cache_dir: str | os.PathLike | None = None,
    logger: Any = None,
    progress: bool = True,
) -> ExpertRatios:
    """Train c(s) on (expert vs offline) ``"expert_features"``, then SMODICE's V_E (KL, eq. 11)
    on R_E = logit; returns whole-dataset log η_Ẽ. Sizes are ``preset``'s; cached in
    ``cache_dir`` under a key of the settings, the data's content and the numerics."""
    batch_size, lr = preset.batch_size, preset.lr
    hidden, disc_hidden = tuple(preset.hidden), tuple(preset.disc_hidden)
    disc_steps, smodice_steps = preset.state_disc_steps, preset.smodice_steps
    settings = dict(
        batch_size=batch_size,
        disc_steps=disc_steps,
        smodice_steps=smodice_steps,
        gamma=gamma,
        hidden=list(hidden),
        disc_hidden=list(disc_hidden),
        lr=lr,
        gradient_penalty=gradient_penalty,
        seed=seed,
        expert_feature_stats=[t.tolist() for t in data.expert_feature_stats],
    )
    if data.absorbing:  # another dual (data without terminations keep their cached ratios)
        settings["absorbing_states"] = True
    # sums depend on the device and thread count: read only ratios computed as this run would
    settings["numerics"] = numerics_signature(device)
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"expert_ratios-{_cache_key(data, settings)}.pt"
        if cache.exists():
            state = load_torch(cache, "expert-ratio cache", weights_only=False)
            print(f"using cached expert ratios {cache}")
            info = {**state["info"], **_expert_behavior_mass(state["log_weights"].exp(), data)}
            return ExpertRatios(state["log_weights"], state["reward"], info)

    torch.manual_seed(seed)
    changes = _thread_changes()
    td = data.offline_td
    # --- state discriminator c(s) (Algorithm 1, pre-compute; WGAN-GP penalty) ---
    disc = make_state_discriminator(td["expert_features"].shape[-1], hidden=disc_hidden)
    disc_loss = StateDiscriminatorLoss(disc, gradient_penalty=gradient_penalty)
    feats = ["expert_features"]
    pairs = PairedSampler(
        TransitionSampler(
            data.expert_td, batch_size, keys=feats, with_initial=False, seed=seed, device=device
        ),
        TransitionSampler(
            td, batch_size, keys=feats, with_initial=False, seed=seed + 1, device=device
        ),
    )
    disc_hist = train_loss(
        disc_loss,
        pairs,
        disc_steps,
        lr=lr,
        device=device,
        logger=logger,
        log_prefix="state_discriminator",
        progress=progress,
        desc="state discriminator",
    )
    with torch.no_grad():
        disc = disc.to(device)
        logits = torch.cat(
            [disc(c.to(device))["logit"].cpu() for c in td.select(*feats).split(DEFAULT_CHUNK_SIZE)]
        )
    reward = logits.clamp(-_REWARD_CLIP, _REWARD_CLIP)
    td.set(("next", "smodice_reward"), reward)  # R_E(s) of the transition's first state

    # --- SMODICE expert ratios (eq. 11-12 with R = R_E) ---
    value = make_value_network(
        data.obs_dim,
        1,
        stats=data.observation_stats,
        hidden=hidden,
        absorbing_key=data.absorbing_key,
    )
    smodice = SMODICELoss(value, divergence="kl", gamma=gamma)
    smodice.set_keys(reward="smodice_reward")
    keys = [*data.value_keys, ("next", "smodice_reward")]
    sampler = TransitionSampler(
        td,
        batch_size,
        keys=keys,
        initial_indices=data.initial_indices,
        initial_keys=data.initial_keys,
        seed=seed + 2,
        device=device,
    )
    smodice_hist = train_loss(  # weight decay 1e-4: the official SMODICE optimiser's
        smodice,
        sampler,
        smodice_steps,
        lr=lr,
        weight_decay=1e-4,
        device=device,
        logger=logger,
        log_prefix="smodice",
        progress=progress,
        desc="SMODICE",
    )

    log_w = precompute_expert_log_weights(smodice, td.select(*keys), device=device, write=False)
    td.del_(("next", "smodice_reward"))
    # per-transition diagnostics over D_O's N transitions (the s_abs rows follow them)
    n = data.transitions_td.shape[0]
    eta, reward_n, source = log_w[:n].exp(), reward[:n], td["source"][:n]
    info = {
        "discriminator_accuracy": disc_hist.get("accuracy", [float("nan")])[-1],
        "smodice_loss": smodice_hist.get("loss_value", [float("nan")])[-1],
        "reward_mean_expert_rows": float(
            reward_n[source == data.source_names.index("expert")].mean()
        )
        if "expert" in data.source_names
        else None,
        "reward_mean": float(reward_n.mean()),
        "eta_mass_by_source": source_mass(eta, source, data.source_names),
        "effective_sample_size": float(eta.sum() ** 2 / (eta.pow(2).sum() * eta.shape[0])),
    }
    if cache is not None and _thread_changes() != changes:
        print("expert ratios not cached: the thread count changed while they were computed")
    elif cache is not None:
        atomic_save_torch({"log_weights": log_w, "reward": reward, "info": info}, cache)
    return ExpertRatios(log_w, reward, {**info, **_expert_behavior_mass(log_w.exp(), data)})


#: η_Ẽ's behaviour diagnostics in ``ExpertRatios.info`` (for labelled data / absorbing states).
EXPERT_BEHAVIOR_KEYS = (
    "expert_eta_mass_by_behavior",
    "expert_eta_mass_before_fall",
    "expert_eta_mass_absorbing",
)


def absorbing_mass(eta: torch.Tensor, data: TaskData) -> list[float] | None:
    """Each column's share on the s_abs rows ``eta[N:]``; ``None`` without absorbing states."""
    if not data.absorbing:
        return None
    n = data.transitions_td.shape[0]
    total = eta.sum(0).clamp_min(1e-30)
    return (eta[n:].sum(0) / total).tolist()


def _expert_behavior_mass(eta: torch.Tensor, data: TaskData) -> dict[str, Any]:
    """:data:`EXPERT_BEHAVIOR_KEYS` over D_O's N transitions (never cached)."""
    n = data.transitions_td.shape[0]
    diag = behavior_diagnostics(eta[:n], data.offline.td, height_key=None)
    out = {f"expert_{k}": v for k, v in diag.items()}
    absorbing = absorbing_mass(eta, data)
    if absorbing is not None:
        out["expert_eta_mass_absorbing"] = absorbing
    return out
