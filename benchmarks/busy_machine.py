"""Does a training stage collapse when the machine is busy? Alone versus beside busy processes.

The stage: state-discriminator training (``StateDiscriminatorLoss``, BCE + gradient penalty,
128-128 MLP on the 3 projected features) and weighted BC (``WeightedBCLoss``, a 256-256
Tanh-Gaussian actor on the 50-dim SOLO12 observation, 12 actions, 3 skills), at batch 512 with
Adam: the quick preset's sizes, on random data. Each configuration runs in a fresh subprocess
(so ``OMP_WAIT_POLICY`` is read when torch loads), alone and beside ``--busy`` processes
spinning single-thread Python/numpy loops. The spinners stop by themselves after a bounded
time, or when this script exits, and are killed on the way out in any case.

Busy from the start (one run alone, one run with the spinners already running): torch's default
thread count (``default``) and the thread policy (``policy``:
:func:`doi_torchrl.threads.apply_thread_policy` with no explicit count, applied in the worker
after the spinners have started, so it sees the busy machine); ``default_passive`` is torch's
default with ``OMP_WAIT_POLICY=PASSIVE`` set before ``import torch``.

Busy from the middle of a run (``adapt``): the worker starts at the policy's count on an idle
machine (2 threads here) and trains through ``doi_torchrl.trainers.loop.train_loop`` (a step
is one discriminator and one BC step) for ``--alone-seconds``, then prints that its alone
phase is done; only then does the driver start the spinners beside it, and the worker trains
``--busy-seconds`` more without being told. ``governed``: the governor ``apply_thread_policy``
installs, ticked by ``train_loop``; ``static``: the start count fixed (the start-time policy
only, as before the governor); ``static_passive`` / ``governed_passive``: the same with
``OMP_WAIT_POLICY=PASSIVE``. Reported: steps/s alone, after the spinners started (all of it,
and from ``--settle`` seconds on), their ratio, the thread counts seen, when the count first
changed, the cores the worker and *other* processes (neither the worker nor the spinners) used
in each phase, and the cost of a governor tick. Before each adapt worker the driver waits (at
most ``--idle-wait`` seconds) for a 1 s sample with less than half a core busy; with
``--repeats N`` it keeps the run with the least other load.

    python benchmarks/busy_machine.py [--steps 300] [--max-seconds 20] [--busy 2] [--passive]
        [--configs default,policy,default_passive,governed,static,static_passive,governed_passive]
        [--repeats 1] [--alone-seconds 8] [--busy-seconds 15] [--settle 4] [--idle-wait 30]

Without ``--configs``: default, policy, governed and static (``--passive`` adds default_passive
and static_passive).

Measured on a 2-core AMD EPYC (torch 2.13 CPU build, GNU OpenMP; steps/s, state discriminator /
weighted BC), with the 1-minute load average at the start 1.1:

    policy            alone 195 / 168 (2 threads)   busy 93 / 109 (1 thread)   slowdown 2.1 / 1.5
    default, passive  alone  53 / 131 (2 threads)   busy 19 /  31 (2 threads)  slowdown 2.8 / 4.2
    default           busy 1.6 / 2.2 (2 threads): 50-100x below the policy's alone rate

Passive waiting keeps the default from collapsing but costs 3.6x alone on the discriminator and
stays 3-5x below one thread when busy; one thread per free core is what helps. (Rerun in one
session with ``--configs policy,default_passive --steps 60 --max-seconds 3``: policy alone 216 /
220, busy 85 / 102, slowdown 2.5 / 2.2; default, passive alone 125 / 138, busy 71 / 80.)

Adapt, on the same machine (``--configs governed,static,static_passive --alone-seconds 5
--busy-seconds 10 --repeats 2 --idle-wait 120``, 2 min; other processes used at most 0.02 cores
in the runs kept; steps/s of one discriminator + one BC step)::

    governed        alone 88.4 (2 thr)  busy 40.9 (2 -> 1 thr 2.8 s after the spinners started;
                                        50.0 from 4 s on)   alone/busy 2.16 (1.77 from 4 s on)
    static          alone 96.6 (2 thr)  busy 20.9 (2 thr)   alone/busy 4.62 (4.68 from 4 s on)
    static_passive  alone 81.0 (2 thr)  busy 57.2 (2 thr)   alone/busy 1.42 (1.32 from 4 s on)

    tick(): 0.06 us with no governor, 0.19 us not due, 0.24 ms due (once per 2 s); a step alone
    takes 11.3 ms

Two more runs of the same configurations: governed 93.0 -> 38.8 (2.40x, first change after
2.6 s), static 78.1 -> 20.1 (3.88x), static_passive 81.8 -> 33.0 (2.48x); and (12 s busy, the
governed run disturbed) static 91.5 -> 10.7 (8.6x; 15x from 4 s on), static_passive 76.5 ->
42.8 (1.8x). The start-time count loses 4-15x when load starts beside it; the governor and
passive waiting stay within the goal of 3x. Passive waiting does as well or better beside the
spinners but costs alone (81-82 steps/s against 78-97 active here, 125 / 138 against 216 / 220
on the single stages above) and must be set before torch loads; the governor keeps the alone
speed and works inside a running process, so it is what the policy uses
(``doi_torchrl/threads.py``, "Limits of the rule").

With ``--repeats N`` each busy-from-the-start configuration is measured N times alone and N
times busy, alternating, and the fastest run of each is kept: load from processes other than
the spinners only ever slows a run down.

The last line is JSON: steps/s alone and busy per stage and configuration, the thread counts,
``slowdown`` (busy time / alone time, i.e. alone steps/s ÷ busy steps/s; goal ≤ 3 for the
policy and for ``governed``), the adapt results under ``"adapt"`` and the load average before
and after.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import signal
import subprocess
import sys
import time

STAGES = ("state_discriminator", "weighted_bc")
OBS, ACT, PROJ, SKILLS, BATCH = 50, 12, 3, 3, 512
HIDDEN, DISC_HIDDEN = (256, 256), (128, 128)
GOAL = 3.0

SPINNER = """
import os, sys, time
import numpy as np
end = time.monotonic() + float(sys.argv[1])
parent = os.getppid()
x = np.ones(64)
print("spinning", flush=True)
while time.monotonic() < end and os.getppid() == parent:
    for _ in range(200):
        x = x * 0.999999 + 1e-6
"""


# ---------------------------------------------------------------------------- the worker
def make_steps() -> dict:
    """The two stages' training steps on random data: ``{stage name: step()}``."""
    import torch
    from tensordict import TensorDict

    from doi_torchrl.models import make_actor, make_state_discriminator
    from doi_torchrl.objectives import StateDiscriminatorLoss, WeightedBCLoss

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    n_expert, n_offline = 20_000, 100_000
    expert_feats = torch.randn(n_expert, PROJ) + 0.5
    offline_feats = torch.randn(n_offline, PROJ)
    obs = torch.randn(n_offline, OBS)
    action = torch.rand(n_offline, ACT) * 1.8 - 0.9
    skill = torch.nn.functional.one_hot(torch.randint(SKILLS, (n_offline,)), SKILLS).float()
    weight = torch.rand(n_offline, 1) * 2

    disc_loss = StateDiscriminatorLoss(make_state_discriminator(PROJ, hidden=DISC_HIDDEN))
    disc_opt = torch.optim.Adam(disc_loss.parameters(), lr=3e-4)

    def disc_step() -> None:
        ie = torch.randint(n_expert, (BATCH,), generator=gen)
        io = torch.randint(n_offline, (BATCH,), generator=gen)
        td = TensorDict(
            {
                "expert": {"expert_features": expert_feats[ie]},
                "offline": {"expert_features": offline_feats[io]},
            },
            [BATCH],
        )
        loss = disc_loss(td)["loss_discriminator"]
        disc_opt.zero_grad(set_to_none=True)
        loss.backward()
        disc_opt.step()

    bc_loss = WeightedBCLoss(make_actor(OBS, ACT, SKILLS, hidden=HIDDEN))
    bc_opt = torch.optim.Adam(bc_loss.parameters(), lr=3e-4)

    def bc_step() -> None:
        i = torch.randint(n_offline, (BATCH,), generator=gen)
        td = TensorDict(
            {"observation": obs[i], "skill": skill[i], "action": action[i], "weight": weight[i]},
            [BATCH],
        )
        loss = bc_loss(td)["loss_actor"]
        bc_opt.zero_grad(set_to_none=True)
        loss.backward()
        bc_opt.step()

    return dict(zip(STAGES, (disc_step, bc_step), strict=True))


def worker(mode: str, steps: int, max_seconds: float, warmup: int) -> dict:
    """Run both stages in this process and return their steps/s (``mode``: default | policy)."""
    import torch

    from doi_torchrl.threads import apply_thread_policy, other_busy_cores

    busy_seen = other_busy_cores()
    threads = apply_thread_policy(None) if mode == "policy" else torch.get_num_threads()
    rates = {}
    for name, step in make_steps().items():
        for _ in range(warmup):
            step()
        done, t0 = 0, time.perf_counter()
        while done < steps and time.perf_counter() - t0 < max_seconds:
            step()
            done += 1
        rates[name] = done / (time.perf_counter() - t0)
    return {
        "threads": threads,
        "other_busy_cores": round(busy_seen, 2),
        "steps_per_s": rates,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }


class _Stop(Exception):
    """Ends the adapt worker's ``train_loop`` when its time is up."""


def tick_cost(calls: int = 20_000) -> dict:
    """Seconds per call of :func:`doi_torchrl.threads.tick`: with no governor, with one that is
    not due (a clock comparison) and with one due at every call (the ``/proc`` and cgroup reads
    and the rule; ``OMP_NUM_THREADS=1`` meanwhile, so that the count, and torch, stay put).
    Measured after the timed phases."""
    import logging

    import torch

    from doi_torchrl import threads

    def per_call(n: int) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            threads.tick()
        return (time.perf_counter() - t0) / n

    count, cap = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    logging.getLogger(threads.__name__).setLevel(logging.WARNING)
    before = threads.install_governor(None)
    cost = {"none": per_call(calls)}
    threads.install_governor(threads.ThreadGovernor(None, every=3600.0))
    cost["not_due"] = per_call(calls)
    os.environ["OMP_NUM_THREADS"] = "1"
    threads.install_governor(threads.ThreadGovernor(None, every=1e-9))
    cost["due"] = per_call(500)
    if cap is None:
        del os.environ["OMP_NUM_THREADS"]
    else:
        os.environ["OMP_NUM_THREADS"] = cap
    threads.install_governor(before)
    torch.set_num_threads(count)
    return cost


def adapt_worker(governed: bool, alone_seconds: float, busy_seconds: float, warmup: int) -> dict:
    """Train alone for ``alone_seconds``, print ``ALONE_DONE``, train ``busy_seconds`` more.

    One step is one state-discriminator and one weighted-BC step, run by the package's
    ``train_loop`` (which ticks the thread governor). The run starts at the count the thread
    policy gives on an idle machine (all cores), whatever else runs at that moment, so that
    the scenario is the same on a shared machine: ``governed`` with the governor that
    :func:`doi_torchrl.threads.apply_thread_policy` installs, otherwise with that count fixed
    (the start-time policy only, as before the governor). The worker is not told whether
    anything starts beside it: the driver starts the spinners when it reads ``ALONE_DONE``.
    """
    import logging

    import torch

    from doi_torchrl import threads
    from doi_torchrl.trainers.loop import train_loop

    logging.basicConfig(level=logging.INFO, format="  worker: %(message)s")  # the governor's log
    start = threads.default_num_threads(1, busy=0.0)  # the policy alone
    if governed:
        policy = threads.apply_thread_policy(None)
        threads.current_governor().threads = start
        torch.set_num_threads(start)
    else:
        policy = start
        threads.apply_thread_policy(start)
    steps = make_steps()
    for _ in range(warmup):
        for step in steps.values():
            step()
    times, counts = [], []
    t0 = time.monotonic()
    print("ALONE_START", flush=True)
    state = {"alone_done": None}

    def update(_: int) -> dict:
        for step in steps.values():
            step()
        now = time.monotonic()
        times.append(now)
        counts.append(torch.get_num_threads())
        if state["alone_done"] is None and now - t0 >= alone_seconds:
            state["alone_done"] = now
            print("ALONE_DONE", flush=True)
        elif state["alone_done"] is not None and now - state["alone_done"] >= busy_seconds:
            raise _Stop
        return {}

    try:
        train_loop(update, 10**9, progress=False, log_every=10**9)
    except _Stop:
        print("BUSY_DONE", flush=True)
    governor = threads.current_governor()
    return {
        "start_threads": start,
        "policy_start_threads": policy,
        "t0": t0,
        "times": times,
        "threads": counts,
        "changes": None if governor is None else governor.changes,
        "tick_cost_s": tick_cost() if governed else None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }


# ---------------------------------------------------------------------------- the driver
class Spinners:
    """``n`` single-thread busy processes that stop after ``seconds`` or when we exit."""

    def __init__(self, n: int, seconds: float) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.procs = [
            subprocess.Popen(
                [sys.executable, "-c", SPINNER, str(seconds)],
                env=env,
                stdout=subprocess.PIPE,
                text=True,
            )
            for _ in range(n)
        ]
        atexit.register(self.stop)

    def wait_spinning(self) -> None:
        """Return once every spinner has entered its loop."""
        for p in self.procs:
            p.stdout.readline()

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
            p.stdout.close()
        self.procs = []


def run_worker(mode: str, env: dict[str, str], args: argparse.Namespace) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", mode]
    cmd += ["--steps", str(args.steps), "--max-seconds", str(args.max_seconds)]
    cmd += ["--warmup", str(args.warmup)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _best(a: dict | None, b: dict) -> dict:
    """Per stage, the faster of two runs (other load on the machine only ever slows a run)."""
    if a is None:
        return b
    rates = {s: max(a["steps_per_s"][s], b["steps_per_s"][s]) for s in STAGES}
    return {**b, "steps_per_s": rates, "threads_seen": sorted({*a["threads_seen"], b["threads"]})}


def measure(mode: str, env: dict[str, str], args: argparse.Namespace) -> dict:
    alone = busy = None
    for _ in range(args.repeats):
        run = run_worker(mode, env, args)
        alone = _best(alone, {**run, "threads_seen": [run["threads"]]})
        # bound: worker start-up (imports) + both stages with warm-up, and a margin
        spinners = Spinners(args.busy, seconds=2 * args.max_seconds + 120)
        try:
            time.sleep(1.0)  # the spinners are running before the worker samples the load
            run = run_worker(mode, env, args)
        finally:
            spinners.stop()
        busy = _best(busy, {**run, "threads_seen": [run["threads"]]})
    slowdown = {
        s: round(alone["steps_per_s"][s] / max(busy["steps_per_s"][s], 1e-9), 2) for s in STAGES
    }
    return {"alone": alone, "busy": busy, "slowdown": slowdown}


def _reading(pids: list[int]) -> tuple:
    """``/proc/stat`` and the CPU ticks used so far by each of ``pids`` (worker first)."""
    from doi_torchrl.threads import _read_cpu_times, _read_own_ticks

    return _read_cpu_times(), [_read_own_ticks(f"/proc/{pid}/stat") for pid in pids]


def _cores(start: tuple, end: tuple) -> tuple[float, float]:
    """Between two :func:`_reading` s: the cores the worker used, and the cores processes other
    than the ones read (the worker, the spinners) kept busy: the load this benchmark does not
    control."""
    from doi_torchrl.threads import _busy_between

    cpus = os.sched_getaffinity(0)
    background = _busy_between(cpus, start[0], sum(start[1]), end[0], sum(end[1]))
    all_busy = _busy_between(cpus, start[0], 0, end[0], 0)
    with_worker = _busy_between(cpus, start[0], start[1][0], end[0], end[1][0])
    return all_busy - with_worker, background


def run_adapt(governed: bool, env: dict[str, str], args: argparse.Namespace) -> dict:
    """One adapt worker: alone, then beside ``--busy`` spinners started once it says its alone
    phase is done. Steps/s alone, after the spinners started, and from ``--settle`` seconds
    after that; the thread counts seen in each phase, when the count first changed, and the
    cores the worker and other processes used in each phase."""
    from doi_torchrl.threads import other_busy_cores

    deadline = time.monotonic() + args.idle_wait
    while other_busy_cores(seconds=1.0) >= 0.5 and time.monotonic() < deadline:
        pass  # "alone" means alone: wait (a bounded time) for other load to end
    cmd = [sys.executable, os.path.abspath(__file__), "--worker"]
    cmd += ["adapt-governed" if governed else "adapt-static", "--warmup", str(args.warmup)]
    cmd += ["--alone-seconds", str(args.alone_seconds)]
    cmd += ["--busy-seconds", str(args.busy_seconds)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    spinners, marks = None, {}
    try:
        for line in proc.stdout:
            if line.startswith("ALONE_START"):
                marks["alone"] = _reading([proc.pid])
            elif line.startswith("ALONE_DONE"):
                marks["alone_done"] = _reading([proc.pid])
                spinners = Spinners(args.busy, seconds=args.busy_seconds + 120)
                spinners.wait_spinning()
                t_busy = time.monotonic()
                pids = [proc.pid] + [p.pid for p in spinners.procs]
                marks["busy"] = _reading(pids)
            elif line.startswith("BUSY_DONE"):
                marks["busy_done"] = _reading(pids)
                spinners.stop()  # the tick costs the worker measures next need no spinners
                break
        out = proc.stdout.read()
        if proc.wait() != 0 or len(marks) != 4:
            raise RuntimeError(f"adapt worker failed (exit {proc.returncode})")
    finally:
        if spinners is not None:
            spinners.stop()
        if proc.poll() is None:
            proc.kill()
    run = json.loads(out.strip().splitlines()[-1])
    worker_alone, background_alone = _cores(marks["alone"], marks["alone_done"])
    worker_busy, background_busy = _cores(marks["busy"], marks["busy_done"])
    times, counts, t0 = run["times"], run["threads"], run["t0"]
    alone_end = next(t for t in times if t - t0 >= args.alone_seconds)

    def window(lo: float, hi: float) -> tuple[float, list[int]]:
        idx = [i for i, t in enumerate(times) if lo < t <= hi]
        rate = len(idx) / (hi - lo) if hi > lo else float("nan")
        return rate, sorted({counts[i] for i in idx})

    end = times[-1]
    alone, thr_alone = window(t0, alone_end)
    busy, thr_busy = window(t_busy, end)
    settled, thr_settled = window(t_busy + args.settle, end)
    first_change = next(
        (t - t_busy for t, c in zip(times, counts, strict=True) if t > t_busy and c != counts[0]),
        None,
    )
    return {
        "start_threads": run["start_threads"],
        "policy_start_threads": run["policy_start_threads"],
        "worker_cores_alone": round(worker_alone, 2),
        "worker_cores_busy": round(worker_busy, 2),
        "background_cores_alone": round(background_alone, 2),
        "background_cores_busy": round(background_busy, 2),
        "steps_per_s_alone": round(alone, 2),
        "steps_per_s_busy": round(busy, 2),
        "steps_per_s_settled": round(settled, 2),
        "slowdown": round(alone / max(busy, 1e-9), 2),
        "slowdown_settled": round(alone / max(settled, 1e-9), 2),
        "threads_alone": thr_alone,
        "threads_busy": thr_busy,
        "threads_settled": thr_settled,
        "first_change_after_s": None if first_change is None else round(first_change, 2),
        "changes": run["changes"],
        "tick_cost_s": run["tick_cost_s"],
        "omp_wait_policy": run["omp_wait_policy"],
    }


ADAPT = ("governed", "static", "static_passive", "governed_passive")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per stage")
    parser.add_argument("--max-seconds", type=float, default=20.0, help="time cap per stage")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps per stage")
    parser.add_argument("--busy", type=int, default=2, help="busy processes beside the run")
    parser.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="alone/busy pairs per configuration (best kept; adapt: the least other load)",
    )
    parser.add_argument("--passive", action="store_true", help="also default + passive wait")
    parser.add_argument(
        "--configs",
        default=None,
        help="comma-separated subset of default,policy,default_passive,governed,static,"
        "static_passive,governed_passive",
    )
    parser.add_argument(
        "--alone-seconds", type=float, default=8.0, help="adapt: seconds alone before spinners"
    )
    parser.add_argument(
        "--busy-seconds", type=float, default=15.0, help="adapt: seconds beside the spinners"
    )
    parser.add_argument(
        "--idle-wait",
        type=float,
        default=30.0,
        help="adapt: at most this many seconds to wait for an idle machine before a worker",
    )
    parser.add_argument(
        "--settle",
        type=float,
        default=4.0,
        help="adapt: seconds after the spinners start left out of the settled rate",
    )
    parser.add_argument(
        "--worker",
        choices=["default", "policy", "adapt-governed", "adapt-static"],
        help=argparse.SUPPRESS,
    )
    args = parser.parse_args()
    if args.worker in ("adapt-governed", "adapt-static"):
        governed = args.worker == "adapt-governed"
        run = adapt_worker(governed, args.alone_seconds, args.busy_seconds, args.warmup)
        print(json.dumps(run))
        return
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.max_seconds, args.warmup)))
        return
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run atexit: kill the spinners

    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    configs = [("default", "default", base), ("policy", "policy", base)]
    passive = dict(base, OMP_WAIT_POLICY="PASSIVE")
    configs.append(("default_passive", "default", passive))
    configs += [("governed", "adapt", base), ("static", "adapt", base)]
    configs += [("static_passive", "adapt", passive), ("governed_passive", "adapt", passive)]
    if args.configs:
        wanted = set(args.configs.split(","))
        unknown = wanted - {name for name, _, _ in configs}
        if unknown:
            parser.error(f"--configs: unknown {sorted(unknown)}")
    else:  # the default set
        wanted = {"default", "policy", "governed", "static"}
        if args.passive:
            wanted |= {"default_passive", "static_passive"}
    configs = [c for c in configs if c[0] in wanted]
    load_start = os.getloadavg()
    results, adapt = {}, {}
    for name, mode, env in configs:
        if mode == "adapt":
            runs = [run_adapt(name.startswith("governed"), env, args) for _ in range(args.repeats)]
            # the run the least disturbed by load this benchmark does not control
            r = adapt[name] = min(
                runs, key=lambda x: x["background_cores_alone"] + x["background_cores_busy"]
            )
            r["repeats"] = len(runs)
            print(
                f"{name:16s} alone {r['steps_per_s_alone']:7.1f} steps/s ({r['threads_alone']} "
                f"thr)   busy {r['steps_per_s_busy']:7.1f} steps/s ({r['threads_busy']} thr; "
                f"after {args.settle:g} s {r['steps_per_s_settled']:.1f}, "
                f"{r['threads_settled']} thr)   alone/busy {r['slowdown']:6.2f}x "
                f"(settled {r['slowdown_settled']:.2f}x), first change "
                f"{r['first_change_after_s']} s after the spinners started; worker "
                f"{r['worker_cores_alone']:.2f} / {r['worker_cores_busy']:.2f} cores, other "
                f"load {r['background_cores_alone']:.2f} / {r['background_cores_busy']:.2f}",
                flush=True,
            )
            continue
        r = results[name] = measure(mode, env, args)
        for s in STAGES:
            print(
                f"{name:16s} {s:20s} alone {r['alone']['steps_per_s'][s]:8.1f} steps/s "
                f"({r['alone']['threads_seen']} thr)   busy {r['busy']['steps_per_s'][s]:8.1f} "
                f"steps/s ({r['busy']['threads_seen']} thr)   slowdown {r['slowdown'][s]:6.2f}x",
                flush=True,
            )
    policy_worst = max(results["policy"]["slowdown"].values()) if "policy" in results else None
    summary = {
        "cores": len(os.sched_getaffinity(0)),
        "busy_processes": args.busy,
        "batch": BATCH,
        "steps": args.steps,
        "loadavg_start": [round(x, 2) for x in load_start],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        **{
            name: {
                "threads_alone": r["alone"]["threads_seen"],
                "threads_busy": r["busy"]["threads_seen"],
                "other_busy_cores_alone": r["alone"]["other_busy_cores"],
                "other_busy_cores_busy": r["busy"]["other_busy_cores"],
                "steps_per_s_alone": {s: round(v, 2) for s, v in r["alone"]["steps_per_s"].items()},
                "steps_per_s_busy": {s: round(v, 2) for s, v in r["busy"]["steps_per_s"].items()},
                "slowdown": r["slowdown"],
            }
            for name, r in results.items()
        },
        "policy_max_slowdown": policy_worst,
        "policy_within_goal": None if policy_worst is None else policy_worst <= GOAL,
        "adapt": {
            "alone_seconds": args.alone_seconds,
            "busy_seconds": args.busy_seconds,
            "settle_seconds": args.settle,
            **adapt,
        },
    }
    if "governed" in adapt:
        summary["governed_within_goal"] = adapt["governed"]["slowdown"] <= GOAL
        cost = adapt["governed"]["tick_cost_s"]
        alone_step = 1.0 / adapt["governed"]["steps_per_s_alone"]
        print(
            f"tick(): {cost['none'] * 1e9:.0f} ns with no governor, {cost['not_due'] * 1e9:.0f} ns "
            f"not due, {cost['due'] * 1e6:.0f} us due; a step alone takes {alone_step * 1e3:.1f} "
            f"ms (not due: {cost['not_due'] / alone_step:.1e} of a step)",
            flush=True,
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
