"""``recipes/doi.py task=<name>``: the generic recipe on local Minari datasets and on the
PointMaze task, end to end in this process (the config composed as the command line composes
it; the command line itself is tested on SOLO12, ``tests/integration/test_recipe_doi.py``), and
on SOLO12, which ``recipes/doi_solo12.py`` (a link to it) runs.

The Minari datasets are a tiny PointMaze D_E / D_O pair written into a temporary Minari store
(``MINARI_DATASETS_PATH``) by :func:`doi_torchrl.collect.pointmaze.collect_pointmaze`.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("minari")

from hydra import compose, initialize_config_dir  # noqa: E402

from doi_torchrl.config import ConfigError, validate_config  # noqa: E402
from doi_torchrl.data.task_data import feature_spec  # noqa: E402
from doi_torchrl.metrics import RunMetrics  # noqa: E402
from support.recipes import FAST, REPO, recipe_env  # noqa: E402

DOI = REPO / "recipes" / "doi.py"
CONFIG_DIR = REPO / "recipes" / "config" / "doi"
# a tiny run made shorter still: every stage runs, for a few steps
MINARI_FAST = [
    *FAST,
    "preset.state_disc_steps=30",
    "preset.smodice_steps=30",
    "preset.eval_rollouts=2",
    "preset.eval_steps=40",
]


def minari_args(expert: str, offline: str, out_dir: Path) -> list[str]:
    return [
        "task=minari",
        f"task.offline={offline}",
        f"task.expert={expert}",
        "task.expert_features=[achieved_goal]",
        "task.skill_features=[0,1]",  # the same (x, y), as indices into the flat observation
        "task.policy_observation=[4,5,6,7]",  # obs_observation: (x, y, vx, vy)
        f"out_dir={out_dir}",
        *MINARI_FAST,
    ]


def test_minari_task_end_to_end(recipe, minari_pair, tmp_path, monkeypatch, capsys):
    from doi_torchrl.data import from_minari
    from doi_torchrl.models import load_policy

    root, expert_id, offline_id = minari_pair
    out_dir = tmp_path / "run"
    monkeypatch.chdir(tmp_path)  # where the expert-ratio cache of Minari data goes
    in_process(recipe, root, monkeypatch, *minari_args(expert_id, offline_id, out_dir))
    capsys.readouterr()
    metrics = json.loads((out_dir / "metrics.json").read_text())
    for key in (
        "epsilon",
        "eta_l1_distance",
        "return_pct_expert",
        "kl_estimate",
        "multiplier",
        "sf_l2_distance",
        "success_rate",
        "expert_return",
        "per_skill",
    ):
        assert key in metrics, key
    assert "base_height_std" not in metrics  # a SOLO12 quantity
    record = RunMetrics.read(out_dir / "metrics.json")  # the one schema reads every task's file
    assert record.base_height_std is None and record.skill_heights == []
    assert record.sf_l2_distance == metrics["sf_l2_distance"]
    assert len(metrics["per_skill"]) == 3
    for z, s in enumerate(metrics["per_skill"]):
        assert s["skill"] == z and {"return_pct_expert", "success_rate", "return"} <= set(s)
        assert 0.0 <= s["success_rate"] <= 1.0
    # return % is against the expert dataset's mean episode return
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        expert = from_minari(expert_id, expert=True)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    td = expert.td
    returns = [
        float(td["next", "reward"][td["episode"] == e].sum()) for e in td["episode"].unique()
    ]
    assert metrics["expert_return"] == pytest.approx(sum(returns) / len(returns))
    assert metrics["features"]["expert_classifier"] == [["achieved_goal", None]]
    assert metrics["features"]["skill_discriminator"] == [["observation", [0, 1]]]
    assert (out_dir / "plots" / "skill_features.png").stat().st_size > 0
    # exported policies read the whole flat observation (8 features) and act in [-1, 1]
    card = json.loads((out_dir / "policies" / "policies.json").read_text())
    assert card["obs_dim"] == 8 and card["env_options"]["minari"]["offline"] == offline_id
    policy = load_policy(out_dir / "policies" / "skill_0.pt2")
    action = policy(torch.zeros(3, 8))
    assert action.shape == (3, 2) and action.abs().max() <= 1.0
    # the expert ratios were cached outside the Minari store, which is left as it was
    caches = list((tmp_path / "outputs" / "cache" / "expert_ratios").glob("minari-*/*.pt"))
    assert len(caches) == 1
    assert not list(root.rglob("expert_ratios*"))

    # the same config again: the run is finished, its files are kept as they are; another
    # config in the same out_dir is refused, naming the key
    written = (out_dir / "metrics.json").read_bytes()
    in_process(recipe, root, monkeypatch, *minari_args(expert_id, offline_id, out_dir))
    assert "is finished: its metrics.json and exports are kept" in capsys.readouterr().out
    assert (out_dir / "metrics.json").read_bytes() == written
    with pytest.raises(FileExistsError, match="epsilon"):
        in_process(
            recipe, root, monkeypatch, *minari_args(expert_id, offline_id, out_dir), "epsilon=2"
        )


def in_process(recipe, root: Path, monkeypatch, *args: str) -> dict:
    """The recipe run in this process on the Minari store ``root``, with the command line's
    config (``preset=tiny logger=none progress=false *args``)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return recipe.run(compose_doi(["preset=tiny", "logger=none", "progress=false", *args]))


def compose_doi(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="doi", overrides=overrides)


def test_minari_task_refusals(recipe, minari_pair, tmp_path, monkeypatch):
    root, expert_id, offline_id = minari_pair
    monkeypatch.chdir(tmp_path)
    out_dir = tmp_path / "run"
    # a task=minari without its datasets: the config names the missing key, nothing is written
    with pytest.raises(ConfigError, match="task.offline must name a dataset"):
        in_process(recipe, root, monkeypatch, "task=minari", f"out_dir={out_dir}")
    assert not out_dir.exists()
    # an id that is not in the local store is refused by name; nothing is downloaded
    with pytest.raises(Exception, match="none/missing-v0.*not in the local Minari store"):
        in_process(
            recipe,
            root,
            monkeypatch,
            "task=minari",
            "task.offline=none/missing-v0",
            f"task.expert={expert_id}",
            f"out_dir={out_dir}",
            *MINARI_FAST,
        )
    # a feature key the data does not have
    with pytest.raises(Exception, match="no_such_key"):
        in_process(
            recipe,
            root,
            monkeypatch,
            *minari_args(expert_id, offline_id, tmp_path / "run2"),
            "task.skill_features=[no_such_key]",
        )


def test_feature_spec_forms():
    keys = ["observation", "achieved_goal"]
    assert feature_spec([0, 1], "k", keys) == [("observation", [0, 1])]
    assert feature_spec(["achieved_goal"], "k", keys) == [("achieved_goal", None)]
    assert feature_spec([["achieved_goal", [1]]], "k", keys) == [("achieved_goal", [1])]
    with pytest.raises(ValueError, match="task.skill_features"):
        feature_spec([0, "achieved_goal"], "task.skill_features", keys)
    with pytest.raises(ValueError, match="not observation keys"):
        feature_spec(["velocity"], "task.skill_features", keys)


def test_task_name_is_checked(recipe, tmp_path):
    """An unknown task is refused before anything is written, naming the registered ones."""
    from doi_torchrl.tasks import TASKS, task_class

    assert task_class("pointmaze") is TASKS["pointmaze"]
    with pytest.raises(ConfigError, match="task.name must be one of minari | pointmaze | solo12"):
        task_class("maze9")
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="task.name must be one of"):
        recipe.run(compose_doi(["task.name=maze9", "preset=tiny", f"out_dir={out}"]))
    assert not out.exists()


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_doi_solo12_is_the_recipe_and_keeps_solo12_signatures():
    """``recipes/doi_solo12.py`` is ``recipes/doi.py`` (a link: one file, its default task
    SOLO12); a SOLO12 DOI run's config.json holds neither ``task`` nor ``method`` (so run
    folders made before either existed resume), other tasks and SMODICE record theirs; an
    eager run holds no ``compile``, a compiled one records it."""
    alias = REPO / "recipes" / "doi_solo12.py"
    assert alias.is_symlink() and alias.resolve() == DOI.resolve()
    doi = _load(DOI, "doi_recipe_tasks")
    base = ["preset=tiny", "logger=none"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        solo = doi.run_signature(compose(config_name="doi", overrides=base))
        smodice = doi.run_signature(compose(config_name="doi", overrides=[*base, "method=smodice"]))
        maze = doi.run_signature(compose(config_name="doi", overrides=[*base, "task=pointmaze"]))
        compiled = doi.run_signature(compose(config_name="doi", overrides=[*base, "compile=true"]))
    assert "task" not in solo and "method" not in solo and "logger" not in solo
    assert "compile" not in solo and compiled == {**solo, "compile": True}
    assert smodice["method"] == "smodice" and smodice["num_skills"] == 1 and "task" not in smodice
    assert maze["task"]["name"] == "pointmaze" and "method" not in maze
    assert str(doi.default_out_dir(validate_config(compose_doi(base)))).startswith(
        "outputs/doi_solo12/tiny/eps1.0-z3-"
    )


def test_minari_default_out_dir_names_the_datasets():
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(
            config_name="doi",
            overrides=["preset=tiny", "task=minari", "task.offline=a/o-v0", "task.expert=a/e-v0"],
        )
    doi = _load(DOI, "doi_recipe_out_dir")
    assert doi.default_out_dir(validate_config(cfg)) == Path(
        "outputs/doi_minari/a_o-v0--a_e-v0/tiny/eps1.0-z3-a10.0-s0"
    )


# ------------------------------------------------------------------------- task=pointmaze
def test_pointmaze_task_end_to_end(recipe, tmp_path, monkeypatch, capsys):
    """An empty Minari store: the run collects the tiny maze datasets into it, then trains,
    evaluates every skill and the scripted expert and draws their trajectories."""
    root = tmp_path / "store"
    out_dir = tmp_path / "run"
    monkeypatch.chdir(tmp_path)
    in_process(
        recipe,
        root,
        monkeypatch,
        "task=pointmaze",
        "num_skills=2",
        f"out_dir={out_dir}",
        *MINARI_FAST,
    )
    assert "collecting the PointMaze datasets (tiny, seed 0)" in capsys.readouterr().out
    assert sorted(p.name for p in (root / "doi_torchrl" / "pointmaze").iterdir() if p.is_dir()) == [
        "tiny-seed0-expert-v0",
        "tiny-seed0-offline-v0",
    ]
    metrics = json.loads((out_dir / "metrics.json").read_text())
    for key in ("epsilon", "eta_l1_distance", "return_pct_expert", "kl_estimate", "multiplier"):
        assert key in metrics, key
    for key in ("sf_l2_distance", "base_height_std"):  # SOLO12's body quantities: left out
        assert key not in metrics, key
    assert not any("base_height" in s for s in metrics["per_skill"])
    record = RunMetrics.read(out_dir / "metrics.json")
    assert record.skill_heights == [] and record.extra["expert_success_rate"] == 1.0
    assert metrics["seed"] == 0 and metrics["episodes"] == 2
    assert metrics["expert_success_rate"] == 1.0  # the scripted expert reaches the goal
    assert metrics["expert_route_share"] == {"route_0": 0.5, "route_1": 0.5, "none": 0.0}
    assert len(metrics["per_skill"]) == 2
    for z, s in enumerate(metrics["per_skill"]):
        assert s["skill"] == z
        assert 0.0 <= s["success_rate"] <= 1.0 and "return_pct_expert" in s
        assert set(s["route_share"]) == {"route_0", "route_1", "none"}
        assert sum(s["route_share"].values()) == pytest.approx(1.0)
    assert metrics["success_rate"] == pytest.approx(
        sum(s["success_rate"] for s in metrics["per_skill"]) / 2
    )
    # both discriminators read (x, y); the policy reads (x, y, vx, vy) of the flat observation
    assert metrics["features"]["expert_classifier"] == [["achieved_goal", None]]
    assert metrics["features"]["skill_discriminator"] == [["achieved_goal", None]]
    assert (out_dir / "plots" / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out_dir / "videos").exists()  # preset.video_steps=0
    card = json.loads((out_dir / "policies" / "policies.json").read_text())
    assert card["obs_dim"] == 8


def test_pointmaze_collection_waits_for_the_data_cache_lock(tmp_path, monkeypatch, capsys):
    """A job that finds another one collecting into the same store waits for it, then reads
    its datasets instead of collecting again."""
    from doi_torchrl.collect.pointmaze import dataset_ids
    from doi_torchrl.io import DirLock
    from doi_torchrl.tasks.pointmaze import ensure_pointmaze_datasets

    root = tmp_path / "store"
    namespace = root / "doi_torchrl" / "pointmaze"
    script = (
        "from doi_torchrl.tasks.pointmaze import ensure_pointmaze_datasets\n"
        "print('imported', flush=True)\n"
        "print(ensure_pointmaze_datasets('tiny', 3))\n"
    )
    env = {**recipe_env(tmp_path), "MINARI_DATASETS_PATH": str(root)}
    lock = DirLock(namespace, what="data cache").acquire()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", script],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout.readline() == "imported\n"
        # blocked on the lock: it says so and waits, collecting nothing while the lock is held
        waiting = proc.stdout.readline()
        assert f"(pid {os.getpid()}): waiting for it" in waiting, waiting
        time.sleep(0.5)
        assert proc.poll() is None and not (namespace / "tiny-seed3-expert-v0").exists()
    finally:
        lock.release()
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "collecting the PointMaze datasets (tiny, seed 3)" in out
    assert str(dataset_ids("tiny", 3)) in out
    # a second job (this process) finds them and collects nothing
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    capsys.readouterr()
    assert ensure_pointmaze_datasets("tiny", 3) == dataset_ids("tiny", 3)
    assert "collecting" not in capsys.readouterr().out


def test_pointmaze_quick_calibration_leaves_other_tasks_and_presets_alone():
    """``task=pointmaze preset=quick`` takes ``task_preset/pointmaze_quick.yaml`` over the quick
    preset; the command line wins over both; every other task and preset keeps its preset
    file's sizes and the extraction's defaults."""
    from omegaconf import OmegaConf

    from doi_torchrl.config import ExtractionConfig

    def composed(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            return compose(config_name="doi", overrides=list(overrides))

    sizes = ("state_disc_steps", "smodice_steps", "doi_iterations", "bc_steps")
    calibration = OmegaConf.load(CONFIG_DIR / "task_preset" / "pointmaze_quick.yaml")
    maze = composed("task=pointmaze")
    for key, value in calibration.preset.items():
        assert maze.preset[key] == value, key
    for key, value in calibration.extraction.items():
        assert maze.extraction[key] == value, key
    assert any(
        maze.preset[k] != OmegaConf.load(CONFIG_DIR / "preset" / "quick.yaml")[k] for k in sizes
    )
    # the command line still wins; other presets and tasks keep their own sizes
    assert composed("task=pointmaze", "preset.bc_steps=7").preset.bc_steps == 7
    defaults = ExtractionConfig()
    for cfg in (composed("task=pointmaze", "preset=tiny"), composed("task=solo12"), composed()):
        preset = OmegaConf.load(CONFIG_DIR / "preset" / f"{cfg.preset.name}.yaml")
        assert [cfg.preset[k] for k in sizes] == [preset[k] for k in sizes], cfg.preset.name
        assert (cfg.extraction.temperature, cfg.extraction.dropout) == (
            defaults.temperature,
            defaults.dropout,
        )
