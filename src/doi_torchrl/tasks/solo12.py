"""The SOLO12 quadruped task: its datasets (collected by :mod:`doi_torchrl.collect`), the
projections the paper uses, the env spec check, and the evaluation in the batched
:class:`~doi_torchrl.envs.Solo12Env` against the scripted trot gait."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from doi_torchrl.data import DatasetError, OfflineDataset
from doi_torchrl.data.layout import ACTION, OBSERVATION
from doi_torchrl.data.normalization import mean_std
from doi_torchrl.evaluation import SF_KEYS, sf_feature_values
from doi_torchrl.pipeline.data import FeatureSpec, TaskData, build_task_data
from doi_torchrl.tasks.base import Task, TaskEvaluation

__all__ = [
    "EXPERT_FEATURES",
    "SKILL_FEATURES",
    "default_data_dir",
    "load_solo12_data",
    "evaluate_solo12",
    "print_solo12_summary",
    "solo12_make_env",
    "solo12_task",
]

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


def default_data_dir(preset: str, seed: int) -> Path:
    """The project's data cache folder ``outputs/data/solo12-<preset>-s<seed>``."""
    return Path(f"outputs/data/solo12-{preset}-s{seed}")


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


def _solo12_datasets(data_dir, preset, seed, progress, cache):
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
    return expert, offline, env_options, expert_path, offline_path


def load_solo12_data(
    data_dir: str | os.PathLike | None = None,
    *,
    preset: str = "quick",
    seed: int = 0,
    expert_features: FeatureSpec = EXPERT_FEATURES,
    skill_features: FeatureSpec = SKILL_FEATURES,
    progress: bool = True,
    cache: bool | None = None,
) -> TaskData:
    """The datasets in ``data_dir``, validated, with the projected features computed once.

    ``data_dir=None`` (or :func:`default_data_dir`) is the project's cache folder: collected
    with :func:`doi_torchrl.collect.ensure_datasets` if absent, refreshed (after saying why)
    if it was made with another preset/seed or does not load. Any other ``data_dir`` is read,
    never replaced: datasets that do not load or were collected with another configuration
    stop the run with the reason; an absent or empty one is collected into. ``cache``
    overrides which of the two a folder is. Concurrent runs on one folder wait for one
    another instead of collecting it twice.
    """
    expert, offline, env_options, expert_path, offline_path = _solo12_datasets(
        data_dir, preset, seed, progress, cache
    )
    return _working_copy(
        expert, offline, env_options, expert_features, skill_features, expert_path, offline_path
    )


def _working_copy(expert, offline, env_options, expert_features, skill_features, e_path, o_path):
    data = build_task_data(
        expert,
        offline,
        expert_features,
        skill_features,
        keep_keys=SF_KEYS,
        env_options=env_options,
        expert_path=e_path,
        offline_path=o_path,
    )
    _sf_stats(data)
    return data


# --------------------------------------------------------------------------- the task
def solo12_task(cfg: Any, device: torch.device, *, skill_features: bool = True) -> Task:
    """The SOLO12 task of a recipe config (``data_dir``, ``data_seed``, ``preset.data_preset``,
    ``expert_features``, ``skill_features``; evaluation sizes from ``preset``)."""
    from doi_torchrl.pipeline.config import data_dir_from_config, expert_cache_dir

    data_dir = data_dir_from_config(cfg)
    expert, offline, env_options, expert_path, offline_path = _solo12_datasets(
        data_dir, cfg.preset.data_preset, cfg.data_seed, cfg.progress, None
    )

    make_env = solo12_make_env(env_options, device)

    def evaluate(data: TaskData, actor, num_skills: int, device: Any) -> TaskEvaluation:
        return _evaluate_solo12(cfg, data, actor, num_skills, make_env)

    return Task(
        name="solo12",
        expert=expert,
        offline=offline,
        expert_features=[tuple(x) for x in cfg.expert_features],
        skill_features=[tuple(x) for x in cfg.skill_features] if skill_features else [],
        evaluate=evaluate,
        make_env=make_env,
        pictures=_solo12_videos,
        keep_keys=SF_KEYS,
        cache_dir=expert_cache_dir(data_dir),
        env_options=env_options,
        export_info={
            "action": "joint targets = stance + action_scale * action, action in [-1, 1]",
        },
        summary=print_solo12_summary,
        stats=_sf_stats,
        expert_path=expert_path,
        offline_path=offline_path,
    )


def _solo12_videos(cfg, data, actor, num_skills: int, out_dir: Path, evaluation):
    """One video per skill (env 0 of a 1-env Solo12Env, tracking camera)."""
    from doi_torchrl.pipeline.outputs import write_skill_videos

    if cfg.preset.video_steps <= 0:
        return {}, {}
    paths = write_skill_videos(
        evaluation.make_env,
        actor,
        num_skills,
        out_dir / "videos",
        steps=cfg.preset.video_steps,
        seed=20_000 + cfg.seed,
    )
    return {}, {f"video/skill_{z}": p for z, p in enumerate(paths)}


def _sf_stats(data: TaskData) -> None:
    """The evaluation's successor features are standardised with D_O's statistics."""
    data.sf_stats = mean_std(sf_feature_values(data.transitions_td))


def solo12_make_env(env_options: dict[str, Any], device: Any):
    """``make_env(num_envs, seed, device=device)``: the batched Solo12Env the data came from."""

    def make_env(n: int, seed: int, device: Any = device):
        from doi_torchrl.envs import Solo12Env

        return Solo12Env(n, device=device, seed=seed, **env_options)

    return make_env


def evaluate_solo12(cfg, data: TaskData, actor, num_skills: int, make_env):
    """:func:`~doi_torchrl.evaluation.evaluate_skills` in the env the data was collected in,
    against the scripted reference gait from the same initial states."""
    from doi_torchrl.envs import TrotGait
    from doi_torchrl.evaluation import evaluate_skills

    return evaluate_skills(
        lambda n, seed: make_env(n, seed),
        actor,
        num_skills,
        TrotGait(),
        rollouts=cfg.preset.eval_rollouts,
        steps=cfg.preset.eval_steps,
        sf_stats=data.sf_stats,
        gamma=cfg.gamma,
        seed=10_000 + cfg.seed,
    )


def _evaluate_solo12(cfg, data: TaskData, actor, num_skills: int, make_env) -> TaskEvaluation:
    result = evaluate_solo12(cfg, data, actor, num_skills, make_env)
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
    return TaskEvaluation(metrics=metrics, scalars=scalars, make_env=make_env)


def print_solo12_summary(metrics: dict, out_dir: Path) -> None:
    """The run's result on SOLO12: diversity, return, per-skill body statistics, φ_z, σ(μ_z)."""
    print(
        f"\nDOI on SOLO12: ε = {metrics['epsilon']}, |Z| = {metrics['num_skills']}, "
        f"α = {metrics['diversity_scale']}  ->  {out_dir}"
    )
    print(
        f"  η ℓ1 distance {metrics['eta_l1_distance']:.3f}   SF ℓ2 {metrics['sf_l2_distance']:.3f}"
        f"   return {metrics['return_pct_expert']:.1f}% of expert   std_z(height) "
        f"{100 * metrics['base_height_std']:.2f} cm"
    )
    print("  skill  return%  height(m)  v_x(m/s)  world v(m/s)  falls   φ_z    σ(μ_z)")
    for s, phi, lam in zip(
        metrics["per_skill"], metrics["kl_estimate"], metrics["multiplier"], strict=True
    ):
        print(
            f"  {s['skill']:>5}  {s['return_pct_expert']:7.1f}  {s['base_height']:9.3f}  "
            f"{s['forward_velocity']:8.3f}  {s['world_velocity']:12.3f}  {s['falls']:5d}  "
            f"{phi:5.2f}  {lam:6.3f}"
        )
    print(f"  time {metrics['total_time_s']:.0f} s  {metrics['timings_s']}")
