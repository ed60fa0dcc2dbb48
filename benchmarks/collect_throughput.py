"""Throughput of the SOLO12 dataset collection (target: 1 M transitions in <= 5 min).

Runs the offline composition (random / noisy / gait family / expert;
docs/algorithm.md, "Data layout") through
:func:`doi_torchrl.collect.collect_transitions` on one batched ``Solo12Env`` and, in the same
run, the bare env loop (``env.step`` + ``step_mdp`` + ``maybe_reset`` with zero actions, no
recording) on the same number of envs and steps. Prints both rates, their ratio (the cost of
the behaviour policies and the recording) and the projected time for 1 M transitions; the last
line is JSON.

    python benchmarks/collect_throughput.py --num-envs 250 --steps 250
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from doi_torchrl.collect import DEFAULT_CONFIG, collect_transitions, family_members, offline_sources
from doi_torchrl.envs import Solo12Env, TrotGait


def bare_loop(num_envs: int, steps: int, num_threads: int, env_options: dict) -> float:
    env = Solo12Env(num_envs=num_envs, device="cpu", seed=0, num_threads=num_threads, **env_options)
    td = env.reset()
    zeros = torch.zeros(num_envs, 12)
    start = time.perf_counter()
    for _ in range(steps):
        td.set("action", zeros)
        td = env.step(td)
        td = env.maybe_reset(env.step_mdp(td))
    seconds = time.perf_counter() - start
    env.close()
    return seconds


def collect_loop(num_envs: int, steps: int, num_threads: int, env_options: dict) -> float:
    comp = dict(DEFAULT_CONFIG["composition"])
    styles = comp.pop("styles")
    expert_params = comp.pop("expert_params")
    sources = offline_sources(**comp, styles=styles, expert_params=expert_params)
    env = Solo12Env(num_envs=num_envs, device="cpu", seed=0, num_threads=num_threads, **env_options)
    with torch.no_grad():
        result = collect_transitions(
            env,
            sources,
            num_envs * steps,
            family=family_members(comp["heights"], styles),
            make_gait=lambda **p: TrotGait.for_env(env, **p),
            generator=torch.Generator().manual_seed(0),
            progress=True,
            desc="benchmark",
        )
    env.close()
    return result.seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=250)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--num-threads", type=int, default=1)
    args = parser.parse_args()
    env_options = dict(DEFAULT_CONFIG["env_options"])
    n = args.num_envs * args.steps
    t_bare = bare_loop(args.num_envs, args.steps, args.num_threads, env_options)
    t_collect = collect_loop(args.num_envs, args.steps, args.num_threads, env_options)
    rate = n / t_collect
    bare_rate = n / t_bare
    result = {
        "num_envs": args.num_envs,
        "steps": args.steps,
        "num_threads": args.num_threads,
        "transitions": n,
        "collect_transitions_per_s": round(rate, 1),
        "bare_env_transitions_per_s": round(bare_rate, 1),
        "collect_over_bare": round(rate / bare_rate, 3),
        "projected_seconds_1M": round(1e6 / rate, 1),
        "target_seconds_1M": 300.0,
        "meets_target": bool(1e6 / rate <= 300.0),
    }
    print(
        f"collection: {rate:.0f} transitions/s; bare env loop: {bare_rate:.0f}/s "
        f"(ratio {rate / bare_rate:.2f}); 1M transitions in {1e6 / rate / 60:.1f} min"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
