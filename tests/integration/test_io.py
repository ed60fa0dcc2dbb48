"""doi_torchrl.io: atomic writes, staging clean-up, read-back errors and the run-folder lock,
exercised with real files and real processes."""

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import torch

from doi_torchrl.io import (
    DirLock,
    DiskFullError,
    LockedError,
    ReadBackError,
    atomic_save_program,
    atomic_save_torch,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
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
    with DirLock(folder), pytest.raises(LockedError):
        DirLock(folder).acquire()  # held: even this process's second lock is refused
    DirLock(folder).acquire().release()  # released on leaving the block


# ------------------------------------------------------------------- lack of space, file size
def test_a_write_over_the_file_size_limit_names_the_target_and_the_limit(tmp_path):
    """A process limited to 64 KiB per file (``ulimit -f``, SIGXFSZ ignored: writes fail with
    EFBIG) saves a checkpoint and a text over old versions of both."""
    ckpt, notes, program = tmp_path / "ckpt.pt", tmp_path / "notes.txt", tmp_path / "skill_0.pt2"
    atomic_save_torch({"w": torch.ones(3)}, ckpt)
    notes.write_text("old notes\n")
    program.write_bytes(b"old program")
    script = textwrap.dedent(
        f"""
        import json, pathlib, resource, signal, torch
        from doi_torchrl.io import (
            DiskFullError, atomic_save_program, atomic_save_torch, atomic_write_text
        )

        class Scale(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.w = torch.nn.Parameter(torch.ones(100_000))

            def forward(self, x):
                return x * self.w

        exported = torch.export.export(Scale(), (torch.zeros(100_000),))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))
        folder = pathlib.Path({str(tmp_path)!r})
        writes = {{
            "ckpt.pt": lambda p: atomic_save_torch({{"w": torch.zeros(100_000)}}, p),
            "notes.txt": lambda p: atomic_write_text("x" * 200_000, p),
            "skill_0.pt2": lambda p: atomic_save_program(exported, p),
        }}
        out = {{}}
        for name, write in writes.items():
            try:
                write(folder / name)
            except DiskFullError as err:
                out[name] = [str(err), err.errno, err.filename, type(err.__cause__).__name__]
        print(json.dumps(out))
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert sorted(out) == ["ckpt.pt", "notes.txt", "skill_0.pt2"]
    causes = {"ckpt.pt": "RuntimeError", "notes.txt": "OSError", "skill_0.pt2": "OSError"}
    for name, cause in causes.items():
        message, code, filename, raised_from = out[name]
        target = str(tmp_path / name)
        assert message.startswith(f"cannot write {target!r}: the file exceeds this process's")
        assert "file-size limit (ulimit -f: 64.0 KiB; 64.0 KiB of the file written)" in message
        assert "raise the limit (ulimit -f unlimited) and run the same command again" in message
        assert (code, filename, raised_from) == (errno.EFBIG, target, cause)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(causes)  # no staging file
    assert torch.equal(load_torch(ckpt)["w"], torch.ones(3))
    assert notes.read_text() == "old notes\n" and program.read_bytes() == b"old program"


def _exported(n):
    """A ``torch.export`` program with ``n`` weights: ``x * w``, ``w`` all ones."""

    class Scale(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(n))

        def forward(self, x):
            return x * self.w

    return torch.export.export(Scale(), (torch.zeros(n),))


@pytest.fixture
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs mounted at ``tmp_path / "disk"`` (root only; skipped where mounting fails)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True
    )
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.decode().strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_a_write_onto_a_full_disk_names_the_target_and_the_free_space(tiny_disk):
    ckpt, notes = tiny_disk / "ckpt.pt", tiny_disk / "notes.txt"
    atomic_save_torch({"w": torch.ones(3)}, ckpt)
    atomic_write_text("old notes\n", notes)
    program = tiny_disk / "skill_0.pt2"
    atomic_save_program(_exported(3), program)
    writes = {
        ckpt: lambda: atomic_save_torch({"w": torch.zeros(1_000_000)}, ckpt),  # 4 MB
        notes: lambda: atomic_write_text("x" * 2_000_000, notes),
        program: lambda: atomic_save_program(_exported(1_000_000), program),
    }
    for target, write in writes.items():
        with pytest.raises(DiskFullError) as err:
            write()
        message = str(err.value)
        assert message.startswith(f"cannot write {str(target)!r}: no space left on the device (")
        assert re.search(
            rf"\(\d+ B free on {re.escape(str(tiny_disk))}, [\d.]+ KiB of the", message
        )
        assert message.endswith(
            "free some space and run the same command again: the run resumes from its last "
            "complete file"
        )
        assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
        assert sorted(p.name for p in tiny_disk.iterdir()) == ["ckpt.pt", "notes.txt", program.name]
    assert torch.equal(load_torch(ckpt)["w"], torch.ones(3))
    assert notes.read_text() == "old notes\n"
    assert torch.equal(torch.export.load(program).module()(torch.ones(3)), torch.ones(3))
    assert shutil.disk_usage(tiny_disk).free > 900 * 1024  # the failed files' space is free again


def test_a_writer_that_swallows_a_full_disk_is_refused_too(tiny_disk):
    """A writer that stops at the full disk without raising (as imageio-ffmpeg does for a video)
    leaves a truncated file: it is refused like a failed write, the old version kept."""
    video = tiny_disk / "skill_0.mp4"
    atomic_write(video, lambda tmp: tmp.write_bytes(b"old video"))

    def swallowing(tmp):
        with contextlib.suppress(OSError), open(tmp, "wb") as f:
            for _ in range(2048):
                f.write(b"\0" * 1024)
                f.flush()

    with pytest.raises(DiskFullError, match="no space left on the device") as err:
        atomic_write(video, swallowing)
    assert err.value.filename == str(video)
    assert video.read_bytes() == b"old video"
    assert sorted(p.name for p in tiny_disk.iterdir()) == ["skill_0.mp4"]


def test_wait_released_blocks_while_held_and_writes_nothing(tmp_path):
    proc, folder = _start_holder(tmp_path)
    lock_file = folder / DirLock.FILE
    before = (lock_file.read_bytes(), lock_file.stat().st_mtime_ns)
    waiter = threading.Thread(target=DirLock(folder).wait_released)
    try:
        waiter.start()
        waiter.join(timeout=1.0)
        assert waiter.is_alive()  # the holder still runs
    finally:
        proc.kill()
        proc.wait()
    waiter.join(timeout=10)
    assert not waiter.is_alive()
    assert (lock_file.read_bytes(), lock_file.stat().st_mtime_ns) == before
    assert before[0] == f"{proc.pid}\n".encode()
    DirLock(tmp_path / "no-lock-here").wait_released()  # no lock file: returns at once
    assert not (tmp_path / "no-lock-here").exists()
