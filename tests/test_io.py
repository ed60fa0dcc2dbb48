"""doi_torchrl.io: atomic writes, staging clean-up, read-back errors and the run-folder lock,
exercised with real files and real processes."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from doi_torchrl.io import (
    DirLock,
    LockedError,
    ReadBackError,
    atomic_save_torch,
    atomic_write,
    atomic_write_json,
    load_torch,
    read_json,
    remove_stale_staging,
    staging_dir,
)


def test_atomic_write_keeps_previous_content_when_the_writer_fails(tmp_path):
    target = atomic_write_json({"a": 1}, tmp_path / "m.json")

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temporary left


def test_atomic_write_temporary_keeps_the_suffix(tmp_path):
    seen = []
    atomic_write(tmp_path / "clip.mp4", lambda tmp: (seen.append(tmp), tmp.write_bytes(b"x")))
    assert seen[0].suffix == ".mp4" and seen[0].name.startswith(".clip.mp4.tmp-")


def test_read_back_errors_name_the_file(tmp_path):
    bad = tmp_path / "config.json"
    bad.write_bytes(os.urandom(64) + b"\xff\xfe")
    with pytest.raises(ReadBackError, match="config.json"):
        read_json(bad, "run config")
    ckpt = tmp_path / "policy.pt"
    atomic_save_torch({"w": torch.ones(3)}, ckpt)
    assert torch.equal(load_torch(ckpt)["w"], torch.ones(3))
    ckpt.write_bytes(ckpt.read_bytes()[:20])
    with pytest.raises(ReadBackError, match=r"policy\.pt.*delete it to recompute"):
        load_torch(ckpt, what="policy")


def test_stale_staging_of_a_dead_process_is_removed_live_one_kept(tmp_path):
    target = tmp_path / "dataset"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".dataset.tmp-{dead.pid}-abcd1234"
    (stale / "sub").mkdir(parents=True)
    old = tmp_path / ".dataset.old-deadbeef"
    old.mkdir()
    live = staging_dir(target)  # this process: alive
    live.mkdir()
    user = tmp_path / ".dataset-notes"  # not a name the project makes
    user.write_text("mine")
    removed = remove_stale_staging(target)
    assert sorted(removed) == sorted([stale, old])
    assert live.exists() and user.read_text() == "mine"


def _holder_script(folder, ready):
    return textwrap.dedent(
        f"""
        import pathlib, time
        from doi_torchrl.io import DirLock
        lock = DirLock({str(folder)!r}).acquire()
        pathlib.Path({str(ready)!r}).write_text("ok")
        time.sleep(60)
        """
    )


def _start_holder(tmp_path):
    folder, ready = tmp_path / "run", tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", _holder_script(folder, ready)])
    for _ in range(300):
        if ready.exists():
            return proc, folder
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("lock holder did not start")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_lock_refuses_a_second_process_and_is_free_after_any_exit(tmp_path, sig):
    proc, folder = _start_holder(tmp_path)
    try:
        with pytest.raises(
            LockedError, match=rf"in use by another running process \(pid {proc.pid}\)"
        ):
            DirLock(folder, what="run folder").acquire()
    finally:
        proc.send_signal(sig)
        proc.wait()
    assert (folder / DirLock.FILE).exists()  # the stale file stays, but does not block
    with DirLock(folder) as lock:
        assert lock.held
    assert not lock.held
