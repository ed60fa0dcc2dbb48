"""Content stamps of datasets on disk: what a run records of the data it read, so that a changed
dataset is never mixed with results computed from the old one.

A stamp is ``{relative path: [size in bytes, sha256 prefix]}`` over every file of a dataset's
folder (a dataset saved by :class:`~doi_torchrl.data.OfflineDataset`, or a Minari dataset of
the local store), hidden files aside. Reading is all it does: the dataset is never written.
Hashing reads the files once per process and state (sizes and modification times); about
0.1 s for the quick preset's 46 MB on this project's 2-core machine.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from doi_torchrl.data.minari import minari_dataset_path

__all__ = ["dataset_files", "dataset_root", "dataset_stamp", "stamp_changes"]

_DIGEST = 16  # hex characters of sha256 kept per file
_memo: dict[tuple, dict[str, list]] = {}


def dataset_root(ref: str | os.PathLike) -> Path:
    """The folder of a dataset: ``ref`` itself if it is a folder, else the local Minari store's
    folder of the dataset id ``ref``."""
    path = Path(ref)
    if path.is_dir():
        return path
    return minari_dataset_path(str(ref))


def dataset_files(root: str | os.PathLike) -> list[Path]:
    """The files of the dataset folder ``root``: every file below it, hidden names (a writer's
    staging files, a lock) and hidden folders left out, symbolic links to folders not
    followed."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        out += [Path(dirpath) / f for f in sorted(filenames) if not f.startswith(".")]
    return out


def dataset_stamp(ref: str | os.PathLike) -> dict[str, list]:
    """``{relative path: [size, sha256 prefix]}`` of every file of the dataset ``ref`` (a
    folder or a Minari id; :func:`dataset_root`). ``{}`` if the folder does not exist."""
    root = dataset_root(ref)
    if not root.is_dir():
        return {}
    files = [(f, f.stat()) for f in dataset_files(root)]
    key = (str(root.resolve()), tuple((str(f), st.st_size, st.st_mtime_ns) for f, st in files))
    if key not in _memo:
        stamp = {}
        for f, st in files:
            with open(f, "rb") as fh:
                digest = hashlib.file_digest(fh, "sha256").hexdigest()[:_DIGEST]
            stamp[f.relative_to(root).as_posix()] = [st.st_size, digest]
        _memo[key] = stamp
    return dict(_memo[key])


def stamp_changes(old: dict[str, Any], new: dict[str, Any], limit: int = 4) -> list[str]:
    """What differs between two stamps, file by file (at most ``limit`` lines, then a count):
    ``"data/main_data.hdf5: 41,216 -> 20,608 bytes"``, ``"… content differs (same size)"``,
    ``"x: added"``, ``"y: removed"``."""
    lines = []
    for name in sorted(set(old) | set(new)):
        if name not in new:
            lines.append(f"{name}: removed")
        elif name not in old:
            lines.append(f"{name}: added")
        elif list(old[name]) != list(new[name]):
            (a, _), (b, _) = old[name], new[name]
            lines.append(
                f"{name}: {a:,} -> {b:,} bytes"
                if a != b
                else f"{name}: content differs (same size)"
            )
    if len(lines) > limit:
        lines = [*lines[:limit], f"and {len(lines) - limit} more file(s)"]
    return lines
