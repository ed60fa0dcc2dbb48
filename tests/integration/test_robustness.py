"""Runs a user can trust after anything: data changed under a finished run, data without an env,
sweeps interrupted and rerun, and refusals that come before any training, naming the key.

The runs are ``recipes/doi.py`` on a tiny PointMaze D_E / D_O pair written into a Minari store
of the module's own (copied per test where a test changes it): called in-process (the config
composed as ``@hydra.main`` would). A Hydra multirun rerun is a real subprocess in
``tests/integration/test_recipe_doi.py`` (its joblib sweep test).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("minari")

from hydra import compose, initialize_config_dir  # noqa: E402

from doi_torchrl.data import DatasetError  # noqa: E402
from support.recipes import FAST, REPO  # noqa: E402

DOI = REPO / "recipes" / "doi.py"
TINY = [
    "preset=tiny",
    "logger=none",
    "progress=false",
    *FAST,
    "preset.state_disc_steps=30",
    "preset.smodice_steps=30",
    "preset.eval_rollouts=2",
    "preset.eval_steps=40",
]


@pytest.fixture(scope="module")
def recipe():
    """``recipes/doi.py`` imported as a module."""
    spec = importlib.util.spec_from_file_location("doi_recipe_robustness", DOI)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def run_in(recipe, tmp_path, monkeypatch):
    """``run_in(store, *overrides)``: the recipe in this process, on the Minari store ``store``,
    from ``tmp_path`` (where the expert-ratio cache of Minari data goes)."""
    monkeypatch.chdir(tmp_path)

    def run(store: Path, *overrides: str) -> dict:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
        with initialize_config_dir(
            config_dir=str(DOI.parent / "config" / "doi"), version_base="1.3"
        ):
            cfg = compose(config_name="doi", overrides=list(overrides))
        return recipe.run(cfg)

    return run


def minari_args(expert: str, offline: str, out_dir: Path, *extra: str) -> list[str]:
    return [
        "task=minari",
        f"task.offline={offline}",
        f"task.expert={expert}",
        "task.expert_features=[achieved_goal]",
        "task.skill_features=[0,1]",
        f"out_dir={out_dir}",
        *TINY,
        *extra,
    ]


def rewrite(store: Path, dataset_id: str, *, keep_env: bool, new_id: str | None = None) -> None:
    """Write ``dataset_id`` again (under ``new_id`` if given) through ``to_minari``: its first
    half of episodes only when replacing it, with or without its env spec."""
    import os

    import minari

    from doi_torchrl.data import OfflineDataset, from_minari, to_minari

    os.environ["MINARI_DATASETS_PATH"] = str(store)
    try:
        ds = from_minari(dataset_id)
        env = minari.load_dataset(dataset_id).spec.env_spec if keep_env else None
        if new_id is None:  # the same id, half the episodes
            td = ds.td
            episodes = td["episode"].reshape(-1)
            td = td[episodes < episodes.unique()[len(episodes.unique()) // 2]]
            ds = OfflineDataset.from_tensordict(
                td.to_tensordict(),
                observation_keys=ds.card.observation_keys,
                sources=[{"name": s.name, "params": s.params} for s in ds.card.sources],
            )
        to_minari(ds, new_id or dataset_id, env=env, overwrite=new_id is None)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


# ------------------------------------------------------------------------- changed data
def test_changed_dataset_is_refused_on_resume_naming_it(minari_pair, tmp_path, run_in):
    """A finished run, then D_O rewritten under the same id: the same command refuses before
    reusing anything trained on the old data, names D_O and what changed, and leaves the run's
    files as they are; ``overwrite=true`` trains afresh on the new data. (A rerun on unchanged
    data skips the finished run: the sweep test below.)"""
    root, expert_id, offline_id = minari_pair
    store = tmp_path / "store"
    shutil.copytree(root, store)
    out_dir = tmp_path / "run"
    run_in(store, *minari_args(expert_id, offline_id, out_dir))
    stamps = json.loads((out_dir / "datasets.json").read_text())
    assert set(stamps) == {"D_E", "D_O"} and stamps["D_O"]["ref"] == offline_id
    assert any(name.endswith(".hdf5") for name in stamps["D_O"]["stamp"])
    metrics = (out_dir / "metrics.json").read_bytes()

    rewrite(store, offline_id, keep_env=True)
    with pytest.raises(DatasetError) as info:
        run_in(store, *minari_args(expert_id, offline_id, out_dir))
    err = str(info.value)
    assert "D_O changed since the run" in err and offline_id in err, err
    assert "main_data.hdf5" in err and "bytes" in err and "overwrite=true" in err, err
    assert (out_dir / "metrics.json").read_bytes() == metrics
    # overwrite=true trains again on the new data
    run_in(store, *minari_args(expert_id, offline_id, out_dir, "overwrite=true"))
    now = json.loads((out_dir / "datasets.json").read_text())
    assert now["D_O"]["stamp"] != stamps["D_O"]["stamp"]
    assert now["D_E"]["stamp"] == stamps["D_E"]["stamp"]
    assert (out_dir / "metrics.json").read_bytes() != metrics


# ------------------------------------------------------------------- data without an env
def test_offline_data_without_env_is_refused_before_training(minari_pair, tmp_path, run_in, capsys):
    """D_O written without an env spec: refused at once naming the dataset and both ways
    forward; ``evaluate=false`` trains and writes the offline metrics; ``task.env=`` evaluates
    in the env given."""
    root, expert_id, offline_id = minari_pair
    store = tmp_path / "store"
    shutil.copytree(root, store)
    bare = "test/pointmaze-noenv-offline-v0"
    rewrite(store, offline_id, keep_env=False, new_id=bare)

    out_dir = tmp_path / "run"
    with pytest.raises(DatasetError) as info:
        run_in(store, *minari_args(expert_id, bare, out_dir))
    err = str(info.value)
    assert "records no environment" in err and bare in err, err
    assert "task.env=" in err and "evaluate=false" in err
    assert not (out_dir / "checkpoints").exists()  # refused before any training

    run_in(store, *minari_args(expert_id, bare, out_dir, "evaluate=false"))
    assert "not evaluated (evaluate=false)" in capsys.readouterr().out
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["return_pct_expert"] is None and metrics["eta_l1_distance"] > 0
    assert [s["skill"] for s in metrics["per_skill"]] == [0, 1, 2]
    assert all(s["return_pct_expert"] is None for s in metrics["per_skill"])
    assert not (out_dir / "videos").exists() and (out_dir / "policies" / "skill_0.pt2").is_file()

    # the same run, evaluated in an env given by id (module:Id registers gymnasium-robotics)
    env_dir = tmp_path / "run-env"
    env = "task.env=gymnasium_robotics:PointMaze_UMaze-v3"
    metrics = run_in(store, *minari_args(expert_id, bare, env_dir, env))
    assert metrics["return_pct_expert"] is not None and "success_rate" in metrics


# -------------------------------------------------------------------------------- sweeps
def test_sweep_names_do_not_depend_on_override_order(monkeypatch):
    """(A sweep rerun with the same command: ``tests/integration/test_recipe_doi.py``,
    its joblib sweep test.)"""
    from doi_torchrl.config import SWEEP_KEYS_ENV, SWEEP_NAME_ENV, job_dirname, sweep_name

    monkeypatch.delenv(SWEEP_NAME_ENV, raising=False)
    monkeypatch.delenv(SWEEP_KEYS_ENV, raising=False)
    name = sweep_name(["seed=0,1", "logger=none", "epsilon=0,1", "data_dir=/a/b"])
    assert name == "data_dir=_a_b-epsilon=0,1-seed=0,1"
    # inside a job the overrides are the job's own: the sweep's name is kept, and the job's
    # folder names the swept keys only
    assert sweep_name(["seed=0", "epsilon=1", "data_dir=/a/b"]) == name
    assert (
        job_dirname(["seed=0", "logger=none", "epsilon=1", "data_dir=/a/b"]) == "epsilon=1-seed=0"
    )
    monkeypatch.delenv(SWEEP_NAME_ENV)
    monkeypatch.delenv(SWEEP_KEYS_ENV)
    assert sweep_name(["epsilon=0,1", "seed=0,1", "data_dir=/a/b"]) == name
    monkeypatch.delenv(SWEEP_NAME_ENV)
    long = sweep_name([f"task.offline={'x' * 200}-v0", "epsilon=0,1"])
    assert len(long) == 96 and long.startswith("epsilon=0,1-task.offline=xxx")


# ------------------------------------------------------------------ refusals up front
def test_out_of_range_feature_indices_are_refused_naming_the_key(minari_pair, tmp_path, run_in):
    from doi_torchrl.config import ConfigError

    root, expert_id, offline_id = minari_pair
    out_dir = tmp_path / "run"
    with pytest.raises(DatasetError) as info:
        run_in(root, *minari_args(expert_id, offline_id, out_dir, "task.skill_features=[0,99]"))
    err = str(info.value)
    assert "skill_features: feature indices [99] of 'observation' are out of range" in err, err
    assert "0..7 (8 features)" in err and offline_id in err
    assert not (out_dir / "checkpoints").exists()
    with pytest.raises(ConfigError, match=r"task.expert_features: feature indices must be >= 0"):
        run_in(root, *minari_args(expert_id, offline_id, out_dir, "task.expert_features=[-1]"))


def test_config_refusals_before_anything_is_written(tmp_path):
    from doi_torchrl.config import ConfigError, validate_config
    from support.recipes import compose_cfg

    (tmp_path / "a_file").write_text("mine")
    cases = {
        "preset.batch_size (2) must be >= num_skills (3)": ["preset.batch_size=2"],
        "out_dir must be a folder, but": [f"out_dir={tmp_path / 'a_file'}"],
        "data_dir must be a folder, but": [f"data_dir={tmp_path / 'a_file'}"],
        "expert_features: feature indices must be >= 0": ["expert_features=[[base_linvel,[-1]]]"],
    }
    for message, overrides in cases.items():
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            validate_config(compose_cfg(["preset=tiny", *overrides]))
    assert (tmp_path / "a_file").read_text() == "mine"


def test_width_mismatch_names_both_minari_datasets(minari_pair, tmp_path):
    """Two Minari datasets whose flat observations differ: both ids in the refusal."""
    import os

    from doi_torchrl.data import DatasetError, from_minari
    from doi_torchrl.data.task_data import build_task_data

    root, expert_id, offline_id = minari_pair
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        expert = from_minari(expert_id, expert=True)
        offline = from_minari(offline_id)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    narrow = expert.td.exclude("source").clone()
    narrow.set("observation", narrow["observation"][:, :6])
    narrow.set(("next", "observation"), narrow["next", "observation"][:, :6])
    from doi_torchrl.data import OfflineDataset

    expert6 = OfflineDataset.from_tensordict(narrow, expert=True, observation_keys=[])
    with pytest.raises(DatasetError) as info:
        build_task_data(
            expert6,
            offline,
            [("observation", [0, 1])],
            [("observation", [0, 1])],
            expert_path=expert_id,
            offline_path=offline_id,
        )
    assert expert_id in str(info.value) and offline_id in str(info.value)
    assert "<in-memory>" not in str(info.value)
