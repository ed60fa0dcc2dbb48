"""The one plotting set-up: a headless matplotlib (Agg) and an atomic figure save."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from doi_torchrl.io import atomic_write

__all__ = ["pyplot", "save_figure"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Save ``fig`` to ``path`` atomically (format from the suffix, default PNG), then close it."""
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    try:
        return atomic_write(
            path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=fmt)
        )
    finally:
        pyplot().close(fig)
