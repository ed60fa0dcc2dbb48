"""The one exception the dataset package raises for bad data: :class:`DatasetError`."""

from __future__ import annotations

from typing import Any

__all__ = ["DatasetError"]


class DatasetError(ValueError):
    """A dataset (or a pair of datasets) does not have the layout of
    docs/algorithm.md, "Data layout".

    The message names the offending key, what was expected, what was found and the dataset's
    path (``"<in-memory>"`` for a dataset not yet saved). The same pieces are kept as attributes
    so callers can react programmatically.
    """

    def __init__(
        self,
        problem: str,
        *,
        key: Any = None,
        expected: Any = None,
        found: Any = None,
        path: Any = None,
    ) -> None:
        self.problem = problem
        self.key = key
        self.expected = expected
        self.found = found
        self.path = "<in-memory>" if path is None else str(path)
        parts = [problem]
        if key is not None:
            parts.append(f"key {key!r}")
        if expected is not None or found is not None:
            parts.append(f"expected {expected}, found {found}")
        parts.append(f"dataset: {self.path}")
        super().__init__("; ".join(parts))
