"""The PointMaze with several routes (``recipes/doi.py task=pointmaze``).

D_E and D_O of :func:`doi_torchrl.collect.pointmaze.collect_pointmaze` for
``(preset.data_preset, data_seed)`` in the local Minari store, collected there first if absent;
Π of c(s) and q(z|s) is the point's ``(x, y)`` (``achieved_goal``), the policy observes
``(x, y, vx, vy)``. The evaluation reports success rates, route shares and
``return_pct_expert``; pictures: ``plots/trajectories.png`` and ``videos/skill_<z>.mp4``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from doi_torchrl.collect.pointmaze import (
    POLICY_OBSERVATION_KEY,
    PROJECTION_KEY,
    collect_pointmaze,
    dataset_ids,
)
from doi_torchrl.config import DataConfig, PresetConfig, TaskConfig
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.envs.pointmaze import route_maze
from doi_torchrl.envs.pointmaze_eval import (
    evaluate_pointmaze_skills,
    json_metrics,
    plot_trajectories,
    write_pointmaze_videos,
)
from doi_torchrl.tasks.base import Evaluation, TaskEvaluation, multipliers, register
from doi_torchrl.tasks.minari import MinariTask, ensure_collected

__all__ = ["PointMazeTask"]

#: The env's observation entries in the order of the flat ``"observation"`` of the data.
ENV_OBSERVATION_KEYS = ("achieved_goal", "desired_goal", "observation")


def ensure_pointmaze_datasets(preset: str, seed: int) -> tuple[str, str]:
    """``(expert_id, offline_id)`` of the PointMaze datasets for ``(preset, seed)`` in the local
    Minari store, collected there first if absent (:func:`.minari.ensure_collected`)."""
    return ensure_collected(
        dataset_ids(preset, seed),
        lambda: collect_pointmaze(preset, seed, overwrite=True),
        f"PointMaze datasets ({preset}, seed {seed})",
    )


def _policy_indices(task: MinariTask) -> list[int]:
    """Indices of ``obs_observation`` ``(x, y, vx, vy)`` in the flat observation."""
    td = task.offline.td
    start = 0
    for key in task.offline.card.observation_keys:
        width = td[key].shape[-1]
        if key == POLICY_OBSERVATION_KEY:
            return list(range(start, start + width))
        start += width
    raise ValueError(
        f"{task.offline_path}: no {POLICY_OBSERVATION_KEY!r} among the observation keys "
        f"{list(task.offline.card.observation_keys)}"
    )


@register
class PointMazeTask(MinariTask):
    """The PointMaze: the datasets of ``(preset.data_preset, data.data_seed)`` in the local
    Minari store (collected there first), Π the point's (x, y)."""

    name = "pointmaze"
    title = "PointMaze"

    def __init__(
        self,
        task: TaskConfig,
        data: DataConfig,
        preset: PresetConfig,
        evaluation: Evaluation,
        *,
        skill_features: Any = (),
        device: Any = "cpu",
        progress: bool = True,
        evaluate: bool = True,
    ) -> None:
        expert_id, offline_id = ensure_pointmaze_datasets(preset.data_preset, data.data_seed)
        maze = TaskConfig(
            name=self.name,
            offline=offline_id,
            expert=expert_id,
            expert_features=[PROJECTION_KEY],
            skill_features=[PROJECTION_KEY],
        )
        super().__init__(maze, data, preset, evaluation, device=device, evaluate=evaluate)
        self.maze = route_maze()
        self.steps = int(self.offline.card.episode_length)
        self.policy_observation = _policy_indices(self)
        self.env_options = {"pointmaze": {"offline": offline_id, "expert": expert_id}}
        self.export_info = {
            "action": "the point's force in [-1, 1]^2",
            "observation": "achieved_goal (x, y), desired_goal, observation (x, y, vx, vy)",
        }

    def evaluate(self, data: TaskData, actor, num_skills: int, device: Any) -> TaskEvaluation:
        result = evaluate_pointmaze_skills(
            actor,
            num_skills,
            episodes=self.evaluation.rollouts,
            seed=self.evaluation.env_seed,
            maze=self.maze,
            max_episode_steps=self.steps,
            observation_keys=ENV_OBSERVATION_KEYS,
            device=device,
        )
        metrics = json_metrics(result)
        metrics["eval_seed"] = metrics.pop("seed")  # "seed" is the run's seed in metrics.json
        metrics["per_skill"] = [{"skill": z, **s} for z, s in enumerate(metrics["per_skill"])]
        scalars = {
            k: float(metrics[k])
            for k in ("success_rate", "return_pct_expert", "expert_success_rate")
        }
        for s in metrics["per_skill"]:
            z = s["skill"]
            scalars[f"success_rate/{z}"] = s["success_rate"]
            scalars[f"return_pct_expert/{z}"] = s["return_pct_expert"]
            for route, share in s["route_share"].items():
                scalars[f"route_share/{z}/{route}"] = share
        return TaskEvaluation(metrics=metrics, scalars=scalars, extra={"result": result})

    def pictures(self, data, actor, num_skills: int, out_dir: Path, evaluation):
        e = self.evaluation
        path = plot_trajectories(
            evaluation.extra["result"],
            out_dir / "plots" / "trajectories.png",
            self.maze,
            title=f"PointMaze skills (ε = {e.epsilon}, |Z| = {num_skills}, seed {e.seed})",
        )
        videos: dict[str, Path] = {}
        if e.video_steps > 0:
            device = next(actor.parameters()).device
            paths = write_pointmaze_videos(
                actor,
                num_skills,
                out_dir / "videos",
                seed=e.video_seed,
                maze=self.maze,
                max_episode_steps=min(int(e.video_steps), self.steps),
                observation_keys=ENV_OBSERVATION_KEYS,
                device=device,
            )
            videos = {f"video/skill_{z}": p for z, p in enumerate(paths)}
        return {"trajectories": path}, videos

    def summary_lines(self, metrics: dict) -> list[str]:
        """Success, route shares per skill, η ℓ1, φ_z, σ(μ_z)."""
        if metrics.get("return_pct_expert") is None:
            return super().summary_lines(metrics)

        def shares(share: dict) -> str:
            return " ".join(f"{k}:{v:.2f}" for k, v in share.items())

        lines = [
            f"η ℓ1 distance {metrics['eta_l1_distance']:.3f}   success "
            f"{metrics['success_rate']:.2f} (expert {metrics['expert_success_rate']:.2f}, routes "
            f"{shares(metrics['expert_route_share'])})   return "
            f"{metrics['return_pct_expert']:.1f}%"
        ]
        for s, phi, lam in zip(
            metrics["per_skill"], metrics["kl_estimate"], multipliers(metrics), strict=True
        ):
            lines.append(
                f"skill {s['skill']}: success {s['success_rate']:.2f}  routes "
                f"{shares(s['route_share'])}  return {s['return_pct_expert']:.1f}%  "
                f"φ_z {phi:.2f}  σ(μ_z) {'-' if lam is None else format(lam, '.3f')}"
            )
        return lines
