"""Tests of doi_torchrl.data: building, saving/loading, validation, sampling, normalisation."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from doi_torchrl.data import DatasetCard, DatasetError, OfflineDataset, validate_pair
from doi_torchrl.data.chunking import chunks
from doi_torchrl.data.normalization import compute_normalization
from doi_torchrl.data.sampling import TransitionSampler
from support.data import FEATURES, make_dataset, make_transitions

EXPERT_LOG_WEIGHT = "expert_log_weight"

# ---------------------------------------------------------------------------- helpers


def _save_raw(td: TensorDict, card: DatasetCard, path: Path) -> Path:
    """Write data and card without any validation (to test the loader's refusals)."""
    td.memmap(prefix=path)
    card.save(path)
    return path


def _good(tmp_path: Path, expert: bool = False) -> tuple[TensorDict, DatasetCard]:
    ds = make_dataset(expert=expert)
    return ds.td.clone(), ds.card


def _expect_load_error(path: Path, *fragments: str) -> DatasetError:
    with pytest.raises(DatasetError) as info:
        OfflineDataset.load(path)
    message = str(info.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return info.value


def _starts(ds: OfflineDataset) -> torch.Tensor:
    return ds.td["is_init"].reshape(-1).nonzero().reshape(-1)


def _sampler(ds: OfflineDataset, batch_size: int, **kwargs) -> TransitionSampler:
    """A sampler over ``ds`` with an ``"initial"`` sub-batch of its episode starts."""
    return TransitionSampler(
        ds.td, batch_size, initial_indices=_starts(ds), initial_keys=ds.observation_keys, **kwargs
    )


def _is_memmap(ds: OfflineDataset) -> bool:
    return all(isinstance(v, MemoryMappedTensor) for v in ds.td.values(True, True))


# ---------------------------------------------------------------------------- building


def test_from_tensordict_card_and_layout():
    ds = make_dataset(num_episodes=6, episode_length=10)
    assert len(ds) == 3 * 10 + 3 * 7  # 3 full episodes of 10 steps, 3 terminated after 7
    assert ds.card.num_episodes == 6
    assert ds.observation_keys == ["observation", "pos", "vel"]
    assert ds.td["is_init"].shape == (51, 1) and ds.td["is_init"].dtype == torch.bool
    assert ds.card.sources[0].transitions + ds.card.sources[1].transitions == 51
    assert ds.card.sources[0].fraction == pytest.approx(30 / 51)
    assert _starts(ds).tolist() == [0, 10, 17, 27, 34, 44]


def test_from_tensordict_builds_observation_and_does_not_mutate_input():
    td = make_transitions().exclude("observation", ("next", "observation"), ("next", "done"))
    td["next", "terminated"] = td["next", "terminated"].float().squeeze(-1)  # loose shape
    before = td["next", "terminated"].clone()
    ds = OfflineDataset.from_tensordict(
        td,
        observation_keys=list(FEATURES),
        episode_length=10,
        sources=[{"name": "a"}, {"name": "b"}],
    )
    torch.testing.assert_close(ds.td["observation"], torch.cat([td["pos"], td["vel"]], -1))
    assert ds.td["next", "terminated"].dtype == torch.bool
    assert ds.td["next", "terminated"].shape == (51, 1)
    torch.testing.assert_close(
        ds.td["next", "done"], ds.td["next", "terminated"] | ds.td["next", "truncated"]
    )
    assert "done" not in td["next"].keys()
    torch.testing.assert_close(td["next", "terminated"], before)


def test_from_replay_buffer_sorts_interleaved_episodes():
    td = make_transitions(num_episodes=2, episode_length=6)  # episodes of 6 and 3 steps
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    # Interleave the two episodes as a 2-env collector would, ids in ("collector","traj_ids").
    ep0, ep1 = td[td["episode"] == 0], td[td["episode"] == 1]
    order = [ep0[:3], ep1[:2], ep0[3:], ep1[2:]]
    data = torch.cat(order, 0).exclude("episode", "is_init")
    data["collector", "traj_ids"] = torch.cat([x["episode"] for x in order]) + 5
    rb.extend(data)
    ds = OfflineDataset.from_replay_buffer(
        rb, episode_length=6, sources=[{"name": "a"}, {"name": "b"}]
    )
    assert ds.td["episode"].tolist() == [5] * 6 + [6] * 3
    assert _starts(ds).tolist() == [0, 6]
    torch.testing.assert_close(ds.td["observation"], td["observation"])
    assert "collector" not in ds.td.keys() and "index" not in ds.td.keys()


def test_from_replay_buffer_empty_refused():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(DatasetError, match="empty"):
        OfflineDataset.from_replay_buffer(rb)


# ---------------------------------------------------------------------------- save / load


def test_save_load_round_trip(tmp_path):
    ds = make_dataset()
    loaded = ds.save(tmp_path / "ds")
    assert _is_memmap(loaded) and not _is_memmap(ds)
    assert set(loaded.td.keys(True, True)) == set(ds.td.keys(True, True))
    for key in ds.td.keys(True, True):
        torch.testing.assert_close(loaded.td[key], ds.td[key])
    assert loaded.card == ds.card
    again = OfflineDataset.load(tmp_path / "ds")
    assert again.card.to_dict() == ds.card.to_dict()
    card = json.loads((tmp_path / "ds" / "metadata.json").read_text())
    for field in (
        "format_version",
        "num_transitions",
        "num_episodes",
        "episode_length",
        "observation_keys",
        "sources",
        "seed",
        "versions",
        "normalization",
        "kind",
    ):
        assert field in card, field
    assert card["observation_keys"] == ["pos", "vel"]
    assert set(card["sources"][0]) == {"name", "params", "fraction", "transitions"}
    assert card["versions"]["torch"] == torch.__version__
    assert card["kind"] == "offline" and card["num_transitions"] == 51
    std = card["normalization"]["pos"]["std"]
    torch.testing.assert_close(torch.tensor(std), ds.td["pos"].std(0, unbiased=False))


def test_overwrite_refused_and_allowed(tmp_path):
    target = tmp_path / "ds"
    make_dataset(seed=0).save(target)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        make_dataset(seed=1).save(target)
    new = make_dataset(seed=1).save(target, overwrite=True)
    assert new.card.seed == 1
    other = tmp_path / "not_a_dataset"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a dataset"):
        make_dataset().save(other, overwrite=True)
    assert (other / "precious.txt").read_text() == "keep me"


@pytest.mark.parametrize("fail_in", [(TensorDict, "memmap"), (DatasetCard, "save")])
def test_interrupted_save_leaves_old_dataset_intact(tmp_path, monkeypatch, fail_in):
    target = tmp_path / "ds"
    old = make_dataset(seed=0).save(target)
    old_obs = old.td["observation"].clone()
    real = getattr(*fail_in)

    def write_then_fail(*args, **kwargs):
        real(*args, **kwargs)  # part of the new dataset is on disk in the temp dir ...
        raise OSError("disk full")  # ... then the write dies

    monkeypatch.setattr(*fail_in, write_then_fail)
    with pytest.raises(OSError, match="disk full"):
        make_dataset(seed=1).save(target, overwrite=True)
    monkeypatch.undo()
    reloaded = OfflineDataset.load(target)
    assert reloaded.card.seed == 0
    torch.testing.assert_close(reloaded.td["observation"], old_obs)
    assert sorted(os.listdir(tmp_path)) == ["ds"]  # the temp directory was removed


def test_expert_dataset_has_no_action(tmp_path):
    ex = make_dataset(expert=True).save(tmp_path / "expert")
    assert ex.expert and "action" not in ex.td.keys()
    assert OfflineDataset.load(tmp_path / "expert", expert=True).expert
    with pytest.raises(DatasetError, match="kind"):
        OfflineDataset.load(tmp_path / "expert", expert=False)


def test_loaded_dataset_is_read_only(tmp_path):
    """A user's dataset is never written by loading it: in-place changes stay in memory."""
    make_dataset().save(tmp_path / "ds")
    before = {p: p.read_bytes() for p in sorted((tmp_path / "ds").rglob("*")) if p.is_file()}
    ds = OfflineDataset.load(tmp_path / "ds")
    ds.td["observation"].zero_()  # copy-on-write: this process only
    assert float(ds.td["observation"].abs().sum()) == 0.0
    del ds
    after = {p: p.read_bytes() for p in sorted((tmp_path / "ds").rglob("*")) if p.is_file()}
    assert after == before


# ---------------------------------------------------------------------------- refusals


def _broken(tmp_path, mutate, *, expert: bool = False, name: str = "bad") -> Path:
    td, card = _good(tmp_path, expert=expert)
    td, card = mutate(td, card)
    return _save_raw(td, card, tmp_path / name)


def test_refuses_missing_key(tmp_path):
    path = _broken(tmp_path, lambda td, c: (td.exclude(("next", "terminated")), c))
    _expect_load_error(path, "missing key", "('next', 'terminated')", "bool [51, 1]")
    path = _broken(tmp_path, lambda td, c: (td.exclude("action"), c), name="noaction")
    _expect_load_error(path, "missing key", "'action'")
    path = _broken(tmp_path, lambda td, c: (td.exclude(("next", "vel")), c), name="nonext")
    _expect_load_error(path, "missing key", "('next', 'vel')", "shape [51, 3]")


def test_refuses_next_shape_mismatch(tmp_path):
    def mutate(td, c):
        td["next"] = td["next"].exclude("observation").set("observation", torch.zeros(51, 4))
        return td, c

    _expect_load_error(
        _broken(tmp_path, mutate),
        "('next', 'observation')",
        "shape [51, 5]",
        "shape [51, 4]",
    )


@pytest.mark.parametrize(
    ("key", "value", "found"),
    [
        (("next", "reward"), torch.zeros(51), "shape [51]"),
        (("next", "terminated"), torch.zeros(51, dtype=torch.bool), "shape [51] dtype torch.bool"),
        (("next", "truncated"), torch.zeros(51, 1), "dtype torch.float32"),
        (("next", "done"), torch.zeros(51, 2, dtype=torch.bool), "shape [51, 2]"),
        ("episode", torch.zeros(51, dtype=torch.int32), "dtype torch.int32"),
        ("is_init", torch.zeros(51, dtype=torch.bool), "shape [51] dtype torch.bool"),
        ("source", torch.zeros(51), "dtype torch.float32"),
        (EXPERT_LOG_WEIGHT, torch.zeros(51), "shape [51]"),
        ("observation", torch.zeros(51, 5, dtype=torch.int64), "dtype torch.int64"),
    ],
)
def test_refuses_wrong_shape_or_dtype(tmp_path, key, value, found):
    def mutate(td, c):
        td = td.exclude(key)
        td.set(key, value)
        return td, c

    err = _expect_load_error(_broken(tmp_path, mutate), repr(key), found)
    assert err.key == key


def test_refuses_source_out_of_range(tmp_path):
    def mutate(td, c):
        td["source"][0] = 2
        return td, c

    _expect_load_error(_broken(tmp_path, mutate), "'source'", "[0, 2)", "[0, 2]")


def test_refuses_non_finite(tmp_path):
    def mutate(td, c):
        td["next", "vel"][7, 1] = float("inf")
        return td, c

    _expect_load_error(_broken(tmp_path, mutate), "non-finite", "row 7", "('next', 'vel')")


def test_refuses_empty(tmp_path):
    def mutate(td, c):
        c.num_transitions = 0
        return td[:0], c

    _expect_load_error(_broken(tmp_path, mutate), "empty")


def test_refuses_terminated_and_truncated(tmp_path):
    def mutate(td, c):
        td["next", "terminated"][9] = True  # row 9 is the time-limit end of episode 0
        td["next", "done"][9] = True
        return td, c

    _expect_load_error(_broken(tmp_path, mutate), "time-limit", "('next', 'terminated')")


def test_refuses_terminated_at_episode_length(tmp_path):
    def mutate(td, c):
        td["next", "truncated"][9] = False
        td["next", "terminated"][9] = True
        return td, c

    _expect_load_error(_broken(tmp_path, mutate), "time-limit", "step 10", "truncated")


def test_refuses_done_inconsistent_and_is_init_wrong(tmp_path):
    def no_done(td, c):
        td["next", "done"][9] = False
        return td, c

    _expect_load_error(_broken(tmp_path, no_done), "('next', 'done')", "terminated | truncated")

    def bad_init(td, c):
        td["is_init"][3] = True
        return td, c

    _expect_load_error(_broken(tmp_path, bad_init, name="init"), "'is_init'", "is_init[3]")


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("num_transitions", 50, "expected 51, found 50"),
        ("num_episodes", 7, "expected 6, found 7"),
        ("format_version", 99, "expected 1, found 99"),
    ],
)
def test_refuses_metadata_inconsistent(tmp_path, field, value, fragment):
    def mutate(td, c):
        setattr(c, field, value)
        return td, c

    _expect_load_error(_broken(tmp_path, mutate), repr(field), fragment)


def test_refuses_source_counts_and_normalization_shapes(tmp_path):
    def counts(td, c):
        c.sources[0].transitions = 1
        return td, c

    _expect_load_error(_broken(tmp_path, counts), "sources", "expected 30, found 1")

    def stats(td, c):
        c.normalization["pos"]["mean"] = [0.0]
        return td, c

    _expect_load_error(_broken(tmp_path, stats, name="stats"), "normalization.pos.mean", "[2]")


def test_refuses_missing_card_and_garbage(tmp_path):
    td, _ = _good(tmp_path)
    td.memmap(prefix=tmp_path / "nocard")
    _expect_load_error(tmp_path / "nocard", "metadata.json")
    with pytest.raises(DatasetError, match="no dataset directory"):
        OfflineDataset.load(tmp_path / "nowhere")


def test_construction_validates_too():
    td = make_transitions()
    td["next", "terminated"][9] = True  # with truncated also true at the time limit
    with pytest.raises(DatasetError, match="time-limit"):
        OfflineDataset.from_tensordict(td, observation_keys=list(FEATURES), episode_length=10)
    td = make_transitions().exclude("source")
    td["observation"][0, 0] = float("nan")
    with pytest.raises(DatasetError, match="non-finite"):
        OfflineDataset.from_tensordict(td, observation_keys=list(FEATURES))


def test_validate_pair(tmp_path):
    expert = make_dataset(expert=True).save(tmp_path / "e")
    offline = make_dataset(seed=3).save(tmp_path / "o")
    validate_pair(expert, offline, ["observation", "vel"])
    with pytest.raises(DatasetError) as info:
        validate_pair(expert, offline, ["action"])
    assert "'action'" in str(info.value) and "expert" in str(info.value)
    assert str(tmp_path / "e") in str(info.value)
    other = make_transitions(seed=4)
    other["vel"] = torch.zeros(len(other), 4)
    with pytest.raises(DatasetError) as info:
        validate_pair(expert, other, ["pos", "vel"])
    message = str(info.value)
    assert "'vel'" in message and "[3]" in message and "[4]" in message
    assert str(tmp_path / "e") in message


# ---------------------------------------------------------------------------- sampling


def test_sampler_shapes_and_initial_rows(tmp_path):
    ds = make_dataset().save(tmp_path / "ds")
    batch = _sampler(ds, 32, seed=0, device="cpu").sample()
    assert batch.batch_size == (32,)
    assert batch["initial"].batch_size == (32,)
    assert set(batch["initial"].keys()) == {"observation", "pos", "vel"}
    assert batch["next", "reward"].shape == (32, 1)
    torch.testing.assert_close(batch["observation"], ds.td["observation"][batch["index"]])
    starts = ds.td["observation"][_starts(ds)]
    match = (batch["initial", "observation"][:, None] == starts[None]).all(-1)
    assert match.any(-1).all()  # every initial state is an episode start
    assert batch.device == torch.device("cpu")


def test_sampler_determinism(tmp_path):
    ds = make_dataset().save(tmp_path / "ds")

    def indices(seed):
        sampler = _sampler(ds, 16, seed=seed)
        return [sampler.sample()["index"] for _ in range(3)]

    a, b, c = indices(1), indices(1), indices(2)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))
    i1 = _sampler(ds, 16, seed=1).sample()["initial", "observation"]
    i2 = _sampler(ds, 16, seed=1).sample()["initial", "observation"]
    torch.testing.assert_close(i1, i2)


def test_sampler_reads_the_memmap_without_copy(tmp_path):
    ds = make_dataset().save(tmp_path / "ds")
    assert _is_memmap(ds)
    sampler = _sampler(ds, 8, seed=0, keys=["observation", ("next", "observation")])
    stored = sampler.storage_td["observation"]
    assert isinstance(stored, MemoryMappedTensor)
    assert stored.data_ptr() == ds.td["observation"].data_ptr()
    ds.td["observation"].fill_(7.0)  # copy-on-write pages of this process; the sampler sees them
    batch = sampler.sample()
    assert (batch["observation"] == 7.0).all()
    assert set(batch.keys()) == {"observation", "next", "index", "initial"}
    assert OfflineDataset.load(tmp_path / "ds").td["observation"][0, 0] != 7.0  # file unchanged


# ---------------------------------------------------------------------------- normalisation


def test_normalization_stats_and_floor():
    td = make_transitions()
    td = td.exclude("source")
    td["pos"][:, 1] = 3.0  # a constant feature
    ds = OfflineDataset.from_tensordict(td, episode_length=10)  # "observation" only
    stats = compute_normalization(ds.td, ["observation", "pos"], chunk_size=7)
    torch.testing.assert_close(stats["observation"][0], td["observation"].mean(0))
    torch.testing.assert_close(stats["observation"][1], td["observation"].std(0, unbiased=False))
    assert stats["pos"][1][1] == pytest.approx(1e-6)
    card_mean = torch.tensor(ds.card.normalization["observation"]["mean"])
    torch.testing.assert_close(card_mean, stats["observation"][0])


def test_chunks_cover_dataset():
    ds = make_dataset()
    parts = list(chunks(ds.td, 20))
    assert [p.shape[0] for p in parts] == [20, 20, 11]
    torch.testing.assert_close(torch.cat([p["observation"] for p in parts]), ds.td["observation"])
    with pytest.raises(ValueError, match="positive"):
        list(chunks(ds.td, 0))


def test_error_is_value_error_with_attributes():
    err = DatasetError("wrong shape", key="x", expected=[1], found=[2], path="/p")
    assert isinstance(err, ValueError)
    assert re.search(r"key 'x'.*expected \[1\], found \[2\].*/p", str(err))


# ------------------------------------------------------- damaged files, as a user meets them


def _tree_bytes(path: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("missing", [3, 4 * 5 * 20])
def test_truncated_memmap_is_refused_and_left_unchanged(tmp_path, missing):
    """A copy a few bytes short (or many rows short) names the file and both sizes."""
    make_dataset().save(tmp_path / "ds")
    file = tmp_path / "ds" / "observation.memmap"
    full = file.stat().st_size
    file.write_bytes(file.read_bytes()[:-missing])
    before = _tree_bytes(tmp_path / "ds")
    err = _expect_load_error(
        tmp_path / "ds", str(file), f"expected {full} bytes", f"found {full - missing} bytes"
    )
    assert err.key == "observation"
    assert _tree_bytes(tmp_path / "ds") == before  # not grown back with zeros
    assert file.stat().st_size == full - missing


def test_garbage_metadata_names_the_file(tmp_path):
    make_dataset().save(tmp_path / "ds")
    card = tmp_path / "ds" / "metadata.json"
    card.write_bytes(bytes(range(128, 256)) * 4)
    _expect_load_error(tmp_path / "ds", str(card), "not UTF-8")
    card.write_text("{not json")
    _expect_load_error(tmp_path / "ds", str(card), "not valid JSON")


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("num_transitions", "51", "expected int, found str '51'"),
        ("num_episodes", True, "expected int, found bool True"),
        ("sources", {"name": "x"}, "expected list of objects, found dict"),
        ("observation_keys", "pos", "expected list of str, found str 'pos'"),
        ("episode_length", 10.5, "expected int or null, found float 10.5"),
        ("extra", [], "expected object, found list []"),
    ],
)
def test_wrong_field_types_name_field_and_file(tmp_path, field, value, expected):
    make_dataset().save(tmp_path / "ds")
    card = tmp_path / "ds" / "metadata.json"
    data = json.loads(card.read_text())
    data[field] = value
    card.write_text(json.dumps(data))
    err = _expect_load_error(tmp_path / "ds", str(card), repr(field), expected)
    assert err.key == field


def test_wrong_source_entry_type_is_named(tmp_path):
    make_dataset().save(tmp_path / "ds")
    card = tmp_path / "ds" / "metadata.json"
    data = json.loads(card.read_text())
    data["sources"][1]["transitions"] = "21"
    card.write_text(json.dumps(data))
    _expect_load_error(tmp_path / "ds", str(card), "'sources[1].transitions'", "str '21'")


def _rewrite_entry(path: Path, key: str, value: torch.Tensor) -> None:
    """Replace one memmap file and its meta.json entry (what a hand-edited copy looks like)."""
    meta_file = path / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta[key]["dtype"] = str(value.dtype)
    meta[key]["shape"] = list(value.shape)
    meta_file.write_text(json.dumps(meta))
    (path / f"{key}.memmap").write_bytes(value.numpy().tobytes())


def test_dtype_and_action_width_checked_against_the_card(tmp_path):
    ds = make_dataset().save(tmp_path / "ds")
    assert ds.card.action_dim == 2
    assert ds.card.entries["observation"] == {"dtype": "float32", "shape": [5]}
    assert ds.card.entries["next/terminated"] == {"dtype": "bool", "shape": [1]}
    obs64 = ds.td["observation"].to(torch.float64)
    action_short = ds.td["action"][:, :1].clone()
    del ds
    _rewrite_entry(tmp_path / "ds", "observation", obs64)
    err = _expect_load_error(
        tmp_path / "ds", "'observation'", "float32 shape [51, 5]", "dtype torch.float64"
    )
    assert err.key == "observation"
    make_dataset().save(tmp_path / "ds2")
    _rewrite_entry(tmp_path / "ds2", "action", action_short)
    err = _expect_load_error(tmp_path / "ds2", "'action'", "float32 shape [51, 2]", "[51, 1]")
    assert err.key == "action"


def test_save_overwrite_keeps_a_users_files(tmp_path):
    make_dataset().save(tmp_path / "ds")
    (tmp_path / "ds" / "NOTES.txt").write_text("my notes")
    before = _tree_bytes(tmp_path / "ds")
    with pytest.raises(FileExistsError, match="NOTES.txt"):
        make_dataset(seed=1).save(tmp_path / "ds", overwrite=True)
    assert _tree_bytes(tmp_path / "ds") == before


def test_save_removes_staging_of_a_killed_save(tmp_path):
    import subprocess
    import sys

    stale = tmp_path / ".ds.tmp-999999-deadbeef"  # a pid that is not running
    stale.mkdir()
    (stale / "observation.memmap").write_bytes(b"\0" * 64)
    live = tmp_path / f".ds.tmp-{os.getpid()}-cafe0000"  # this process: may be writing it, kept
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        running = tmp_path / f".ds.tmp-{child.pid}-0badcafe"  # another live process: kept
        running.mkdir()
        live.mkdir()
        make_dataset().save(tmp_path / "ds")
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ds", live.name, running.name])
    finally:
        child.kill()
        child.wait()


def test_terminations_on_the_last_step_load_when_the_card_says_they_are_real(tmp_path):
    from doi_torchrl.data.layout import TERMINAL_AT_LIMIT

    td = make_transitions().exclude("source")
    td["next", "terminated"][9] = True  # a goal reached exactly on the time limit's last step
    td["next", "truncated"][9] = False
    with pytest.raises(DatasetError, match="time-limit"):
        OfflineDataset.from_tensordict(td, observation_keys=list(FEATURES), episode_length=10)
    ds = OfflineDataset.from_tensordict(
        td, observation_keys=list(FEATURES), episode_length=10, extra={TERMINAL_AT_LIMIT: True}
    )
    ds.save(tmp_path / "ds")
    loaded = OfflineDataset.load(tmp_path / "ds")
    assert bool(loaded.td["next", "terminated"][9])
    with pytest.raises(DatasetError, match="terminal_at_limit"):
        OfflineDataset.from_tensordict(
            td, observation_keys=list(FEATURES), episode_length=10, extra={TERMINAL_AT_LIMIT: 1}
        )
