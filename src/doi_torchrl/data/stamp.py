"""Content stamps of datasets on disk, ``{relative path: [size in bytes, sha256 prefix]}`` over
every file of a dataset's folder (hidden names aside): what a run records of the data it read,
so that a changed dataset is never mixed with results computed from the old one. Each file is
hashed once per process and state (size, modification time)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from doi_torchrl.data.minari import minari_dataset_path

_DIGEST = 16  # hex characters of sha256 kept per file
_memo: dict[tuple, dict[str, list]] = {}


def dataset_root(ref: str | os.PathLike) -> Path:
    """The folder of a dataset: ``ref`` if it is a folder, else the local Minari store's folder
    of the dataset id ``ref``."""
    path = Path(ref)
    return path if path.is_dir() else minari_dataset_path(str(ref))


def dataset_files(root: str | os.PathLike) -> list[Path]:
    """Every file below ``root``, hidden names (staging files, a lock) and hidden folders left
    out, links to folders not followed."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        out += [Path(dirpath) / f for f in sorted(filenames) if not f.startswith(".")]
    return out


def dataset_stamp(ref: str | os.PathLike) -> dict[str, list]:
    """The stamp of the dataset ``ref`` (a folder or a Minari id); ``{}`` if there is none."""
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
    """What differs between two stamps, a line per file (``"x: 41,216 -> 20,608 bytes"``,
    ``"x: content differs (same size)"``, ``"x: added"``, ``"x: removed"``), at most ``limit``
    lines and then a count."""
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
