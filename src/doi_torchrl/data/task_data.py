"""The working copy of a task's datasets with the projections Π: what the tasks and the stages
share (a task builds it, every stage reads it).

:func:`build_task_data` takes a task's D_E and D_O (:class:`~doi_torchrl.tasks.Task`) and builds
the in-memory working copy the training stages sample from: the keys V, π and the
discriminators read, plus two projected feature keys

* ``"expert_features"``: what the expert classifier c(s) reads, standardised with the **expert**
  data's statistics (docs/algorithm.md, "Pitfalls": with D_O's statistics the gradient penalty
  squeezes R_E);
* ``"skill_features"``: what the skill discriminator q(z|s) reads, standardised with D_O's.

Only the first state of a transition is projected: R_E(s) and log q(z|s) are functions of s.

With ``absorbing_states`` (the recipes' default) and terminations in D_O, the working copy is
:func:`~doi_torchrl.data.add_absorbing_states` of D_O: its N transitions, then one self-loop
row of the absorbing state s_abs per terminated episode, with the flag ``"absorbing"``
(docs/algorithm.md, "Pitfalls"). V, c(s) and q(z|s) read the flag (both projections get it as
one more, unstandardised, feature and are 0 elsewhere on s_abs). Where D_E's episodes terminate
too (the PointMaze expert stops at the goal) D_E gets its own s_abs rows the same way, so that
c(s) compares like with like: one s_abs row per terminated episode in both datasets. All
statistics are those of the real rows, and every per-transition output reads rows ``[:N]``
(:attr:`TaskData.transitions_td`).

A projection is a list of ``(observation key, indices | None)`` pairs (:data:`FeatureSpec`, read
by :class:`~doi_torchrl.models.FeatureProjection`): ``("base_linvel", (0, 1))`` reads two
entries of a key, ``("observation", (0, 1))`` two entries of the flat observation, ``("x", None)``
all of key ``x``; :func:`feature_spec` reads a config's spelling of one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict

from doi_torchrl.data import DatasetError, OfflineDataset, validate_pair
from doi_torchrl.data.absorbing import ABSORBING, NEXT_ABSORBING, add_absorbing_states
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
    "ABSORBING_KEYS",
    "DOI_KEYS",
    "EXPERT_FEATURES_KEY",
    "OFFLINE_KEYS",
    "SKILL_FEATURES_KEY",
    "VALUE_KEYS",
    "TaskData",
    "FeatureSpec",
    "build_task_data",
    "feature_spec",
    "with_absorbing",
]

FeatureSpec = Sequence[tuple[str, Sequence[int] | None]]

#: Where the working copies hold the projected features.
EXPERT_FEATURES_KEY = "expert_features"
SKILL_FEATURES_KEY = "skill_features"
#: What the value pass reads: s, s' and the termination flag (the layout's own keys).
VALUE_KEYS = (OBSERVATION, ("next", OBSERVATION), TERMINATED)
#: Keys of the offline working copy taken from D_O (besides the projected features).
OFFLINE_KEYS = (*VALUE_KEYS, ACTION, IS_INIT, SOURCE)
#: What DOILoss reads of the working copy (after the expert stage added log η_Ẽ).
DOI_KEYS = (*VALUE_KEYS, SKILL_FEATURES_KEY, EXPERT_LOG_WEIGHT)
#: The absorbing-state flags a working copy with absorbing states adds to both.
ABSORBING_KEYS = (ABSORBING, NEXT_ABSORBING)


def with_absorbing(keys: Sequence, td: TensorDict) -> list:
    """``keys`` plus :data:`ABSORBING_KEYS` where ``td`` holds absorbing states."""
    return [*keys, *ABSORBING_KEYS] if ABSORBING in td.keys() else list(keys)


def feature_spec(spec: Any, key: str, observation_keys: Sequence[str] = ()) -> list:
    """A config's projection as ``[(key, indices | None)]`` pairs.

    ``spec`` lists ``[key, indices | null]`` pairs, or indices into the flat ``"observation"``
    (``[0, 1]``), or key names (``["achieved_goal"]``); a mix of the last two is refused.
    ``key`` names the config key in the error."""
    spec = list(spec)
    if spec and all(isinstance(i, int) and not isinstance(i, bool) for i in spec):
        return [("observation", [int(i) for i in spec])]
    if spec and all(isinstance(s, str) for s in spec):
        unknown = [s for s in spec if observation_keys and s not in observation_keys]
        if unknown:
            raise ValueError(
                f"{key}: {unknown} are not observation keys of the data "
                f"(it has {list(observation_keys)})"
            )
        return [(s, None) for s in spec]
    pairs = []
    for pair in spec:
        if not (
            isinstance(pair, list | tuple)
            and len(pair) == 2
            and isinstance(pair[0], str)
            and (pair[1] is None or all(isinstance(i, int) for i in pair[1]))
        ):
            raise ValueError(
                f"{key} must list indices into the flat observation, observation key names, or "
                f"[key, indices | null] pairs; got {spec!r}"
            )
        pairs.append((pair[0], None if pair[1] is None else [int(i) for i in pair[1]]))
    if not pairs:
        raise ValueError(f"{key} must not be empty")
    return pairs


@dataclass
class TaskData:
    """The working copy of D_E and D_O for one pipeline run.

    ``policy_observation``: the flat-observation indices the policy reads (``None``: all);
    ``skill_projection``: the Π q(z|s) reads (empty for a single policy); ``task_stats``: a
    task's own statistics of the copy (SOLO12's successor-feature standardisation)."""

    expert: OfflineDataset
    offline: OfflineDataset
    offline_td: TensorDict
    expert_td: TensorDict
    env_options: dict[str, Any]
    observation_stats: tuple[torch.Tensor, torch.Tensor]
    expert_feature_stats: tuple[torch.Tensor, torch.Tensor]
    skill_feature_stats: tuple[torch.Tensor, torch.Tensor] | None
    source_names: list[str] = field(default_factory=list)
    policy_observation: Sequence[int] | None = None
    skill_projection: FeatureSpec = ()
    task_stats: dict[str, Any] = field(default_factory=dict)
    expert_path: Any = None
    offline_path: Any = None
    #: N, the transitions of D_O: the working copy's first N rows (then the s_abs rows)
    num_transitions: int | None = None

    @property
    def absorbing(self) -> bool:
        """Whether the working copy holds absorbing states (rows ``[N:]``, flag set)."""
        return ABSORBING in self.offline_td.keys()

    @property
    def absorbing_key(self) -> str | None:
        """The flag the value networks read (``None`` without absorbing states)."""
        return ABSORBING if self.absorbing else None

    @property
    def value_keys(self) -> list:
        """What the value pass reads: :data:`VALUE_KEYS` (plus the flags)."""
        return with_absorbing(VALUE_KEYS, self.offline_td)

    @property
    def doi_keys(self) -> list:
        """What DOILoss reads: :data:`DOI_KEYS` (plus the flags)."""
        return with_absorbing(DOI_KEYS, self.offline_td)

    @property
    def initial_keys(self) -> list:
        """The keys of the ``"initial"`` sub-batch (s0 ~ μ0; never s_abs)."""
        return [OBSERVATION, ABSORBING] if self.absorbing else [OBSERVATION]

    @property
    def transitions_td(self) -> TensorDict:
        """The rows of D_O's N transitions (the whole working copy without absorbing states)."""
        if not self.absorbing:
            return self.offline_td
        return self.offline_td[: self.num_transitions]

    @property
    def obs_dim(self) -> int:
        return self.offline_td["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.offline_td["action"].shape[-1]

    @property
    def initial_indices(self) -> torch.Tensor:
        return self.offline_td["is_init"].reshape(-1).nonzero().squeeze(-1)


def _check_indices(name: str, spec: FeatureSpec, td: Any, path: Any) -> None:
    """Refuse a projection index outside its key's features, naming the config key."""
    for key, indices in spec:
        if indices is None:
            continue
        width = td.get(key).shape[-1] if td.get(key).ndim > 1 else 1
        bad = [i for i in indices if not 0 <= int(i) < width]
        if bad:
            raise DatasetError(
                f"{name}: feature indices {bad} of {key!r} are out of range",
                key=key,
                expected=f"indices in 0..{width - 1} ({width} features)",
                found=list(indices),
                path=path,
            )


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
    absorbing_states: bool = False,
    policy_observation: Sequence[int] | None = None,
) -> TaskData:
    """The working copy of ``expert`` (D_E) and ``offline`` (D_O) with the projected features.

    ``keep_keys``: further keys of both datasets to keep (a task's evaluation statistics).
    ``expert_path`` / ``offline_path``: where the datasets were read (named in errors).
    ``absorbing_states``: where D_O has terminated transitions, augment it (and a terminating
    D_E) with absorbing states (module docstring); without terminations nothing changes.
    ``policy_observation``: the flat-observation indices the policy reads (``None``: all).
    Refuses (naming the key and the files) feature keys missing from or shaped differently in
    the two datasets and flat observations of different widths. D_O without ``"source"`` is
    one source named ``"offline"``.
    """
    feature_keys = sorted({k for k, _ in (*expert_features, *skill_features)} | set(keep_keys))
    validate_pair(expert, offline, feature_keys, paths=(expert_path, offline_path))
    if expert.td[OBSERVATION].shape[-1] != offline.td[OBSERVATION].shape[-1]:
        raise DatasetError(
            "the expert and offline flat observations have different widths",
            key=OBSERVATION,
            expected=f"{expert.td[OBSERVATION].shape[-1]} features (expert {expert_path})",
            found=f"{offline.td[OBSERVATION].shape[-1]} (offline {offline_path})",
            path=f"expert {expert_path} / offline {offline_path}",
        )
    for name, spec in (("expert_features", expert_features), ("skill_features", skill_features)):
        _check_indices(name, spec, offline.td, offline_path)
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
    n = offline_td.shape[0]
    absorbing = absorbing_states and bool(offline_td.get(TERMINATED).any())
    if absorbing:
        offline_td = add_absorbing_states(offline_td, state_keys=state_keys)
        expert_td = _expert_absorbing(expert, expert_td, state_keys)
    n_expert = expert.td.shape[0]

    # c(s) reads Π_E(s) standardised with the expert's statistics, for both datasets
    expert_proj = FeatureProjection(expert_features, "_")
    exp_raw = expert_proj.project(expert_td)
    exp_mean, exp_std = exp_stats = mean_std(exp_raw[:n_expert] if absorbing else exp_raw)
    expert_td.set(EXPERT_FEATURES_KEY, _flagged((exp_raw - exp_mean) / exp_std, expert_td))
    offline_td.set(
        EXPERT_FEATURES_KEY,
        _flagged((expert_proj.project(offline_td) - exp_mean) / exp_std, offline_td),
    )
    skill_stats = None
    if skill_features:  # the single-policy SMODICE baseline has no skill discriminator
        q_raw = FeatureProjection(skill_features, "_").project(offline_td)
        q_mean, q_std = skill_stats = mean_std(q_raw[:n] if absorbing else q_raw)
        offline_td.set(SKILL_FEATURES_KEY, _flagged((q_raw - q_mean) / q_std, offline_td))

    # Recomputed rather than read from the cards: the cards' float64 chunked statistics differ
    # from these by up to one float32 ulp, which would change every trained network's bits.
    obs_stats = mean_std(offline_td[OBSERVATION][:n] if absorbing else offline_td[OBSERVATION])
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
        skill_projection=list(skill_features),
        expert_path=expert_path,
        offline_path=offline_path,
        num_transitions=n,
        policy_observation=policy_observation,
    )


def _expert_absorbing(
    expert: OfflineDataset, expert_td: TensorDict, state_keys: Sequence[str]
) -> TensorDict:
    """D_E's states with one s_abs row per terminated expert episode (flag ``"absorbing"``;
    none where D_E holds no terminations, the flag is then 0 on every row)."""
    src = expert.td
    if TERMINATED not in src.keys(True) or ("next", OBSERVATION) not in src.keys(True):
        expert_td.set(ABSORBING, torch.zeros(expert_td.shape[0], 1))
        return expert_td
    full = src.select(OBSERVATION, ("next", OBSERVATION), TERMINATED, *state_keys).to_tensordict()
    return add_absorbing_states(full, state_keys=state_keys).exclude("next")


def _flagged(features: torch.Tensor, td: TensorDict) -> torch.Tensor:
    """``[features · (1 − flag), flag]`` where ``td`` holds absorbing states, else ``features``:
    the discriminators see s_abs as the flag alone."""
    if ABSORBING not in td.keys():
        return features
    flag = td.get(ABSORBING).to(features.dtype)
    return torch.cat([features * (1.0 - flag), flag], dim=-1)
