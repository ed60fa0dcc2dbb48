"""Progress bars and warnings for a terminal or a log file: tqdm on a terminal or in a Jupyter
kernel; in a file or a pipe one plain line per tenth of a bar (:class:`LineProgress`) and one
line per warning (:func:`setup_console`, called by a recipe before ``@hydra.main``)."""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import IO, Any

import tqdm.autonotebook
import tqdm.std
from tqdm.auto import tqdm as _auto_tqdm

__all__ = ["setup_console"]

#: Lines a :class:`LineProgress` with a known total prints at most (one per tenth done).
PARTS = 10
#: Without a known total, a :class:`LineProgress` prints a line at most this often (seconds).
HEARTBEAT_SECONDS = 60.0

# tqdm.auto picked its notebook widget: the process runs in a Jupyter kernel
_IN_NOTEBOOK = tqdm.autonotebook.tqdm is not tqdm.std.tqdm


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


class LineProgress:
    """A progress bar for a log file, with tqdm's ``update``, ``set_postfix``, ``close``,
    iteration and ``with``: ``DOI: 45/150 (30%) 19.2 s elapsed, 2.35 it/s, phi=1.04`` at each
    further tenth of ``total`` and at the end (no total: ``N UNIT, T s elapsed, R UNIT/s`` at
    most every :data:`HEARTBEAT_SECONDS`). The rate counts the steps since the bar was made."""

    def __init__(
        self,
        iterable: Iterable | None = None,
        *,
        total: int | None = None,
        initial: int = 0,
        desc: str | None = None,
        unit: str = "it",
        file: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.iterable, self.total = iterable, total
        self.n = self.initial = int(initial)
        self.desc, self.unit, self.postfix = desc or "", unit, ""
        self._file, self._clock = file, clock
        self._start = self._last_time = clock()
        self._printed = self.n  # the count in the last line printed
        self._closed = False
        self._next = self._next_line_at(self.n)

    def _next_line_at(self, n: int) -> int | float:
        """The count at which the next line is due (a known total), ``inf`` otherwise."""
        if not self.total or self.total <= 0:
            return math.inf
        done = n * PARTS // self.total  # tenths reached
        return -(-(done + 1) * self.total // PARTS)  # ceil((done + 1) * total / PARTS)

    def __len__(self) -> int:
        return 0 if self.total is None else self.total

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("LineProgress: no iterable to iterate over")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more; print a line when one is due."""
        self.n += n
        if self.n >= self._next:
            self._emit()
            self._next = self._next_line_at(self.n)
        elif self.total is None and self._clock() - self._last_time >= HEARTBEAT_SECONDS:
            self._emit()

    def set_postfix(
        self, ordered_dict: Mapping[str, Any] | None = None, refresh: bool = True, **kwargs: Any
    ) -> None:
        """The ``k=v`` pairs shown at the end of the next lines (numbers as tqdm writes them)."""
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = " ".join(
            f"{k}={tqdm.std.tqdm.format_num(v) if isinstance(v, int | float) else str(v).strip()}"
            for k, v in items.items()
        )

    def close(self) -> None:
        """Print the last line, unless the count is the one printed last; then stay silent."""
        if not self._closed and self.n != self._printed:
            self._emit()
        self._closed = True

    def _emit(self) -> None:
        elapsed = max(0.0, self._clock() - self._start)
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            head += f"{self.n}/{self.total} ({100 * self.n // self.total}%) "
        else:
            head += f"{self.n} {self.unit}, "
        parts = [head + f"{elapsed:.1f} s elapsed"]
        if elapsed > 0:
            rate = (self.n - self.initial) / elapsed
            shown = f"{rate:.0f}" if rate >= 100 else f"{rate:.3g}"
            parts.append(f"{shown} {self.unit}/s")
        if self.postfix:
            parts.append(self.postfix)
        file = sys.stderr if self._file is None else self._file
        file.write(", ".join(parts) + "\n")
        file.flush()
        self._printed, self._last_time = self.n, self._clock()


def progress_bar(
    iterable: Iterable | None = None,
    *,
    total: int | None = None,
    initial: int = 0,
    desc: str | None = None,
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    **tqdm_kwargs: Any,
) -> Any:
    """A progress bar on ``sys.stderr``: tqdm on a terminal or in a notebook (``tqdm_kwargs``
    passed on), a :class:`LineProgress` otherwise (``leave=False`` bars print their lines too);
    disabled, tqdm's silent bar."""
    common = {"total": total, "initial": initial, "desc": desc, "unit": unit}
    if disable or _IN_NOTEBOOK or _is_terminal(sys.stderr):
        return _auto_tqdm(iterable, disable=disable, leave=leave, **common, **tqdm_kwargs)
    return LineProgress(iterable, **common)


def one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    line: str | None = None,
) -> str:
    """:func:`warnings.formatwarning` on one line, ``file:line: Category: message`` (line
    breaks become spaces, no source line)."""
    text = " ".join(str(message).split())
    return f"{filename}:{lineno}: {category.__name__}: {text}\n"


def setup_console(stream: Any = None) -> bool:
    """Off a terminal (``stream``, default ``sys.stderr``) make every warning one line
    (:func:`one_line_warning`, also those routed to :mod:`logging`); returns whether it did."""
    if _IN_NOTEBOOK or _is_terminal(sys.stderr if stream is None else stream):
        return False
    warnings.formatwarning = one_line_warning
    return True
