"""Staging files of killed writers are removed in every subfolder of a run, and only those: a
real process killed (SIGKILL, SIGTERM) in the middle of an atomic write of a policy program,
then :func:`doi_torchrl.io.remove_stale_staging_tree` and the next :func:`open_run_dir`."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from doi_torchrl.io import remove_stale_staging_tree, staging_dir

# writes the head of the file into the staging name, then blocks until it is killed
WRITER = textwrap.dedent(
    """
    import sys, time
    from doi_torchrl.io import atomic_write

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(b"PK\\x03\\x04" + bytes(4096))
            f.flush()
            print(tmp, flush=True)
            time.sleep(60)

    atomic_write(sys.argv[1], write)
    """
)


def _killed_while_writing(target, sig):
    """Start an atomic write of ``target`` in a child, kill it with ``sig`` mid-write; return
    the staging file it left."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(target)], stdout=subprocess.PIPE, text=True
    )
    try:
        tmp = proc.stdout.readline().strip()
    finally:
        proc.send_signal(sig)
        proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -sig
    return target.parent / os.path.basename(tmp)


def _dead_pid():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_staging_of_a_killed_policy_write_is_removed_from_every_subfolder(tmp_path, sig):
    run = tmp_path / "run"
    target = run / "policies" / "skill_0.pt2"
    left = _killed_while_writing(target, sig)
    assert left.is_file() and left.name.startswith(".skill_0.pt2.tmp-") and left.suffix == ".pt2"
    assert list(target.parent.glob("*.pt2")) == [left]  # what a reader globbing would get
    dead = _dead_pid()
    deep = run / "logs" / "csv"
    deep.mkdir(parents=True)
    stale_dir = deep / f".dataset.tmp-{dead}-0badcafe"  # a staged folder of a dead process
    (stale_dir / "sub").mkdir(parents=True)
    (stale_dir / "sub" / f".x.tmp-{dead}-abcdef.pt").write_bytes(b"x")
    old = run / "checkpoints" / ".doi.old-deadbeef"  # a replaced folder a crash left
    old.mkdir(parents=True)
    live = target.with_name(f".skill_1.pt2.tmp-{os.getpid()}-abcdef.pt2")  # this process's
    live.write_bytes(b"being written")
    live_dir = staging_dir(run / "plots" / "trajectories")  # this process's staged folder
    live_dir.mkdir(parents=True)
    (live_dir / f".y.tmp-{dead}-abcdef.png").write_bytes(b"not entered")
    mine = [run / ".notes", target.parent / ".notes", deep / f".notes.tmp-{dead}-backup"]
    mine += [deep / f".a.pt.tmp-{dead}-abcdef.txt"]  # not a suffix atomic_write gives a.pt
    for f in mine:
        f.write_text("the user's")
    outside = tmp_path / "elsewhere"  # reached through a symbolic link: not followed
    outside.mkdir()
    foreign = outside / f".z.tmp-{dead}-abcdef.pt"
    foreign.write_bytes(b"x")
    (run / "linked").symlink_to(outside, target_is_directory=True)

    removed = remove_stale_staging_tree(run)

    assert sorted(removed) == sorted([left, stale_dir, old])
    assert not left.exists() and not stale_dir.exists() and not old.exists()
    assert (
        live.read_bytes() == b"being written" and (live_dir / f".y.tmp-{dead}-abcdef.png").exists()
    )
    assert all(f.read_text() == "the user's" for f in mine)
    assert foreign.exists()
    assert list(target.parent.glob("*.pt2")) == [live]
    assert remove_stale_staging_tree(run) == []


def test_the_next_run_in_the_folder_removes_the_killed_runs_staging(tmp_path):
    from doi_torchrl.pipeline.runs import open_run_dir

    run = tmp_path / "run"
    signature = {"seed": 0, "epsilon": 1.0}
    lock, resumed = open_run_dir(run, signature, overwrite=False)
    lock.release()
    left = _killed_while_writing(run / "policies" / "skill_0.pt2", signal.SIGKILL)
    ckpt = _killed_while_writing(run / "checkpoints" / "doi.pt", signal.SIGTERM)
    live = run / "policies" / f".skill_1.pt2.tmp-{os.getpid()}-abcdef.pt2"
    live.write_bytes(b"being written")
    (run / ".notes").write_text("mine")
    assert left.exists() and ckpt.exists()

    lock, resumed = open_run_dir(run, signature, overwrite=False)
    lock.release()

    assert resumed
    assert not left.exists() and not ckpt.exists()
    assert live.exists() and (run / ".notes").read_text() == "mine"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == []


def test_readers_of_datasets_and_runs_skip_hidden_names(tmp_path, monkeypatch):
    """A staging file or a set-aside copy (hidden names) changes no cache key and is no run."""
    from doi_torchrl.analysis.runs import discover_runs
    from doi_torchrl.tasks.minari import minari_cache_dir
    from doi_torchrl.tasks.solo12 import expert_cache_dir
    from support.runs import write_run

    data_dir = tmp_path / "my-data"  # a user's data folder: its cards name the cache
    for name in ("expert", "offline"):
        (data_dir / name).mkdir(parents=True)
        (data_dir / name / "metadata.json").write_text("{}")
    store = tmp_path / "store"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
    (store / "ns" / "d-v0" / "data").mkdir(parents=True)
    (store / "ns" / "d-v0" / "data" / "metadata.json").write_text("{}")
    runs = tmp_path / "outputs"
    write_run(runs / "eps1.0-s0", 1.0, 0)
    keys = expert_cache_dir(data_dir), minari_cache_dir("ns/d-v0")

    (data_dir / ".expert.old-deadbeef").mkdir()
    (data_dir / ".expert.old-deadbeef" / "metadata.json").write_text("{}")
    tmp = f".main_data.hdf5.tmp-{_dead_pid()}-abcdef.hdf5"
    (store / "ns" / "d-v0" / "data" / tmp).write_bytes(b"half")
    write_run(runs / ".trash" / "eps2.0-s1", 2.0, 1)

    assert (expert_cache_dir(data_dir), minari_cache_dir("ns/d-v0")) == keys
    assert [(r.epsilon, r.seed) for r in discover_runs([runs], verbose=False)] == [(1.0, 0)]


def test_a_collection_removes_what_a_killed_one_left_inside_its_folder(tmp_path):
    from doi_torchrl.collect import CollectPreset, collect_datasets

    out = tmp_path / "data"
    dead = _dead_pid()
    old = out / ".expert.old-deadbeef"  # an old dataset a crash between two renames set aside
    (old / "sub").mkdir(parents=True)
    (out / "analysis").mkdir()
    tmp = out / "analysis" / f".table.csv.tmp-{dead}-abcdef.csv"
    tmp.write_text("half")
    notes = out / ".notes"
    notes.write_text("mine")
    preset = CollectPreset(expert_transitions=250, offline_transitions=2_000, num_envs=8)
    collect_datasets(out, preset, overwrite=True, progress=False, plots=False, verbose=False)
    assert not old.exists() and not tmp.exists() and notes.read_text() == "mine"
    assert (out / "expert" / "metadata.json").is_file()
