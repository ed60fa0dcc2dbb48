"""Progress bars and warnings for a terminal or a log file: the one place both are decided.

:func:`progress_bar` is tqdm, as before, when its stream (``sys.stderr``) is a terminal or the
process runs in a Jupyter kernel (tqdm's notebook widget). Written to a file or a pipe
(``make run > log 2>&1``, a launcher's job log) it is a :class:`LineProgress` instead: one plain
line each time a further tenth of the total is done and one at the end, e.g.::

    DOI: 45/150 (30%) 19.2 s elapsed, 2.35 it/s, phi=1.040 lam=0.710

rather than tqdm's carriage-return redraws (about ten a second per bar), which pile up in a
file as thousands of ``\\r`` updates. Both take the arguments the package uses (``total``,
``initial``, ``desc``, ``unit``, ``disable``, ``leave``) and offer ``update``,
``set_postfix``, ``close``, iteration and ``with``.

:func:`setup_console` does the same for warnings: off a terminal each warning is one line,
``file:line: Category: message``, instead of Python's two (the message, then the source line).
A recipe calls it at module level, before its ``@hydra.main`` decorator runs (which may itself
warn).
"""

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

__all__ = ["LineProgress", "is_terminal", "one_line_warning", "progress_bar", "setup_console"]

#: Lines a :class:`LineProgress` with a known total prints at most (one per tenth done).
PARTS = 10

#: Without a known total, a :class:`LineProgress` prints a line at most this often (seconds).
HEARTBEAT_SECONDS = 60.0

# tqdm.auto picked its notebook widget: the process runs in a Jupyter kernel
_IN_NOTEBOOK = tqdm.autonotebook.tqdm is not tqdm.std.tqdm


def is_terminal(stream: Any = None) -> bool:
    """Whether ``stream`` (default ``sys.stderr``) is a terminal; ``False`` if it cannot say."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


class LineProgress:
    """A progress bar for a log file: a line at each further tenth of ``total`` and at the end.

    ``DESC: N/TOTAL (P%) T s elapsed, R UNIT/s, k=v k=v`` (the postfix last, if set); without
    a ``total`` (an iterable with no length) ``DESC: N UNIT, T s elapsed, R UNIT/s`` at most
    every :data:`HEARTBEAT_SECONDS` and at the end. The rate counts the steps done since the
    bar was made (not ``initial``). Lines go to ``file`` (default ``sys.stderr`` when written),
    flushed at once.
    """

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
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.iterable = iterable
        self.total = total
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
        """Count ``n`` more; print a line when a further tenth is done (or, without a total,
        when :data:`HEARTBEAT_SECONDS` have passed since the last line)."""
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

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        """Show ``s`` at the end of the next lines."""
        self.postfix = str(s)

    def close(self) -> None:
        """Print the last line, unless the count is the one printed last; then stay silent."""
        if self._closed:
            return
        self._closed = True
        if self.n != self._printed:
            self._emit()

    def format_line(self) -> str:
        """The line for the count so far."""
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
        return ", ".join(parts)

    def _emit(self) -> None:
        file = sys.stderr if self._file is None else self._file
        file.write(self.format_line() + "\n")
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
    passed on, e.g. ``dynamic_ncols``), a :class:`LineProgress` otherwise (``leave=False``
    bars print their lines too: a log keeps them); disabled, tqdm's silent bar. Iterate over
    it or call ``update``; ``close`` (or ``with``) ends it."""
    if disable or _IN_NOTEBOOK or is_terminal(sys.stderr):
        return _auto_tqdm(
            iterable,
            total=total,
            initial=initial,
            desc=desc,
            unit=unit,
            disable=disable,
            leave=leave,
            **tqdm_kwargs,
        )
    return LineProgress(iterable, total=total, initial=initial, desc=desc, unit=unit)


def one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    line: str | None = None,
) -> str:
    """``file:line: Category: message`` on one line (the message's line breaks become spaces),
    with the signature of :func:`warnings.formatwarning`; the source line is left out."""
    text = " ".join(str(message).split())
    return f"{filename}:{lineno}: {category.__name__}: {text}\n"


def setup_console(stream: Any = None) -> bool:
    """Off a terminal (``stream``, default ``sys.stderr``, is not a TTY) make every warning one
    line in the log (:func:`one_line_warning`, also for warnings routed to :mod:`logging` by
    ``logging.captureWarnings``). Returns whether it did. Progress bars need no setup:
    :func:`progress_bar` decides for each bar."""
    if _IN_NOTEBOOK or is_terminal(stream):
        return False
    warnings.formatwarning = one_line_warning
    return True
