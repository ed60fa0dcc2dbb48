"""Files the project writes and reads back: one home for atomic writes, staged directories,
run locks and read-back errors that name the file.

Every file is written to a hidden temporary name in the same folder, flushed, then renamed over
the target (``os.replace``), so a reader never sees a half-written file and an interrupted write
leaves the previous version in place. Directories are built in a hidden staging folder beside
the target and swapped in with renames (:func:`replace_dir`); staging folders left behind by a
killed process are removed by the next writer of the same target (:func:`remove_stale_staging`).

:class:`DirLock` holds one folder for one process at a time with an OS-level lock
(``fcntl.flock``): the kernel releases it however the holder exits (an exception, SIGTERM,
SIGKILL), so a lock file left on disk by a dead process is never mistaken for a live holder.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "DirLock",
    "LockedError",
    "ReadBackError",
    "atomic_save_torch",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "load_torch",
    "locked",
    "read_json",
    "remove_stale_staging",
    "replace_dir",
    "staging_dir",
]

_STAGING_TAGS = (".tmp-", ".old-")


class ReadBackError(ValueError):
    """A file the project wrote earlier (config, checkpoint, cache, policy) cannot be read back."""


class LockedError(RuntimeError):
    """Another live process holds the folder."""


# ------------------------------------------------------------------------------ atomic files
def _tmp_path(path: Path) -> Path:
    # keeps the suffix, so writers that pick a format from the file name still work
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}{path.suffix}")


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` to produce the file at a temporary path, then rename it to ``path``.

    The one atomic-write mechanism: every writer below (text, JSON, torch, figures, videos,
    exported programs) goes through it. On any error the temporary file is removed and ``path``
    keeps its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_bytes(data: bytes, path: str | os.PathLike) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(text: str, path: str | os.PathLike) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(obj: Any, path: str | os.PathLike) -> Path:
    """Write ``obj`` as indented JSON (non-JSON numbers through ``float``) atomically."""
    return atomic_write_text(json.dumps(obj, indent=2, default=float) + "\n", path)


def atomic_save_torch(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically."""
    import torch

    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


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
    import torch

    path = Path(path)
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
    """Move the complete ``staged`` directory to ``target``, replacing what was there.

    Between the two renames that replace an existing target, the target is briefly missing: a
    crash exactly there leaves the previous version under ``.<name>.old-<token>`` beside it.
    """
    staged, target = Path(staged), Path(target)
    if target.exists():
        old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(staged, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staged, target)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError as err:
        return err.errno == errno.EPERM
    return True


def remove_stale_staging(target: str | os.PathLike) -> list[Path]:
    """Remove the staging folders and files beside ``target`` that a dead process left behind.

    Only names this module creates (``.<name>.tmp-<pid>-…`` and ``.<name>.old-…``) are touched;
    a ``.tmp-`` entry whose process is still alive is kept. Returns what was removed.
    """
    target = Path(target)
    if not target.parent.is_dir():
        return []
    removed = []
    prefix = f".{target.name}"
    for entry in target.parent.iterdir():
        rest = entry.name[len(prefix) :] if entry.name.startswith(prefix) else ""
        if not rest.startswith(_STAGING_TAGS):
            continue
        if rest.startswith(".tmp-"):
            pid = rest[len(".tmp-") :].split("-", 1)[0]
            if pid.isdigit() and _pid_alive(int(pid)):
                continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


# ---------------------------------------------------------------------------------- locks
class DirLock:
    """An exclusive OS-level lock on a folder (the file ``<folder>/.lock``), for one process.

    ``with DirLock(out_dir): ...`` or ``lock.acquire()`` / ``lock.release()``. ``acquire``
    fails at once with :class:`LockedError` naming the holder's pid when another process holds
    it (``wait=True`` blocks instead: jobs that share a cache wait for one another). The kernel
    drops the lock when the holder exits in any way, so a stale ``.lock`` file is simply reused.
    """

    FILE = ".lock"

    def __init__(self, folder: str | os.PathLike, *, what: str = "folder") -> None:
        self.folder = Path(folder)
        self.what = what
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.folder / self.FILE

    def acquire(self, *, wait: bool = False) -> DirLock:
        if self._fd is not None:
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise LockedError(
                f"{self.what} {os.fspath(self.folder)!r} is in use by another running process "
                f"(pid {holder}); wait for it to finish or choose another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        with contextlib.suppress(Exception):
            self.release()


@contextlib.contextmanager
def locked(
    folder: str | os.PathLike, *, wait: bool = False, what: str = "folder"
) -> Iterator[DirLock]:
    """``with locked(folder, wait=True):`` — :class:`DirLock` as a context manager with options."""
    lock = DirLock(folder, what=what).acquire(wait=wait)
    try:
        yield lock
    finally:
        lock.release()
