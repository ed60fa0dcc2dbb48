"""PointMaze with several routes: the maze, the scripted expert, the D_E / D_O collection."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from support.read_only import MODES, read_only, tree_state

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("minari")

from doi_torchrl.collect.pointmaze import (  # noqa: E402
    POINTMAZE_PRESETS,
    PointMazePreset,
    collect_pointmaze,
    dataset_ids,
)
from doi_torchrl.data import from_minari  # noqa: E402
from doi_torchrl.envs.pointmaze import (  # noqa: E402
    PDController,
    expert_policy,
    make_pointmaze_env,
    route_maze,
    run_episode,
)


@pytest.fixture(autouse=True)
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.mark.parametrize("num_routes", [2, 3])
def test_routes_have_equal_shortest_length(num_routes):
    maze = route_maze(num_routes=num_routes)
    assert maze.num_routes == num_routes
    shortest = maze.distances_to(maze.start)[maze.goal]
    graph = maze.neighbours
    for k, cells in enumerate(maze.routes):
        assert len(cells) - 1 == shortest, k
        assert cells[0] == maze.start and cells[-1] == maze.goal
        assert all(b in graph[a] for a, b in zip(cells[:-1], cells[1:], strict=True))
    # the routes are apart between the left and right columns
    inner = [
        {c for c in r if maze.inner_columns[0] <= c[1] <= maze.inner_columns[1]}
        for r in maze.routes
    ]
    assert all(not (inner[a] & inner[b]) for a in range(num_routes) for b in range(a))
    rows = maze.as_map()
    assert rows[maze.start[0]][maze.start[1]] == "r" and rows[maze.goal[0]][maze.goal[1]] == "g"


def test_cell_coordinates_match_the_env():
    maze = route_maze()
    env = make_pointmaze_env(maze, max_episode_steps=5)
    inner = env.unwrapped.maze
    for cell in maze.free_cells:
        np.testing.assert_allclose(maze.cell_to_xy(cell), inner.cell_rowcol_to_xy(np.array(cell)))
        assert maze.xy_to_cell(maze.cell_to_xy(cell) + 0.3) == cell
    env.close()


def test_pd_controller_is_d4rls():
    action = PDController()(np.array([0.0, 0.0, 0.5, 0.0]), np.array([0.01, -1.0]))
    np.testing.assert_allclose(action, [10 * 0.01 - 0.5, -1.0], atol=1e-6)


def test_expert_reaches_goal_on_its_route():
    maze = route_maze()
    env = make_pointmaze_env(maze)
    results = []
    for e in range(20):
        route = e % 2
        ep = run_episode(env, expert_policy(maze, route), seed=100 + e)
        results.append(
            (route, ep["success"], maze.classify_route(ep["observations"]["achieved_goal"]))
        )
    env.close()
    assert np.mean([s for _, s, _ in results]) >= 0.9
    assert all(route == found for route, _, found in results)


def test_collection_expert_shares_coverage_and_readback():
    preset = PointMazePreset(expert_episodes=40, offline_transitions=3_000)
    c = collect_pointmaze(preset, seed=0)
    assert c.expert_success_rate >= 0.9
    assert 0.3 <= c.expert_route_share[0] <= 0.7
    assert sum(c.expert_route_share.values()) == pytest.approx(1.0)
    maze = route_maze()
    expert = from_minari(c.expert_id)
    assert expert.expert and "action" not in expert.td.keys()
    # route classification of every D_E episode matches the route drawn for it
    for e in torch.unique(expert.td["episode"]).tolist():
        rows = expert.td[expert.td["episode"] == e]
        path = torch.cat([rows["achieved_goal"], rows["next", "achieved_goal"][-1:]]).numpy()
        assert maze.classify_route(path) == int(rows["route"][0])
    offline = from_minari(c.offline_id)
    assert len(offline) == 3_000
    assert [s.name for s in offline.card.sources] == ["coverage", "noisy", "random", "expert"]
    counts = torch.bincount(offline.td["source"], minlength=4).tolist()
    assert counts[1] == counts[2] == 750 and counts[3] >= 3_000 / 160
    # every free cell is visited
    xy = torch.cat([offline.td["achieved_goal"], offline.td["next", "achieved_goal"]]).numpy()
    assert {maze.xy_to_cell(p) for p in xy} >= set(maze.free_cells)
    # policy observation (x, y, vx, vy) and projection (x, y) agree
    torch.testing.assert_close(offline.td["obs_observation"][:, :2], offline.td["achieved_goal"])
    # the env that Minari recovers is the maze
    import minari

    env = minari.load_dataset(c.offline_id).recover_environment()
    assert env.unwrapped.maze.maze_map == maze.as_map()
    env.close()


def test_collection_is_deterministic(store, monkeypatch, tmp_path):
    first = collect_pointmaze("tiny", seed=3)
    a = from_minari(first.offline_id).td
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "other"))
    second = collect_pointmaze("tiny", seed=3)
    b = from_minari(second.offline_id).td
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key
    third = collect_pointmaze("tiny", seed=4)
    assert not torch.equal(
        from_minari(third.offline_id).td["observation"][:100], a["observation"][:100]
    )
    with pytest.raises(FileExistsError, match="overwrite=True"):
        collect_pointmaze("tiny", seed=3)
    assert set(POINTMAZE_PRESETS) >= {"tiny", "quick"}


@pytest.mark.parametrize("mode", MODES)
def test_a_read_only_store_that_holds_the_datasets_is_read_without_a_lock(
    store, monkeypatch, tmp_path, mode
):
    """``task=pointmaze`` on a store that already holds its datasets, as the recipe loads it:
    no ``PermissionError`` on the namespace folder's ``.lock``, and nothing in the store
    changes (no lock file, no file added, no modification time moved)."""
    from hydra import compose, initialize_config_dir

    from doi_torchrl.config import validate_config
    from support.recipes import CONFIG_DIR, load_recipe

    collection = collect_pointmaze("tiny", 0)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = validate_config(compose("doi", ["task=pointmaze", "preset=tiny", "logger=none"]))
    monkeypatch.chdir(tmp_path)  # the expert ratios' cache (outputs/cache) goes here
    before = tree_state(store)
    with read_only(store, mode) as view:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(view))
        task = load_recipe().make_task(cfg, torch.device("cpu"))
        assert (task.expert_path, task.offline_path) == (
            collection.expert_id,
            collection.offline_id,
        )
        assert len(task.offline) == 3_000 and task.policy_observation == [4, 5, 6, 7]
    assert tree_state(store) == before
    assert not list(store.rglob(".lock"))


def test_collecting_removes_what_a_killed_collection_left_in_the_namespace(store, capsys):
    from doi_torchrl.tasks.pointmaze import ensure_pointmaze_datasets

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    namespace = store / "doi_torchrl" / "pointmaze"
    staged = namespace / f".tiny-seed0-expert-v0.tmp-{dead.pid}-0badcafe"  # to_minari's staging
    (staged / "doi_torchrl" / "pointmaze" / "tiny-seed0-expert-v0" / "data").mkdir(parents=True)
    old = namespace / ".tiny-seed0-offline-v0.old-deadbeef"  # set aside by a replace
    old.mkdir()
    notes = namespace / ".notes"
    notes.write_text("mine")
    assert ensure_pointmaze_datasets("tiny", 0) == dataset_ids("tiny", 0)
    assert "collecting the PointMaze datasets (tiny, seed 0)" in capsys.readouterr().out
    assert not staged.exists() and not old.exists() and notes.read_text() == "mine"
