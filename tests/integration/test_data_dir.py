"""A user's ``data_dir`` is read, never replaced; the project's cache folder is refreshed only
after saying why; killed collections leave nothing behind. (Jobs sharing an empty cache collect
once: the joblib sweep test of ``tests/integration/test_recipe_doi.py``.)

Each test works as a user meets the case: real collections on disk, real subprocesses where a
kill or a second job is involved.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from doi_torchrl.collect import CACHE_MARKER, CollectPreset, collect_datasets, ensure_datasets
from doi_torchrl.data import DatasetError
from doi_torchrl.tasks.solo12 import default_data_dir, load_solo12_datasets

SMALL = CollectPreset(expert_transitions=250, offline_transitions=2_000, num_envs=8)
SMALL_ARGS = "CollectPreset(expert_transitions=250, offline_transitions=2_000, num_envs=8)"


def _tree(path: Path) -> dict[str, bytes | None]:
    """Every entry under ``path`` (folders as ``None``), for byte-identity checks."""
    return {
        os.fspath(p.relative_to(path)): None if p.is_dir() else p.read_bytes()
        for p in sorted(path.rglob("*"))
    }


@pytest.fixture(scope="module")
def tiny_seed0(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("datadir") / "tiny-s0"
    collect_datasets(out, "tiny", seed=0, progress=False, verbose=False, plots=False)
    return out


def _user_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    (dst / "NOTES.txt").write_text("my seed notes\n")
    (dst / "analysis").mkdir()
    (dst / "analysis" / "plot.csv").write_text("a,b\n1,2\n")
    return dst


def test_user_data_dir_with_another_seed_is_refused_and_left_byte_identical(tiny_seed0, tmp_path):
    user = _user_copy(tiny_seed0, tmp_path / "my-data")
    before = _tree(user)
    with pytest.raises(DatasetError) as err:
        load_solo12_datasets(user, preset="tiny", seed=1, progress=False)
    message = str(err.value)
    assert "seed: expected 1, found 0" in message
    assert str(user) in message and "never replaced" in message
    assert _tree(user) == before  # NOTES.txt, the sub-folder and the data are all still there


def test_user_data_dir_with_a_nan_is_refused_with_the_loaders_message(tiny_seed0, tmp_path):
    user = _user_copy(tiny_seed0, tmp_path / "my-data")
    offline = user / "offline"
    shape = tuple(json.loads((offline / "meta.json").read_text())["base_height"]["shape"])
    arr = np.memmap(offline / "base_height.memmap", dtype=np.float32, mode="r+", shape=shape)
    arr[1234, 0] = np.nan
    arr.flush()
    del arr
    before = _tree(user)
    with pytest.raises(DatasetError) as err:
        load_solo12_datasets(user, preset="tiny", seed=0, progress=False)
    message = str(err.value)
    assert "the data does not load" in message
    assert "non-finite value (NaN or inf) at row 1234" in message
    assert "'base_height'" in message and str(offline) in message
    assert _tree(user) == before


def test_data_that_does_not_fit_the_env_is_refused_at_load(tiny_seed0, tmp_path):
    """An ``action`` 11 wide (SOLO12 has 12 joints) stops the run before any training."""
    from doi_torchrl.data import OfflineDataset

    user = tmp_path / "eleven"
    shutil.copytree(tiny_seed0, user)
    offline = OfflineDataset.load(user / "offline")
    td = offline.td.to_tensordict()
    td["action"] = td["action"][:, :11].clone()
    card = offline.card
    del offline
    shutil.rmtree(user / "offline")
    OfflineDataset.from_tensordict(
        td,
        observation_keys=card.observation_keys,
        sources=card.sources,
        episode_length=card.episode_length,
        seed=card.seed,
        extra=card.extra,
    ).save(user / "offline")
    with pytest.raises(DatasetError) as err:
        load_solo12_datasets(user, preset="tiny", seed=0, progress=False)
    message = str(err.value)
    assert "'action'" in message and "SOLO12 env" in message
    assert "expected shape [20000, 12] dtype torch.float32" in message
    assert "found shape [20000, 11]" in message and str(user / "offline") in message


def test_cache_folder_is_refreshed_after_saying_why_and_keeps_other_files(tmp_path, capsys):
    cache = tmp_path / "cache"
    ensure_datasets(cache, SMALL, seed=0, progress=False, verbose=False, cache=True)
    assert (cache / CACHE_MARKER).is_file()
    (cache / "NOTES.txt").write_text("kept")
    capsys.readouterr()
    expert, offline = ensure_datasets(cache, SMALL, seed=1, progress=False, cache=True)
    out = capsys.readouterr().out
    assert f"refreshing the datasets in {cache}" in out and "seed: expected 1, found 0" in out
    from doi_torchrl.data import OfflineDataset

    assert OfflineDataset.load(offline).card.extra["collection"]["seed"] == 1
    assert (cache / "NOTES.txt").read_text() == "kept"
    # a folder at the cache's place that the project did not create is never replaced
    other = tmp_path / "not-a-cache"
    shutil.copytree(cache, other)
    (other / CACHE_MARKER).unlink()
    before = _tree(other)
    with pytest.raises(DatasetError, match=f"holds no {CACHE_MARKER} file"):
        ensure_datasets(other, SMALL, seed=0, progress=False, cache=True)
    assert _tree(other) == before


def test_default_data_dir_is_the_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert default_data_dir("tiny", 3) == Path("outputs/data/solo12-tiny-s3")
    calls = []

    def record(data_dir, preset, seed, **kwargs):
        calls.append((Path(data_dir), kwargs["cache"]))
        raise RuntimeError("stop")

    import doi_torchrl.tasks.solo12 as solo12

    monkeypatch.setattr(solo12, "ensure_datasets", record)
    for data_dir in (None, "outputs/data/solo12-tiny-s3", tmp_path / "mine"):
        with pytest.raises(RuntimeError, match="stop"):
            load_solo12_datasets(data_dir, preset="tiny", seed=3)
    assert [c[1] for c in calls] == [True, True, False]


def _env() -> dict[str, str]:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def test_sigkilled_collection_staging_is_removed_by_the_next_run(tmp_path):
    target = tmp_path / "data"
    script = textwrap.dedent(
        f"""
        from doi_torchrl.collect import CollectPreset, collect_datasets
        collect_datasets({os.fspath(target)!r}, {SMALL_ARGS.replace("2_000", "40_000")},
                         seed=0, progress=False, verbose=False, plots=False)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], env=_env())
    pattern = f".data.tmp-{child.pid}-*"
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(pattern)) and time.monotonic() < deadline:
        assert child.poll() is None, "the collection ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    staged = list(tmp_path.glob(pattern))
    assert staged, "a killed collection leaves its staging folder"
    collect_datasets(target, SMALL, seed=0, progress=False, verbose=False, plots=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
