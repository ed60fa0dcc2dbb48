"""Files the project writes and reads back: atomic writes (a hidden temporary beside the target,
renamed over it), staged directories, the OS-level folder lock (``flock``: released however the
holder exits) and read-back errors that name the file."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import resource
import shutil
import sys
import traceback
import uuid
from collections.abc import Callable, Iterator
from io import BytesIO
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "DirLock",
    "DiskFullError",
    "LockedError",
    "ReadBackError",
    "atomic_save_torch",
    "atomic_write_json",
    "atomic_write_text",
    "load_torch",
    "read_json",
]

#: The hidden names staged beside a target ``<name>``: ``.<name>.tmp-<pid>-<6 hex><suffix>``
#: (:func:`atomic_write`), ``.<name>.tmp-<pid>-<8 hex>`` (:func:`staging_dir`) and
#: ``.<name>.old-<8 hex>`` (:func:`replace_dir`).
_STAGING_NAME = re.compile(
    r"\.(?P<target>.+)\.(?:tmp-(?P<pid>\d+)-(?:[0-9a-f]{8}|(?P<file>[0-9a-f]{6})(?P<suffix>\..*)?)"
    r"|old-[0-9a-f]{8})"
)


class ReadBackError(ValueError):
    """A file the project wrote earlier (config, checkpoint, cache, policy) cannot be read back."""


class LockedError(RuntimeError):
    """Another live process holds the folder."""


class DiskFullError(OSError):
    """A write failed for lack of space (ENOSPC, EDQUOT) or over the file-size limit (EFBIG);
    ``filename`` is the target."""

    def __str__(self) -> str:
        return str(self.strerror)


# ------------------------------------------------------------------------------ atomic files
def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` to a temporary path, then rename it to ``path``; on any error ``path``
    keeps its previous content. Lack of space or the file-size limit (also a write that leaves
    no free block: imageio-ffmpeg swallows ENOSPC) raises :class:`DiskFullError`."""
    path = Path(path)  # the temporary keeps the suffix: writers pick a format from it
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}{path.suffix}")
    handled = sys.exc_info()[1]  # an exception the caller is handling: not this write's
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        st = os.statvfs(tmp.parent)  # (f_blocks 0: a file system that reports no sizes)
        if st.f_blocks > 0 and st.f_bfree == 0:  # a writer that swallowed its ENOSPC (ffmpeg)
            raise OSError(errno.ENOSPC, "the file system is full after the write", str(tmp))
        os.replace(tmp, path)
    except Exception as err:
        try:
            full = _space_failure(err, path, tmp, handled)
        except Exception:  # looking into the failure failed: the original error as it is
            full = None
        if full is None:
            raise
        # the finished frames of the failed write drop their objects: a writer that still
        # holds ``tmp`` open closes it, so its space is freed when ``tmp`` is removed below
        for e in _exception_chain(err, handled):
            traceback.clear_frames(e.__traceback__)
        raise full from err
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


#: Messages of torch's zip writer (``torch.save``, ``torch.export.save``) when a write of the
#: file fails; they carry no errno.
_STREAM_WRITE_FAILURES = (
    "unexpected pos",
    "PytorchStreamWriter failed writing",
    "file write failed",
    "basic_ios::clear",
)
#: Free space below which a failed zip write is taken for a full file system.
_ALMOST_FULL = 16 * 2**20
_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _human_bytes(n: float) -> str:
    """``1536`` -> ``"1.5 KiB"``."""
    if n < 1024:
        return f"{int(n)} B"
    for unit in ("KiB", "MiB", "GiB", "TiB"):
        n /= 1024
        if n < 1024 or unit == "TiB":
            break
    return f"{n:.1f} {unit}"


def _exception_chain(err: BaseException, stop: BaseException | None) -> Iterator[BaseException]:
    """``err`` and the exceptions it was raised from or during, ``stop`` and its own excluded."""
    seen, todo = {id(stop)}, [err]
    while todo:
        e = todo.pop()
        if e is not None and id(e) not in seen:
            seen.add(id(e))
            yield e
            todo += [e.__cause__, e.__context__]


def _space_failure(
    err: Exception, target: Path, tmp: Path, handled: BaseException | None
) -> DiskFullError | None:
    """A :class:`DiskFullError` if ``err``'s chain (``handled``'s excluded) holds an ``OSError``
    ENOSPC, EDQUOT or EFBIG, or a failure of torch's zip writer (no errno) while the file system
    is (almost) full or the file reached the file-size limit; else ``None``."""
    folder = Path(os.path.abspath(target.parent))
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent
    try:
        written = tmp.stat().st_size
    except OSError:
        written = 0
    try:
        st = os.statvfs(folder)
        free: int | None = st.f_bavail * st.f_frsize  # what shutil.disk_usage calls free
        no_inodes = st.f_files > 0 and st.f_favail == 0  # f_files 0: no fixed inode table
    except OSError:
        free, no_inodes = None, False
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)  # ulimit -f
    limit = None if soft == resource.RLIM_INFINITY else int(soft)
    chain = list(_exception_chain(err, handled))
    codes = [e.errno for e in chain if isinstance(e, OSError) and e.errno in _SPACE_ERRNOS]
    code = codes[0] if codes else None
    if code is None and not isinstance(err, OSError):
        text = " ".join(str(e) for e in chain)
        if any(marker in text for marker in _STREAM_WRITE_FAILURES):
            if free is not None and free < _ALMOST_FULL:
                code = errno.ENOSPC
            elif limit is not None and written >= limit:
                code = errno.EFBIG
    if code is None:
        return None
    name = repr(os.fspath(target))
    so_far = f"{_human_bytes(written)} of the file written"
    again = "run the same command again: the run resumes from its last complete file"
    where = folder.resolve()
    while not os.path.ismount(where) and where != where.parent:
        where = where.parent
    if code == errno.EFBIG and limit is not None:
        message = (
            f"cannot write {name}: the file exceeds this process's file-size limit "
            f"(ulimit -f: {_human_bytes(limit)}; {so_far}); raise the limit "
            f"(ulimit -f unlimited) and {again}"
        )
    elif code == errno.EFBIG:
        message = (
            f"cannot write {name}: the file is larger than the file system on {where} allows "
            f"({so_far}); run the command again with its output on another file system"
        )
    else:
        what = {errno.EDQUOT: "the disk quota is used up"}.get(code, "no space left on the device")
        space = "unknown space" if free is None else _human_bytes(free)
        inodes = ", no file entries (inodes) left" if no_inodes else ""
        message = (
            f"cannot write {name}: {what} ({space} free on {where}{inodes}, {so_far}); "
            f"free some space and {again}"
        )
    return DiskFullError(code, message, os.fspath(target))


def atomic_write_text(text: str, path: str | os.PathLike) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(obj: Any, path: str | os.PathLike) -> Path:
    """Write ``obj`` as indented JSON (non-JSON numbers through ``float``) atomically."""
    return atomic_write_text(json.dumps(obj, indent=2, default=float) + "\n", path)


def atomic_save_torch(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


def atomic_save_program(program: Any, path: str | os.PathLike) -> Path:
    """``torch.export.save(program)`` to ``path`` atomically, built in memory first: torch's
    archive writer aborts the process when a write to its file fails (a full disk)."""
    buffer = BytesIO()
    torch.export.save(program, buffer)
    return atomic_write(path, lambda tmp: tmp.write_bytes(buffer.getbuffer()))


# ----------------------------------------------------------------------------- read back
def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Parse a JSON file the project wrote; any failure names the file and the reason."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ReadBackError(f"{what} {os.fspath(path)!r} cannot be read: {err}") from err


def load_torch(path: str | os.PathLike, what: str = "file", **kwargs: Any) -> Any:
    """``torch.load(path)``; a corrupt or truncated file fails with its path and the remedy."""
    try:
        return torch.load(path, **kwargs)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises many types for damaged files
        raise ReadBackError(
            f"{what} {os.fspath(path)!r} cannot be loaded ({type(err).__name__}: {err}); "
            "delete it to recompute it"
        ) from err


# --------------------------------------------------------------------------- directories
def staging_dir(target: str | os.PathLike) -> Path:
    """A fresh hidden path beside ``target`` (``.<name>.tmp-<pid>-<token>``), not yet created."""
    target = Path(target)
    return target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def replace_dir(staged: str | os.PathLike, target: str | os.PathLike) -> None:
    """Move the complete ``staged`` directory to ``target``, replacing what was there (a crash
    between the two renames leaves the previous version under ``.<name>.old-<token>``)."""
    staged, target = Path(staged), Path(target)
    if target.exists():
        old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(staged, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staged, target)


def _stale_staging(name: str, target: str | None = None) -> bool:
    """Whether ``name`` is a staging name of :data:`_STAGING_NAME` (beside ``target`` if given)
    left by a dead process (``.old-`` entries: always)."""
    m = _STAGING_NAME.fullmatch(name)
    if m is None or (target is not None and m["target"] != target):
        return False
    if m["file"] is not None and (m["suffix"] or "") != Path(m["target"]).suffix:
        return False
    if m["pid"] is None:
        return True
    try:
        os.kill(int(m["pid"]), 0)
    except OSError as err:
        return err.errno != errno.EPERM  # EPERM: alive, another user's
    return False


def _remove_stale(folder: Path, names: list[str], target: str | None = None) -> list[Path]:
    removed = [folder / name for name in names if _stale_staging(name, target)]
    for entry in removed:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
    return removed


def remove_stale_staging(target: str | os.PathLike) -> list[Path]:
    """Remove the staging files and folders beside ``target`` that a dead process left (only
    names this module creates; a live process's are kept); returns what was removed."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    return _remove_stale(target.parent, os.listdir(target.parent), target.name)


def remove_stale_staging_tree(root: str | os.PathLike) -> list[Path]:
    """:func:`remove_stale_staging` for any target, in ``root`` and every folder below it (links
    not followed, a live process's staging not entered); returns what was removed."""
    removed = []
    for folder, dirs, files in os.walk(root):
        removed += _remove_stale(Path(folder), [*dirs, *files])
        dirs[:] = [d for d in dirs if not _STAGING_NAME.fullmatch(d)]
    return removed


# ---------------------------------------------------------------------------------- locks
class DirLock:
    """An exclusive OS-level lock on a folder (``<folder>/.lock``): ``with DirLock(folder):`` or
    ``acquire()`` / ``release()``; ``acquire`` raises :class:`LockedError` naming the holder's
    pid, or waits with ``wait=True``."""

    FILE = ".lock"

    def __init__(self, folder: str | os.PathLike, *, what: str = "folder") -> None:
        self.folder, self.what = Path(folder), what
        self.path = self.folder / self.FILE
        self._fd: int | None = None

    def acquire(self, *, wait: bool = False) -> DirLock:
        if self._fd is not None:
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            busy = f"{self.what} {os.fspath(self.folder)!r} is in use by another running process"
            if not wait:
                os.close(fd)
                raise LockedError(
                    f"{busy} (pid {holder}); wait for it to finish or choose another folder"
                ) from None
            print(f"{busy} (pid {holder}): waiting for it", flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def wait_released(self) -> None:
        """Block while another process holds the lock, writing nothing (for readers of a folder
        that may be read-only); returns at once when there is no lock file."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return
        try:
            with contextlib.suppress(OSError):  # a file system without flock: nothing to wait on
                fcntl.flock(fd, fcntl.LOCK_SH)
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        with contextlib.suppress(Exception):
            self.release()
