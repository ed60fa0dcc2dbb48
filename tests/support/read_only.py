"""Read-only folders for tests: permission bits taken away, or a read-only bind mount.

``chmod -R a-w`` stops a normal user from writing but not root; a read-only bind mount (root
only) stops everyone, root included, with ``EROFS``. :func:`tree_state` records every entry's
kind, size and modification time, so a test also sees a write that permission bits let through.
"""

from __future__ import annotations

import contextlib
import gc
import os
import stat
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

MODES = ("chmod", "ro-mount")


def tree_state(root: Path) -> dict[str, tuple[bool, int, int]]:
    """``{relative path: (is folder, size, mtime_ns)}`` of ``root`` and everything under it."""
    state = {}
    for folder, dirs, files in os.walk(root):
        for name in [".", *dirs, *files]:
            path = Path(folder) / name
            st = path.lstat()
            rel = os.path.normpath(os.path.relpath(path, root))
            state[rel] = (stat.S_ISDIR(st.st_mode), st.st_size, st.st_mtime_ns)
    return state


def _chmod_tree(root: Path, writable: bool) -> None:
    paths = [Path(folder) / n for folder, dirs, files in os.walk(root) for n in [*dirs, *files]]
    for path in [root, *paths]:
        if path.is_symlink():
            continue
        mode = path.stat().st_mode
        bits = stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH
        path.chmod(mode | stat.S_IWUSR if writable else mode & ~bits)


@contextlib.contextmanager
def read_only(root: Path, mode: str) -> Iterator[Path]:
    """``root`` made read-only for the block; yields the path to read it through.

    ``"chmod"``: the write bits of ``root`` and everything under it removed (restored after,
    so the temporary folder can be deleted). ``"ro-mount"``: ``root`` bind-mounted read-only
    at ``<root>-ro`` (unmounted after); skips the test where that cannot be done.
    """
    if mode == "chmod":
        _chmod_tree(root, writable=False)
        try:
            yield root
        finally:
            _chmod_tree(root, writable=True)
        return
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root")
    view = root.with_name(root.name + "-ro")
    view.mkdir()
    bind = subprocess.run(["mount", "--bind", str(root), str(view)], capture_output=True)
    if bind.returncode != 0:
        pytest.skip(f"cannot bind-mount here: {bind.stderr.decode().strip()}")
    try:
        ro = subprocess.run(
            ["mount", "-o", "remount,bind,ro", str(view)], capture_output=True, text=True
        )
        if ro.returncode != 0:
            pytest.skip(f"cannot make a bind mount read-only here: {ro.stderr.strip()}")
        yield view
    finally:
        gc.collect()  # memory maps of files under the mount that nothing references any more
        if subprocess.run(["umount", str(view)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "--lazy", str(view)], check=True)  # still mapped: detach
