"""Does a training stage collapse when the machine is busy? Alone versus beside busy processes.

The stage: state-discriminator training (``StateDiscriminatorLoss``, BCE + gradient penalty,
128-128 MLP on the 3 projected features) and weighted BC (``WeightedBCLoss``, a 256-256
Tanh-Gaussian actor on the 50-dim SOLO12 observation, 12 actions, 3 skills), at batch 512 with
Adam: the quick preset's sizes, on random data. Each configuration runs in a fresh subprocess
(so ``OMP_WAIT_POLICY`` is read when torch loads), once alone and once beside ``--busy``
processes spinning single-thread Python/numpy loops. The spinners stop by themselves after a
bounded time, or when this script exits, and are killed on the way out in any case.

Configurations: torch's default thread count (``default``) and the thread policy
(``policy``: :func:`doi_torchrl.threads.apply_thread_policy` with no explicit count, applied
in the worker after the spinners have started, so it sees the busy machine). ``--passive``
adds torch's default with ``OMP_WAIT_POLICY=PASSIVE`` set before ``import torch``.

    python benchmarks/busy_machine.py [--steps 300] [--max-seconds 20] [--busy 2] [--passive]
                                      [--configs default,policy,default_passive] [--repeats 1]

Measured on a 2-core CPU (torch 2.13 CPU build, GNU OpenMP; steps/s, state discriminator /
weighted BC), with the 1-minute load average at the start 1.1:

    policy            alone 195 / 168 (2 threads)   busy 93 / 109 (1 thread)   slowdown 2.1 / 1.5
    default, passive  alone  53 / 131 (2 threads)   busy 19 /  31 (2 threads)  slowdown 2.8 / 4.2
    default           busy 1.6 / 2.2 (2 threads): 50-100x below the policy's alone rate

Passive waiting keeps the default from collapsing but costs 3.6x alone on the discriminator and
stays 3-5x below one thread when busy; one thread per free core is what helps.

With ``--repeats N`` each configuration is measured N times alone and N times busy, alternating,
and the fastest run of each is kept: load from processes other than the spinners only ever
slows a run down.

The last line is JSON: steps/s alone and busy per stage and configuration, the thread counts,
``slowdown`` (busy time / alone time, i.e. alone steps/s ÷ busy steps/s; goal ≤ 3 for the
policy) and the load average before and after.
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
while time.monotonic() < end and os.getppid() == parent:
    for _ in range(200):
        x = x * 0.999999 + 1e-6
"""


# ---------------------------------------------------------------------------- the worker
def worker(mode: str, steps: int, max_seconds: float, warmup: int) -> dict:
    """Run both stages in this process and return their steps/s (``mode``: default | policy)."""
    import torch
    from tensordict import TensorDict

    from doi_torchrl.models import make_actor, make_state_discriminator
    from doi_torchrl.objectives import StateDiscriminatorLoss, WeightedBCLoss
    from doi_torchrl.threads import apply_thread_policy, other_busy_cores

    busy_seen = other_busy_cores()
    threads = apply_thread_policy(None) if mode == "policy" else torch.get_num_threads()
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

    rates = {}
    for name, step in zip(STAGES, (disc_step, bc_step), strict=True):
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


# ---------------------------------------------------------------------------- the driver
class Spinners:
    """``n`` single-thread busy processes that stop after ``seconds`` or when we exit."""

    def __init__(self, n: int, seconds: float) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.procs = [
            subprocess.Popen([sys.executable, "-c", SPINNER, str(seconds)], env=env)
            for _ in range(n)
        ]
        atexit.register(self.stop)

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per stage")
    parser.add_argument("--max-seconds", type=float, default=20.0, help="time cap per stage")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps per stage")
    parser.add_argument("--busy", type=int, default=2, help="busy processes beside the run")
    parser.add_argument(
        "--repeats", type=int, default=1, help="alone/busy pairs per configuration (best kept)"
    )
    parser.add_argument("--passive", action="store_true", help="also default + passive wait")
    parser.add_argument(
        "--configs", default=None, help="comma-separated subset (default,policy,default_passive)"
    )
    parser.add_argument("--worker", choices=["default", "policy"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.max_seconds, args.warmup)))
        return
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run atexit: kill the spinners

    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    configs = [("default", "default", base), ("policy", "policy", base)]
    if args.passive or (args.configs and "default_passive" in args.configs):
        configs.append(("default_passive", "default", dict(base, OMP_WAIT_POLICY="PASSIVE")))
    if args.configs:
        wanted = set(args.configs.split(","))
        unknown = wanted - {name for name, _, _ in configs}
        if unknown:
            parser.error(f"--configs: unknown {sorted(unknown)}")
        configs = [c for c in configs if c[0] in wanted]
    load_start = os.getloadavg()
    results = {}
    for name, mode, env in configs:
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
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
