"""What a task gives the DOI pipeline: :class:`Task` and the result of its evaluation.

A task names its two datasets (D_E: expert states, D_O: offline transitions), the projections Π
read by the expert classifier c(s) and the skill discriminator q(z|s), what the policy observes,
an env factory and its own evaluation. Every stage after that (expert ratios, DOI, policy
extraction, outputs) is the same for every task (``recipes/doi.py``).

A projection is a list of ``(observation key, indices | None)`` pairs
(:class:`~doi_torchrl.models.FeatureProjection`): ``("base_linvel", (0, 1))`` reads two entries
of a key, ``("observation", (0, 1))`` two entries of the flat observation, ``("x", None)`` all
of key ``x``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from doi_torchrl.data import OfflineDataset

__all__ = ["FeatureSpec", "Task", "TaskEvaluation", "feature_spec"]

FeatureSpec = Sequence[tuple[str, Sequence[int] | None]]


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
class TaskEvaluation:
    """What a task's evaluation reports.

    ``metrics``: the keys written into ``metrics.json`` besides the offline ones, at least
    ``return_pct_expert`` and ``per_skill`` (one dict per skill, each with
    ``return_pct_expert``), plus the task's own keys. ``scalars``: what is logged as
    ``eval/<name>`` (CSV / W&B). ``make_env``: the env factory the pictures use."""

    metrics: dict[str, Any]
    scalars: dict[str, float] = field(default_factory=dict)
    make_env: Callable[..., Any] | None = None


@dataclass
class Task:
    """One DOI task: data, projections, what the policy reads, evaluation and pictures.

    Attributes:
        name: the task's name (``solo12``, ``minari`` ...).
        expert: D_E, states only (an :class:`OfflineDataset` with ``expert=True``).
        offline: D_O, transitions with actions.
        expert_features: Π read by c(s) (standardised with D_E's statistics).
        skill_features: Π read by q(z|s) (standardised with D_O's); empty for a single policy.
        policy_observation: indices into the flat observation the policy reads (``None``: all);
            the exported policies still take the whole observation.
        make_env: ``make_env(num_envs, seed, device)``, the env the policies are evaluated in.
        evaluate: ``evaluate(data, actor, num_skills, device) -> TaskEvaluation``.
        pictures: ``pictures(cfg, data, actor, num_skills, out_dir, evaluation) ->
            (plots, videos)``, two ``{name: path}`` dicts (the W&B keys), written into
            ``out_dir`` (``plots/``, ``videos/``).
        keep_keys: further keys of both datasets the working copy keeps (the task's own
            evaluation statistics).
        cache_dir: where the expert ratios of this pair of datasets are cached.
        env_options: what the exported policies' card records about the env.
        export_info: further entries of the exported policies' card.
        summary: ``summary(metrics, out_dir)`` prints the run's result (default: a short one).
        stats: ``stats(data)``, the task's statistics of the working copy (set on
            ``data.task_stats``), e.g. SOLO12's successor-feature standardisation.
    """

    name: str
    expert: OfflineDataset
    offline: OfflineDataset
    expert_features: FeatureSpec
    skill_features: FeatureSpec
    evaluate: Callable[..., TaskEvaluation]
    make_env: Callable[..., Any] | None = None
    pictures: Callable[..., tuple[dict[str, Path], dict[str, Path]]] = lambda *a: ({}, {})
    policy_observation: Sequence[int] | None = None
    keep_keys: Sequence[str] = ()
    cache_dir: Path | None = None
    env_options: Mapping[str, Any] = field(default_factory=dict)
    export_info: Mapping[str, Any] = field(default_factory=dict)
    summary: Callable[[dict, Path], None] | None = None
    stats: Callable[[Any], Any] | None = None
    expert_path: Any = None
    offline_path: Any = None
