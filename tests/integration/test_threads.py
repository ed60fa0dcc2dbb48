"""The CPU thread policy: cores, load sample, launcher jobs, explicit counts, the governor."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from omegaconf import OmegaConf

from doi_torchrl import threads
from doi_torchrl.threads import (
    apply_thread_policy,
    available_cores,
    cgroup_cpu_limit,
    default_num_threads,
    launcher_jobs,
    other_busy_cores,
    resolve_jobs,
)

SRC = str(Path(__file__).resolve().parents[2] / "src")
SPIN = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pass
"""


@pytest.fixture
def torch_threads():
    """Restore torch's thread count and the process-wide governor after the test."""
    before, governor = torch.get_num_threads(), threads.current_governor()
    yield
    torch.set_num_threads(before)
    threads.install_governor(governor)


# ------------------------------------------------------------------------------------ cores
def test_available_cores_is_the_cpu_set_capped_by_the_quota():
    assert available_cores(range(8), quota=None) == 8
    assert available_cores({0, 2, 5}, quota=None) == 3
    assert available_cores(range(8), quota=1.5) == 2  # 150% of a core: two may run
    assert available_cores(range(8), quota=0.3) == 1
    assert available_cores(range(2), quota=4.0) == 2
    assert available_cores(quota=None) == len(os.sched_getaffinity(0))


def test_cgroup_cpu_limit_reads_v2_and_v1(tmp_path):
    assert cgroup_cpu_limit(tmp_path) is None  # no files: no limit
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cgroup_cpu_limit(tmp_path) is None
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert cgroup_cpu_limit(tmp_path) == pytest.approx(1.5)

    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert cgroup_cpu_limit(v1) is None
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("300000\n")
    assert cgroup_cpu_limit(v1) == pytest.approx(3.0)


# ------------------------------------------------------------------------------------- load
def test_other_busy_cores_sums_the_cpu_set_and_subtracts_this_process():
    samples = iter(
        [
            {0: (100, 1000), 1: (50, 1000), 2: (0, 1000)},
            {0: (125, 1025), 1: (60, 1025), 2: (25, 1025)},  # cpu 2 is outside the set
        ]
    )
    own = iter([40, 45])  # this process used 5 of the 25 ticks
    slept = []
    busy = other_busy_cores(
        {0, 1},
        0.25,
        read_cpu_times=lambda: next(samples),
        read_own_ticks=lambda: next(own),
        sleep=slept.append,
    )
    assert slept == [0.25]
    assert busy == pytest.approx(1.0 + 0.4 - 0.2)


def test_other_busy_cores_is_never_negative_and_zero_without_proc():
    samples = iter([{0: (0, 0)}, {0: (5, 25)}])
    own = iter([0, 25])  # ticks of several own threads: more than the machine's busy time
    assert (
        other_busy_cores(
            {0}, 0, read_cpu_times=lambda: next(samples), read_own_ticks=lambda: next(own)
        )
        == 0.0
    )

    def missing():
        raise FileNotFoundError("/proc/stat")

    assert other_busy_cores({0}, 0, read_cpu_times=missing, sleep=lambda s: None) == 0.0


def test_proc_readers_on_this_machine():
    times = threads._read_cpu_times()
    assert set(os.sched_getaffinity(0)) <= set(times)
    assert all(0 <= busy <= total for busy, total in times.values())
    before = threads._read_own_ticks()
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass
    assert threads._read_own_ticks() - before >= 0.2 * os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------------- launchers
def test_resolve_jobs_follows_joblib():
    assert resolve_jobs(None) == 1
    assert resolve_jobs(3) == 3
    assert resolve_jobs(-1, cores=4) == 4
    assert resolve_jobs(-2, cores=4) == 3
    assert resolve_jobs(-9, cores=4) == 1
    for bad in (0, "2", 1.5, True):
        with pytest.raises(ValueError, match="hydra.launcher.n_jobs must be a non-zero integer"):
            resolve_jobs(bad)


def test_launcher_jobs_reads_n_jobs_in_a_multirun():
    from hydra.types import RunMode

    joblib = OmegaConf.create({"mode": "MULTIRUN", "launcher": {"n_jobs": 2}})
    assert launcher_jobs(joblib) == 2
    assert launcher_jobs(SimpleNamespace(mode=RunMode.MULTIRUN, launcher=joblib.launcher)) == 2
    assert launcher_jobs(OmegaConf.create({"mode": "RUN", "launcher": {"n_jobs": 2}})) == 1
    basic = OmegaConf.create({"mode": "MULTIRUN", "launcher": {"_target_": "basic"}})
    assert launcher_jobs(basic) == 1
    assert launcher_jobs() == 1  # no Hydra app running in the test process


# ---------------------------------------------------------------------------------- policy
@pytest.mark.parametrize(
    ("cores", "busy", "jobs", "env", "expected"),
    [
        (8, 0.0, 1, {}, 8),
        (8, 2.4, 1, {}, 6),  # busy rounds to the nearest core
        (8, 2.6, 1, {}, 5),
        (8, 20.0, 1, {}, 1),  # never below one thread
        (2, 2.0, 1, {}, 1),
        (8, 0.0, 3, {}, 2),  # cores // jobs before the siblings start
        (8, 5.0, 2, {}, 3),  # the siblings are busy: what is free
        (8, 0.0, 1, {"OMP_NUM_THREADS": "2"}, 2),  # a cap set for this process
        (8, 0.0, 1, {"OMP_NUM_THREADS": "4,2"}, 4),
        (8, 0.0, 1, {"OMP_NUM_THREADS": "many"}, 8),  # not a number: ignored
        (2, 0.0, 1, {"OMP_NUM_THREADS": "16"}, 2),  # a cap, never more than free
    ],
)
def test_default_num_threads(cores, busy, jobs, env, expected):
    assert default_num_threads(jobs, cores=cores, busy=busy, environ=env) == expected


def test_default_num_threads_refuses_zero_jobs():
    with pytest.raises(ValueError, match="jobs must be >= 1, got 0"):
        default_num_threads(0, cores=2, busy=0.0, environ={})


def test_apply_thread_policy_sets_torch(monkeypatch, torch_threads):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    monkeypatch.setattr(threads, "other_busy_cores", lambda seconds: 1.0)
    assert apply_thread_policy(None) == 3
    assert torch.get_num_threads() == 3
    assert apply_thread_policy(None, jobs=4) == 1
    assert torch.get_num_threads() == 1
    assert apply_thread_policy(2) == 2  # explicit always wins, even above the free cores
    assert torch.get_num_threads() == 2
    assert apply_thread_policy(7, jobs=4) == 7
    assert torch.get_num_threads() == 7


@pytest.mark.parametrize("bad", [0, -1, "2", 1.5, True])
def test_apply_thread_policy_refuses_bad_counts(bad, torch_threads):
    before = torch.get_num_threads()
    with pytest.raises(ValueError, match=r"num_threads must be an integer >= 1, or null"):
        apply_thread_policy(bad)
    assert torch.get_num_threads() == before


# ------------------------------------------------------------------- real processes
def _spinners(n: int, cpus: set[int], seconds: float = 30.0) -> list[subprocess.Popen]:
    procs = []
    for _ in range(n):
        p = subprocess.Popen([sys.executable, "-c", SPIN, str(seconds)])
        os.sched_setaffinity(p.pid, cpus)
        procs.append(p)
    return procs


def test_policy_beside_busy_processes_in_a_subprocess():
    """Two single-thread spinners on this process's CPU set: the load sample sees them, and a
    fresh process applying the policy leaves their cores to them."""
    cpus = set(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs two CPUs")
    pair = set(sorted(cpus)[:2])
    procs = _spinners(2, pair)
    try:
        time.sleep(0.5)
        assert other_busy_cores(pair, 0.5) >= 1.5
        code = (
            "import os, torch\n"
            f"os.sched_setaffinity(0, {pair!r})\n"
            "from doi_torchrl.threads import apply_thread_policy\n"
            "n = apply_thread_policy(None)\n"
            "print(n, torch.get_num_threads())\n"
        )
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        env["PYTHONPATH"] = SRC
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == ["1", "1"]
    finally:
        for p in procs:
            p.kill()
            p.wait()


class _FakeMachine:
    """A clock and ``/proc`` readings on CPUs 0-1: ``run(seconds, other, own)`` advances them."""

    def __init__(self) -> None:
        self.now, self.busy, self.total, self.own = 0.0, [0, 0], [0, 0], 0

    def run(self, seconds: float, other: float, own: float) -> None:
        ticks = int(seconds * 100)
        share = min(2.0, other + own) / 2  # per-CPU busy share
        for c in (0, 1):
            self.busy[c] += int(share * ticks)
            self.total[c] += ticks
        self.own += int(own * ticks)
        self.now += seconds

    def cpu_times(self):
        return {c: (self.busy[c], self.total[c]) for c in (0, 1)}


def _idle_two_cores(monkeypatch) -> None:
    """The policy on a fake idle 2-core machine (CPUs 0-1, no OMP_NUM_THREADS cap)."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    monkeypatch.setattr(threads, "_affinity", lambda: {0, 1})
    monkeypatch.setattr(threads, "other_busy_cores", lambda seconds: 0.0)


def _policy_governor(m: _FakeMachine, every: float) -> threads.ThreadGovernor:
    """A governor of the policy (no explicit count, one job) reading the fake machine ``m``."""
    return threads.ThreadGovernor(
        None,
        jobs=1,
        every=every,
        clock=lambda: m.now,
        read_cpu_times=m.cpu_times,
        read_own_ticks=lambda: m.own,
    )


def test_thread_governor_follows_the_load(monkeypatch, torch_threads):
    _idle_two_cores(monkeypatch)  # idle at the start
    m = _FakeMachine()
    gov = _policy_governor(m, every=10.0)
    assert gov.threads == 2 and torch.get_num_threads() == 2
    m.run(5, other=2.0, own=0.7)  # two busy processes start
    assert gov.tick() == 2  # not yet time to look
    m.run(6, other=2.0, own=0.7)
    assert gov.tick() == 1 and torch.get_num_threads() == 1
    m.run(11, other=2.0, own=0.67)
    assert gov.tick() == 1
    m.run(11, other=0.0, own=1.0)  # they end: the cores come back
    assert gov.tick() == 2 and torch.get_num_threads() == 2


def test_thread_governor_keeps_an_explicit_count(monkeypatch, torch_threads):
    m = _FakeMachine()
    gov = threads.ThreadGovernor(
        3, every=1.0, clock=lambda: m.now, read_cpu_times=m.cpu_times, read_own_ticks=lambda: 0
    )
    m.run(5, other=2.0, own=0.0)
    assert gov.tick() == 3 and torch.get_num_threads() == 3
    with pytest.raises(ValueError, match="every must be > 0 seconds"):
        threads.ThreadGovernor(None, every=0)


# ------------------------------------------------------- the governor in the training loop
def test_train_loop_ticks_the_installed_governor(monkeypatch, torch_threads):
    from doi_torchrl.trainers.loop import train_loop

    _idle_two_cores(monkeypatch)
    m = _FakeMachine()
    gov = _policy_governor(m, every=2.0)
    threads.install_governor(gov)
    assert torch.get_num_threads() == 2
    seen = []

    def update(step):  # one simulated second per step; two busy processes in seconds 4-10
        other = 2.0 if 4 <= step < 10 else 0.0
        m.run(1.0, other=other, own=1.0 if other == 0 else 0.7)
        seen.append(torch.get_num_threads())
        return {"loss_x": torch.tensor(0.0)}

    train_loop(update, 14, progress=False)
    # a tick after every step, due at 2, 4, 6, ... simulated seconds: the load seen in [4, 6)
    # drops the count at the tick after step 5, the idle [10, 12) brings it back after step 11
    assert seen == [2] * 6 + [1] * 6 + [2] * 2
    assert gov.changes == 2


def test_an_explicit_count_installs_no_governor(monkeypatch, torch_threads):
    from doi_torchrl.trainers.loop import train_loop

    _idle_two_cores(monkeypatch)
    assert apply_thread_policy(None) == 2
    policy = threads.current_governor()
    assert isinstance(policy, threads.ThreadGovernor) and not policy.fixed
    m = _FakeMachine()  # a governor that would drop to one thread at its first tick
    threads.install_governor(_policy_governor(m, every=1.0))
    with pytest.raises(ValueError, match="num_threads must be an integer"):
        apply_thread_policy(0)
    assert threads.current_governor() is not None  # a refused count changes nothing

    assert apply_thread_policy(2) == 2
    assert threads.current_governor() is None and threads.tick() is None

    def update(step):
        m.run(5.0, other=2.0, own=0.5)  # a busy machine: a governor would go to one thread
        return {"loss_x": torch.tensor(0.0)}

    train_loop(update, 5, progress=False)
    assert torch.get_num_threads() == 2


def test_a_tick_that_is_not_due_reads_nothing(monkeypatch, torch_threads):
    _idle_two_cores(monkeypatch)
    m = _FakeMachine()
    reads = {"cpu": 0, "own": 0}

    def cpu_times():
        reads["cpu"] += 1
        return m.cpu_times()

    def own_ticks():
        reads["own"] += 1
        return m.own

    gov = threads.ThreadGovernor(
        None,
        jobs=1,
        every=2.0,
        clock=lambda: m.now,
        read_cpu_times=cpu_times,
        read_own_ticks=own_ticks,
    )
    threads.install_governor(gov)
    assert reads == {"cpu": 1, "own": 1}  # the first reading, when it is made
    for _ in range(1000):
        m.now += 0.001
        assert threads.tick() == 2
    assert reads == {"cpu": 1, "own": 1}
    m.now += 1.0
    threads.tick()
    assert reads == {"cpu": 2, "own": 2}  # due: one reading
