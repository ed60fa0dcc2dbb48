"""Gymnasium's MuJoCo locomotion envs (``Hopper-v5``, ``Walker2d-v5``, ``HalfCheetah-v5``,
``Ant-v5``) as TorchRL envs, and D4RL's reference returns for their normalised scores.

The envs are Gymnasium's own (``gymnasium[mujoco]``, MuJoCo 3+), wrapped by TorchRL's
``GymEnv`` with the transforms every TorchRL SAC recipe uses: ``InitTracker``, a
``StepCounter`` truncating at the env's 1000 steps, ``DoubleToFloat`` (float32 observations)
and ``RewardSum`` (the episode return, ``episode_reward``).
"""

from __future__ import annotations

from dataclasses import dataclass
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

__all__ = ["LOCOMOTION_ENVS", "EPISODE_STEPS", "ReferenceReturns", "make_locomotion_env"]

#: Gymnasium's episode length for these envs (its ``TimeLimit``), kept by the ``StepCounter``.
EPISODE_STEPS = 1000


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
