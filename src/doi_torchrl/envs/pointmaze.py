"""PointMaze with several routes of equal length (gymnasium-robotics, MuJoCo).

:func:`route_maze` builds a :class:`RouteMaze` whose start ``"r"`` (top left) and goal ``"g"``
(bottom right) are joined by ``num_routes`` corridors and a left and a right column; every route
moves only right or down, so all have the same length. The default::

    1 1 1 1 1 1 1
    1 r 0 0 0 0 1      route 0: right along the top corridor, then down
    1 0 1 1 1 0 1
    1 0 0 0 0 g 1      route 1: down the left column, then right along the bottom corridor
    1 1 1 1 1 1 1

Cell ``(i, j)`` (row from the top, column) has its centre at ``x = j + 0.5 - width / 2``,
``y = height / 2 - (i + 0.5)``; the env adds uniform noise in ``[-0.25, 0.25]`` to the start and
goal at every reset and terminates within 0.45 of the goal (``info["success"]``).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["RouteMaze", "make_pointmaze_env", "route_maze"]

#: Default time limit (the expert needs about 110 steps on the default maze).
DEFAULT_EPISODE_STEPS = 300

Cell = tuple[int, int]


@dataclasses.dataclass(frozen=True)
class RouteMaze:
    """A maze map (rows of ``1`` wall, ``0`` free, ``"r"`` start, ``"g"`` goal), its ``start``
    and ``goal`` cells, per route its cells from start to goal and its corridor row, and the
    ``inner_columns`` ``(first, last)`` between the left and right columns (the routes apart)."""

    maze_map: tuple[tuple[Any, ...], ...]
    start: Cell
    goal: Cell
    routes: tuple[tuple[Cell, ...], ...]
    route_rows: tuple[int, ...]
    inner_columns: tuple[int, int]

    @property
    def height(self) -> int:
        return len(self.maze_map)

    @property
    def width(self) -> int:
        return len(self.maze_map[0])

    @property
    def num_routes(self) -> int:
        return len(self.routes)

    def is_free(self, cell: Cell) -> bool:
        i, j = cell
        return 0 <= i < self.height and 0 <= j < self.width and self.maze_map[i][j] != 1

    @property
    def free_cells(self) -> list[Cell]:
        return [
            (i, j) for i in range(self.height) for j in range(self.width) if self.is_free((i, j))
        ]

    @property
    def neighbours(self) -> dict[Cell, list[Cell]]:
        """The maze-cell graph: each free cell's 4-connected free neighbours."""
        out = {}
        for i, j in self.free_cells:
            out[(i, j)] = [
                c for c in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)) if self.is_free(c)
            ]
        return out

    def cell_to_xy(self, cell: Cell) -> np.ndarray:
        i, j = cell
        return np.array([j + 0.5 - self.width / 2, self.height / 2 - (i + 0.5)])

    def xy_to_cell(self, xy: Sequence[float]) -> Cell:
        i = int(np.floor(self.height / 2 - float(xy[1])))
        j = int(np.floor(float(xy[0]) + self.width / 2))
        return (min(max(i, 0), self.height - 1), min(max(j, 0), self.width - 1))

    def nearest_free_cell(self, xy: Sequence[float]) -> Cell:
        """The cell holding ``xy``, or the free cell with the nearest centre if it is a wall."""
        cell = self.xy_to_cell(xy)
        if self.is_free(cell):
            return cell
        free = self.free_cells
        centres = np.stack([self.cell_to_xy(c) for c in free])
        return free[int(np.argmin(((centres - np.asarray(xy)[:2]) ** 2).sum(-1)))]

    def distances_to(self, target: Cell) -> dict[Cell, int]:
        """BFS distance (in cell moves) from every reachable free cell to ``target``."""
        graph = self.neighbours
        dist = {target: 0}
        queue = deque([target])
        while queue:
            cell = queue.popleft()
            for nxt in graph[cell]:
                if nxt not in dist:
                    dist[nxt] = dist[cell] + 1
                    queue.append(nxt)
        return dist

    def next_waypoint(
        self,
        xy: Sequence[float],
        target: Cell,
        *,
        route: int | None = None,
        distances: dict[Cell, int] | None = None,
    ) -> Cell:
        """The next cell to head for from ``xy``: with ``route``, the cell after the current one
        on it (off the route, the nearest route cell); otherwise the neighbour one BFS step
        closer to ``target`` (``distances``: ``distances_to(target)``), or ``target`` there."""
        cell = self.nearest_free_cell(xy)
        if route is not None:
            cells = self.routes[route]
            if cell in cells:
                k = cells.index(cell)
                return cells[min(k + 1, len(cells) - 1)]
            dist = self.distances_to(cell)
            return min(cells, key=lambda c: (dist.get(c, 10**9), -cells.index(c)))
        if cell == target:
            return target
        dist = distances if distances is not None else self.distances_to(target)
        return min(self.neighbours[cell], key=lambda c: dist.get(c, 10**9))

    def classify_route(self, xy: np.ndarray) -> int:
        """Which route an ``[T, 2+]`` path of ``(x, y)`` took: the corridor whose row holds most
        of its positions between the left and right columns; ``-1`` if it never went there."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, np.asarray(xy).shape[-1])[:, :2]
        j = np.floor(xy[:, 0] + self.width / 2)
        inner = (j >= self.inner_columns[0]) & (j <= self.inner_columns[1])
        if not inner.any():
            return -1
        rows = np.floor(self.height / 2 - xy[inner, 1])
        counts = [int((rows == r).sum()) for r in self.route_rows]
        return int(np.argmax(counts)) if max(counts) > 0 else -1

    def as_map(self) -> list[list[Any]]:
        """``maze_map`` as the list of lists ``gym.make`` takes."""
        return [list(row) for row in self.maze_map]


def route_maze(num_routes: int = 2, corridor_length: int = 3, wall_thickness: int = 1) -> RouteMaze:
    """The maze of ``num_routes`` equal-length routes: corridors of ``corridor_length`` cells
    between the left and right columns, ``wall_thickness`` wall rows apart."""
    if num_routes < 2 or corridor_length < 1 or wall_thickness < 1:
        raise ValueError(
            f"route_maze needs num_routes >= 2, corridor_length >= 1 and wall_thickness >= 1; "
            f"got {num_routes}, {corridor_length}, {wall_thickness}"
        )
    rows = [1 + k * (wall_thickness + 1) for k in range(num_routes)]
    height = rows[-1] + 2
    width = corridor_length + 4
    left, right = 1, width - 2
    grid: list[list[Any]] = [[1] * width for _ in range(height)]
    for i in range(rows[0], rows[-1] + 1):
        grid[i][left] = 0
        grid[i][right] = 0
    for r in rows:
        for j in range(left, right + 1):
            grid[r][j] = 0
    start, goal = (rows[0], left), (rows[-1], right)
    grid[start[0]][start[1]] = "r"
    grid[goal[0]][goal[1]] = "g"
    routes = []
    for r in rows:
        down_left = [(i, left) for i in range(rows[0], r + 1)]
        across = [(r, j) for j in range(left + 1, right + 1)]
        down_right = [(i, right) for i in range(r + 1, rows[-1] + 1)]
        routes.append(tuple(down_left + across + down_right))
    return RouteMaze(
        maze_map=tuple(tuple(row) for row in grid),
        start=start,
        goal=goal,
        routes=tuple(routes),
        route_rows=tuple(rows),
        inner_columns=(left + 1, right - 1),
    )


@dataclasses.dataclass
class PDController:
    """D4RL's waypoint controller: ``clip(p_gain (waypoint - xy) + d_gain v, -1, 1)``."""

    p_gain: float = 10.0
    d_gain: float = -1.0

    def __call__(self, obs: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        action = self.p_gain * (np.asarray(waypoint) - obs[:2]) + self.d_gain * obs[2:4]
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def make_pointmaze_env(
    maze: RouteMaze | None = None,
    *,
    max_episode_steps: int = DEFAULT_EPISODE_STEPS,
    render_mode: str | None = None,
    **kwargs: Any,
) -> Any:
    """``gym.make("PointMaze_UMaze-v3", maze_map=maze, continuing_task=False, ...)``: dict
    observations ``observation`` ``(x, y, vx, vy)``, ``achieved_goal`` ``(x, y)``,
    ``desired_goal``; actions ``[2]`` in ``[-1, 1]``; reward 1 at the goal, where the episode
    terminates. ``kwargs`` go to ``gym.make``."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    maze = maze if maze is not None else route_maze()
    return gym.make(
        "PointMaze_UMaze-v3",
        maze_map=maze.as_map(),
        continuing_task=False,
        max_episode_steps=max_episode_steps,
        render_mode=render_mode,
        **kwargs,
    )


def run_episode(
    env: Any,
    policy: Callable[[dict[str, np.ndarray], int], np.ndarray],
    *,
    seed: int | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Run ``policy(obs, t) -> action`` for one episode (``max_steps``: cut earlier, the last
    step truncated); returns ``observations`` (``[T+1, ...]`` arrays), ``actions`` ``[T, 2]``
    float32, ``rewards``, ``terminations``, ``truncations`` ``[T]`` and ``success``."""
    obs, _ = env.reset(seed=seed)
    observations = {k: [np.asarray(v)] for k, v in obs.items()}
    actions, rewards, terms, truncs = [], [], [], []
    success = False
    t = 0
    while True:
        action = np.asarray(policy(obs, t), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        t += 1
        if max_steps is not None and t >= max_steps and not terminated:
            truncated = True
        for k, v in obs.items():
            observations[k].append(np.asarray(v))
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated) and not bool(terminated))
        success = success or bool(info.get("success", False))
        if terminated or truncated:
            break
    return {
        "observations": {k: np.stack(v) for k, v in observations.items()},
        "actions": np.stack(actions),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "terminations": np.asarray(terms, dtype=bool),
        "truncations": np.asarray(truncs, dtype=bool),
        "success": success,
    }


def expert_policy(
    maze: RouteMaze, route: int, controller: PDController | None = None
) -> Callable[[dict[str, np.ndarray], int], np.ndarray]:
    """The scripted expert on one route: the route's next cell, then the goal position."""
    controller = controller or PDController()

    def policy(obs: dict[str, np.ndarray], t: int) -> np.ndarray:
        xy = obs["observation"][:2]
        waypoint = maze.next_waypoint(xy, maze.goal, route=route)
        target = obs["desired_goal"] if waypoint == maze.goal else maze.cell_to_xy(waypoint)
        return controller(obs["observation"], target)

    return policy
