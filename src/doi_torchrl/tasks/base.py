"""What a task gives the DOI stages: :class:`Task`, registered by name, and its evaluation.

A task names its two datasets (D_E: expert states, D_O: offline transitions), the projections Π
read by the expert classifier c(s) and the skill discriminator q(z|s)
(:data:`~doi_torchrl.data.task_data.FeatureSpec`), what the policy observes, the env its
policies are evaluated in and its own evaluation and pictures. Every stage (expert ratios, DOI,
policy extraction, outputs) is the same for every task and reads only the working copy
(:class:`~doi_torchrl.data.task_data.TaskData`) a task builds; ``recipes/doi.py`` composes the
two. A new task is one module with a :class:`Task` subclass decorated with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from doi_torchrl.data import OfflineDataset
from doi_torchrl.data.task_data import FeatureSpec, TaskData, build_task_data

__all__ = [
    "EVAL_SEED_OFFSET",
    "EXPERT_CACHE",
    "TASKS",
    "VIDEO_SEED_OFFSET",
    "Evaluation",
    "Task",
    "TaskEvaluation",
    "register",
]

#: The evaluation's and the videos' env seeds are the run's seed plus these offsets, away from
#: the seeds of the collection (the data seed) and of training (the run's seed).
EVAL_SEED_OFFSET = 10_000
VIDEO_SEED_OFFSET = 20_000
#: Where expert ratios are cached for datasets the project may not write beside (a user's own
#: data folder, a read-only cache, the Minari store), one folder per dataset pair.
EXPERT_CACHE = Path("outputs") / "cache" / "expert_ratios"


@dataclass(frozen=True)
class Evaluation:
    """How a task evaluates and pictures one run's policies: ``rollouts`` episodes of at most
    ``steps`` steps per skill, videos of ``video_steps`` steps (0: none), successor features
    discounted by ``gamma``; env seeds from ``seed`` (the run's) and :data:`EVAL_SEED_OFFSET` /
    :data:`VIDEO_SEED_OFFSET`; ``epsilon`` titles the pictures."""

    rollouts: int
    steps: int
    video_steps: int
    gamma: float
    seed: int
    epsilon: float

    @classmethod
    def from_config(cls, cfg: Any) -> Evaluation:
        """A recipe config's: ``preset.eval_rollouts`` / ``eval_steps`` / ``video_steps``,
        ``gamma``, ``seed``, ``epsilon`` (0 where the recipe has none)."""
        p = cfg.preset
        epsilon = float(getattr(cfg, "epsilon", 0.0))
        return cls(p.eval_rollouts, p.eval_steps, p.video_steps, cfg.gamma, cfg.seed, epsilon)

    @property
    def env_seed(self) -> int:
        return EVAL_SEED_OFFSET + self.seed

    @property
    def video_seed(self) -> int:
        return VIDEO_SEED_OFFSET + self.seed


@dataclass
class TaskEvaluation:
    """What a task's evaluation reports.

    ``metrics``: the keys written into ``metrics.json`` besides the offline ones, at least
    ``return_pct_expert`` and ``per_skill`` (one dict per skill, each with
    ``return_pct_expert``), plus the task's own keys. ``scalars``: what is logged as
    ``eval/<name>`` (CSV / W&B). ``extra``: what the task's pictures reuse of the rollouts."""

    metrics: dict[str, Any]
    scalars: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


class Task:
    """One DOI task: data, projections, what the policy reads, evaluation and pictures.

    Attributes:
        name: the task's registered name (``solo12``, ``minari`` ...).
        keep_keys: further keys of both datasets the working copy keeps (the task's own
            evaluation statistics).
        expert: D_E, states only (an :class:`OfflineDataset` with ``expert=True``).
        offline: D_O, transitions with actions.
        expert_features: Π read by c(s) (standardised with D_E's statistics).
        skill_features: Π read by q(z|s) (standardised with D_O's); empty for a single policy.
        evaluation: the sizes and seeds of :meth:`evaluate` and :meth:`pictures`.
        policy_observation: indices into the flat observation the policy reads (``None``: all);
            the exported policies still take the whole observation.
        cache_dir: where the expert ratios of this pair of datasets are cached.
        env_options: what the exported policies' card records about the env.
        export_info: further entries of the exported policies' card.
        expert_path, offline_path: where D_E and D_O were read (a folder or a Minari id).

    Subclasses build these from a recipe config in ``__init__(cfg, device)`` and implement
    :meth:`evaluate`; :meth:`make_env`, :meth:`pictures`, :meth:`stats` and :meth:`summary`
    are optional.
    """

    name: ClassVar[str] = ""
    keep_keys: ClassVar[Sequence[str]] = ()

    def __init__(
        self,
        expert: OfflineDataset,
        offline: OfflineDataset,
        expert_features: FeatureSpec,
        skill_features: FeatureSpec,
        evaluation: Evaluation,
        *,
        policy_observation: Sequence[int] | None = None,
        cache_dir: Path | None = None,
        env_options: Mapping[str, Any] | None = None,
        export_info: Mapping[str, Any] | None = None,
        expert_path: Any = None,
        offline_path: Any = None,
    ) -> None:
        self.expert, self.offline = expert, offline
        self.expert_features = list(expert_features)
        self.skill_features = list(skill_features)
        self.evaluation = evaluation
        self.policy_observation = policy_observation
        self.cache_dir = cache_dir
        self.env_options = dict(env_options or {})
        self.export_info = dict(export_info or {})
        self.expert_path, self.offline_path = expert_path, offline_path

    def data(self, *, absorbing_states: bool = False, skill_features: bool = True) -> TaskData:
        """The working copy of the task's datasets with the projections and the task's
        statistics (:meth:`stats`); ``absorbing_states``: as
        :func:`~doi_torchrl.data.task_data.build_task_data`; ``skill_features=False``: no skill
        projection (a single policy, the SMODICE baseline)."""
        data = build_task_data(
            self.expert,
            self.offline,
            self.expert_features,
            self.skill_features if skill_features else [],
            keep_keys=self.keep_keys,
            env_options=self.env_options,
            expert_path=self.expert_path,
            offline_path=self.offline_path,
            absorbing_states=absorbing_states,
        )
        data.policy_observation = self.policy_observation
        self.stats(data)
        return data

    def stats(self, data: TaskData) -> None:
        """The task's own statistics of the working copy (e.g. SOLO12's successor features)."""

    def make_env(self, num_envs: int, seed: int, device: Any = "cpu", render: bool = False):
        """The env the policies are evaluated in, ``num_envs`` copies seeded from ``seed``."""
        raise NotImplementedError(f"task {self.name!r} has no env")

    def evaluate(self, data: TaskData, actor: Any, num_skills: int, device: Any) -> TaskEvaluation:
        """Every skill of ``actor`` rolled out in :meth:`make_env`."""
        raise NotImplementedError

    def pictures(
        self, data: TaskData, actor: Any, num_skills: int, out_dir: Path, evaluation: TaskEvaluation
    ) -> tuple[dict[str, Path], dict[str, Path]]:
        """``(plots, videos)``, two ``{name: path}`` dicts (the W&B keys), written into
        ``out_dir`` (``plots/``, ``videos/``)."""
        return {}, {}

    def summary(self, metrics: dict, out_dir: Path) -> bool:
        """Print the run's result the task's way; ``False``: the recipe's short one."""
        return False


#: ``name`` -> the :class:`Task` subclass registered under it.
TASKS: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: make ``cls`` the task ``cls.name`` of ``recipes/doi.py task=<name>``."""
    if not cls.name or cls.name in TASKS:
        raise ValueError(f"a task needs a new name, got {cls.name!r} (taken: {sorted(TASKS)})")
    TASKS[cls.name] = cls
    return cls
