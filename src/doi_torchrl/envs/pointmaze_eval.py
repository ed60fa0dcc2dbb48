"""Evaluation of skill policies on the PointMaze with several routes.

:func:`evaluate_pointmaze_skills` rolls every skill of a TorchRL actor out from the maze's start
(deterministic actions), and the scripted expert the same way, episode ``e`` of each from a
reset with seed ``seed + e`` (the same initial state). The expert's episode ``e`` follows route
``e % num_routes``. Per skill: ``success_rate`` (episodes reaching the goal), ``route_share``
(``{"route_k": fraction}`` over all episodes by the route each path took,
:meth:`~doi_torchrl.envs.pointmaze.RouteMaze.classify_route`, or ``"none"``), ``return`` and
``return_pct_expert`` (with the sparse reward, the success rate relative to the expert's).
Episodes run batched: one gymnasium env per running episode, the actor called once per step.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.device import resolve_device
from doi_torchrl.envs.pointmaze import (
    DEFAULT_EPISODE_STEPS,
    RouteMaze,
    expert_policy,
    make_pointmaze_env,
    route_maze,
)
from doi_torchrl.envs.render import write_video
from doi_torchrl.plotting import pyplot, save_figure

__all__ = ["evaluate_pointmaze_skills", "plot_trajectories", "write_pointmaze_videos"]

#: ``policy(obs, jobs) -> actions [B, 2]`` for the running episodes' ``(skill, episode)`` jobs.
BatchPolicy = Callable[[dict[str, np.ndarray], list[tuple[int, int]]], np.ndarray]


def route_shares(routes: Sequence[int], num_routes: int) -> dict[str, float]:
    """``{"route_k": fraction}`` over ``routes`` (every route named, ``"none"`` for -1 last)."""
    n = max(len(routes), 1)
    share = {f"route_{k}": sum(r == k for r in routes) / n for k in range(num_routes)}
    share["none"] = sum(r < 0 for r in routes) / n
    return share


def _rollout_batch(
    policy: BatchPolicy,
    jobs: Sequence[tuple[int, int]],
    *,
    maze: RouteMaze,
    seed: int,
    max_episode_steps: int = DEFAULT_EPISODE_STEPS,
    num_envs: int = 64,
) -> list[dict[str, Any]]:
    """One episode per job ``(skill, episode)`` (reset with seed ``seed + episode``),
    ``num_envs`` at a time; per job: ``xy`` ``[T+1, 2]``, ``return``, ``success``, ``steps``."""
    if num_envs < 1:
        raise ValueError(f"rollout_batch needs num_envs >= 1, got {num_envs}")
    envs = [
        make_pointmaze_env(maze, max_episode_steps=max_episode_steps)
        for _ in range(min(num_envs, len(jobs)))
    ]
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))[::-1]
    running: dict[int, dict[str, Any]] = {}  # env slot -> episode state
    try:
        while pending or running:
            for slot in range(len(envs)):
                if slot not in running and pending:
                    job = pending.pop()
                    obs, _ = envs[slot].reset(seed=int(seed) + int(jobs[job][1]))
                    running[slot] = {
                        "job": job,
                        "obs": obs,
                        "xy": [np.asarray(obs["achieved_goal"], dtype=np.float64)],
                        "return": 0.0,
                        "success": False,
                    }
            slots = sorted(running)
            obs = {
                k: np.stack([running[s]["obs"][k] for s in slots]) for k in running[slots[0]]["obs"]
            }
            actions = np.asarray(policy(obs, [jobs[running[s]["job"]] for s in slots]))
            if actions.shape != (len(slots), 2) or not np.isfinite(actions).all():
                raise ValueError(
                    f"policy must return finite actions of shape [{len(slots)}, 2], got "
                    f"{actions.dtype} {tuple(actions.shape)}"
                )
            for row, slot in enumerate(slots):
                state = running[slot]
                nxt, reward, terminated, truncated, info = envs[slot].step(
                    actions[row].astype(np.float32)
                )
                state["obs"] = nxt
                state["xy"].append(np.asarray(nxt["achieved_goal"], dtype=np.float64))
                state["return"] += float(reward)
                state["success"] = state["success"] or bool(info.get("success", False))
                if terminated or truncated:
                    results[state["job"]] = {
                        "xy": np.stack(state["xy"]),
                        "return": state["return"],
                        "success": state["success"],
                        "steps": len(state["xy"]) - 1,
                    }
                    del running[slot]
    finally:
        for env in envs:
            env.close()
    return results  # type: ignore[return-value]


def _actor_policy(actor: Any, num_skills: int, keys: Sequence[str], device) -> BatchPolicy:

    def policy(obs: dict[str, np.ndarray], jobs: list[tuple[int, int]]) -> np.ndarray:
        x = np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in keys], -1)
        skill = torch.zeros(len(jobs), num_skills)
        skill[torch.arange(len(jobs)), torch.tensor([z for z, _ in jobs])] = 1.0
        td = TensorDict(
            {"observation": torch.as_tensor(x), "skill": skill}, batch_size=[len(jobs)]
        ).to(device)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = actor(td)
        return out["action"].detach().cpu().numpy().astype(np.float64)

    return policy


def _expert_batch_policy(maze: RouteMaze) -> BatchPolicy:
    experts = [expert_policy(maze, r) for r in range(maze.num_routes)]

    def policy(obs: dict[str, np.ndarray], jobs: list[tuple[int, int]]) -> np.ndarray:
        # a job's "skill" is the route its expert follows; the expert ignores the time step
        rows = [({k: v[row] for k, v in obs.items()}, route) for row, (route, _) in enumerate(jobs)]
        return np.stack([experts[route](o, 0) for o, route in rows])

    return policy


def _summary(episodes: list[dict[str, Any]], maze: RouteMaze) -> dict[str, Any]:
    routes = [maze.classify_route(ep["xy"]) for ep in episodes]
    return {
        "success_rate": float(np.mean([ep["success"] for ep in episodes])),
        "route_share": route_shares(routes, maze.num_routes),
        "return": float(np.mean([ep["return"] for ep in episodes])),
        "episode_steps": float(np.mean([ep["steps"] for ep in episodes])),
    }


def evaluate_pointmaze_skills(
    actor: Any,
    num_skills: int,
    *,
    episodes: int = 30,
    seed: int = 0,
    maze: RouteMaze | None = None,
    max_episode_steps: int = DEFAULT_EPISODE_STEPS,
    observation_keys: Sequence[str] = ("observation",),
    device: torch.device | str = "cpu",
    num_envs: int = 64,
) -> dict[str, Any]:
    """Evaluate every skill of ``actor`` and the scripted expert on ``maze`` (module docstring).

    ``actor`` reads ``"observation"`` (the env's ``observation_keys`` concatenated; default
    ``(x, y, vx, vy)``) and the one-hot ``"skill"`` and writes ``"action"`` ``[B, 2]``
    (:func:`doi_torchrl.models.make_actor`); ``num_envs`` episodes run at the same time.
    Returns ``success_rate`` and ``return_pct_expert`` (means over skills),
    ``expert_success_rate``, ``expert_route_share``, ``expert_return``, ``per_skill``
    (``success_rate``, ``route_share``, ``return``, ``return_pct_expert``, ``episode_steps``),
    ``episodes``, ``seed``, ``route_names`` and ``trajectories`` (``{"skills": [[xy [T+1, 2]]
    per skill], "expert": [xy], "expert_routes": [...]}``, dropped by :func:`json_metrics`).
    """
    if num_skills < 1 or episodes < 1:
        raise ValueError(
            f"evaluate_pointmaze_skills needs num_skills >= 1 and episodes >= 1, got "
            f"{num_skills} and {episodes}"
        )
    maze = maze if maze is not None else route_maze()
    device = resolve_device(device) if isinstance(device, str) else device
    kwargs = dict(maze=maze, seed=seed, max_episode_steps=max_episode_steps, num_envs=num_envs)

    expert_jobs = [(e % maze.num_routes, e) for e in range(episodes)]
    expert_eps = _rollout_batch(_expert_batch_policy(maze), expert_jobs, **kwargs)
    expert = _summary(expert_eps, maze)

    jobs = [(z, e) for z in range(num_skills) for e in range(episodes)]
    policy = _actor_policy(actor, num_skills, observation_keys, device)
    skill_eps = _rollout_batch(policy, jobs, **kwargs)
    per_skill, trajectories = [], []
    for z in range(num_skills):
        eps = skill_eps[z * episodes : (z + 1) * episodes]
        summary = _summary(eps, maze)
        reference = expert["return"]
        summary["return_pct_expert"] = (
            float(100.0 * summary["return"] / reference) if reference > 0 else float("nan")
        )
        per_skill.append(summary)
        trajectories.append([ep["xy"] for ep in eps])
    return {
        "success_rate": float(np.mean([s["success_rate"] for s in per_skill])),
        "return_pct_expert": float(np.mean([s["return_pct_expert"] for s in per_skill])),
        "expert_success_rate": expert["success_rate"],
        "expert_route_share": expert["route_share"],
        "expert_return": expert["return"],
        "per_skill": per_skill,
        "episodes": episodes,
        "seed": int(seed),
        "route_names": [f"route_{k}" for k in range(maze.num_routes)],
        "trajectories": {
            "skills": trajectories,
            "expert": [ep["xy"] for ep in expert_eps],
            "expert_routes": [r for r, _ in expert_jobs],
        },
    }


def json_metrics(result: dict[str, Any]) -> dict[str, Any]:
    """``result`` without its ``trajectories`` (what ``metrics.json`` can hold)."""
    return {k: v for k, v in result.items() if k != "trajectories"}


def _draw_walls(ax: Any, maze: RouteMaze) -> None:
    from matplotlib.patches import Rectangle

    for i in range(maze.height):
        for j in range(maze.width):
            if not maze.is_free((i, j)):
                x, y = maze.cell_to_xy((i, j))
                ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1.0, 1.0, color="0.35", linewidth=0))
    for cell, label in ((maze.start, "start"), (maze.goal, "goal")):
        x, y = maze.cell_to_xy(cell)
        ax.annotate(label, (x, y), ha="center", va="center", fontsize=8, color="0.2")
    ax.set_xlim(-maze.width / 2, maze.width / 2)
    ax.set_ylim(-maze.height / 2, maze.height / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(
    result: dict[str, Any],
    path: str | os.PathLike,
    maze: RouteMaze | None = None,
    *,
    title: str | None = None,
) -> Path:
    """Draw every skill's trajectories (one colour per skill) and the expert's (grey, left
    panel) over the maze walls; save to ``path`` (e.g. ``plots/trajectories.png``)."""
    maze = maze if maze is not None else route_maze()
    traj = result["trajectories"]
    plt = pyplot()
    num_skills = len(traj["skills"])
    panels = num_skills + 1
    fig, axes = plt.subplots(1, panels, figsize=(2.6 * panels, 2.6 * maze.height / maze.width))
    axes = np.atleast_1d(axes)
    colours = plt.get_cmap("tab10")
    shares = [result["expert_route_share"]] + [s["route_share"] for s in result["per_skill"]]
    rates = [result["expert_success_rate"]] + [s["success_rate"] for s in result["per_skill"]]
    for k, ax in enumerate(axes):
        _draw_walls(ax, maze)
        paths = traj["expert"] if k == 0 else traj["skills"][k - 1]
        colour = "0.25" if k == 0 else colours((k - 1) % 10)
        for xy in paths:
            ax.plot(xy[:, 0], xy[:, 1], color=colour, alpha=0.5, linewidth=0.8)
        share = ", ".join(f"{n.removeprefix('route_')}:{v:.2f}" for n, v in shares[k].items())
        name = "expert" if k == 0 else f"skill {k - 1}"
        ax.set_title(f"{name}  success {rates[k]:.2f}\nroutes {share}", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9, y=1.08)
    return save_figure(fig, path)


def write_pointmaze_videos(
    actor: Any,
    num_skills: int,
    out_dir: str | os.PathLike,
    *,
    seed: int = 0,
    maze: RouteMaze | None = None,
    max_episode_steps: int = DEFAULT_EPISODE_STEPS,
    observation_keys: Sequence[str] = ("observation",),
    device: torch.device | str = "cpu",
    every: int = 2,
) -> list[Path]:
    """One episode per skill from the start (env reset with ``seed``), rendered offscreen by
    MuJoCo every ``every`` steps, written as ``out_dir/skill_<z>.mp4`` (GIF where ffmpeg is
    missing, :func:`~doi_torchrl.envs.render.write_video`); returns the paths written."""
    maze = maze if maze is not None else route_maze()
    device = resolve_device(device) if isinstance(device, str) else device
    policy = _actor_policy(actor, num_skills, observation_keys, device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for z in range(num_skills):
        env = make_pointmaze_env(
            maze,
            max_episode_steps=max_episode_steps,
            render_mode="rgb_array",
            width=240,
            height=240,
        )
        try:
            obs, _ = env.reset(seed=int(seed))
            frames = [env.render()]
            for t in range(max_episode_steps):
                action = policy({k: np.asarray(v)[None] for k, v in obs.items()}, [(z, 0)])[0]
                obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
                if (t + 1) % every == 0 or terminated or truncated:
                    frames.append(env.render())
                if terminated or truncated:
                    break
        finally:
            env.close()
        paths.append(write_video(np.stack(frames), out_dir / f"skill_{z}.mp4", fps=25.0))
    return paths
