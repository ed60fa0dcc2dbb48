"""How many CPU threads a run gives torch: never more than the cores that are free for it.

OpenMP threads spin while they wait: beside busy processes a run can become tens of times slower
(``benchmarks/busy_machine.py``). The policy (:func:`default_num_threads`)::

    cores   = len(os.sched_getaffinity(0)), capped by a cgroup CPU quota (cpu.max)
    busy    = round(CPU time that *other* processes used on those cores during a short sample)
    threads = max(1, min(cores - busy, cores // jobs, OMP_NUM_THREADS if set))

``jobs``: the runs a parallel Hydra launcher starts side by side. Without an explicit count a
:class:`ThreadGovernor` re-applies it every :data:`GOVERNOR_EVERY` s at a :func:`tick` (after
every ``train_loop`` step). Limits of the rule: load is seen 2 to 4 s late, only at training
steps; only an explicit ``num_threads`` is bit-reproducible (``ThreadGovernor.changes``). Passive
OpenMP waiting is read once, when torch loads, and costs speed alone: not used.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "ThreadGovernor",
    "apply_thread_policy",
    "current_governor",
    "default_num_threads",
    "install_governor",
    "other_busy_cores",
    "tick",
]

log = logging.getLogger(__name__)

#: Length of the load sample taken by :func:`default_num_threads`, in seconds.
SAMPLE_SECONDS = 0.25
#: How often the governor looks at the load, in seconds.
GOVERNOR_EVERY = 2.0
_Times = Mapping[int, tuple[int, int]]  # {cpu: (busy ticks, total ticks)}


# ------------------------------------------------------------------------------- the cores
def cgroup_cpu_limit(root: str | os.PathLike = "/sys/fs/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in cores, ``None`` if none (cgroup v2
    ``cpu.max``, else v1 ``cpu/cpu.cfs_quota_us`` / ``cpu.cfs_period_us``)."""
    root = Path(root)
    try:
        fields = (root / "cpu.max").read_text().split()
        if len(fields) != 2 or fields[0] == "max":
            return None
        quota, period = float(fields[0]), float(fields[1])
    except (OSError, ValueError):
        try:
            quota = float((root / "cpu" / "cpu.cfs_quota_us").read_text())
            period = float((root / "cpu" / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            return None
    return quota / period if quota > 0 and period > 0 else None


def _affinity() -> set[int]:
    if hasattr(os, "sched_getaffinity"):
        return set(os.sched_getaffinity(0))
    return set(range(os.cpu_count() or 1))


def available_cores(
    affinity: Iterable[int] | None = None, quota: float | None | bool = True
) -> int:
    """Cores this process may run on: its CPU set (default ``os.sched_getaffinity(0)``), capped
    by a cgroup quota rounded up (default :func:`cgroup_cpu_limit`; ``None``: no quota)."""
    cpus = len(set(affinity)) if affinity is not None else len(_affinity())
    if quota is True:
        quota = cgroup_cpu_limit()
    if quota is not None and quota is not False:
        cpus = min(cpus, max(1, math.ceil(float(quota) - 1e-9)))
    return max(1, cpus)


# --------------------------------------------------------------------------------- the load
def _read_cpu_times(path: str = "/proc/stat") -> dict[int, tuple[int, int]]:
    """``{cpu: (busy ticks, total ticks)}`` from ``/proc/stat``: busy = user + nice + system +
    irq + softirq + steal, idle = idle + iowait."""
    out: dict[int, tuple[int, int]] = {}
    with open(path) as f:
        for line in f:
            if not line.startswith("cpu") or line.startswith("cpu "):
                continue
            name, *vals = line.split()
            try:
                cpu = int(name[3:])
                user, nice, system, idle, iowait, irq, softirq, steal = map(int, vals[:8])
            except ValueError:
                continue
            busy = user + nice + system + irq + softirq + steal
            out[cpu] = (busy, busy + idle + iowait)
    return out


def _read_own_ticks(path: str = "/proc/self/stat") -> int:
    """CPU ticks (user + system) used so far by all threads of this process."""
    with open(path) as f:
        text = f.read()
    fields = text[text.rindex(")") + 2 :].split()  # the name may contain spaces
    return int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of proc(5))


def _busy_between(cpus: Iterable[int], t0: _Times, own0: int, t1: _Times, own1: int) -> float:
    """Other processes' busy cores between two readings of ``/proc/stat`` and own ticks."""
    busy, ticks = 0.0, []
    for cpu in cpus:
        if cpu not in t0 or cpu not in t1:
            continue
        d_busy, d_total = t1[cpu][0] - t0[cpu][0], t1[cpu][1] - t0[cpu][1]
        if d_total > 0:
            busy += min(1.0, max(0.0, d_busy / d_total))
            ticks.append(d_total)
    if not ticks:
        return 0.0
    own = max(0, own1 - own0) / (sum(ticks) / len(ticks))  # per the sample's length in ticks
    return max(0.0, busy - own)


def other_busy_cores(
    cpus: Iterable[int] | None = None,
    seconds: float = SAMPLE_SECONDS,
    *,
    read_cpu_times: Callable[[], _Times] = _read_cpu_times,
    read_own_ticks: Callable[[], int] = _read_own_ticks,
    sleep: Callable[[float], None] = time.sleep,
) -> float:
    """Cores that *other* processes kept busy on ``cpus`` (default: this process's CPU set)
    over a sample of ``seconds``: each CPU's busy share summed, minus this process's own CPU
    time. ``0.0`` where ``/proc`` cannot be read."""
    cpus = _affinity() if cpus is None else set(cpus)
    try:
        t0, own0 = read_cpu_times(), read_own_ticks()
        sleep(seconds)
        t1, own1 = read_cpu_times(), read_own_ticks()
    except (OSError, ValueError, IndexError):
        return 0.0
    return _busy_between(cpus, t0, own0, t1, own1)


# ------------------------------------------------------------------------------ the launcher
def resolve_jobs(n_jobs: Any, cores: int | None = None) -> int:
    """joblib's meaning of ``n_jobs``: ``k >= 1`` jobs, ``-1`` all cores, ``-2`` all but one...;
    ``None`` is one job, anything else is refused."""
    if n_jobs is None:
        return 1
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs == 0:
        raise ValueError(f"hydra.launcher.n_jobs must be a non-zero integer, got {n_jobs!r}")
    if n_jobs > 0:
        return n_jobs
    cores = available_cores() if cores is None else cores
    return max(1, cores + 1 + n_jobs)


def launcher_jobs(hydra_cfg: Any = None) -> int:
    """Runs a parallel Hydra launcher starts side by side: ``hydra.launcher.n_jobs`` in a
    ``MULTIRUN``, else 1. ``hydra_cfg``: the ``hydra`` node (default: Hydra's current one)."""
    if hydra_cfg is None:
        if "hydra" not in sys.modules:  # no Hydra app in this process
            return 1
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return 1
        hydra_cfg = HydraConfig.get()
    mode = getattr(hydra_cfg, "mode", None)
    if str(getattr(mode, "name", mode)).upper() != "MULTIRUN":
        return 1
    launcher = getattr(hydra_cfg, "launcher", None)
    return resolve_jobs(launcher.get("n_jobs") if hasattr(launcher, "get") else None)


# -------------------------------------------------------------------------------- the policy
def default_num_threads(
    jobs: int | None = None,
    *,
    cores: int | None = None,
    busy: float | None = None,
    environ: Mapping[str, str] | None = None,
) -> int:
    """``max(1, min(cores - busy, cores // jobs, OMP_NUM_THREADS))``: ``jobs`` defaults to
    :func:`launcher_jobs`, ``cores`` to :func:`available_cores`, ``busy`` (rounded) to
    :func:`other_busy_cores`, ``environ`` to ``os.environ``."""
    jobs = launcher_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs!r}")
    cores = available_cores() if cores is None else int(cores)
    if busy is None:
        busy = other_busy_cores(seconds=SAMPLE_SECONDS)
    threads = min(cores - int(math.floor(busy + 0.5)), cores // jobs)
    env = os.environ if environ is None else environ
    try:
        cap = int(env.get("OMP_NUM_THREADS", "").split(",")[0])
    except ValueError:
        cap = 0
    return max(1, min(threads, cap) if cap >= 1 else threads)


def apply_thread_policy(num_threads: int | None, *, jobs: int | None = None) -> int:
    """Set torch's intra-op thread count and return it: ``num_threads`` (an integer >= 1) stays
    fixed (a governor installed before is removed); ``None`` applies :func:`default_num_threads`
    (``jobs`` default :func:`launcher_jobs`) and installs a :class:`ThreadGovernor`."""
    governor = ThreadGovernor(num_threads, jobs=jobs if num_threads is None else 1)
    install_governor(None if governor.fixed else governor)
    return governor.threads


class ThreadGovernor:
    """The thread policy kept up to date: :meth:`tick` (from the thread that trains) re-applies
    :func:`default_num_threads` at most every ``every`` seconds, on other processes' load since
    its last look. With an explicit ``num_threads`` the count is fixed and ticks do nothing."""

    def __init__(
        self,
        num_threads: int | None,
        *,
        jobs: int | None = None,
        every: float = GOVERNOR_EVERY,
        clock: Callable[[], float] = time.monotonic,
        read_cpu_times: Callable[[], _Times] = _read_cpu_times,
        read_own_ticks: Callable[[], int] = _read_own_ticks,
    ) -> None:
        if not every > 0:
            raise ValueError(f"every must be > 0 seconds, got {every!r}")
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
        ):
            raise ValueError(
                f"num_threads must be an integer >= 1, or null for the thread policy "
                f"(the cores free for this run); got {num_threads!r}"
            )
        self.jobs = launcher_jobs() if jobs is None else int(jobs)
        self.fixed = num_threads is not None
        if num_threads is None:
            num_threads = default_num_threads(self.jobs)
            log.info(
                f"thread policy: {num_threads} torch thread(s) ({available_cores()} core(s), "
                f"{self.jobs} parallel job(s))"
            )
        torch.set_num_threads(num_threads)
        self.threads = num_threads
        self.every = float(every)
        self._clock, self._read_cpu, self._read_own = clock, read_cpu_times, read_own_ticks
        self._next = clock() + self.every
        self._last = self._reading()
        #: how many times :meth:`tick` changed the count (a cache keyed on it should not keep
        #: a result computed across a change)
        self.changes = 0

    def _reading(self) -> tuple[_Times, int] | None:
        try:
            return self._read_cpu(), self._read_own()
        except (OSError, ValueError, IndexError):
            return None

    def tick(self) -> int:
        """Re-apply the policy if due (else one clock reading); return the thread count."""
        if self.fixed or self._clock() < self._next:
            return self.threads
        self._next = self._clock() + self.every
        now, last = self._reading(), self._last
        self._last = now
        if now is None or last is None:
            return self.threads
        busy = _busy_between(_affinity(), last[0], last[1], now[0], now[1])
        threads = default_num_threads(self.jobs, busy=busy)
        if threads != self.threads:
            log.info(
                f"thread policy: {self.threads} -> {threads} torch thread(s) "
                f"({busy:.1f} core(s) busy with other processes)"
            )
            torch.set_num_threads(threads)
            self.threads = threads
            self.changes += 1
        return self.threads


_governor: ThreadGovernor | None = None


def install_governor(governor: ThreadGovernor | None) -> ThreadGovernor | None:
    """Make ``governor`` the one :func:`tick` advances (``None``: none); return the previous one."""
    global _governor
    previous, _governor = _governor, governor
    return previous


def current_governor() -> ThreadGovernor | None:
    """The governor :func:`tick` advances, ``None`` when the thread count is fixed."""
    return _governor


def tick() -> int | None:
    """Advance the process-wide governor (:meth:`ThreadGovernor.tick`): its thread count, or
    ``None`` when none is installed."""
    return None if _governor is None else _governor.tick()
