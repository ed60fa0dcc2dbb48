"""Small synthetic datasets in the layout of docs/algorithm.md, "Data layout", for tests.

``make_transitions(...)`` returns a TensorDict; ``make_dataset(...)`` wraps it in an
:class:`~doi_torchrl.data.OfflineDataset`. Episodes alternate between full length (ending
``truncated``: the time limit) and shorter ones ending ``terminated``. Observation features are
``"pos"`` [2] and ``"vel"`` [3], concatenated into ``"observation"`` [5] in that order, and
``("next", k)`` is the next row's state within an episode. Everything is seeded.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import torch
from tensordict import TensorDict

from doi_torchrl.data import OfflineDataset, Source

FEATURES = {"pos": 2, "vel": 3}


def make_transitions(
    num_episodes: int = 6,
    episode_length: int = 10,
    *,
    action_dim: int = 2,
    num_sources: int = 2,
    expert: bool = False,
    seed: int = 0,
) -> TensorDict:
    """``num_episodes`` episodes; even ones run ``episode_length`` steps (truncated), odd ones
    ``episode_length - 3`` (terminated). ``source`` = episode index mod ``num_sources``."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for ep in range(num_episodes):
        length = episode_length if ep % 2 == 0 else max(1, episode_length - 3)
        states = {k: torch.randn(length + 1, d, generator=g) + ep for k, d in FEATURES.items()}
        obs = torch.cat([states[k] for k in FEATURES], -1)
        terminated = torch.zeros(length, 1, dtype=torch.bool)
        truncated = torch.zeros(length, 1, dtype=torch.bool)
        (truncated if ep % 2 == 0 else terminated)[-1] = True
        is_init = torch.zeros(length, 1, dtype=torch.bool)
        is_init[0] = True
        data: dict[str, Any] = {
            **{k: v[:-1] for k, v in states.items()},
            "observation": obs[:-1],
            "episode": torch.full((length,), ep, dtype=torch.int64),
            "is_init": is_init,
            "source": torch.full((length,), ep % num_sources, dtype=torch.int64),
            "step_count": torch.arange(length, dtype=torch.int64).unsqueeze(-1),
            "next": {
                **{k: v[1:] for k, v in states.items()},
                "observation": obs[1:],
                "reward": torch.randn(length, 1, generator=g),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        }
        if not expert:
            data["action"] = torch.rand(length, action_dim, generator=g) * 2 - 1
        rows.append(TensorDict(data, batch_size=[length]))
    return torch.cat(rows, 0)


def make_dataset(
    num_episodes: int = 6,
    episode_length: int = 10,
    *,
    expert: bool = False,
    num_sources: int = 2,
    seed: int = 0,
    **kwargs: Any,
) -> OfflineDataset:
    """:func:`make_transitions` as an in-memory :class:`OfflineDataset` with a full card."""
    td = make_transitions(
        num_episodes, episode_length, expert=expert, num_sources=num_sources, seed=seed
    )
    sources = [Source(name=f"policy{i}", params={"i": i}) for i in range(num_sources)]
    return OfflineDataset.from_tensordict(
        td,
        expert=expert,
        observation_keys=list(FEATURES),
        sources=sources,
        episode_length=episode_length,
        seed=seed,
        **kwargs,
    )


def bc_task(td: TensorDict, *, bc_steps: int = 40, batch_size: int = 48) -> tuple[Any, Any]:
    """``(preset, data)``: the least of a preset and of task data that
    the recipe's ``fit_policy`` reads, for BC on ``td`` (``"observation"``, ``"action"``)
    with 16-16 networks at learning rate 1e-3."""
    preset = SimpleNamespace(hidden=(16, 16), batch_size=batch_size, bc_steps=bc_steps, lr=1e-3)
    data = SimpleNamespace(
        transitions_td=td,
        obs_dim=td["observation"].shape[-1],
        action_dim=td["action"].shape[-1],
        observation_stats=None,
        policy_observation=None,
    )
    return preset, data
