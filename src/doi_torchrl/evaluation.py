"""Online evaluation of skill policies in the batched SOLO12 env.

The protocol is the paper's Section 6 (docs/algorithm.md, "Evaluation protocol").

One batched :class:`~doi_torchrl.envs.Solo12Env` runs every skill at once (``rollouts`` envs per
skill); the expert reference gait runs in an env with the same seed, so both see the same initial
states. Episodes end at the first fall (``terminated``); everything after it is masked out.

Reported per skill: return as % of the expert's return, body-frame forward velocity, world-frame
progress (horizontal displacement per second: policies that circle have a high body-frame v_x but
little progress), mean base height, falls; and across skills the Monte-Carlo successor features
ψ_z = (1-γ) mean_rollouts Σ_t γ^t φ(s_t) with φ = (base height, vertical velocity, roll rate, pitch
rate) standardised with D_O's statistics, summarised as the mean pairwise ‖ψ_zi − ψ_zj‖₂.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.envs._config import Solo12Config
from doi_torchrl.metrics import successor_feature_distance, successor_features
from doi_torchrl.models import SkillConditionedPolicy

__all__ = [
    "EvaluationResult",
    "alive_mask",
    "evaluate_skills",
    "rollout_features",
    "rollout_policy",
]


def alive_mask(done: torch.Tensor) -> torch.Tensor:
    """``[N, T]`` float mask: 1 up to and including each env's first done step, 0 after."""
    done = done.reshape(done.shape[0], done.shape[1]).float()
    ended_before = torch.cumsum(done, dim=1) - done
    return (ended_before == 0).float()


def rollout_policy(env, policy: TensorDictModuleBase, steps: int) -> TensorDictBase:
    """``env.rollout(steps, policy)`` with deterministic actions, never stopping early."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy, break_when_any_done=False, auto_reset=True)


def rollout_features(
    traj: TensorDictBase, control_dt: float = Solo12Config.control_dt
) -> dict[str, torch.Tensor]:
    """Per-env summaries of a ``[N, T]`` rollout (masked at the first fall).

    ``control_dt`` (s per step, the env's ``config.control_dt``; default the SOLO12 task's)
    turns the displacement into the world-frame velocity."""
    nxt = traj["next"]
    mask = alive_mask(nxt["done"])
    length = mask.sum(1).clamp_min(1.0)
    reward = nxt["reward"].reshape(mask.shape)
    height = nxt["base_height"].reshape(mask.shape)
    linvel = nxt["base_linvel"]
    pos = nxt["base_pos"]
    last = (length.long() - 1).clamp_min(0)
    start_pos = traj["base_pos"][:, 0, :2]
    end_pos = pos[torch.arange(pos.shape[0]), last, :2]
    world_velocity = (end_pos - start_pos).norm(dim=-1) / (length * control_dt)
    falls = (nxt["terminated"].reshape(mask.shape).float() * mask).sum(1)
    return {
        "mask": mask,
        "return": (reward * mask).sum(1),
        "forward_velocity": (linvel[..., 0] * mask).sum(1) / length,
        "world_velocity": world_velocity,
        "base_height": (height * mask).sum(1) / length,
        "falls": falls,
        "length": length,
    }


#: The keys the successor features φ read.
SF_KEYS = ("base_height", "base_linvel", "base_angvel")


def sf_feature_values(td: TensorDictBase) -> torch.Tensor:
    """φ(s) = (base height, vertical velocity, roll rate, pitch rate), unstandardised ``[..., 4]``
    (docs/algorithm.md, "Evaluation protocol"); D_O's statistics of it standardise the
    evaluation's φ."""
    return torch.cat(
        [td["base_height"], td["base_linvel"][..., 2:3], td["base_angvel"][..., 0:2]], dim=-1
    ).float()


def sf_features(traj: TensorDictBase, stats: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """φ(s_t) of a ``[N, T]`` rollout, standardised with ``stats``: ``[N, T, 4]``."""
    phi = sf_feature_values(traj["next"])
    mean, std = stats
    return (phi - mean.to(phi)) / std.to(phi).clamp_min(1e-6)


def _control_dt(env) -> float:
    """The env's control period (s): ``env.config.control_dt`` for a SOLO12 env."""
    config = getattr(env, "config", None)
    return float(getattr(config, "control_dt", Solo12Config.control_dt))


@dataclass
class EvaluationResult:
    """Metrics of one evaluation; ``per_skill`` is a list of dicts (one per skill)."""

    expert_return: float
    return_pct_expert: float
    sf_l2_distance: float
    base_height_std: float
    per_skill: list[dict]
    successor_features: torch.Tensor

    def to_dict(self) -> dict:
        return {
            "expert_return": self.expert_return,
            "return_pct_expert": self.return_pct_expert,
            "sf_l2_distance": self.sf_l2_distance,
            "base_height_std": self.base_height_std,
            "per_skill": self.per_skill,
        }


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
    """Roll out every skill ``rollouts`` times and the expert ``rollouts`` times.

    ``make_env(num_envs, seed)`` builds the batched env (same seed → same initial states).
    """
    n = num_skills * rollouts
    skills = torch.arange(num_skills).repeat_interleave(rollouts)
    env = make_env(n, seed)
    policy = SkillConditionedPolicy(actor, skills.to(env.device), num_skills)
    control_dt = _control_dt(env)
    traj = rollout_policy(env, policy, steps).to("cpu")
    env.close()
    expert_env = make_env(rollouts, seed)
    expert_traj = rollout_policy(expert_env, expert_policy, steps).to("cpu")
    expert_env.close()

    feats = rollout_features(traj, control_dt)
    expert_return = float(rollout_features(expert_traj, control_dt)["return"].mean())
    phi = sf_features(traj, sf_stats)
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
        successor_features=psi,
    )
