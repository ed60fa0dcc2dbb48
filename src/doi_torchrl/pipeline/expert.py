"""What stages 1-2 of the recipe (the state discriminator c(s), SMODICE's value V_E) leave: the
expert ratios log η_Ẽ(s, a) of every transition of D_O with their diagnostics
(:class:`ExpertRatios`), SMODICE's reward from c(s) (:func:`expert_reward`) and the cache of the
ratios under a key of all they depend on, not ε (:class:`ExpertRatioCache`)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.config import PresetConfig
from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.data.stamp import dataset_stamp
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.device import numerics_signature
from doi_torchrl.io import atomic_save_torch, load_torch
from doi_torchrl.metrics.behavior import behavior_diagnostics
from doi_torchrl.threads import current_governor

__all__ = ["EXPERT_BEHAVIOR_KEYS", "ExpertRatioCache", "ExpertRatios", "expert_reward"]

#: R_E = log c/(1-c) is clipped to ±this before SMODICE (guards the dual's exp).
_REWARD_CLIP = 20.0


def _collection_hash(card: Any) -> str | None:
    collection = card.extra.get("collection")
    return collection.get("config_hash") if isinstance(collection, dict) else None


def _cache_key(data: TaskData, settings: dict[str, Any]) -> str:
    card, expert = data.offline.card, data.expert.card
    refs = [data.expert_path, data.offline_path]  # the datasets' files, by content (data.stamp)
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

    @classmethod
    def of(
        cls,
        log_weights: torch.Tensor,
        reward: torch.Tensor,
        data: TaskData,
        *,
        discriminator_history: dict[str, list],
        smodice_history: dict[str, list],
    ) -> ExpertRatios:
        """The ratios with their diagnostics over D_O's N transitions (the s_abs rows follow
        them): the last logged discriminator accuracy and SMODICE loss, the mean reward (on the
        expert rows too), η_Ẽ's mass per source and its effective sample size."""
        n = data.transitions_td.shape[0]
        eta, reward_n, source = log_weights[:n].exp(), reward[:n], data.offline_td["source"][:n]
        info = {
            "discriminator_accuracy": discriminator_history.get("accuracy", [float("nan")])[-1],
            "smodice_loss": smodice_history.get("loss_value", [float("nan")])[-1],
            "reward_mean_expert_rows": float(
                reward_n[source == data.source_names.index("expert")].mean()
            )
            if "expert" in data.source_names
            else None,
            "reward_mean": float(reward_n.mean()),
            "eta_mass_by_source": source_mass(eta, source, data.source_names),
            "effective_sample_size": float(eta.sum() ** 2 / (eta.pow(2).sum() * eta.shape[0])),
        }
        return cls(log_weights, reward, info)


@torch.no_grad()
def expert_reward(discriminator: torch.nn.Module, td: TensorDictBase, device: Any) -> torch.Tensor:
    """SMODICE's reward R_E(s) = log c(s)/(1 - c(s)), the logit of the state discriminator on
    every row's ``"expert_features"`` ``[N, 1]``, clipped to ±20 (the dual's exp overflows
    beyond)."""
    chunks = td.select("expert_features").split(DEFAULT_CHUNK_SIZE)
    logits = torch.cat([discriminator(c.to(device))["logit"].cpu() for c in chunks])
    return logits.clamp(-_REWARD_CLIP, _REWARD_CLIP)


class ExpertRatioCache:
    """The file ``cache_dir/expert_ratios-<key>.pt`` holding a dataset pair's
    :class:`ExpertRatios`, keyed by every setting they depend on (``preset``'s sizes, γ, the
    seed, the gradient penalty, the expert features' statistics, absorbing states; not ε), the
    data's content and the numerics (device, thread count, ``compile``); ``cache_dir=None``: no
    cache.
    Ratios computed while the thread policy changed the thread count are not saved."""

    def __init__(
        self,
        data: TaskData,
        preset: PresetConfig,
        *,
        gamma: float,
        seed: int,
        gradient_penalty: float,
        device: torch.device | str,
        cache_dir: str | os.PathLike | None,
        compile: bool = False,
    ) -> None:
        settings = dict(
            batch_size=preset.batch_size,
            disc_steps=preset.state_disc_steps,
            smodice_steps=preset.smodice_steps,
            gamma=gamma,
            hidden=list(preset.hidden),
            disc_hidden=list(preset.disc_hidden),
            lr=preset.lr,
            gradient_penalty=gradient_penalty,
            seed=seed,
            expert_feature_stats=[t.tolist() for t in data.expert_feature_stats],
        )
        if data.absorbing:  # another dual (data without terminations keep their cached ratios)
            settings["absorbing_states"] = True
        # sums depend on the device and thread count: read only ratios computed as this run would
        settings["numerics"] = numerics_signature(device)
        if compile:  # compiled kernels round otherwise (eager runs keep their cached ratios)
            settings["compile"] = True
        self.data = data
        self.path = None
        if cache_dir is not None:
            self.path = Path(cache_dir) / f"expert_ratios-{_cache_key(data, settings)}.pt"
        self._changes = _thread_changes()

    def load(self) -> ExpertRatios | None:
        """The cached ratios (their behaviour diagnostics recomputed), or ``None``."""
        if self.path is None or not self.path.exists():
            return None
        state = load_torch(self.path, "expert-ratio cache", weights_only=False)
        print(f"using cached expert ratios {self.path}")
        info = {**state["info"], **_expert_behavior_mass(state["log_weights"].exp(), self.data)}
        return ExpertRatios(state["log_weights"], state["reward"], info)

    def save(self, ratios: ExpertRatios) -> ExpertRatios:
        """Cache ``ratios`` (unless the thread count changed since this cache was made) and
        return them with their behaviour diagnostics."""
        if self.path is not None and _thread_changes() != self._changes:
            print("expert ratios not cached: the thread count changed while they were computed")
        elif self.path is not None:
            state = {"log_weights": ratios.log_weights, "reward": ratios.reward}
            atomic_save_torch({**state, "info": ratios.info}, self.path)
        info = {**ratios.info, **_expert_behavior_mass(ratios.log_weights.exp(), self.data)}
        return ExpertRatios(ratios.log_weights, ratios.reward, info)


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
