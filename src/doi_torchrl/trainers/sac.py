"""State-based experts trained with TorchRL's soft actor-critic: the actor
(:func:`doi_torchrl.models.make_expert_actor`) and the critics (:func:`make_sac_agent`), the loss
and the target critics' updater (:func:`make_sac_loss`) and the deterministic evaluation
(:func:`evaluate_returns`). The loop is ``recipes/train_expert.py``'s; the expert file it writes
is :func:`doi_torchrl.models.save_expert`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from doi_torchrl.config import SACConfig
from doi_torchrl.data.layout import OBSERVATION
from doi_torchrl.models import make_expert_actor, mlp

__all__ = ["evaluate_returns", "make_sac_agent", "make_sac_loss"]


def make_sac_agent(
    env: EnvBase, hidden: Sequence[int], device: Any = "cpu"
) -> tuple[ProbabilisticActor, ValueOperator]:
    """The tanh-Gaussian actor ``observation -> action`` within the env's action bounds and the
    critic ``(observation, action) -> state_action_value`` (``SACLoss`` makes two of it), MLPs of
    widths ``hidden``."""
    obs_dim = env.observation_spec[OBSERVATION].shape[-1]
    space = env.action_spec.space
    low = torch.as_tensor(space.low, dtype=torch.float32)
    high = torch.as_tensor(space.high, dtype=torch.float32)
    actor = make_expert_actor(obs_dim, low, high, hidden)
    critic = mlp(obs_dim + low.shape[-1], 1, hidden)
    qvalue = ValueOperator(critic, in_keys=[OBSERVATION, "action"])
    return actor.to(device), qvalue.to(device)


def make_sac_loss(
    actor: ProbabilisticActor, qvalue: ValueOperator, cfg: SACConfig
) -> tuple[SACLoss, SoftUpdate]:
    """SAC's loss (two critics with target copies, a learnt temperature aiming at the entropy
    −|A|) and the Polyak update of the target critics."""
    # deactivate_vmap: the two critics one after the other (mm) rather than vmapped (bmm): 0.9x
    # the update's time at 256-256, batch 256 on this CPU (17.3/19.1 vs 19.3/20.8 ms, one thread)
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_qvalue=True,
        deactivate_vmap=True,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss, SoftUpdate(loss, eps=cfg.target_update)


def evaluate_returns(env: EnvBase, actor: ProbabilisticActor, episodes: int) -> list[float]:
    """The returns of ``episodes`` episodes of ``env`` acting by the actor's mode (tanh of the
    Gaussian's mean); each episode runs until it terminates or the env truncates it."""
    returns = []
    max_steps = int(getattr(env.transform[1], "max_steps", 1000) or 1000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(float(td["next", "reward"].sum()))
    return returns
