"""A SOLO12 data folder that already holds its datasets is read without a lock or a write, so a
read-only one works: the project's cache folder (marker and lock file in it) and a user's folder,
made read-only by permission bits and, where root can, by a read-only bind mount.
(PointMaze's Minari store: ``tests/integration/test_pointmaze.py``.)"""

from __future__ import annotations

import os

import pytest

from doi_torchrl.collect import CACHE_MARKER, CollectPreset, ensure_datasets
from doi_torchrl.data.task_data import build_task_data
from doi_torchrl.tasks.solo12 import expert_cache_dir, load_solo12_datasets
from support.read_only import MODES, read_only, tree_state

#: projections of the SOLO12 keys (c(s)'s default and part of q(z|s)'s) for the working copy
EXPERT_FEATURES = [("base_linvel", [0, 1]), ("base_angvel", [2])]
SKILL_FEATURES = [("base_height", None), ("base_linvel", [2]), ("gravity", None)]
SMALL = CollectPreset(expert_transitions=250, offline_transitions=2_000, num_envs=8)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A data cache folder as a first run leaves it: datasets, marker and lock file."""
    folder = tmp_path_factory.mktemp("solo12") / "solo12-small-s0"
    ensure_datasets(folder, SMALL, 0, progress=False, verbose=False, cache=True)
    assert (folder / CACHE_MARKER).is_file() and (folder / ".lock").is_file()
    return folder


@pytest.mark.parametrize("mode", MODES)
def test_a_read_only_data_folder_with_its_datasets_is_read_without_a_lock(cache, mode, capsys):
    before = tree_state(cache)
    with read_only(cache, mode) as view:
        for as_cache in (True, False):  # the project's cache folder, or named as a user's
            expert, offline, *_ = load_solo12_datasets(
                view, preset=SMALL, seed=0, progress=False, cache=as_cache
            )
            assert len(offline) == 2_000 and offline.path == view / "offline"
            data = build_task_data(expert, offline, EXPERT_FEATURES, SKILL_FEATURES)
            assert data.offline_td.shape[0] == 2_000
            del expert, offline, data  # its memory maps of the folder are closed before the unmount
        # the expert ratios of a folder that cannot be written are cached outside it
        writable = os.access(view, os.W_OK)  # root writes through permission bits
        assert (expert_cache_dir(view) == view / "cache") == writable
    assert tree_state(cache) == before
    out = capsys.readouterr().out
    assert f"using cached datasets in {view}" in out and f"using the datasets in {view}" in out
