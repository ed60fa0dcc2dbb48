"""Online evaluation of skill policies in the batched SOLO12 env (the paper's Section 6,
docs/algorithm.md, "Evaluation protocol").

Every skill runs ``rollouts`` times in one batched :class:`~doi_torchrl.envs.Solo12Env`, the
expert reference gait in an env of the same seed (the same initial states); episodes end at the
first fall, everything after it is masked out. Per skill: the return as % of the expert's,
body-frame forward velocity, world-frame progress (horizontal displacement per second), mean
base height, falls; across skills the mean pairwise ‖ψ_zi − ψ_zj‖₂ of the Monte-Carlo successor
features ψ_z = (1-γ) mean_rollouts Σ_t γ^t φ(s_t), φ = (base height, vertical velocity, roll
rate, pitch rate) standardised with D_O's statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.envs import Solo12Config
from doi_torchrl.metrics import successor_feature_distance, successor_features
from doi_torchrl.models import SkillConditionedPolicy

__all__ = ["evaluate_skills"]

#: The keys the successor features φ read.
SF_KEYS = ("base_height", "base_linvel", "base_angvel")


def _rollout(env, policy: TensorDictModuleBase, steps: int) -> TensorDictBase:
    """``env.rollout(steps, policy)`` with deterministic actions, never stopping early."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        traj = env.rollout(steps, policy, break_when_any_done=False, auto_reset=True).to("cpu")
    env.close()
    return traj


def rollout_features(traj: TensorDictBase, control_dt: float) -> dict[str, torch.Tensor]:
    """Per-env summaries of a ``[N, T]`` rollout masked after the first fall; ``control_dt``
    (s per step) turns the displacement into the world-frame velocity."""
    nxt = traj["next"]
    done = nxt["done"].reshape(nxt.shape[0], nxt.shape[1]).float()
    mask = ((torch.cumsum(done, dim=1) - done) == 0).float()  # up to the first done step
    length = mask.sum(1).clamp_min(1.0)
    reward = nxt["reward"].reshape(mask.shape)
    height = nxt["base_height"].reshape(mask.shape)
    pos = nxt["base_pos"]
    last = (length.long() - 1).clamp_min(0)
    start_pos = traj["base_pos"][:, 0, :2]
    end_pos = pos[torch.arange(pos.shape[0]), last, :2]
    falls = (nxt["terminated"].reshape(mask.shape).float() * mask).sum(1)
    return {
        "mask": mask,
        "return": (reward * mask).sum(1),
        "forward_velocity": (nxt["base_linvel"][..., 0] * mask).sum(1) / length,
        "world_velocity": (end_pos - start_pos).norm(dim=-1) / (length * control_dt),
        "base_height": (height * mask).sum(1) / length,
        "falls": falls,
        "length": length,
    }


def sf_feature_values(td: TensorDictBase) -> torch.Tensor:
    """φ(s) = (base height, vertical velocity, roll rate, pitch rate) ``[..., 4]``,
    unstandardised (D_O's statistics of it standardise the evaluation's φ)."""
    return torch.cat(
        [td["base_height"], td["base_linvel"][..., 2:3], td["base_angvel"][..., 0:2]], dim=-1
    ).float()


@dataclass
class EvaluationResult:
    """Metrics of one evaluation; ``per_skill`` is a list of dicts (one per skill)."""

    expert_return: float
    return_pct_expert: float
    sf_l2_distance: float
    base_height_std: float
    per_skill: list[dict]


def evaluate_skills(
    make_env,
    actor: TensorDictModuleBase,
    num_skills: int,
    expert_policy: TensorDictModuleBase,
    *,
    rollouts: int = 30,
    steps: int = Solo12Config.episode_length,
    sf_stats: tuple[torch.Tensor, torch.Tensor],
    gamma: float = 0.99,
    seed: int = 0,
) -> EvaluationResult:
    """Roll out every skill ``rollouts`` times and the expert ``rollouts`` times;
    ``make_env(num_envs, seed)`` builds the batched env, ``sf_stats`` is D_O's ``(mean, std)``
    of :func:`sf_feature_values`."""
    n = num_skills * rollouts
    skills = torch.arange(num_skills).repeat_interleave(rollouts)
    env = make_env(n, seed)
    policy = SkillConditionedPolicy(actor, skills.to(env.device), num_skills)
    config = getattr(env, "config", None)
    control_dt = float(getattr(config, "control_dt", Solo12Config.control_dt))
    traj = _rollout(env, policy, steps)
    expert_traj = _rollout(make_env(rollouts, seed), expert_policy, steps)

    feats = rollout_features(traj, control_dt)
    expert_return = float(rollout_features(expert_traj, control_dt)["return"].mean())
    mean, std = sf_stats
    phi = sf_feature_values(traj["next"])
    phi = (phi - mean.to(phi)) / std.to(phi).clamp_min(1e-6)
    psi = successor_features(
        phi.reshape(num_skills, rollouts, steps, -1),
        gamma=gamma,
        valid=feats["mask"].reshape(num_skills, rollouts, steps).bool(),
    )
    per_skill = []
    for z in range(num_skills):
        sel = skills == z
        per_skill.append(
            {
                "skill": z,
                "return_pct_expert": 100.0 * float(feats["return"][sel].mean()) / expert_return,
                "forward_velocity": float(feats["forward_velocity"][sel].mean()),
                "world_velocity": float(feats["world_velocity"][sel].mean()),
                "base_height": float(feats["base_height"][sel].mean()),
                "falls": int(feats["falls"][sel].sum()),
                "episode_length": float(feats["length"][sel].mean()),
            }
        )
    heights = torch.tensor([s["base_height"] for s in per_skill])
    return EvaluationResult(
        expert_return=expert_return,
        return_pct_expert=float(sum(s["return_pct_expert"] for s in per_skill) / num_skills),
        sf_l2_distance=float(successor_feature_distance(psi)),
        base_height_std=float(heights.std(unbiased=False)) if num_skills > 1 else 0.0,
        per_skill=per_skill,
    )
