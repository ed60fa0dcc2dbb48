"""Stage 0 of the DOI pipeline: the working copy of a task's datasets, with the projections Π.

:func:`build_task_data` takes a task's D_E and D_O (:class:`~doi_torchrl.tasks.Task`) and builds
the in-memory working copy the training stages sample from: the keys V, π and the
discriminators read, plus two projected feature keys

* ``"expert_features"``: what the expert classifier c(s) reads, standardised with the **expert**
  data's statistics (docs/algorithm.md, "Pitfalls": with D_O's statistics the gradient penalty
  squeezes R_E);
* ``"skill_features"``: what the skill discriminator q(z|s) reads, standardised with D_O's.

Only the first state of a transition is projected: R_E(s) and log q(z|s) are functions of s.
The SOLO12 task's loader (:func:`doi_torchrl.tasks.solo12.load_solo12_data`, also importable
from here) is one user of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict

from doi_torchrl.data import OfflineDataset, validate_pair
from doi_torchrl.data.layout import (
    ACTION,
    EXPERT_LOG_WEIGHT,
    IS_INIT,
    OBSERVATION,
    SOURCE,
    TERMINATED,
)
from doi_torchrl.data.normalization import mean_std
from doi_torchrl.models import FeatureProjection

__all__ = [
    "DOI_KEYS",
    "EXPERT_FEATURES_KEY",
    "OFFLINE_KEYS",
    "SKILL_FEATURES_KEY",
    "VALUE_KEYS",
    "SoloData",
    "TaskData",
    "build_task_data",
    "projection",
]

#: The SOLO12 task's names, importable from here as before (defined in doi_torchrl.tasks.solo12).
_SOLO12 = ("EXPERT_FEATURES", "SKILL_FEATURES", "default_data_dir", "load_solo12_data")


def __getattr__(name: str) -> Any:
    if name in _SOLO12:
        from doi_torchrl.tasks import solo12

        return getattr(solo12, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


FeatureSpec = Sequence[tuple[str, Sequence[int] | None]]

#: Where the working copies hold the projected features.
EXPERT_FEATURES_KEY = "expert_features"
SKILL_FEATURES_KEY = "skill_features"
#: What the value pass reads: s, s' and the absorbing flag (the layout's own keys).
VALUE_KEYS = (OBSERVATION, ("next", OBSERVATION), TERMINATED)
#: Keys of the offline working copy taken from D_O (besides the projected features).
OFFLINE_KEYS = (*VALUE_KEYS, ACTION, IS_INIT, SOURCE)
#: What DOILoss reads of the working copy (after the expert stage added log η_Ẽ).
DOI_KEYS = (*VALUE_KEYS, SKILL_FEATURES_KEY, EXPERT_LOG_WEIGHT)


def projection(spec: FeatureSpec, out_key: str, stats=None) -> FeatureProjection:
    """A :class:`~doi_torchrl.models.FeatureProjection` from a config-style spec."""
    return FeatureProjection([(k, None if i is None else list(i)) for k, i in spec], out_key, stats)


@dataclass
class TaskData:
    """The working copy of D_E and D_O for one pipeline run.

    ``sf_stats``: SOLO12's successor-feature standardisation (``None`` for other tasks);
    ``task``: the :class:`~doi_torchrl.tasks.Task` it was built from."""

    expert: OfflineDataset
    offline: OfflineDataset
    offline_td: TensorDict
    expert_td: TensorDict
    env_options: dict[str, Any]
    observation_stats: tuple[torch.Tensor, torch.Tensor]
    expert_feature_stats: tuple[torch.Tensor, torch.Tensor]
    skill_feature_stats: tuple[torch.Tensor, torch.Tensor] | None
    sf_stats: tuple[torch.Tensor, torch.Tensor] | None = None
    source_names: list[str] = field(default_factory=list)
    task: Any = None

    @property
    def obs_dim(self) -> int:
        return self.offline_td["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.offline_td["action"].shape[-1]

    @property
    def initial_indices(self) -> torch.Tensor:
        return self.offline_td["is_init"].reshape(-1).nonzero().squeeze(-1)


#: The working copy's former name (SOLO12 was the only task).
SoloData = TaskData


def build_task_data(
    expert: OfflineDataset,
    offline: OfflineDataset,
    expert_features: FeatureSpec,
    skill_features: FeatureSpec,
    *,
    keep_keys: Sequence[str] = (),
    env_options: dict[str, Any] | None = None,
    expert_path: Any = None,
    offline_path: Any = None,
) -> TaskData:
    """The working copy of ``expert`` (D_E) and ``offline`` (D_O) with the projected features.

    ``keep_keys``: further keys of both datasets to keep (a task's evaluation statistics).
    Refuses (naming the key and the files) feature keys missing from or shaped differently in
    the two datasets and flat observations of different widths. D_O without ``"source"`` is
    one source named ``"offline"``.
    """
    feature_keys = sorted({k for k, _ in (*expert_features, *skill_features)} | set(keep_keys))
    validate_pair(expert, offline, feature_keys)
    if expert.td[OBSERVATION].shape[-1] != offline.td[OBSERVATION].shape[-1]:
        raise ValueError(
            f"'observation' has {expert.td[OBSERVATION].shape[-1]} features in {expert_path} "
            f"but {offline.td[OBSERVATION].shape[-1]} in {offline_path}"
        )
    state_keys = [k for k in feature_keys if k != OBSERVATION]
    source_names = [s.name for s in offline.card.sources]
    offline_keys = list(OFFLINE_KEYS)
    if SOURCE not in offline.td.keys():
        offline_keys.remove(SOURCE)
    offline_td = offline.td.select(*offline_keys, *state_keys, strict=True).to_tensordict()
    if SOURCE not in offline_td.keys():
        offline_td.set(SOURCE, torch.zeros(offline_td.shape[0], dtype=torch.int64))
        source_names = ["offline"]
    elif not source_names:
        source_names = [f"source_{i}" for i in range(int(offline_td[SOURCE].max()) + 1)]
    expert_src = expert.td.select(OBSERVATION, *state_keys, strict=True)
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
    obs_stats = mean_std(offline_td[OBSERVATION])
    return TaskData(
        expert=expert,
        offline=offline,
        offline_td=offline_td,
        expert_td=expert_td,
        env_options=dict(env_options or {}),
        observation_stats=obs_stats,
        expert_feature_stats=exp_stats,
        skill_feature_stats=skill_stats,
        source_names=source_names,
    )
