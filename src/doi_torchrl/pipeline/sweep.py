"""Deprecated alias of :mod:`doi_torchrl.analysis` (the sweep tools); removed in the next
release. Import from ``doi_torchrl.analysis`` instead."""

from __future__ import annotations

import warnings

from doi_torchrl.analysis import *  # noqa: F403
from doi_torchrl.analysis import __all__ as _analysis_all
from doi_torchrl.analysis.aggregate import aligned_history as _aligned  # noqa: F401

warnings.warn(
    "doi_torchrl.pipeline.sweep is deprecated and will be removed in the next release; "
    "import from doi_torchrl.analysis instead",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = list(_analysis_all)
