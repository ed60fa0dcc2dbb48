"""The SOLO12 quadruped task (``recipes/doi.py task=solo12``): datasets collected by
:mod:`doi_torchrl.collect`, evaluation in :class:`~doi_torchrl.envs.Solo12Env` against the
scripted trot gait, one video per skill."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.collect import CACHE_MARKER, ensure_datasets
from doi_torchrl.config import DataConfig, PresetConfig, TaskConfig
from doi_torchrl.data import DatasetError, OfflineDataset
from doi_torchrl.data.layout import ACTION, OBSERVATION
from doi_torchrl.data.normalization import mean_std
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.envs import Solo12Env, TrotGait, render_rollout
from doi_torchrl.evaluation import SF_KEYS, evaluate_skills, sf_feature_values
from doi_torchrl.models import SkillConditionedPolicy
from doi_torchrl.plotting import pyplot, save_figure
from doi_torchrl.tasks.base import (
    EXPERT_CACHE,
    Evaluation,
    Task,
    TaskEvaluation,
    multipliers,
    register,
)

__all__ = ["Solo12Task", "plot_skill_frames", "write_skill_videos"]


def default_data_dir(preset: str, seed: int) -> Path:
    """The project's data cache folder ``outputs/data/solo12-<preset>-s<seed>``."""
    return Path(f"outputs/data/solo12-{preset}-s{seed}")


def _check_against_env(
    ds: OfflineDataset, env_options: dict[str, Any], *, actions: bool, path: Any
) -> None:
    """Refuse data whose observation (and action) dtype or width differs from the env's."""
    env = Solo12Env(1, **env_options)
    try:
        specs = {OBSERVATION: env.observation_spec[OBSERVATION]}
        if actions:
            specs[ACTION] = env.action_spec
    finally:
        env.close()
    for key, spec in specs.items():
        value = ds.td.get(key)
        want = [len(ds), *spec.shape[1:]]
        if value.dtype != spec.dtype or list(value.shape) != want:
            raise DatasetError(
                "data does not fit the SOLO12 env it is trained and evaluated in",
                key=key,
                expected=f"shape {want} dtype {spec.dtype} (env options {env_options})",
                found=f"shape {list(value.shape)} dtype {value.dtype}",
                path=path,
            )


def load_solo12_datasets(
    data_dir: str | os.PathLike | None = None,
    *,
    preset: Any = "quick",
    seed: int = 0,
    progress: bool = True,
    cache: bool | None = None,
) -> tuple[OfflineDataset, OfflineDataset, dict[str, Any], Path, Path]:
    """``(expert, offline, env_options, expert_path, offline_path)``: the datasets in
    ``data_dir``, checked against the SOLO12 env they were collected in.

    ``data_dir=None`` (:func:`default_data_dir`) is the project's cache folder: collected if
    absent, refreshed (saying why) if made with another preset/seed or unreadable. Any other
    ``data_dir`` is read, never replaced (an absent or empty one is collected into); ``cache``
    overrides which of the two a folder is. Concurrent runs on one folder wait for one another.
    """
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
    return expert, offline, env_options, expert_path, offline_path


def _sf_stats(data: TaskData) -> None:
    """The evaluation's successor features are standardised with D_O's statistics."""
    data.task_stats["sf"] = mean_std(sf_feature_values(data.transitions_td))


def expert_cache_dir(data_dir: Path) -> Path:
    """``<data_dir>/cache`` for a writable data cache the project made (it holds
    :data:`~doi_torchrl.collect.CACHE_MARKER`); else a folder under ``EXPERT_CACHE`` named after
    the folder's resolved path and its cards' sizes and modification times."""
    data_dir = Path(data_dir)
    if (data_dir / CACHE_MARKER).exists() and os.access(data_dir, os.W_OK):
        return data_dir / "cache"  # (a read-only cache is treated as the user's folder)
    stamp = [str(data_dir.resolve())]
    # hidden folders are staging or replaced copies of a dataset, not datasets
    for card in sorted(c for c in data_dir.glob("*/metadata.json") if c.parent.name[0] != "."):
        st = card.stat()
        stamp.append(f"{card.parent.name}:{st.st_size}:{st.st_mtime_ns}")
    return EXPERT_CACHE / hashlib.sha256("|".join(stamp).encode()).hexdigest()[:16]


def write_skill_videos(
    make_env, actor, num_skills: int, out_dir: str | os.PathLike, *, steps: int, seed: int = 0
) -> tuple[list[Path], list[np.ndarray]]:
    """One MP4 per skill (skill z drives env z of one batched ``Solo12Env``, tracking camera), a
    frame every 2 control steps (25 fps at SOLO12's 50 Hz control: rendering costs about 12 ms a
    frame on a CPU); returns the files written and each skill's frames ``[T, H, W, 3]``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = make_env(num_skills, seed)
    skills = torch.arange(num_skills, device=env.device)
    policy = SkillConditionedPolicy(actor, skills, num_skills)
    paths = [out_dir / f"skill_{z}.mp4" for z in range(num_skills)]
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            frames = render_rollout(
                env, policy, paths, max_steps=steps, indices=range(num_skills), every=2
            )
    finally:
        env.close()
    return [path if path.exists() else path.with_suffix(".gif") for path in paths], frames


def plot_skill_frames(
    frames: Sequence[np.ndarray], per_skill: Sequence[dict], path: str | os.PathLike
) -> Path:
    """Each skill's video frame at the middle of its video, side by side, titled with the
    skill's mean base height and return over the evaluation (``per_skill``)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 2.8), squeeze=False)
    for ax, video, skill in zip(axes[0], frames, per_skill, strict=True):
        ax.imshow(video[len(video) // 2])
        ax.set_title(
            f"skill {skill['skill']}: {100 * skill['base_height']:.1f} cm, "
            f"{skill['return_pct_expert']:.0f}%",
            fontsize=9,
        )
        ax.axis("off")
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the task
@register
class Solo12Task(Task):
    """SOLO12: the datasets in ``data.data_dir`` (default: the project's cache, collected on first
    use), Π of c(s) from ``data.expert_features`` and of q(z|s) from ``skill_features``."""

    name = "solo12"
    title = "SOLO12"
    keep_keys = SF_KEYS

    def __init__(
        self,
        task: TaskConfig,
        data: DataConfig,
        preset: PresetConfig,
        evaluation: Evaluation,
        *,
        skill_features: Sequence = (),
        device: Any = "cpu",
        progress: bool = True,
        evaluate: bool = True,
    ) -> None:
        data_dir = Path(data.data_dir or default_data_dir(preset.data_preset, data.data_seed))
        expert, offline, env_options, expert_path, offline_path = load_solo12_datasets(
            data_dir, preset=preset.data_preset, seed=data.data_seed, progress=progress
        )
        super().__init__(
            expert,
            offline,
            [tuple(x) for x in data.expert_features],
            [tuple(x) for x in skill_features],
            evaluation,
            cache_dir=expert_cache_dir(data_dir),
            env_options=env_options,
            export_info={
                "action": "joint targets = stance + action_scale * action, action in [-1, 1]",
            },
            expert_path=expert_path,
            offline_path=offline_path,
        )
        self.device = device

    def stats(self, data: TaskData) -> None:
        _sf_stats(data)

    def make_env(self, num_envs: int, seed: int, device: Any = None, render: bool = False):
        """The batched :class:`~doi_torchrl.envs.Solo12Env` the data came from."""
        device = self.device if device is None else device
        return Solo12Env(num_envs, device=device, seed=seed, **self.env_options)

    def evaluate(self, data: TaskData, actor, num_skills: int, device: Any) -> TaskEvaluation:
        """:func:`~doi_torchrl.evaluation.evaluate_skills` against the scripted gait."""
        e = self.evaluation
        result = evaluate_skills(
            lambda n, seed: self.make_env(n, seed),
            actor,
            num_skills,
            TrotGait(),
            rollouts=e.rollouts,
            steps=e.steps,
            sf_stats=data.task_stats["sf"],
            gamma=e.gamma,
            seed=e.env_seed,
        )
        metrics = {
            "sf_l2_distance": result.sf_l2_distance,
            "return_pct_expert": result.return_pct_expert,
            "base_height_std": result.base_height_std,
            "expert_return": result.expert_return,
            "per_skill": result.per_skill,
        }
        scalars = {
            k: float(metrics[k]) for k in ("sf_l2_distance", "return_pct_expert", "base_height_std")
        }
        for s in result.per_skill:
            for key in ("return_pct_expert", "base_height", "forward_velocity", "world_velocity"):
                scalars[f"{key}/{s['skill']}"] = float(s[key])
        return TaskEvaluation(metrics=metrics, scalars=scalars)

    def pictures(self, data, actor, num_skills: int, out_dir: Path, evaluation):
        if self.evaluation.video_steps <= 0:
            return {}, {}
        paths, frames = write_skill_videos(
            self.make_env,
            actor,
            num_skills,
            out_dir / "videos",
            steps=self.evaluation.video_steps,
            seed=self.evaluation.video_seed,
        )
        skills = plot_skill_frames(
            frames, evaluation.metrics["per_skill"], out_dir / "plots" / "skills.png"
        )
        return {"skills": skills}, {f"video/skill_{z}": p for z, p in enumerate(paths)}

    def summary_lines(self, metrics: dict) -> list[str]:
        """Diversity, return, per-skill body statistics, φ_z, σ(μ_z)."""
        if metrics.get("return_pct_expert") is None:
            return super().summary_lines(metrics)
        lines = [
            f"η ℓ1 distance {metrics['eta_l1_distance']:.3f}   "
            f"SF ℓ2 {metrics['sf_l2_distance']:.3f}   return "
            f"{metrics['return_pct_expert']:.1f}% of expert   std_z(height) "
            f"{100 * metrics['base_height_std']:.2f} cm",
            "skill  return%  height(m)  v_x(m/s)  world v(m/s)  falls   φ_z    σ(μ_z)",
        ]
        for s, phi, lam in zip(
            metrics["per_skill"], metrics["kl_estimate"], multipliers(metrics), strict=True
        ):
            lines.append(
                f"{s['skill']:>5}  {s['return_pct_expert']:7.1f}  {s['base_height']:9.3f}  "
                f"{s['forward_velocity']:8.3f}  {s['world_velocity']:12.3f}  {s['falls']:5d}  "
                f"{phi:5.2f}  {'-' if lam is None else format(lam, '6.3f'):>6}"
            )
        return lines
