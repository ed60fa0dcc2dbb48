"""MuJoCo locomotion from observation (``recipes/doi.py task=locomotion task.env=Hopper-v5``).

D_E and D_O of :func:`doi_torchrl.collect.locomotion.collect_locomotion` for ``(task.env,
preset.data_preset, data_seed)`` in the local Minari store, collected there first with the expert
``task.expert_policy`` (default: the one shipped for the env). c(s) reads the whole observation
(SMODICE's discriminator reads the full state); q(z|s) and the online diversity (SF ℓ2) read
the torso's height and forward velocity (:data:`~doi_torchrl.envs.locomotion.SKILL_FEATURES`).
The evaluation is the Minari task's (return % of the expert data's mean return, SF ℓ2) plus
D4RL's normalised score per skill and on average.
"""

from __future__ import annotations

from typing import Any

from doi_torchrl.collect.locomotion import LOCOMOTION_PRESETS, collect_locomotion, dataset_ids
from doi_torchrl.config import ConfigError, DataConfig, PresetConfig, TaskConfig
from doi_torchrl.data.task_data import TaskData
from doi_torchrl.envs.locomotion import LOCOMOTION_ENVS, SKILL_FEATURES, shipped_expert
from doi_torchrl.tasks.base import Evaluation, TaskEvaluation, register
from doi_torchrl.tasks.minari import MinariTask, ensure_collected

__all__ = ["LocomotionTask"]


@register
class LocomotionTask(MinariTask):
    """Hopper, Walker2d, HalfCheetah or Ant (``task.env``) from random + expert data."""

    name = "locomotion"
    title = "MuJoCo locomotion"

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
        env = task.env or "Hopper-v5"
        if env not in LOCOMOTION_ENVS:
            raise ConfigError(
                f"invalid configuration:\n  task.env must be one of {sorted(LOCOMOTION_ENVS)}, "
                f"got {env!r}"
            )
        size = preset.data_preset
        if size not in LOCOMOTION_PRESETS:
            raise ConfigError(
                "invalid configuration:\n  preset.data_preset must be one of "
                f"{sorted(LOCOMOTION_PRESETS)} for task=locomotion, got {size!r}"
            )
        seed = data.data_seed
        ids = dataset_ids(env, size, seed)
        ensure_collected(
            ids,
            lambda: collect_locomotion(
                env, task.expert_policy or shipped_expert(env), size, seed, overwrite=True
            ),
            f"{env} datasets ({size}, seed {seed})",
        )
        locomotion = TaskConfig(
            name=self.name,
            expert=ids[0],
            offline=ids[1],
            skill_features=list(SKILL_FEATURES[env]),
            env=env,
        )
        super().__init__(locomotion, data, preset, evaluation, device=device, evaluate=evaluate)
        self.env_id = env
        self.reference = LOCOMOTION_ENVS[env]
        self.env_options = {"locomotion": {"env": env, "offline": ids[1], "expert": ids[0]}}
        self.export_info = {
            "action": f"{env}'s action in [-1, 1]",
            "observation": f"{env}'s observation (Gymnasium v5), float32",
        }

    def evaluate(self, data: TaskData, actor, num_skills: int, device: Any) -> TaskEvaluation:
        result = super().evaluate(data, actor, num_skills, device)
        skills, feats, valid = result.extra["rollout_features"]  # standardised (height, v_x)
        if data.skill_feature_stats is not None:
            mean, std = data.skill_feature_stats
            feats = feats * std + mean
        for skill in result.metrics["per_skill"]:
            z = skill["skill"]
            if feats.shape[-1] == 2:  # (none for SMODICE's one policy: no skill projection)
                visited = feats[skills == z][valid[skills == z]]  # [steps, 2]: steps alive
                skill["torso_height"], skill["forward_velocity"] = visited.mean(0).tolist()
            skill["normalised_score"] = self.reference.normalised(skill["return"])
            result.scalars[f"normalised_score/{z}"] = skill["normalised_score"]
        scores = [s["normalised_score"] for s in result.metrics["per_skill"]]
        result.metrics["normalised_score"] = sum(scores) / len(scores)
        result.scalars["normalised_score"] = result.metrics["normalised_score"]
        return result

    def summary_lines(self, metrics: dict) -> list[str]:
        lines = super().summary_lines(metrics)
        if metrics.get("normalised_score") is None:
            return lines
        head = (
            f"D4RL-normalised score {metrics['normalised_score']:.1f} (D4RL's random "
            f"{self.reference.random:.0f} / expert {self.reference.expert:.0f})"
            + (f"   SF ℓ2 {metrics['sf_l2_distance']:.3f}" if "sf_l2_distance" in metrics else "")
        )
        per_skill = [
            f"skill {s['skill']}: score {s['normalised_score']:.1f}"
            + (
                f"  torso height {s['torso_height']:.3f} m  forward velocity "
                f"{s['forward_velocity']:.2f} m/s"
                if "torso_height" in s
                else ""
            )
            for s in metrics["per_skill"]
        ]
        return [*lines, head, *per_skill]
