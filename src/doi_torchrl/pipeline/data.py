"""Stage 0 of the SOLO12 pipeline: datasets and the observation projections Π.

:func:`load_solo12_data` makes sure the datasets exist (collected into a cache otherwise), loads
and validates them, and builds the in-memory working copy the training stages sample from: the
keys V, π and the discriminators read, plus two projected feature keys

* ``"expert_features"``: what the expert classifier c(s) reads, standardised with the **expert**
  data's statistics (DESIGN §4b: with D_O's statistics the gradient penalty squeezes R_E);
* ``"skill_features"``: what the skill discriminator q(z|s) reads, standardised with D_O's.

Only the first state of a transition is projected: R_E(s) and log q(z|s) are functions of s.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from doi_torchrl.data import OfflineDataset, validate_pair
from doi_torchrl.evaluation import SF_KEYS, sf_feature_values
from doi_torchrl.models import FeatureProjection

__all__ = ["EXPERT_FEATURES", "SKILL_FEATURES", "SoloData", "load_solo12_data", "projection"]

FeatureSpec = Sequence[tuple[str, Sequence[int] | None]]

#: c(s) reads body-frame (v_x, v_y, ω_z): the paper's expert projection.
EXPERT_FEATURES: FeatureSpec = (("base_linvel", (0, 1)), ("base_angvel", (2,)))
#: q(z|s) reads the state minus the expert projection (DESIGN §3's neutral default).
SKILL_FEATURES: FeatureSpec = (
    ("base_height", None),
    ("base_linvel", (2,)),
    ("base_angvel", (0, 1)),
    ("gravity", None),
    ("joint_pos", None),
)

#: Keys of the offline working copy (besides the projected features).
_OFFLINE_KEYS = (
    "observation",
    ("next", "observation"),
    ("next", "terminated"),
    "action",
    "is_init",
    "source",
)


def projection(spec: FeatureSpec, out_key: str, stats=None) -> FeatureProjection:
    """A :class:`~doi_torchrl.models.FeatureProjection` from a config-style spec."""
    return FeatureProjection([(k, None if i is None else list(i)) for k, i in spec], out_key, stats)


def _mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and population std (floored at 1e-6) over the rows of ``x``."""
    return x.mean(0), x.std(0, unbiased=False).clamp_min(1e-6)


@dataclass
class SoloData:
    """The working copy of D_E and D_O for one pipeline run."""

    expert: OfflineDataset
    offline: OfflineDataset
    offline_td: TensorDict
    expert_td: TensorDict
    env_options: dict[str, Any]
    observation_stats: tuple[torch.Tensor, torch.Tensor]
    expert_feature_stats: tuple[torch.Tensor, torch.Tensor]
    skill_feature_stats: tuple[torch.Tensor, torch.Tensor] | None
    sf_stats: tuple[torch.Tensor, torch.Tensor]
    source_names: list[str] = field(default_factory=list)

    @property
    def obs_dim(self) -> int:
        return self.offline_td["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.offline_td["action"].shape[-1]

    @property
    def initial_indices(self) -> torch.Tensor:
        return self.offline_td["is_init"].reshape(-1).nonzero().squeeze(-1)


def load_solo12_data(
    data_dir: str | os.PathLike,
    *,
    preset: str = "quick",
    seed: int = 0,
    expert_features: FeatureSpec = EXPERT_FEATURES,
    skill_features: FeatureSpec = SKILL_FEATURES,
    progress: bool = True,
) -> SoloData:
    """Datasets in ``data_dir`` (collected with :func:`doi_torchrl.collect.ensure_datasets` if
    absent), validated, with the projected features computed once."""
    from doi_torchrl.collect import ensure_datasets

    expert_path, offline_path = ensure_datasets(Path(data_dir), preset, seed, progress=progress)
    expert = OfflineDataset.load(expert_path)
    offline = OfflineDataset.load(offline_path)
    # the evaluation's successor features are standardised with D_O's statistics
    feature_keys = sorted({k for k, _ in (*expert_features, *skill_features)} | set(SF_KEYS))
    validate_pair(expert, offline, feature_keys)
    if expert.td["observation"].shape[-1] != offline.td["observation"].shape[-1]:
        raise ValueError(
            f"'observation' has {expert.td['observation'].shape[-1]} features in {expert_path} "
            f"but {offline.td['observation'].shape[-1]} in {offline_path}"
        )
    offline_td = offline.td.select(*_OFFLINE_KEYS, *feature_keys, strict=True).to_tensordict()
    expert_src = expert.td.select("observation", *feature_keys, strict=True)
    expert_td = expert_src.to_tensordict()

    # c(s) reads Π_E(s) standardised with the expert's statistics, for both datasets
    expert_proj = projection(expert_features, "_")
    exp_raw = expert_proj.project(expert_td)
    exp_mean, exp_std = exp_stats = _mean_std(exp_raw)
    expert_td.set("expert_features", (exp_raw - exp_mean) / exp_std)
    offline_td.set("expert_features", (expert_proj.project(offline_td) - exp_mean) / exp_std)
    skill_stats = None
    if skill_features:  # the single-policy SMODICE baseline has no skill discriminator
        q_raw = projection(skill_features, "_").project(offline_td)
        q_mean, q_std = skill_stats = _mean_std(q_raw)
        offline_td.set("skill_features", (q_raw - q_mean) / q_std)

    obs_stats = _mean_std(offline_td["observation"])
    sf_stats = _mean_std(sf_feature_values(offline_td))
    card = offline.card
    env_options = dict(card.extra.get("env_options", {}))
    return SoloData(
        expert=expert,
        offline=offline,
        offline_td=offline_td,
        expert_td=expert_td,
        env_options=env_options,
        observation_stats=obs_stats,
        expert_feature_stats=exp_stats,
        skill_feature_stats=skill_stats,
        sf_stats=sf_stats,
        source_names=[s.name for s in card.sources],
    )
