"""Gymnasium's MuJoCo locomotion envs (``Hopper-v5``, ``Walker2d-v5``, ``HalfCheetah-v5``,
``Ant-v5``) as TorchRL envs, and D4RL's reference returns for their normalised scores.

The envs are Gymnasium's own (``gymnasium[mujoco]``, MuJoCo 3+), wrapped by TorchRL's
``GymEnv`` with the transforms every TorchRL SAC recipe uses: ``InitTracker``, a
``StepCounter`` truncating at the env's 1000 steps, ``DoubleToFloat`` (float32 observations)
and ``RewardSum`` (the episode return, ``episode_reward``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

__all__ = [
    "EPISODE_STEPS",
    "LOCOMOTION_ENVS",
    "SKILL_FEATURES",
    "ReferenceReturns",
    "make_locomotion_env",
    "shipped_expert",
]

#: Gymnasium's episode length for these envs (its ``TimeLimit``), kept by the ``StepCounter``.
EPISODE_STEPS = 1000
#: The torso's height and forward velocity in each env's flat observation (Gymnasium v5, which
#: leaves the torso's x (and Ant's y) position out): DOI's skill features for q(z|s) and SF ℓ2.
SKILL_FEATURES: dict[str, list[int]] = {
    "Hopper-v5": [0, 5],  # qpos[1:] (rootz first), then qvel (rootx's first)
    "Walker2d-v5": [0, 8],
    "HalfCheetah-v5": [0, 8],
    "Ant-v5": [0, 13],  # qpos[2:] (torso z first), then qvel
}
#: The experts trained by recipes/train_expert.py that ship with the package (<env>.pt).
EXPERTS_DIR = Path(__file__).parent / "experts"


@dataclass(frozen=True)
class ReferenceReturns:
    """D4RL's reference returns of an env (``d4rl/infos.py``: ``REF_MIN_SCORE`` from a random
    policy, ``REF_MAX_SCORE`` from its expert), for the normalised score
    ``100 · (R − random) / (expert − random)`` comparable with the literature's tables."""

    random: float
    expert: float

    def normalised(self, episode_return: float) -> float:
        return 100.0 * (episode_return - self.random) / (self.expert - self.random)


#: The locomotion envs DOI's benchmark reads, with D4RL's reference returns.
LOCOMOTION_ENVS: dict[str, ReferenceReturns] = {
    "Hopper-v5": ReferenceReturns(random=-20.272305, expert=3234.3),
    "Walker2d-v5": ReferenceReturns(random=1.629008, expert=4592.3),
    "HalfCheetah-v5": ReferenceReturns(random=-280.178953, expert=12135.0),
    "Ant-v5": ReferenceReturns(random=-325.6, expert=3879.7),
}


def make_locomotion_env(
    env_id: str, *, seed: int = 0, device: Any = "cpu", max_steps: int = EPISODE_STEPS
) -> TransformedEnv:
    """One Gymnasium env ``env_id`` as a TorchRL env seeded with ``seed``: observation
    ``"observation"`` (float32), ``("next", "episode_reward")`` the return so far, episodes
    truncated at ``max_steps`` steps."""
    env = TransformedEnv(
        GymEnv(env_id, device=device),
        Compose(InitTracker(), StepCounter(max_steps), DoubleToFloat(), RewardSum()),
    )
    env.set_seed(seed)
    return env


def shipped_expert(env_id: str) -> Path:
    """The expert of ``env_id`` that ships with the package; a missing one is refused with the
    command that trains it."""
    path = EXPERTS_DIR / f"{env_id}.pt"
    if not path.is_file():
        raise FileNotFoundError(
            f"no expert for {env_id!r} ships in {EXPERTS_DIR}: train one with `python "
            f"recipes/train_expert.py env={env_id}` and pass task.expert_policy=<its out_dir>/"
            "expert.pt"
        )
    return path
