"""The PointMaze datasets D_E and D_O, collected the way D4RL's maze datasets were, as Minari
datasets.

A waypoint planner over the maze cells plus the PD controller of
:mod:`doi_torchrl.envs.pointmaze` drives the point; every episode starts at the maze's start
cell (the env's reset, position noise included) and ends when the point reaches the goal
(``terminated``), at the time limit or where its source's budget runs out (``truncated``).

- **D_E** (states only, card kind ``"expert"``): the scripted expert from the start to the
  goal, each episode on one route drawn uniformly (per-transition ``route``).
- **D_O** (card order = ``source`` ids):

  * ``coverage``: the controller towards random goal cells (uniform over the free cells),
    re-drawn each time the point reaches one — coverage of the whole maze;
  * ``noisy``: the same with i.i.d. Gaussian action noise (``noise_std``), clipped to [-1, 1];
  * ``random``: uniform random actions in [-1, 1];
  * ``expert``: 1/160 of the transitions (whole episodes, at least one) from the expert.

  ``coverage`` takes what the fixed fractions leave (about 0.49).

Both are built as :class:`~doi_torchrl.data.OfflineDataset` (validated) and written with
:func:`~doi_torchrl.data.to_minari` (the env spec included, so ``recover_environment`` gives
the maze). Keys follow :func:`~doi_torchrl.data.from_minari`'s naming: ``obs_observation``
``(x, y, vx, vy)`` (the policy's observation), ``achieved_goal`` ``(x, y)`` (the projection
read by both discriminators), ``desired_goal``, and ``observation`` their concatenation.
Everything is fixed by ``seed`` (numpy generators and per-episode env seeds drawn from it).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from doi_torchrl.data import OfflineDataset, Source
from doi_torchrl.data.layout import TERMINAL_AT_LIMIT
from doi_torchrl.data.minari import to_minari
from doi_torchrl.envs.pointmaze import (
    DEFAULT_EPISODE_STEPS,
    PDController,
    RouteMaze,
    expert_policy,
    make_pointmaze_env,
    route_maze,
    run_episode,
)

__all__ = [
    "OFFLINE_SOURCES",
    "POINTMAZE_PRESETS",
    "POLICY_OBSERVATION_KEY",
    "PROJECTION_KEY",
    "PointMazeCollection",
    "PointMazePreset",
    "collect_pointmaze",
    "dataset_ids",
]

#: The policy observes ``(x, y, vx, vy)``; both discriminators read ``(x, y)``.
POLICY_OBSERVATION_KEY = "obs_observation"
PROJECTION_KEY = "achieved_goal"
#: D_O's sources in card order: name -> (fraction or None for the remainder, params).
OFFLINE_SOURCES: dict[str, tuple[float | None, dict[str, float]]] = {
    "coverage": (None, {}),
    "noisy": (0.25, {"noise_std": 0.5}),
    "random": (0.25, {"low": -1.0, "high": 1.0}),
    "expert": (1.0 / 160.0, {}),
}


@dataclasses.dataclass(frozen=True)
class PointMazePreset:
    """Sizes: ``expert_episodes`` in D_E, ``offline_transitions`` in D_O, the time limit."""

    expert_episodes: int
    offline_transitions: int
    episode_steps: int = DEFAULT_EPISODE_STEPS
    description: str = ""


POINTMAZE_PRESETS: dict[str, PointMazePreset] = {
    "tiny": PointMazePreset(10, 3_000, description="tests: seconds"),
    "quick": PointMazePreset(100, 100_000, description="CPU default"),
}


@dataclasses.dataclass
class PointMazeCollection:
    """What :func:`collect_pointmaze` wrote and measured."""

    expert_id: str
    offline_id: str
    expert_transitions: int
    offline_transitions: int
    expert_success_rate: float
    expert_route_share: dict[int, float]
    seconds: dict[str, float]


def dataset_ids(preset: str, seed: int, namespace: str = "doi_torchrl") -> tuple[str, str]:
    """``(expert_id, offline_id)``: ``<namespace>/pointmaze/<preset>-seed<seed>-<kind>-v0``."""
    base = f"{namespace}/pointmaze/{preset}-seed{seed}"
    return f"{base}-expert-v0", f"{base}-offline-v0"


def _coverage_policy(
    maze: RouteMaze,
    rng: np.random.Generator,
    controller: PDController,
    noise_std: float = 0.0,
) -> Callable[[dict[str, np.ndarray], int], np.ndarray]:
    free = maze.free_cells
    tables = {c: maze.distances_to(c) for c in free}
    state: dict[str, Any] = {"target": free[int(rng.integers(len(free)))]}

    def policy(obs: dict[str, np.ndarray], t: int) -> np.ndarray:
        xy = obs["observation"][:2]
        cell = maze.nearest_free_cell(xy)
        while cell == state["target"]:
            state["target"] = free[int(rng.integers(len(free)))]
        target = state["target"]
        waypoint = maze.next_waypoint(xy, target, distances=tables[target])
        action = controller(obs["observation"], maze.cell_to_xy(waypoint))
        if noise_std > 0:
            action = np.clip(action + noise_std * rng.standard_normal(2), -1.0, 1.0)
        return action.astype(np.float32)

    return policy


def _random_policy(rng: np.random.Generator, low: float, high: float) -> Callable:
    return lambda obs, t: rng.uniform(low, high, 2).astype(np.float32)


def _episode_td(ep: dict[str, Any], *, source: int, route: int, with_actions: bool) -> TensorDict:
    steps = len(ep["actions"])
    obs = ep["observations"]
    names = {"achieved_goal": "achieved_goal", "desired_goal": "desired_goal"}
    names["observation"] = POLICY_OBSERVATION_KEY
    data: dict[Any, Any] = {}
    for entry, key in names.items():
        value = torch.as_tensor(obs[entry], dtype=torch.float32)
        data[key] = value[:-1]
        data[("next", key)] = value[1:]
    if with_actions:
        data["action"] = torch.as_tensor(ep["actions"], dtype=torch.float32)
    data[("next", "reward")] = torch.as_tensor(ep["rewards"], dtype=torch.float32).reshape(-1, 1)
    data[("next", "terminated")] = torch.as_tensor(ep["terminations"]).reshape(-1, 1)
    data[("next", "truncated")] = torch.as_tensor(ep["truncations"]).reshape(-1, 1)
    data["source"] = torch.full((steps,), source, dtype=torch.int64)
    data["route"] = torch.full((steps,), route, dtype=torch.int64)
    is_init = torch.zeros(steps, 1, dtype=torch.bool)
    is_init[0] = True
    data["is_init"] = is_init
    td = TensorDict({}, batch_size=[steps])
    for key, value in data.items():
        td.set(key, value)
    return td


def _finish(parts: list[TensorDict]) -> TensorDict:
    td = torch.cat(parts, 0)
    td.set("episode", torch.cumsum(td.get("is_init").reshape(-1).long(), 0) - 1)
    return td


def _feature_keys() -> list[str]:
    # the order from_minari gives PointMaze's Dict space (its sorted entry names)
    return ["achieved_goal", "desired_goal", POLICY_OBSERVATION_KEY]


def collect_pointmaze(
    preset: str | PointMazePreset = "tiny",
    seed: int = 0,
    *,
    maze: RouteMaze | None = None,
    namespace: str = "doi_torchrl",
    overwrite: bool = False,
) -> PointMazeCollection:
    """Collect D_E and D_O on ``maze`` (default :func:`route_maze`) into the local Minari store.

    Returns the two dataset ids (:func:`dataset_ids`), sizes, the expert's success rate and
    route shares in D_E, and the collection times. ``overwrite`` replaces datasets of the same
    ids that this function wrote before.
    """
    name = preset if isinstance(preset, str) else "custom"
    if isinstance(preset, str):
        if preset not in POINTMAZE_PRESETS:
            raise ValueError(
                f"unknown PointMaze preset {preset!r}; known presets: {sorted(POINTMAZE_PRESETS)}"
            )
        preset = POINTMAZE_PRESETS[preset]
    maze = maze or route_maze()
    env = make_pointmaze_env(maze, max_episode_steps=preset.episode_steps)
    controller = PDController()
    ss_expert, ss_offline = np.random.SeedSequence(int(seed)).spawn(2)
    expert_id, offline_id = dataset_ids(name, seed, namespace)
    extra = {
        "maze_map": maze.as_map(),
        "routes": [list(map(list, r)) for r in maze.routes],
        "policy_observation_key": POLICY_OBSERVATION_KEY,
        "projection_key": PROJECTION_KEY,
        "preset": name,
        "preset_sizes": dataclasses.asdict(preset),
        # reaching the goal on the time limit's last step is a real termination
        TERMINAL_AT_LIMIT: True,
    }
    seconds: dict[str, float] = {}
    try:
        # ---------------------------------------------------------------- D_E
        rng = np.random.default_rng(ss_expert)
        start = time.perf_counter()
        parts, successes, routes = [], [], []
        for _ in range(preset.expert_episodes):
            route = int(rng.integers(maze.num_routes))
            ep = run_episode(
                env, expert_policy(maze, route, controller), seed=int(rng.integers(2**31))
            )
            parts.append(_episode_td(ep, source=0, route=route, with_actions=False))
            successes.append(ep["success"])
            routes.append(route)
        seconds["expert"] = time.perf_counter() - start
        expert = OfflineDataset.from_tensordict(
            _finish(parts),
            expert=True,
            observation_keys=_feature_keys(),
            sources=[{"name": "expert", "params": {"routes": "uniform per episode"}}],
            episode_length=preset.episode_steps,
            seed=int(seed),
            extra=extra,
        )
        # ---------------------------------------------------------------- D_O
        rng = np.random.default_rng(ss_offline)
        total = preset.offline_transitions
        names = list(OFFLINE_SOURCES)
        budgets = {n: round(f * total) for n, (f, _) in OFFLINE_SOURCES.items() if f is not None}
        start = time.perf_counter()
        parts, counts = [], {}
        # the expert's share first: whole episodes until it holds at least its budget
        expert_parts, n_expert = [], 0
        while n_expert < max(1, budgets["expert"]):
            route = int(rng.integers(maze.num_routes))
            ep = run_episode(
                env, expert_policy(maze, route, controller), seed=int(rng.integers(2**31))
            )
            expert_parts.append(
                _episode_td(ep, source=names.index("expert"), route=route, with_actions=True)
            )
            n_expert += len(ep["actions"])
        budgets["expert"] = n_expert
        budgets["coverage"] = total - sum(budgets.values())
        if budgets["coverage"] < 1:
            raise ValueError(f"{total} offline transitions are too few for the composition")
        for index, source in enumerate(names):
            if source == "expert":
                parts += expert_parts
                counts[source] = n_expert
                continue
            params = OFFLINE_SOURCES[source][1]
            left = budgets[source]
            while left > 0:
                if source == "random":
                    policy = _random_policy(rng, params["low"], params["high"])
                else:
                    policy = _coverage_policy(
                        maze, rng, controller, noise_std=params.get("noise_std", 0.0)
                    )
                ep = run_episode(env, policy, seed=int(rng.integers(2**31)), max_steps=left)
                parts.append(_episode_td(ep, source=index, route=-1, with_actions=True))
                left -= len(ep["actions"])
            counts[source] = budgets[source]
        seconds["offline"] = time.perf_counter() - start
        offline = OfflineDataset.from_tensordict(
            _finish(parts),
            observation_keys=_feature_keys(),
            sources=[
                Source(n, dict(OFFLINE_SOURCES[n][1]), fraction=counts[n] / total) for n in names
            ],
            episode_length=preset.episode_steps,
            seed=int(seed),
            extra=extra,
        )
        start = time.perf_counter()
        info_keys = ["source", "episode", "route"]
        to_minari(
            expert,
            expert_id,
            env=env,
            info_keys=info_keys,
            overwrite=overwrite,
            algorithm_name="scripted expert: waypoint planner + PD controller",
        )
        to_minari(
            offline,
            offline_id,
            env=env,
            info_keys=info_keys,
            overwrite=overwrite,
            algorithm_name="coverage/noisy/random/expert waypoint controllers",
        )
        seconds["write"] = time.perf_counter() - start
    finally:
        env.close()
    share = {r: routes.count(r) / len(routes) for r in range(maze.num_routes)}
    return PointMazeCollection(
        expert_id=expert_id,
        offline_id=offline_id,
        expert_transitions=len(expert),
        offline_transitions=len(offline),
        expert_success_rate=float(np.mean(successes)),
        expert_route_share=share,
        seconds={k: round(v, 3) for k, v in seconds.items()},
    )
