"""Files the project writes and reads back: one home for atomic writes, staged directories,
run locks and read-back errors that name the file.

Every file is written to a hidden temporary name in the same folder, flushed, then renamed over
the target (``os.replace``), so a reader never sees a half-written file and an interrupted write
leaves the previous version in place. Directories are built in a hidden staging folder beside
the target and swapped in with renames (:func:`replace_dir`); staging folders left behind by a
killed process are removed by the next writer of the same target (:func:`remove_stale_staging`)
or, for a whole folder tree such as a run folder, by :func:`remove_stale_staging_tree`.

A write that fails for lack of space or over the file-size limit raises :class:`DiskFullError`
naming the target, the free space (or the limit) and what to do.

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
    "atomic_save_program",
    "atomic_save_torch",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "load_torch",
    "locked",
    "read_json",
    "remove_stale_staging",
    "remove_stale_staging_tree",
    "replace_dir",
    "staging_dir",
]

#: The hidden names this module stages under, beside a target ``<name>``:
#: ``.<name>.tmp-<pid>-<6 hex><suffix of name>`` (a file of :func:`atomic_write`),
#: ``.<name>.tmp-<pid>-<8 hex>`` (:func:`staging_dir`) and ``.<name>.old-<8 hex>``
#: (:func:`replace_dir`).
_STAGING_NAME = re.compile(
    r"\.(?P<target>.+)\.(?:tmp-(?P<pid>\d+)-(?:[0-9a-f]{8}|(?P<file>[0-9a-f]{6})(?P<suffix>\..*)?)"
    r"|old-[0-9a-f]{8})"
)


class ReadBackError(ValueError):
    """A file the project wrote earlier (config, checkpoint, cache, policy) cannot be read back."""


class LockedError(RuntimeError):
    """Another live process holds the folder."""


class DiskFullError(OSError):
    """A write failed for lack of space (``errno`` ENOSPC or EDQUOT) or over the file-size limit
    (EFBIG). The message names the target, the free space or the limit, and what to do;
    ``filename`` is the target."""

    def __str__(self) -> str:
        return str(self.strerror)


# ------------------------------------------------------------------------------ atomic files
def _tmp_path(path: Path) -> Path:
    # keeps the suffix, so writers that pick a format from the file name still work
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}{path.suffix}")


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` to produce the file at a temporary path, then rename it to ``path``.

    The one atomic-write mechanism: every writer below (text, JSON, torch, figures, videos,
    exported programs) goes through it. On any error the temporary file is removed and ``path``
    keeps its previous content. A failure for lack of space or over the file-size limit raises
    :class:`DiskFullError` (naming ``path``) from the original error; so does a write that
    returns normally but leaves no free block at all (imageio-ffmpeg, for one, reports a full
    disk only on ffmpeg's stderr, and the video it leaves is truncated).
    """
    path = Path(path)
    tmp = _tmp_path(path)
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
        for e in _exception_chain(err, stop=handled):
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
    """``1536`` -> ``"1.5 KiB"`` (``"512 B"`` below one KiB)."""
    if n < 1024:
        return f"{int(n)} B"
    for unit in ("KiB", "MiB", "GiB", "TiB"):
        n /= 1024
        if n < 1024 or unit == "TiB":
            break
    return f"{n:.1f} {unit}"


def _mount_point(folder: Path) -> Path:
    """The mount point of the file system that holds ``folder``."""
    folder = folder.resolve()
    while not os.path.ismount(folder) and folder != folder.parent:
        folder = folder.parent
    return folder


def _exception_chain(
    err: BaseException, stop: BaseException | None = None
) -> Iterator[BaseException]:
    """``err`` and the exceptions it was raised from or during, ``stop`` and its own excluded."""
    seen: set[int] = {id(stop)} if stop is not None else set()
    todo: list[BaseException] = [err]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]


def _file_size_limit() -> int | None:
    """This process's file-size limit (``ulimit -f``) in bytes, ``None`` when unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def _space_failure(
    err: Exception, target: Path, tmp: Path, handled: BaseException | None = None
) -> DiskFullError | None:
    """A :class:`DiskFullError` for ``err`` if the write of ``target`` failed for lack of space
    or over the file-size limit, else ``None``.

    That is an ``OSError`` with errno ENOSPC, EDQUOT or EFBIG anywhere in ``err``'s chain, or a
    write failure of torch's zip writer (no errno) while the target's file system has (almost)
    no free space left or the file reached the file-size limit. ``handled`` (an exception the
    caller was handling, not this write's) and its chain are not looked at.
    """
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
    limit = _file_size_limit()
    code = next(
        (
            e.errno
            for e in _exception_chain(err, stop=handled)
            if isinstance(e, OSError) and e.errno in _SPACE_ERRNOS
        ),
        None,
    )
    if code is None and not isinstance(err, OSError):
        text = " ".join(str(e) for e in _exception_chain(err, stop=handled))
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
    where = _mount_point(folder)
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
        what = "no space left on the device"
        if code == errno.EDQUOT:
            what = "the disk quota is used up"
        space = "unknown space" if free is None else _human_bytes(free)
        inodes = ", no file entries (inodes) left" if no_inodes else ""
        message = (
            f"cannot write {name}: {what} ({space} free on {where}{inodes}, {so_far}); "
            f"free some space and {again}"
        )
    return DiskFullError(code, message, os.fspath(target))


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
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


def atomic_save_program(program: Any, path: str | os.PathLike) -> Path:
    """``torch.export.save(program)`` to ``path`` atomically.

    The archive is built in memory, then written: torch's archive writer ends the whole process
    (C++ ``terminate``, SIGABRT) when a write to its file fails, e.g. on a full disk, where the
    write from memory raises :class:`DiskFullError`.
    """
    buffer = BytesIO()
    torch.export.save(program, buffer)
    return atomic_write_bytes(buffer.getbuffer(), path)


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


def _stale_staging(name: str, target: str | None = None) -> bool:
    """Whether ``name`` is a staging name this module creates (:data:`_STAGING_NAME`; beside the
    target named ``target`` if given) left by a process that is no longer alive (``.old-``
    entries: always)."""
    m = _STAGING_NAME.fullmatch(name)
    if m is None or (target is not None and m["target"] != target):
        return False
    if m["file"] is not None and (m["suffix"] or "") != Path(m["target"]).suffix:
        return False
    return m["pid"] is None or not _pid_alive(int(m["pid"]))


def _remove(entry: Path) -> None:
    if entry.is_dir() and not entry.is_symlink():
        shutil.rmtree(entry, ignore_errors=True)
    else:
        entry.unlink(missing_ok=True)


def remove_stale_staging(target: str | os.PathLike) -> list[Path]:
    """Remove the staging folders and files beside ``target`` that a dead process left behind.

    Only names this module creates (``.<name>.tmp-<pid>-…`` and ``.<name>.old-…``) are touched;
    a ``.tmp-`` entry whose process is still alive is kept. Returns what was removed.
    """
    target = Path(target)
    if not target.parent.is_dir():
        return []
    removed = []
    for entry in target.parent.iterdir():
        if _stale_staging(entry.name, target.name):
            _remove(entry)
            removed.append(entry)
    return removed


def remove_stale_staging_tree(root: str | os.PathLike) -> list[Path]:
    """Remove the staging files and folders that dead processes left in ``root`` and in every
    folder below it (symbolic links are not followed); returns what was removed.

    The rule is :func:`remove_stale_staging`'s, for any target name: only names this module
    creates are touched, a ``.tmp-`` entry of a live process is kept (and not entered), and
    any other file (a user's hidden ``.notes`` included) stays.
    """
    removed = []
    for folder, dirs, files in os.walk(root):
        here = Path(folder)
        staged = [n for n in (*dirs, *files) if _STAGING_NAME.fullmatch(n)]
        for name in staged:
            if _stale_staging(name):
                _remove(here / name)
                removed.append(here / name)
        dirs[:] = [d for d in dirs if d not in staged]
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
        """Block while another process holds the lock, without taking it or writing anything
        (a shared lock on the lock file opened read-only, dropped at once): for readers of a
        folder that may be read-only. Returns at once when there is no lock file."""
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
