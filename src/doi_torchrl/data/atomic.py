"""Atomic replacement of a directory: write everything into a hidden staging directory beside
the target, then swap it in with renames, so readers never see a half-written directory.

Between the two renames that replace an existing target, the target is briefly missing: a crash
exactly there leaves the previous version under ``.<name>.old-<token>`` beside it.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

__all__ = ["replace_dir", "staging_dir"]


def staging_dir(target: Path) -> Path:
    """A fresh hidden path beside ``target`` (``.<name>.tmp-<token>``), not yet created."""
    return target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"


def replace_dir(staged: Path, target: Path) -> None:
    """Move the complete ``staged`` directory to ``target``, replacing what was there."""
    if target.exists():
        old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(staged, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staged, target)
