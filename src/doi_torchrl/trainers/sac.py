"""State-based experts trained with TorchRL's soft actor-critic: the actor and the critics
(:func:`make_sac_agent`), the loss and the target critics' updater (:func:`make_sac_loss`), the
deterministic evaluation (:func:`evaluate_returns`) and the expert file a collection loads
(:func:`save_expert`, :func:`load_expert`). The training loop is ``recipes/train_expert.py``'s.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.nn.distributions import NormalParamExtractor
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from doi_torchrl.config import SACConfig
from doi_torchrl.io import ReadBackError, atomic_save_torch, load_torch

__all__ = ["evaluate_returns", "load_expert", "make_sac_agent", "make_sac_loss", "save_expert"]

OBSERVATION = "observation"


def _actor(obs_dim: int, low: torch.Tensor, high: torch.Tensor, hidden: Sequence[int]):
    act_dim = low.shape[-1]
    net = nn.Sequential(
        MLP(obs_dim, 2 * act_dim, num_cells=list(hidden), activation_class=nn.ReLU),
        NormalParamExtractor(),  # [loc, scale]: scale by a biased softplus, as TorchRL's SAC
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[OBSERVATION], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Bounded(low, high, shape=low.shape),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )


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
    actor = _actor(obs_dim, low, high, hidden)
    critic = MLP(obs_dim + low.shape[-1], 1, num_cells=list(hidden), activation_class=nn.ReLU)
    qvalue = ValueOperator(critic, in_keys=[OBSERVATION, "action"])
    return actor.to(device), qvalue.to(device)


def make_sac_loss(
    actor: ProbabilisticActor, qvalue: ValueOperator, cfg: SACConfig
) -> tuple[SACLoss, SoftUpdate]:
    """SAC's loss (two critics with target copies, a learnt temperature aiming at the entropy
    −|A|) and the Polyak update of the target critics."""
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", delay_qvalue=True)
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


def save_expert(
    actor: ProbabilisticActor, path: str | os.PathLike, info: Mapping[str, Any]
) -> Path:
    """The actor's weights, its shapes and bounds and ``info`` (the env, its returns) in one file
    (:func:`load_expert`), written atomically."""
    space = actor.spec["action"].space
    net = actor.module[0].module  # the MLP and the [loc, scale] split
    linears = [m for m in net[0] if isinstance(m, nn.Linear)]
    state = {
        "hidden": [m.out_features for m in linears[:-1]],
        "obs_dim": linears[0].in_features,
        "low": space.low.cpu(),
        "high": space.high.cpu(),
        "weights": {k: v.cpu() for k, v in net.state_dict().items()},
        "info": dict(info),
    }
    return atomic_save_torch(state, path)


def load_expert(path: str | os.PathLike) -> tuple[ProbabilisticActor, dict]:
    """``(actor, info)`` from :func:`save_expert`'s file, on the CPU; a file of anything else
    is refused, naming it."""
    state = load_torch(path, "expert", map_location="cpu", weights_only=True)
    keys = {"hidden", "obs_dim", "low", "high", "weights", "info"}
    if not isinstance(state, Mapping) or not keys <= set(state):
        raise ReadBackError(
            f"expert {os.fspath(path)!r} lacks {sorted(keys - set(state or {}))}: it is not a "
            "file written by save_expert (recipes/train_expert.py)"
        )
    actor = _actor(int(state["obs_dim"]), state["low"], state["high"], state["hidden"])
    actor.module[0].module.load_state_dict(state["weights"])
    return actor, dict(state["info"])
