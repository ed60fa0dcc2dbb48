"""How many CPU threads a run gives torch: never more than the cores that are free for it.

torch's default is one OpenMP thread per core the process may run on. On a machine that is busy
with other processes that default collapses: OpenMP threads wait for one another at the end of
every parallel region by spinning, and a thread that spins for a core another process holds
makes the whole region wait for the scheduler. Small networks (batch 512, 256-256 MLPs) enter
thousands of such regions per second, so a run that is fast alone can become tens of times
slower beside two busy single-thread processes (``benchmarks/busy_machine.py`` measures it).

The policy (:func:`default_num_threads`)::

    cores   = len(os.sched_getaffinity(0)), capped by a cgroup CPU quota (cpu.max)
    busy    = round(CPU time that *other* processes used on those cores during a short sample)
    threads = max(1, min(cores - busy, cores // jobs, OMP_NUM_THREADS if set))

``jobs`` is the number of runs started side by side by a parallel launcher (Hydra's joblib
launcher: :func:`launcher_jobs` reads ``hydra.launcher.n_jobs`` in a multirun); each gets at
most its share of the cores even when its siblings have not started yet. ``OMP_NUM_THREADS``
is a cap because a user or a launcher set it for this process (joblib's process workers get
``cores // n_jobs`` there). An explicit thread count always wins (:func:`apply_thread_policy`).

During a run the rule is applied again: with no explicit count :func:`apply_thread_policy`
installs a process-wide :class:`ThreadGovernor`, and :func:`tick` (called by
:func:`doi_torchrl.trainers.loop.train_loop` after every step of every trainer: state
discriminator, SMODICE, DOI, weighted BC) re-applies it every :data:`GOVERNOR_EVERY` seconds on
the load measured since its last look. Thread changes are logged (``thread policy: 2 -> 1
torch thread(s) (1.0 core(s) busy with other processes)``).

Limits of the rule:

* ``busy`` is measured at a run's start (a 0.25 s sample) and then over each 2 s between two
  looks of the governor, so load that starts during a run is seen 2 to 4 s later, and only
  at a training step: between looks, and outside ``train_loop`` (collection, evaluation,
  whole-dataset passes), the count is the last one. Measured (``benchmarks/busy_machine.py``,
  a worker started alone at 2 threads on 2 cores, two single-thread spinners started beside it
  later): the governor dropped to one thread 2.6-2.8 s after they started and the run kept
  1/2.2-1/2.4 of its alone speed (1/1.8-1/2.0 from 4 s on); with the start-time count only it
  kept 1/3.9-1/8.6. A tick that is not due is one clock reading (0.2-0.5 µs); a due one reads
  ``/proc`` and the cgroup (0.2-0.5 ms, once per 2 s): both negligible against a 5-10 ms step.
* The count may change in the middle of a run (``ThreadGovernor.changes`` counts it): a run
  left to the policy is reproducible only with an explicit ``num_threads`` (no governor then),
  and a result computed across a change was not computed at one thread count.
* Each window is short (0.25 s at the start, 2 s later, in 1/100 s clock ticks): bursty load
  is caught or missed by chance. Hypervisor steal time counts as busy.
* Only CPU use is measured, not demand: ten runnable processes on two cores count as two busy
  cores — which is all that matters here, since either way no core is free.
* Under a cgroup quota narrower than the CPU set, other tenants' use of the host cores is
  still subtracted from the quota: the estimate errs towards fewer threads.

Passive OpenMP waiting (``OMP_WAIT_POLICY=PASSIVE``, threads sleep instead of spinning) is read
by the GNU OpenMP runtime once, when it is loaded with ``import torch``: it cannot be changed
from inside a process that has imported torch. :func:`passive_wait_env` returns an environment
for child processes with it set. Measured (``benchmarks/busy_machine.py``), passive waiting
keeps a run at 2 threads from collapsing when spinners start beside it (it kept 1/1.4-1/2.5 of
its alone speed, the governor 1/2.2-1/2.4) but costs alone: 125 / 138 steps/s against 216 / 220
at 2 threads on the discriminator / BC stage. The governor needs no environment set before
torch loads and keeps the alone speed, so the policy uses it and not passive waiting.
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
    "available_cores",
    "cgroup_cpu_limit",
    "current_governor",
    "default_num_threads",
    "install_governor",
    "launcher_jobs",
    "other_busy_cores",
    "passive_wait_env",
    "resolve_jobs",
    "tick",
]

log = logging.getLogger(__name__)

#: Default length of the load sample taken by :func:`default_num_threads`, in seconds.
SAMPLE_SECONDS = 0.25

#: How often the governor installed by :func:`apply_thread_policy` looks at the load, in seconds.
GOVERNOR_EVERY = 2.0

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


# ------------------------------------------------------------------------------- the cores
def cgroup_cpu_limit(root: str | os.PathLike = "/sys/fs/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in cores (``quota / period``), ``None`` if none.

    Reads cgroup v2 ``cpu.max`` (``"max 100000"`` = no limit) or cgroup v1
    ``cpu/cpu.cfs_quota_us`` and ``cpu/cpu.cfs_period_us`` (quota ``-1`` = no limit).
    """
    root = Path(root)
    try:
        fields = (root / "cpu.max").read_text().split()
        if len(fields) == 2 and fields[0] != "max":
            quota, period = float(fields[0]), float(fields[1])
            return quota / period if quota > 0 and period > 0 else None
        return None
    except (OSError, ValueError):
        pass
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
    """Cores this process may run on: its CPU set, capped by a cgroup quota (rounded up).

    ``affinity`` defaults to ``os.sched_getaffinity(0)``; ``quota`` to
    :func:`cgroup_cpu_limit` (pass ``None`` for no quota, a number for a given one).
    """
    cpus = len(set(affinity)) if affinity is not None else len(_affinity())
    if quota is True:
        quota = cgroup_cpu_limit()
    if quota is not None and quota is not False:
        cpus = min(cpus, max(1, math.ceil(float(quota) - 1e-9)))
    return max(1, cpus)


# --------------------------------------------------------------------------------- the load
def _read_cpu_times(path: str = "/proc/stat") -> dict[int, tuple[int, int]]:
    """``{cpu: (busy ticks, total ticks)}`` from the per-CPU lines of ``/proc/stat``.

    Busy = user + nice + system + irq + softirq + steal (guest time is inside user);
    idle = idle + iowait.
    """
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


def _busy_between(
    cpus: Iterable[int],
    t0: Mapping[int, tuple[int, int]],
    own0: int,
    t1: Mapping[int, tuple[int, int]],
    own1: int,
) -> float:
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
    per_cpu_ticks = sum(ticks) / len(ticks)  # the sample's length in ticks
    own = max(0, own1 - own0) / per_cpu_ticks
    return max(0.0, busy - own)


def other_busy_cores(
    cpus: Iterable[int] | None = None,
    seconds: float = SAMPLE_SECONDS,
    *,
    read_cpu_times: Callable[[], Mapping[int, tuple[int, int]]] = _read_cpu_times,
    read_own_ticks: Callable[[], int] = _read_own_ticks,
    sleep: Callable[[float], None] = time.sleep,
) -> float:
    """Cores that *other* processes kept busy on ``cpus`` (default: this process's CPU set)
    over a sample of ``seconds``: the busy share of each CPU summed, minus this process's own
    CPU time in the sample. ``0.0`` where ``/proc`` cannot be read (not Linux)."""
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
    """joblib's meaning of ``n_jobs``: ``k >= 1`` jobs, ``-1`` all cores, ``-2`` all but one...

    ``None`` is one job. Anything else is refused with the value named.
    """
    if n_jobs is None:
        return 1
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs == 0:
        raise ValueError(f"hydra.launcher.n_jobs must be a non-zero integer, got {n_jobs!r}")
    if n_jobs > 0:
        return n_jobs
    cores = available_cores() if cores is None else cores
    return max(1, cores + 1 + n_jobs)


def launcher_jobs(hydra_cfg: Any = None) -> int:
    """How many runs a parallel Hydra launcher starts side by side (1 outside a multirun).

    Reads ``hydra.launcher.n_jobs`` (the joblib launcher) when ``hydra.mode`` is ``MULTIRUN``.
    ``hydra_cfg`` is the ``hydra`` node (default: Hydra's current one, if Hydra is running).
    The number of jobs in the sweep is not known inside a job: a sweep shorter than
    ``n_jobs`` still divides the cores by ``n_jobs``.
    """
    if hydra_cfg is None:
        if "hydra" not in sys.modules:  # no Hydra app in this process
            return 1
        try:
            from hydra.core.hydra_config import HydraConfig
        except ImportError:
            return 1
        if not HydraConfig.initialized():
            return 1
        hydra_cfg = HydraConfig.get()
    mode = getattr(hydra_cfg, "mode", None)
    if str(getattr(mode, "name", mode)).upper() != "MULTIRUN":
        return 1
    launcher = getattr(hydra_cfg, "launcher", None)
    n_jobs = launcher.get("n_jobs") if hasattr(launcher, "get") else None
    return resolve_jobs(n_jobs)


# -------------------------------------------------------------------------------- the policy
def _env_thread_cap(environ: Mapping[str, str]) -> int | None:
    value = environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    try:
        cap = int(value)
    except ValueError:
        return None
    return cap if cap >= 1 else None


def default_num_threads(
    jobs: int | None = None,
    *,
    cores: int | None = None,
    busy: float | None = None,
    sample_seconds: float = SAMPLE_SECONDS,
    environ: Mapping[str, str] | None = None,
) -> int:
    """The cores free for this run: ``max(1, min(cores - busy, cores // jobs, OMP_NUM_THREADS))``.

    Args:
        jobs: runs started side by side (default :func:`launcher_jobs`).
        cores: default :func:`available_cores`.
        busy: cores busy with other processes (default: :func:`other_busy_cores` over
            ``sample_seconds``), rounded to the nearest integer.
        environ: where ``OMP_NUM_THREADS`` is read (default ``os.environ``).
    """
    jobs = launcher_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs!r}")
    cores = available_cores() if cores is None else int(cores)
    if busy is None:
        busy = other_busy_cores(seconds=sample_seconds)
    free = cores - int(math.floor(busy + 0.5))
    threads = min(free, cores // jobs)
    cap = _env_thread_cap(os.environ if environ is None else environ)
    if cap is not None:
        threads = min(threads, cap)
    return max(1, threads)


def _check_num_threads(num_threads: Any) -> None:
    if num_threads is not None and (
        isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
    ):
        raise ValueError(
            f"num_threads must be an integer >= 1, or null for the thread policy "
            f"(the cores free for this run); got {num_threads!r}"
        )


def _set_thread_count(num_threads: int | None, jobs: int) -> int:
    """Set torch's thread count to ``num_threads``, or the policy's count when ``None``."""
    if num_threads is None:
        threads = default_num_threads(jobs)
        log.info(
            "thread policy: %d torch thread(s) (%d core(s), %d parallel job(s))",
            threads,
            available_cores(),
            jobs,
        )
    else:
        threads = num_threads
    torch.set_num_threads(threads)
    return threads


def apply_thread_policy(num_threads: int | None, *, jobs: int | None = None) -> int:
    """Set torch's intra-op thread count and return it.

    ``num_threads`` (an integer >= 1) always wins and stays fixed: no governor is installed
    (one installed before is removed). ``None`` applies :func:`default_num_threads` (``jobs``
    defaults to :func:`launcher_jobs`) and installs a process-wide :class:`ThreadGovernor`
    that keeps it up to date: :func:`tick`, called once per step by
    :func:`doi_torchrl.trainers.loop.train_loop`, re-applies the rule every
    :data:`GOVERNOR_EVERY` seconds on the load measured since its last look.
    """
    _check_num_threads(num_threads)
    if num_threads is None:
        governor = ThreadGovernor(None, jobs=jobs)
        install_governor(governor)
        return governor.threads
    install_governor(None)
    return _set_thread_count(num_threads, 1)


class ThreadGovernor:
    """The thread policy kept up to date during a run: :meth:`tick` once per training step.

    :func:`apply_thread_policy` with no explicit count installs one for the process, which the
    module-level :func:`tick` advances (``train_loop`` calls it after every step). At most
    every ``every`` seconds (default :data:`GOVERNOR_EVERY`), :meth:`tick` measures other
    processes' load since its last look (no extra sampling wait: two readings of ``/proc/stat``
    apart by ``every`` seconds, this process's own CPU time subtracted) and sets torch's thread
    count to what :func:`default_num_threads` gives for it. A run that started on an idle
    machine so drops to fewer threads when other processes start, and takes the cores back
    when they end.
    With an explicit ``num_threads`` the count is fixed and :meth:`tick` does nothing.
    ``torch.set_num_threads`` acts on the calling thread's OpenMP settings: call
    :meth:`tick` from the thread that runs the training.
    """

    def __init__(
        self,
        num_threads: int | None,
        *,
        jobs: int | None = None,
        every: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        read_cpu_times: Callable[[], Mapping[int, tuple[int, int]]] = _read_cpu_times,
        read_own_ticks: Callable[[], int] = _read_own_ticks,
    ) -> None:
        every = GOVERNOR_EVERY if every is None else every
        if not every > 0:
            raise ValueError(f"every must be > 0 seconds, got {every!r}")
        _check_num_threads(num_threads)
        self.jobs = launcher_jobs() if jobs is None else int(jobs)
        self.threads = _set_thread_count(num_threads, self.jobs)
        self.fixed = num_threads is not None
        self.every = float(every)
        self._clock, self._read_cpu, self._read_own = clock, read_cpu_times, read_own_ticks
        self._next = clock() + self.every
        self._last = self._reading()
        #: how many times :meth:`tick` changed the thread count (a result computed across a
        #: change did not run at one count: a cache keyed on the count should not keep it)
        self.changes = 0

    def _reading(self) -> tuple[Mapping[int, tuple[int, int]], int] | None:
        try:
            return self._read_cpu(), self._read_own()
        except (OSError, ValueError, IndexError):
            return None

    def tick(self) -> int:
        """Re-apply the policy if ``every`` seconds have passed; return the thread count.

        When not due this is one clock reading and a comparison (no ``/proc`` read).
        """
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
                "thread policy: %d -> %d torch thread(s) (%.1f core(s) busy with other processes)",
                self.threads,
                threads,
                busy,
            )
            torch.set_num_threads(threads)
            self.threads = threads
            self.changes += 1
        return self.threads


#: The process-wide governor :func:`tick` advances (installed by :func:`apply_thread_policy`).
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
    """Advance the process-wide governor (see :meth:`ThreadGovernor.tick`); its thread count,
    or ``None`` when none is installed. Cheap when not due: one clock reading."""
    governor = _governor
    return None if governor is None else governor.tick()


def passive_wait_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``environ`` (default ``os.environ``) with ``OMP_WAIT_POLICY=PASSIVE`` for a
    child process, unless the variable is already set. It takes effect only in a process
    that has not loaded the OpenMP runtime yet (before ``import torch``)."""
    env = dict(os.environ if environ is None else environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return env
