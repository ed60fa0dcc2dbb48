"""The PointMaze datasets, collected the way D4RL's maze datasets were, as Minari datasets.

A waypoint planner plus :class:`~doi_torchrl.envs.pointmaze.PDController` drives the point from
the start; an episode ends at the goal (``terminated``), the time limit or its source's budget
(``truncated``). D_E (states only): the scripted expert on one route drawn per episode
(``route``). D_O (card order = ``source`` ids): ``coverage`` (towards uniformly drawn free cells,
re-drawn on arrival; the rest after the fixed fractions), ``noisy`` (plus Gaussian action noise),
``random`` (uniform actions) and ``expert`` (1/160, whole episodes). Keys: ``obs_observation``
``(x, y, vx, vy)`` (the policy's), ``achieved_goal`` ``(x, y)`` (the discriminators'),
``desired_goal`` and ``observation``, their concatenation. ``seed`` fixes everything.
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

__all__ = ["POLICY_OBSERVATION_KEY", "PROJECTION_KEY", "collect_pointmaze", "dataset_ids"]

#: The policy observes ``(x, y, vx, vy)``; both discriminators read ``(x, y)``.
POLICY_OBSERVATION_KEY = "obs_observation"
PROJECTION_KEY = "achieved_goal"
#: The order from_minari gives PointMaze's Dict space (its sorted entry names).
_FEATURE_KEYS = ("achieved_goal", "desired_goal", POLICY_OBSERVATION_KEY)
#: D_O's sources in card order: name -> (fraction or None for the remainder, params).
_OFFLINE_SOURCES: dict[str, tuple[float | None, dict[str, float]]] = {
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


def dataset_ids(preset: str, seed: int) -> tuple[str, str]:
    """``(expert_id, offline_id)``: ``doi_torchrl/pointmaze/<preset>-seed<seed>-<kind>-v0``."""
    base = f"doi_torchrl/pointmaze/{preset}-seed{seed}"
    return f"{base}-expert-v0", f"{base}-offline-v0"


def _coverage_policy(
    maze: RouteMaze, rng: np.random.Generator, controller: PDController, noise_std: float = 0.0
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
    td = TensorDict({}, batch_size=[steps])
    for entry, key in (
        ("achieved_goal", "achieved_goal"),
        ("desired_goal", "desired_goal"),
        ("observation", POLICY_OBSERVATION_KEY),
    ):
        value = torch.as_tensor(ep["observations"][entry], dtype=torch.float32)
        td.set(key, value[:-1])
        td.set(("next", key), value[1:])
    if with_actions:
        td.set("action", torch.as_tensor(ep["actions"], dtype=torch.float32))
    td.set(("next", "reward"), torch.as_tensor(ep["rewards"], dtype=torch.float32).reshape(-1, 1))
    td.set(("next", "terminated"), torch.as_tensor(ep["terminations"]).reshape(-1, 1))
    td.set(("next", "truncated"), torch.as_tensor(ep["truncations"]).reshape(-1, 1))
    td.set("source", torch.full((steps,), source, dtype=torch.int64))
    td.set("route", torch.full((steps,), route, dtype=torch.int64))
    is_init = torch.zeros(steps, 1, dtype=torch.bool)
    is_init[0] = True
    td.set("is_init", is_init)
    return td


def _finish(parts: list[TensorDict]) -> TensorDict:
    td = torch.cat(parts, 0)
    td.set("episode", torch.cumsum(td.get("is_init").reshape(-1).long(), 0) - 1)
    return td


def collect_pointmaze(
    preset: str | PointMazePreset = "tiny", seed: int = 0, *, overwrite: bool = False
) -> PointMazeCollection:
    """Collect D_E and D_O on :func:`~doi_torchrl.envs.pointmaze.route_maze` into the local
    Minari store (ids :func:`dataset_ids`); ``overwrite`` replaces datasets of the same ids
    written before. Returns the ids, sizes, the expert's success rate and route shares in D_E
    and the times."""
    name = preset if isinstance(preset, str) else "custom"
    if isinstance(preset, str):
        if preset not in POINTMAZE_PRESETS:
            raise ValueError(
                f"unknown PointMaze preset {preset!r}; known presets: {sorted(POINTMAZE_PRESETS)}"
            )
        preset = POINTMAZE_PRESETS[preset]
    maze = route_maze()
    env = make_pointmaze_env(maze, max_episode_steps=preset.episode_steps)
    controller = PDController()
    ss_expert, ss_offline = np.random.SeedSequence(int(seed)).spawn(2)
    expert_id, offline_id = dataset_ids(name, seed)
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
    names = list(_OFFLINE_SOURCES)

    def expert_episode(rng: np.random.Generator, source: int, with_actions: bool):
        route = int(rng.integers(maze.num_routes))
        policy = expert_policy(maze, route, controller)
        ep = run_episode(env, policy, seed=int(rng.integers(2**31)))
        return ep, _episode_td(ep, source=source, route=route, with_actions=with_actions), route

    def dataset(parts: list[TensorDict], sources: list, **kwargs: Any) -> OfflineDataset:
        return OfflineDataset.from_tensordict(
            _finish(parts),
            observation_keys=list(_FEATURE_KEYS),
            sources=sources,
            episode_length=preset.episode_steps,
            seed=int(seed),
            extra=extra,
            **kwargs,
        )

    seconds: dict[str, float] = {}
    try:
        rng = np.random.default_rng(ss_expert)
        start = time.perf_counter()
        parts, successes, routes = [], [], []
        for _ in range(preset.expert_episodes):
            ep, td, route = expert_episode(rng, 0, False)
            parts.append(td)
            successes.append(ep["success"])
            routes.append(route)
        seconds["expert"] = time.perf_counter() - start
        expert_source = {"name": "expert", "params": {"routes": "uniform per episode"}}
        expert = dataset(parts, [expert_source], expert=True)

        rng = np.random.default_rng(ss_offline)
        total = preset.offline_transitions
        budgets = {n: round(f * total) for n, (f, _) in _OFFLINE_SOURCES.items() if f is not None}
        start = time.perf_counter()
        # the expert's share first: whole episodes until it holds at least its budget
        expert_parts, n_expert = [], 0
        while n_expert < max(1, budgets["expert"]):
            ep, td, _ = expert_episode(rng, names.index("expert"), True)
            expert_parts.append(td)
            n_expert += len(ep["actions"])
        budgets["expert"] = n_expert
        budgets["coverage"] = total - sum(budgets.values())
        if budgets["coverage"] < 1:
            raise ValueError(f"{total} offline transitions are too few for the composition")
        parts = []
        for index, source in enumerate(names):
            if source == "expert":
                parts += expert_parts
                continue
            params = _OFFLINE_SOURCES[source][1]
            left = budgets[source]
            while left > 0:
                if source == "random":
                    policy = _random_policy(rng, params["low"], params["high"])
                else:
                    policy = _coverage_policy(maze, rng, controller, params.get("noise_std", 0.0))
                ep = run_episode(env, policy, seed=int(rng.integers(2**31)), max_steps=left)
                parts.append(_episode_td(ep, source=index, route=-1, with_actions=True))
                left -= len(ep["actions"])
        seconds["offline"] = time.perf_counter() - start
        offline = dataset(
            parts,
            [Source(n, dict(_OFFLINE_SOURCES[n][1]), fraction=budgets[n] / total) for n in names],
        )
        start = time.perf_counter()
        for ds, dataset_id, algorithm in (
            (expert, expert_id, "scripted expert: waypoint planner + PD controller"),
            (offline, offline_id, "coverage/noisy/random/expert waypoint controllers"),
        ):
            to_minari(
                ds,
                dataset_id,
                env=env,
                info_keys=["source", "episode", "route"],
                overwrite=overwrite,
                algorithm_name=algorithm,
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
