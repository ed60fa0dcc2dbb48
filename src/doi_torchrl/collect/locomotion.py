"""The locomotion datasets of the DICE literature's imitation from observation (SMODICE's
protocol), collected with a trained expert in Gymnasium's MuJoCo envs, as Minari datasets.

D_E: ``expert_episodes`` episodes of the expert, states only (the protocol's one by default).
D_O (card order = ``source`` ids): ``random`` (``random_transitions`` steps of uniform random
actions, D4RL's random-v2 size at the full preset) and ``expert`` (``offline_expert_episodes``
whole episodes of the expert). The expert acts by sampling its tanh-Gaussian, as D4RL's SAC
experts did. Episodes end where the env terminates them or at ``episode_steps`` (truncated).
``seed`` fixes everything. The mean episode returns of the two sources (``returns`` of
:class:`LocomotionCollection`) are the reference returns of a normalised score measured on these
datasets, beside D4RL's own (doi_torchrl.envs.locomotion).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.data import OfflineDataset, Source
from doi_torchrl.data.layout import (
    ACTION,
    EPISODE,
    IS_INIT,
    OBSERVATION,
    REWARD,
    SOURCE,
    TERMINATED,
    TRUNCATED,
)
from doi_torchrl.data.minari import to_minari
from doi_torchrl.envs.locomotion import EPISODE_STEPS
from doi_torchrl.models import load_expert

__all__ = ["LOCOMOTION_PRESETS", "LocomotionPreset", "collect_locomotion", "dataset_ids"]


@dataclasses.dataclass(frozen=True)
class LocomotionPreset:
    """Sizes: episodes of D_E, D_O's random transitions and expert episodes, the time limit."""

    expert_episodes: int
    random_transitions: int
    offline_expert_episodes: int
    episode_steps: int = EPISODE_STEPS
    description: str = ""


LOCOMOTION_PRESETS: dict[str, LocomotionPreset] = {
    "tiny": LocomotionPreset(1, 2_000, 2, episode_steps=100, description="tests: seconds"),
    "quick": LocomotionPreset(1, 100_000, 20, description="CPU default: a minute"),
    "paper": LocomotionPreset(1, 1_000_000, 200, description="SMODICE's protocol, D4RL's sizes"),
}
#: D_O's sources in card order.
SOURCES = ("random", "expert")


def dataset_ids(env_id: str, preset: str, seed: int) -> tuple[str, str]:
    """``(expert_id, offline_id)`` in Minari's style: ``doi_torchrl/hopper/expert-quick-s0-v0``,
    ``doi_torchrl/hopper/random-expert-quick-s0-v0``."""
    name = env_id.split("-")[0].lower()
    return (
        f"doi_torchrl/{name}/expert-{preset}-s{seed}-v0",
        f"doi_torchrl/{name}/random-expert-{preset}-s{seed}-v0",
    )


@dataclasses.dataclass
class LocomotionCollection:
    """What :func:`collect_locomotion` wrote and measured."""

    expert_id: str
    offline_id: str
    expert_transitions: int
    offline_transitions: int
    returns: dict[str, float]  # mean episode return per source ("random", "expert")
    seconds: dict[str, float]
    datasets: tuple[OfflineDataset, OfflineDataset] = dataclasses.field(repr=False)  # as written


def _episode(env, act, seed: int, max_steps: int) -> dict[str, np.ndarray]:
    """One episode of a Gymnasium env from ``reset(seed=seed)``, acting ``act(observation)``."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    for t in range(max_steps):
        action = act(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        truncated = truncated or t == max_steps - 1
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terms.append(terminated)
        truncs.append(truncated and not terminated)
        if terminated or truncated:
            break
    return {
        "observations": np.asarray(observations, dtype=np.float32),
        "actions": np.asarray(actions, dtype=np.float32),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "terminations": np.asarray(terms, dtype=bool),
        "truncations": np.asarray(truncs, dtype=bool),
    }


def _episode_td(ep: dict[str, np.ndarray], source: int, with_actions: bool) -> TensorDict:
    steps = len(ep["actions"])
    obs = torch.as_tensor(ep["observations"])
    td = TensorDict({OBSERVATION: obs[:-1], ("next", OBSERVATION): obs[1:]}, batch_size=[steps])
    if with_actions:
        td.set(ACTION, torch.as_tensor(ep["actions"]))
    td.set(REWARD, torch.as_tensor(ep["rewards"]).reshape(-1, 1))
    td.set(TERMINATED, torch.as_tensor(ep["terminations"]).reshape(-1, 1))
    td.set(TRUNCATED, torch.as_tensor(ep["truncations"]).reshape(-1, 1))
    td.set(SOURCE, torch.full((steps,), source, dtype=torch.int64))
    is_init = torch.zeros(steps, 1, dtype=torch.bool)
    is_init[0] = True
    td.set(IS_INIT, is_init)
    return td


def _expert_act(actor):
    """The expert's stochastic action for one observation (a sample of its tanh-Gaussian)."""

    def act(obs: np.ndarray) -> np.ndarray:
        td = TensorDict({OBSERVATION: torch.as_tensor(obs, dtype=torch.float32)}, [])
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            return actor(td)[ACTION].numpy()

    return act


def collect_locomotion(
    env_id: str,
    expert: str | os.PathLike,
    preset: str | LocomotionPreset = "quick",
    seed: int = 0,
    *,
    overwrite: bool = False,
) -> LocomotionCollection:
    """Collect D_E and D_O of ``env_id`` with the expert file ``expert``
    (:func:`doi_torchrl.models.save_expert`) into the local Minari store (ids
    :func:`dataset_ids`); ``overwrite`` replaces datasets of the same ids written before."""
    import gymnasium as gym

    name = preset if isinstance(preset, str) else "custom"
    if isinstance(preset, str):
        if preset not in LOCOMOTION_PRESETS:
            raise ValueError(
                f"unknown locomotion preset {preset!r}; known: {sorted(LOCOMOTION_PRESETS)}"
            )
        preset = LOCOMOTION_PRESETS[preset]
    actor, info = load_expert(expert)
    if info.get("env") != env_id:
        raise ValueError(
            f"expert {os.fspath(expert)!r} was trained on {info.get('env')!r}, not {env_id!r}"
        )
    torch.manual_seed(seed)  # the expert's action noise
    rng = np.random.default_rng(seed)
    env = gym.make(env_id, max_episode_steps=preset.episode_steps)
    env.action_space.seed(int(rng.integers(2**31)))
    expert_id, offline_id = dataset_ids(env_id, name, seed)
    act = _expert_act(actor)
    extra = {"env_id": env_id, "expert": dict(info), "preset": name}
    extra["preset_sizes"] = dataclasses.asdict(preset)
    seconds, returns = {}, {}

    def episodes(count: int, source: int, with_actions: bool) -> list[TensorDict]:
        """``count`` expert episodes as ``source`` (its index in the dataset's card)."""
        eps = [
            _episode(env, act, int(rng.integers(2**31)), preset.episode_steps) for _ in range(count)
        ]
        returns.setdefault("expert", []).extend(float(ep["rewards"].sum()) for ep in eps)
        return [_episode_td(ep, source, with_actions) for ep in eps]

    def dataset(parts: list[TensorDict], sources: list, **kwargs: Any) -> OfflineDataset:
        td = torch.cat(parts, 0)
        td.set(EPISODE, torch.cumsum(td.get(IS_INIT).reshape(-1).long(), 0) - 1)
        return OfflineDataset.from_tensordict(
            td,
            observation_keys=[OBSERVATION],
            sources=sources,
            episode_length=preset.episode_steps,
            seed=int(seed),
            extra=extra,
            **kwargs,
        )

    try:
        start = time.perf_counter()
        expert_td = episodes(preset.expert_episodes, 0, False)  # D_E's one source
        expert_source = {"name": "expert", "params": {"policy": "sampled"}}
        d_e = dataset(expert_td, [expert_source], expert=True)
        seconds["expert"] = time.perf_counter() - start

        start = time.perf_counter()
        random_parts, left = [], preset.random_transitions
        while left > 0:
            ep = _episode(env, lambda _: env.action_space.sample(), int(rng.integers(2**31)), left)
            returns.setdefault("random", []).append(float(ep["rewards"].sum()))
            random_parts.append(_episode_td(ep, SOURCES.index("random"), True))
            left -= len(ep["actions"])
        expert_parts = episodes(preset.offline_expert_episodes, SOURCES.index("expert"), True)
        n = preset.random_transitions + sum(p.shape[0] for p in expert_parts)
        counts = {"random": preset.random_transitions, "expert": n - preset.random_transitions}
        d_o = dataset(
            random_parts + expert_parts,
            [Source(s, {}, fraction=counts[s] / n) for s in SOURCES],
        )
        seconds["offline"] = time.perf_counter() - start

        start = time.perf_counter()
        for ds, dataset_id, algorithm in (
            (d_e, expert_id, "SAC expert (recipes/train_expert.py), sampled"),
            (d_o, offline_id, "uniform random actions + the SAC expert, sampled"),
        ):
            to_minari(
                ds,
                dataset_id,
                env=env_id,
                info_keys=[SOURCE, EPISODE],
                overwrite=overwrite,
                algorithm_name=algorithm,
            )
        seconds["write"] = time.perf_counter() - start
    finally:
        env.close()
    return LocomotionCollection(
        expert_id=expert_id,
        offline_id=offline_id,
        expert_transitions=len(d_e),
        offline_transitions=len(d_o),
        returns={k: float(np.mean(v)) for k, v in returns.items()},
        seconds={k: round(v, 3) for k, v in seconds.items()},
        datasets=(d_e, d_o),
    )
