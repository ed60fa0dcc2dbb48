"""Stage 0 of the SOLO12 pipeline: datasets and the observation projections Π.

:func:`load_solo12_data` reads the datasets of a ``data_dir`` (collected into the project's cache
folder when none is named), validates them against the SOLO12 env's specs, and builds the
in-memory working copy the training stages sample from: the keys V, π and the discriminators
read, plus two projected feature keys

* ``"expert_features"``: what the expert classifier c(s) reads, standardised with the **expert**
  data's statistics (docs/algorithm.md, "Pitfalls": with D_O's statistics the gradient penalty
  squeezes R_E);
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

from doi_torchrl.data import DatasetError, OfflineDataset, validate_pair
from doi_torchrl.data.layout import (
    ACTION,
    EXPERT_LOG_WEIGHT,
    IS_INIT,
    OBSERVATION,
    SOURCE,
    TERMINATED,
)
from doi_torchrl.data.normalization import mean_std
from doi_torchrl.evaluation import SF_KEYS, sf_feature_values
from doi_torchrl.models import FeatureProjection

__all__ = [
    "DOI_KEYS",
    "EXPERT_FEATURES",
    "EXPERT_FEATURES_KEY",
    "OFFLINE_KEYS",
    "SKILL_FEATURES",
    "SKILL_FEATURES_KEY",
    "VALUE_KEYS",
    "SoloData",
    "default_data_dir",
    "load_solo12_data",
    "projection",
]

FeatureSpec = Sequence[tuple[str, Sequence[int] | None]]

#: c(s) reads body-frame (v_x, v_y, ω_z): the paper's expert projection.
EXPERT_FEATURES: FeatureSpec = (("base_linvel", (0, 1)), ("base_angvel", (2,)))
#: q(z|s) reads the state minus the expert projection (the neutral default).
SKILL_FEATURES: FeatureSpec = (
    ("base_height", None),
    ("base_linvel", (2,)),
    ("base_angvel", (0, 1)),
    ("gravity", None),
    ("joint_pos", None),
)

#: Where the working copies hold the projected features.
EXPERT_FEATURES_KEY = "expert_features"
SKILL_FEATURES_KEY = "skill_features"
#: What the value pass reads: s, s' and the absorbing flag (the layout's own keys).
VALUE_KEYS = (OBSERVATION, ("next", OBSERVATION), TERMINATED)
#: Keys of the offline working copy taken from D_O (besides the projected features).
OFFLINE_KEYS = (*VALUE_KEYS, ACTION, IS_INIT, SOURCE)
#: What DOILoss reads of the working copy (after the expert stage added log η_Ẽ).
DOI_KEYS = (*VALUE_KEYS, SKILL_FEATURES_KEY, EXPERT_LOG_WEIGHT)


def default_data_dir(preset: str, seed: int) -> Path:
    """The project's data cache folder ``outputs/data/solo12-<preset>-s<seed>``."""
    return Path(f"outputs/data/solo12-{preset}-s{seed}")


def projection(spec: FeatureSpec, out_key: str, stats=None) -> FeatureProjection:
    """A :class:`~doi_torchrl.models.FeatureProjection` from a config-style spec."""
    return FeatureProjection([(k, None if i is None else list(i)) for k, i in spec], out_key, stats)


def _check_against_env(
    ds: OfflineDataset, env_options: dict[str, Any], *, actions: bool, path: Any
) -> None:
    """Refuse data whose observation (and action) dtype or width differs from the env's."""
    from doi_torchrl.envs import Solo12Env

    env = Solo12Env(1, **env_options)
    try:
        specs = {OBSERVATION: env.observation_spec[OBSERVATION]}
        if actions:
            specs[ACTION] = env.action_spec
    finally:
        env.close()
    n = len(ds)
    for key, spec in specs.items():
        value = ds.td.get(key)
        want = [n, *spec.shape[1:]]
        if value.dtype != spec.dtype or list(value.shape) != want:
            raise DatasetError(
                "data does not fit the SOLO12 env it is trained and evaluated in",
                key=key,
                expected=f"shape {want} dtype {spec.dtype} (env options {env_options})",
                found=f"shape {list(value.shape)} dtype {value.dtype}",
                path=path,
            )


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
    data_dir: str | os.PathLike | None = None,
    *,
    preset: str = "quick",
    seed: int = 0,
    expert_features: FeatureSpec = EXPERT_FEATURES,
    skill_features: FeatureSpec = SKILL_FEATURES,
    progress: bool = True,
    cache: bool | None = None,
) -> SoloData:
    """The datasets in ``data_dir``, validated, with the projected features computed once.

    ``data_dir=None`` (or :func:`default_data_dir`) is the project's cache folder: collected
    with :func:`doi_torchrl.collect.ensure_datasets` if absent, refreshed (after saying why)
    if it was made with another preset/seed or does not load. Any other ``data_dir`` is read,
    never replaced: datasets that do not load or were collected with another configuration
    stop the run with the reason; an absent or empty one is collected into. ``cache``
    overrides which of the two a folder is. Concurrent runs on one folder wait for one
    another instead of collecting it twice.
    """
    from doi_torchrl.collect import ensure_datasets

    default = default_data_dir(preset, seed)
    data_dir = default if data_dir is None else Path(data_dir)
    if cache is None:
        cache = data_dir.resolve() == default.resolve()
    expert_path, offline_path = ensure_datasets(
        data_dir, preset, seed, progress=progress, cache=cache
    )
    expert = OfflineDataset.load(expert_path, expert=True)
    offline = OfflineDataset.load(offline_path, expert=False)
    env_options = dict(offline.card.extra.get("env_options", {}))
    _check_against_env(expert, env_options, actions=False, path=expert_path)
    _check_against_env(offline, env_options, actions=True, path=offline_path)
    # the evaluation's successor features are standardised with D_O's statistics
    feature_keys = sorted({k for k, _ in (*expert_features, *skill_features)} | set(SF_KEYS))
    validate_pair(expert, offline, feature_keys)
    if expert.td["observation"].shape[-1] != offline.td["observation"].shape[-1]:
        raise ValueError(
            f"'observation' has {expert.td['observation'].shape[-1]} features in {expert_path} "
            f"but {offline.td['observation'].shape[-1]} in {offline_path}"
        )
    offline_td = offline.td.select(*OFFLINE_KEYS, *feature_keys, strict=True).to_tensordict()
    expert_src = expert.td.select("observation", *feature_keys, strict=True)
    expert_td = expert_src.to_tensordict()

    # c(s) reads Π_E(s) standardised with the expert's statistics, for both datasets
    expert_proj = projection(expert_features, "_")
    exp_raw = expert_proj.project(expert_td)
    exp_mean, exp_std = exp_stats = mean_std(exp_raw)
    expert_td.set(EXPERT_FEATURES_KEY, (exp_raw - exp_mean) / exp_std)
    offline_td.set(EXPERT_FEATURES_KEY, (expert_proj.project(offline_td) - exp_mean) / exp_std)
    skill_stats = None
    if skill_features:  # the single-policy SMODICE baseline has no skill discriminator
        q_raw = projection(skill_features, "_").project(offline_td)
        q_mean, q_std = skill_stats = mean_std(q_raw)
        offline_td.set(SKILL_FEATURES_KEY, (q_raw - q_mean) / q_std)

    # Recomputed rather than read from the cards: the cards' float64 chunked statistics differ
    # from these by up to one float32 ulp, which would change every trained network's bits.
    obs_stats = mean_std(offline_td["observation"])
    sf_stats = mean_std(sf_feature_values(offline_td))
    card = offline.card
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
