"""SOLO12 dataset collection (doi_torchrl.collect): composition, layout, reliability, refusals.

One session-scoped ``tiny`` collection (~20k offline + 2.5k expert transitions, a few seconds)
serves most tests; determinism, interruption and caching use smaller custom sizes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from doi_torchrl.collect import (
    PRESETS,
    CollectPreset,
    collect_datasets,
    ensure_datasets,
    offline_sources,
)
from doi_torchrl.collect import pipeline as pipeline_mod
from doi_torchrl.collect.pipeline import COLLECTION_FILE, resolve_config
from doi_torchrl.collect.rollout import allocate_budgets, source_grid
from doi_torchrl.data import DatasetError, OfflineDataset
from doi_torchrl.data.layout import BEHAVIORS
from doi_torchrl.io import DirLock

REPO = Path(__file__).resolve().parents[2]
SMALL = CollectPreset(expert_transitions=250, offline_transitions=4_000, num_envs=16)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "tiny"
    expert, offline = collect_datasets(out, "tiny", seed=0, progress=False, verbose=False)
    return out, OfflineDataset.load(expert, expert=True), OfflineDataset.load(offline, expert=False)


def _sources(ds):
    return {s.name: s for s in ds.card.sources}


def test_preset_lookup_and_size_overrides():
    assert resolve_config("tiny")["sizes"] == {
        "expert_transitions": 2_500,
        "offline_transitions": 20_000,
        "num_envs": 80,
    }
    with pytest.raises(ValueError, match=r"unknown preset 'huge'.*paper.*quick.*tiny"):
        resolve_config("huge")
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        CollectPreset(expert_transitions=10, offline_transitions=10, num_envs=0)
    cfg = resolve_config("tiny", 3, {"offline_transitions": 1000, "env_options": {"x": 1}})
    assert cfg["sizes"]["offline_transitions"] == 1000
    assert cfg["sizes"]["expert_transitions"] == PRESETS["tiny"].expert_transitions
    assert cfg["seed"] == 3 and cfg["env_options"] == {"phase_clock": True, "x": 1}
    with pytest.raises(ValueError, match="expert_transitions must be >= 1"):
        resolve_config("tiny", 0, {"expert_transitions": 0})


def test_budgets_and_grid():
    sources = offline_sources()
    budgets = allocate_budgets(sources, 1_000_000, 250)
    by_name = dict(zip([s.name for s in sources], budgets, strict=True))
    assert sum(budgets) == 1_000_000
    assert by_name["random"] == 500_000 and by_name["noisy_strong"] == 250_000
    assert by_name["noisy_mild"] == 125_000 and by_name["expert"] == 6_250  # exactly 1/160
    family = [b for n, b in by_name.items() if n.startswith("gait_")]
    assert len(family) == 5 and sum(family) == 1_000_000 - 881_250
    # Small totals round the expert share to whole episodes (at least one).
    small = dict(
        zip([s.name for s in sources], allocate_budgets(sources, 20_000, 250), strict=True)
    )
    assert small["expert"] == 250
    grid = source_grid([5, 3, 4], num_envs=5)  # 12 cells in a 5 x 3 grid, 3 padding
    assert grid.shape == (5, 3)
    assert grid.reshape(-1).tolist() == [0] * 5 + [1] * 3 + [2] * 4 + [-1] * 3


def test_offline_composition(tiny):
    _, _, off = tiny
    card = off.card
    n = card.num_transitions
    assert n == PRESETS["tiny"].offline_transitions == len(off)
    src = _sources(off)
    assert src["random"].fraction == pytest.approx(0.5, abs=1e-3)
    assert src["noisy_strong"].fraction == pytest.approx(0.25, abs=1e-3)
    assert src["noisy_mild"].fraction == pytest.approx(0.125, abs=1e-3)
    expert = src["expert"]
    assert expert.transitions % 250 == 0 and expert.transitions >= 250
    family = [s for name, s in src.items() if name.startswith("gait_")]
    assert len(family) >= 5
    heights = {s.params["base_height"] for s in family}
    assert min(heights) <= 0.16 + 1e-6 and max(heights) >= 0.30 - 1e-6 and len(heights) >= 5
    assert sum(s.fraction for s in family) == pytest.approx(1 - 0.875 - expert.fraction, abs=2e-3)
    # One frequency across all gaits (the phase clock is meaningful).
    freqs = {s.params["frequency"] for s in card.sources if s.params["kind"] == "gait"}
    assert len(freqs) == 1 and card.extra["gait_frequency_hz"] == pytest.approx(freqs.pop())
    # The per-transition source ids match the card, and each entry has the required fields.
    source = off.td["source"]
    assert source.dtype == torch.int64 and source.shape == (n,)
    counts = torch.bincount(source, minlength=len(card.sources)).tolist()
    assert counts == [s.transitions for s in card.sources]
    assert sum(s.transitions for s in card.sources) == n
    for s in card.sources:
        assert s.name and isinstance(s.params, dict) and s.fraction is not None
    # Random and noisy episodes start with warm-up gait steps, not all from the reset stance.
    for name in ("random", "noisy_strong", "noisy_mild"):
        assert 0 < src[name].params["warmup_transitions"] < src[name].transitions


def test_expert_dataset_states_only(tiny):
    _, exp, off = tiny
    assert exp.card.kind == "expert" and "action" not in exp.td.keys()
    assert [s.name for s in exp.card.sources] == ["expert"]
    assert len(exp) == PRESETS["tiny"].expert_transitions
    assert exp.card.observation_keys == off.card.observation_keys
    # Randomised initial states: the episodes' first states differ.
    first = exp.td["joint_pos"][exp.td["is_init"].squeeze(-1)]
    assert first.shape[0] >= 2 and float(first.std(0).max()) > 1e-3
    # The deterministic reference gait walks near 1 m/s and does not fall.
    assert float(exp.td["base_linvel"][:, 0].mean()) > 0.8
    assert not bool(exp.td["next", "terminated"].any())


def test_actions_and_layout(tiny):
    _, _, off = tiny
    td = off.td
    action = td["action"]
    assert action.shape == (len(off), 12)
    assert float(action.min()) >= -1.0 and float(action.max()) <= 1.0
    # half the data is random: some actions sit at the bounds
    assert float((action.abs() == 1.0).float().mean()) > 0.01
    term, trunc, done = (td["next", k].squeeze(-1) for k in ("terminated", "truncated", "done"))
    assert not bool((term & trunc).any()) and bool(torch.equal(done, term | trunc))
    assert bool(term.any()), "random actions should make the robot fall sometimes"
    # episodes: unique contiguous ids, is_init at their starts, each ends done, <= 250 steps
    episode = td["episode"]
    assert episode.dtype == torch.int64
    starts = td["is_init"].squeeze(-1)
    assert bool(torch.equal(torch.cumsum(starts.long(), 0) - 1, episode))
    assert int(starts.sum()) == off.card.num_episodes == int(done.sum())
    assert bool(done[-1])
    lengths = torch.bincount(episode)
    assert int(lengths.max()) <= 250
    # time-limit ends are truncations, never terminations
    step = td["next", "step_count"].squeeze(-1)
    assert not bool((term & (step >= 250)).any())
    assert bool(trunc[step == 250].all())
    # one source per episode
    src = td["source"]
    first_src = src[starts]
    assert bool(torch.equal(first_src[episode], src))
    # the observation is the concatenation of the card's keys
    obs = torch.cat([td[k] for k in off.card.observation_keys], -1)
    assert torch.equal(obs, td["observation"])


def test_summary_outputs(tiny):
    out, _, _ = tiny
    assert (out / "offline.png").stat().st_size > 1000 and (out / "expert.png").is_file()
    summary = json.loads((out / COLLECTION_FILE).read_text())
    rows = {r["name"]: r for r in summary["offline"]["table"]}
    assert set(rows) >= {"random", "noisy_strong", "noisy_mild", "expert"}
    assert rows["expert"]["mean_vx"] > 0.8 and rows["expert"]["fall_rate"] == 0.0
    assert rows["random"]["fall_rate"] > rows["noisy_mild"]["fall_rate"]
    assert summary["preset"] == "tiny" and summary["seed"] == 0


def test_overwrite_refused(tiny):
    out, _, _ = tiny
    before = (out / "offline" / "metadata.json").read_text()
    with pytest.raises(FileExistsError, match="overwrite"):
        collect_datasets(out, "tiny", seed=0, progress=False, verbose=False)
    assert (out / "offline" / "metadata.json").read_text() == before


def test_deterministic_for_a_seed(tmp_path):
    a = collect_datasets(tmp_path / "a", SMALL, seed=3, progress=False, verbose=False, plots=False)
    b = collect_datasets(tmp_path / "b", SMALL, seed=3, progress=False, verbose=False, plots=False)
    c = collect_datasets(tmp_path / "c", SMALL, seed=4, progress=False, verbose=False, plots=False)
    for pa, pb, pc in zip(a, b, c, strict=True):
        ta, tb, tc = (OfflineDataset.load(p).td for p in (pa, pb, pc))
        assert set(ta.keys(True, True)) == set(tb.keys(True, True))
        for key in ta.keys(True, True):
            assert torch.equal(ta[key], tb[key]), key
        assert not torch.equal(ta["observation"], tc["observation"])
    # overwrite=True replaces an existing collection
    collect_datasets(
        tmp_path / "a", SMALL, seed=4, overwrite=True, progress=False, verbose=False, plots=False
    )
    t_new = OfflineDataset.load(tmp_path / "a" / "offline").td
    assert torch.equal(t_new["observation"], OfflineDataset.load(c[1]).td["observation"])


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = pipeline_mod._save

    def save_then_fail(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the expert dataset is written, the offline one is interrupted
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline_mod, "_save", save_then_fail)
    with pytest.raises(KeyboardInterrupt):
        collect_datasets(tmp_path / "x", SMALL, seed=0, progress=False, verbose=False)
    assert not (tmp_path / "x").exists()
    assert list(tmp_path.iterdir()) == []  # the temporary directory is removed too


def test_ensure_datasets_caches(tmp_path, monkeypatch):
    paths = ensure_datasets(tmp_path / "d", SMALL, seed=0, progress=False, verbose=False)
    assert all(OfflineDataset.load(p) is not None for p in paths)

    def fail(*args, **kwargs):
        raise AssertionError("should have used the cache")

    monkeypatch.setattr(pipeline_mod, "collect_datasets", fail)
    assert ensure_datasets(tmp_path / "d", SMALL, seed=0, verbose=False) == paths
    # a directory that is not a collection is never replaced
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="no dataset directory"):
        ensure_datasets(tmp_path / "other", SMALL, seed=0, verbose=False)
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["notes.txt"]


def test_loader_refuses_corrupted_copies(tiny, tmp_path):
    out, _, _ = tiny
    # NaN injected into a copy's memmap
    nan_copy = tmp_path / "nan"
    shutil.copytree(out / "offline", nan_copy)
    meta = json.loads((nan_copy / "meta.json").read_text())["base_height"]
    arr = np.memmap(
        nan_copy / "base_height.memmap", dtype=np.float32, mode="r+", shape=tuple(meta["shape"])
    )
    arr[123, 0] = np.nan
    arr.flush()
    del arr
    with pytest.raises(DatasetError) as err:
        OfflineDataset.load(nan_copy)
    assert "base_height" in str(err.value) and str(nan_copy) in str(err.value)
    # a key deleted
    cut_copy = tmp_path / "cut"
    shutil.copytree(out / "offline", cut_copy)
    next_meta = json.loads((cut_copy / "next" / "meta.json").read_text())
    del next_meta["terminated"]
    (cut_copy / "next" / "meta.json").write_text(json.dumps(next_meta))
    os.remove(cut_copy / "next" / "terminated.memmap")
    with pytest.raises(DatasetError) as err:
        OfflineDataset.load(cut_copy)
    assert "terminated" in str(err.value) and str(cut_copy) in str(err.value)


def test_recipe_cli(tmp_path):
    out = tmp_path / "cli"
    cmd = [
        sys.executable,
        str(REPO / "recipes" / "collect_solo12.py"),
        "preset=tiny",
        f"out_dir={out}",
        "seed=1",
        "offline_transitions=4000",
        "expert_transitions=250",
        "num_envs=4",
        "progress=false",
        "plots=false",
    ]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    # the folder's data-cache lock, held as a DOI recipe collecting there holds it: the
    # collection waits for it instead of writing beside that recipe
    lock = DirLock(out, what="data cache").acquire()
    try:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env
        )
        printed = [proc.stdout.readline() for _ in range(1)]
        while printed[-1] and "waiting for it" not in printed[-1] and len(printed) < 50:
            printed.append(proc.stdout.readline())  # (lines an import may print first)
        waiting = printed[-1]
        assert f"data cache '{out}' is in use by another running process (pid " in waiting
        assert waiting.rstrip().endswith("waiting for it"), printed
        time.sleep(1.0)
        assert proc.poll() is None and sorted(p.name for p in out.iterdir()) == [".lock"]
    finally:
        lock.release()
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    assert "random" in stdout and "expert" in stdout
    off = OfflineDataset.load(out / "offline")
    assert len(off) == 4000 and off.card.extra["collection"]["seed"] == 1
    assert list(tmp_path.glob("*.log")) == []


def test_behaviour_labels(tiny):
    _, exp, off = tiny
    names = list(BEHAVIORS)
    assert off.card.extra["behaviors"] == names == exp.card.extra["behaviors"]
    assert exp.td["behavior"].tolist() == [names.index("expert")] * len(exp)
    behavior, source = off.td["behavior"], off.td["source"]
    assert behavior.dtype == torch.int64 and behavior.shape == (len(off),)
    src = _sources(off)
    for i, s in enumerate(off.card.sources):
        per = torch.bincount(behavior[source == i], minlength=len(names)).tolist()
        counts = dict(zip(names, per, strict=True))
        own = {"random": "random", "noisy_strong": "noisy", "noisy_mild": "noisy"}.get(
            s.name, "expert" if s.name == "expert" else "gait"
        )
        expected = dict.fromkeys(names, 0)
        expected[own] = s.transitions
        if own in ("random", "noisy"):  # warm-up steps first, counted on the card
            expected["warmup"] = s.params["warmup_transitions"]
            expected[own] -= s.params["warmup_transitions"]
        assert counts == expected, s.name
    # Per episode the warm-up is a prefix of 0..warmup_max clean-gait steps, then the random /
    # noisy actions take over; random actions are clipped N(0, 0.5²), the warm-up's are a gait's.
    episode = off.td["episode"]
    warm_id, rand_id = names.index("warmup"), names.index("random")
    for name in ("random", "noisy_strong", "noisy_mild"):
        rows = source == off.card.sources.index(src[name])
        lengths = []
        for e in episode[rows].unique():
            b = behavior[episode == e]
            w = int((b == warm_id).sum())
            assert bool((b[:w] == warm_id).all()) and not bool((b[w:] == warm_id).any()), e
            if w < len(b):  # episodes cut before their warm-up ended are shorter
                lengths.append(w)
        assert 0 <= min(lengths) and max(lengths) <= src[name].params["warmup_max"]
        assert len(set(lengths)) > 3  # drawn per episode
    action = off.td["action"]
    rand = action[behavior == rand_id]
    assert float(rand.std()) == pytest.approx(0.5, abs=0.06)
    warm = action[behavior == warm_id]
    assert float(warm.abs().max()) <= 1.0 and float(warm.std()) < 0.6 * float(rand.std())
