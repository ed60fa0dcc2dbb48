"""PointMaze skill evaluation: success, route shares, return against the expert, plots, videos."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

pytest.importorskip("gymnasium_robotics")

from doi_torchrl.envs.pointmaze import PDController, route_maze  # noqa: E402
from doi_torchrl.envs.pointmaze_eval import (  # noqa: E402
    evaluate_pointmaze_skills,
    json_metrics,
    plot_trajectories,
    route_shares,
    write_pointmaze_videos,
)
from doi_torchrl.models import make_actor  # noqa: E402

MAZE = route_maze()


def _route_of(xy: np.ndarray, skill: int | None) -> int:
    """The route a scripted actor follows: ``skill``'s, or (``None``) the one the start cell's
    position leans to (right of the diagonal: route 0), which the motion then reinforces."""
    if skill is not None:
        return skill
    cell = MAZE.nearest_free_cell(xy)
    if cell == MAZE.start:
        cx, cy = MAZE.cell_to_xy(cell)
        return 0 if (xy[0] - cx) > (cy - xy[1]) else 1
    on = [k for k, cells in enumerate(MAZE.routes) if cell in cells]
    return on[0]


class ScriptedActor(torch.nn.Module):
    """The waypoint planner + PD controller as a TorchRL-style actor reading only
    ``observation`` ``(x, y, vx, vy)`` and ``skill``; ``by_skill``: skill z takes route z."""

    def __init__(self, by_skill: bool) -> None:
        super().__init__()
        self.by_skill = by_skill
        self.controller = PDController()

    def forward(self, obs: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        actions = []
        for o, z in zip(obs.numpy(), skill.argmax(-1).tolist(), strict=True):
            route = _route_of(o[:2], z if self.by_skill else None)
            waypoint = MAZE.next_waypoint(o[:2], MAZE.goal, route=route)
            actions.append(self.controller(o, MAZE.cell_to_xy(waypoint)))
        return torch.as_tensor(np.stack(actions))


def scripted(by_skill: bool) -> TensorDictModule:
    return TensorDictModule(
        ScriptedActor(by_skill), in_keys=["observation", "skill"], out_keys=["action"]
    )


def test_scripted_expert_as_actor_reaches_goal_on_both_routes():
    result = evaluate_pointmaze_skills(scripted(False), 2, episodes=12, seed=3, maze=MAZE)
    assert result["expert_success_rate"] == 1.0
    assert result["expert_route_share"] == {"route_0": 0.5, "route_1": 0.5, "none": 0.0}
    assert result["success_rate"] >= 0.9
    for skill in result["per_skill"]:
        assert skill["success_rate"] >= 0.9
        assert 0.25 <= skill["route_share"]["route_0"] <= 0.75
        assert skill["route_share"]["route_0"] + skill["route_share"]["route_1"] == 1.0
        assert skill["return_pct_expert"] == pytest.approx(100 * skill["success_rate"])
    # episode e of every skill and of the expert starts from the same state
    traj = result["trajectories"]
    for e, start in enumerate(traj["expert"]):
        for z in range(2):
            np.testing.assert_array_equal(traj["skills"][z][e][0], start[0])
    assert len(traj["skills"][0]) == 12 and traj["expert_routes"][:2] == [0, 1]
    # what metrics.json can hold
    import json

    json.dumps(json_metrics(result))


def test_each_skill_on_its_own_route_is_measured_as_such():
    result = evaluate_pointmaze_skills(scripted(True), 2, episodes=6, seed=0, maze=MAZE)
    assert result["per_skill"][0]["route_share"]["route_0"] == 1.0
    assert result["per_skill"][1]["route_share"]["route_1"] == 1.0
    assert all(s["success_rate"] == 1.0 for s in result["per_skill"])


def test_failed_episodes_count_by_the_route_taken_or_none():
    assert route_shares([0, 0, -1, 1], 2) == {"route_0": 0.5, "route_1": 0.25, "none": 0.25}
    maze = MAZE
    # a path that stays in the start cell took no route; one along the top corridor took route 0
    start = maze.cell_to_xy(maze.start)
    assert maze.classify_route(np.stack([start, start + 0.1])) == -1
    top = np.stack([maze.cell_to_xy((maze.route_rows[0], j)) for j in range(1, 4)])
    assert maze.classify_route(top) == 0


def test_untrained_actor_deterministic_rollouts_and_plot(tmp_path):
    torch.manual_seed(0)
    actor = make_actor(4, 2, 2)
    kwargs = dict(episodes=2, seed=5, maze=MAZE, max_episode_steps=40)
    first = evaluate_pointmaze_skills(actor, 2, **kwargs)
    second = evaluate_pointmaze_skills(actor, 2, **kwargs, num_envs=1)
    for a, b in zip(first["trajectories"]["skills"], second["trajectories"]["skills"], strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_allclose(x, y)
    assert all(len(xy) == 41 for xy in first["trajectories"]["skills"][0])
    path = plot_trajectories(first, tmp_path / "plots" / "trajectories.png", MAZE)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from doi_torchrl.plotting import pyplot

    image = pyplot().imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 300


def test_bad_actions_are_refused():
    class Wrong(torch.nn.Module):
        def forward(self, obs, skill):
            return torch.zeros(obs.shape[0], 3)

    actor = TensorDictModule(Wrong(), in_keys=["observation", "skill"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"shape \[2, 2\]"):
        evaluate_pointmaze_skills(actor, 2, episodes=1, maze=MAZE, max_episode_steps=5)
    with pytest.raises(ValueError, match="num_skills >= 1"):
        evaluate_pointmaze_skills(actor, 0, maze=MAZE)


def test_one_video_per_skill(tmp_path):
    paths = write_pointmaze_videos(
        scripted(True), 2, tmp_path / "videos", maze=MAZE, max_episode_steps=12, every=3
    )
    assert [p.stem for p in paths] == ["skill_0", "skill_1"]
    for p in paths:
        assert p.exists() and p.stat().st_size > 1000
        import imageio.v2 as imageio

        fmt = "GIF" if p.suffix == ".gif" else "FFMPEG"
        frames = [np.asarray(f) for f in imageio.get_reader(p, format=fmt)]
        assert len(frames) >= 4 and frames[0].shape == (240, 240, 3)
        assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0  # it moved
