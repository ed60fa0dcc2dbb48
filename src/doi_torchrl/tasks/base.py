"""What a task gives the DOI stages: :class:`Task`, registered by name, and its evaluation.

Every stage reads only the working copy (:class:`~doi_torchrl.data.task_data.TaskData`) a task
builds; a new task is one module with a :class:`Task` subclass decorated with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from doi_torchrl.config import PresetConfig
from doi_torchrl.data import OfflineDataset
from doi_torchrl.data.task_data import FeatureSpec, TaskData, build_task_data

__all__ = ["Evaluation", "Task", "TaskEvaluation", "register"]

#: The evaluation's and the videos' env seeds: the run's seed plus these offsets.
EVAL_SEED_OFFSET = 10_000
VIDEO_SEED_OFFSET = 20_000
#: Where expert ratios are cached for datasets the project may not write beside (a user's data
#: folder, a read-only cache, the Minari store), one folder per dataset pair.
EXPERT_CACHE = Path("outputs") / "cache" / "expert_ratios"


@dataclass(frozen=True)
class Evaluation:
    """How a task evaluates one run's policies: ``rollouts`` episodes of at most ``steps`` steps
    per skill, videos of ``video_steps`` steps (0: none), successor features discounted by
    ``gamma``, env seeds from ``seed`` (the run's); ``epsilon`` titles the pictures."""

    rollouts: int
    steps: int
    video_steps: int
    gamma: float
    seed: int
    epsilon: float

    @classmethod
    def of(cls, preset: PresetConfig, *, gamma: float, seed: int, epsilon: float = 0.0):
        """``preset``'s ``eval_rollouts`` / ``eval_steps`` / ``video_steps`` for a run."""
        return cls(
            preset.eval_rollouts, preset.eval_steps, preset.video_steps, gamma, seed, epsilon
        )

    @property
    def env_seed(self) -> int:
        return EVAL_SEED_OFFSET + self.seed

    @property
    def video_seed(self) -> int:
        return VIDEO_SEED_OFFSET + self.seed


@dataclass
class TaskEvaluation:
    """What a task's evaluation reports: ``metrics``, the ``metrics.json`` keys besides the
    offline ones (at least ``return_pct_expert`` and ``per_skill``, one dict per skill with its
    ``return_pct_expert``); ``scalars``, logged as ``eval/<name>``; ``extra``, what the pictures
    reuse of the rollouts."""

    metrics: dict[str, Any]
    scalars: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


class Task:
    """One DOI task: D_E (``expert``, states only) and D_O (``offline``, transitions), the Π read
    by c(s) (``expert_features``) and by q(z|s) (``skill_features``, empty for a single policy),
    the flat-observation indices the policy reads (``policy_observation``, ``None``: all), the
    expert-ratio cache (``cache_dir``), the exported policies' card entries (``env_options``,
    ``export_info``) and where the datasets were read (``expert_path``, ``offline_path``).

    Subclasses build these in ``__init__(task, data, preset, evaluation, *, skill_features,
    device, progress, evaluate)`` from the recipe's typed config and implement :meth:`evaluate`;
    :meth:`make_env`, :meth:`pictures`, :meth:`stats` and :meth:`summary_lines` are optional.
    """

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""  # how the run summary names the task (default: ``name``)
    keep_keys: ClassVar[Sequence[str]] = ()  # further dataset keys the working copy keeps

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
        """The working copy of the datasets with the projections and :meth:`stats`
        (``skill_features=False``: no skill projection, for a single policy)."""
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
            policy_observation=self.policy_observation,
        )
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

    def summary_lines(self, metrics: dict) -> list[str]:
        """The run summary's lines under its header: η ℓ1 and the return, then one per skill."""
        evaluated = metrics.get("return_pct_expert") is not None
        result = (
            f"return {metrics['return_pct_expert']:.1f}% of expert"
            if evaluated
            else "not evaluated (evaluate=false)"
        )
        lines = [f"η ℓ1 distance {metrics['eta_l1_distance']:.3f}   {result}"]
        for s, phi in zip(metrics["per_skill"], metrics["kl_estimate"], strict=True):
            ret = f"return {s['return_pct_expert']:.1f}%  " if evaluated else ""
            lines.append(f"skill {s['skill']}: {ret}φ_z {phi:.2f}")
        return lines


def multipliers(metrics: dict) -> list[float | None]:
    """The run's σ(μ_z) per skill; ``None`` each for a run without DOI (the SMODICE baseline)."""
    return metrics.get("multiplier") or [None] * len(metrics["per_skill"])


#: ``name`` -> the :class:`Task` subclass registered under it.
TASKS: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: make ``cls`` the task ``cls.name`` of ``recipes/doi.py task=<name>``."""
    if not cls.name or cls.name in TASKS:
        raise ValueError(f"a task needs a new name, got {cls.name!r} (taken: {sorted(TASKS)})")
    TASKS[cls.name] = cls
    return cls
