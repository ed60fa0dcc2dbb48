"""Control steps per second of the SOLO12 envs, all measured in one run.

- ``solo12_env``: ``Solo12Env(num_envs=16)`` stepped with ``env.rollout`` (TorchRL's loop:
  step, step_mdp, auto-reset), counting 16 control steps per batched step;
- ``raw_mujoco``: a plain ``mujoco.mj_step`` loop on one ``MjData`` of the same model, 4
  substeps per control step, ctrl written from the same kind of actions;
- ``dmcontrol_wrapper``: TorchRL's ``DMControlWrapper(solo12.load("walk"))`` stepped with
  ``env.rollout``.

All three apply small random actions (N(0, 0.1^2), clipped) around the stance, so the robots stand
on their four feet and the contact load is the same. The last line printed is JSON with the
figures and ``ratio_vs_raw_mujoco``, ``ratio_vs_dmcontrol_wrapper`` (targets: >= 0.7 and >= 3).

Usage: python benchmarks/env_throughput.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import DMControlWrapper

from doi_torchrl.envs import Solo12Env, solo12
from doi_torchrl.envs._model import build_model, stance_qpos

torch.set_num_threads(1)


class NoisePolicy(TensorDictModuleBase):
    """Writes N(0, std^2) actions, clipped to [-1, 1], of the env's action shape."""

    def __init__(self, shape: tuple[int, ...], std: float = 0.1, seed: int = 0) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [], ["action"]
        self.shape, self.std = shape, std
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        a = torch.randn(self.shape, generator=self.gen) * self.std
        td.set("action", a.clamp(-1, 1).to(torch.float32 if len(self.shape) > 1 else torch.float64))
        return td


def bench_solo12_env(steps: int, num_envs: int = 16) -> float:
    env = Solo12Env(num_envs=num_envs, device="cpu", seed=0)
    policy = NoisePolicy((num_envs, 12))
    env.rollout(10, policy, break_when_any_done=False)  # warm-up
    t0 = time.perf_counter()
    env.rollout(steps, policy, break_when_any_done=False)
    return steps * num_envs / (time.perf_counter() - t0)


def bench_raw_mujoco(steps: int) -> float:
    model = build_model()
    data = mujoco.MjData(model)
    qpos0 = stance_qpos(0.8)
    data.qpos[:] = qpos0
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0, 0.1, size=(steps, 12)), -1, 1)
    stance = qpos0[7:]
    t0 = time.perf_counter()
    for t in range(steps):
        data.ctrl[:] = stance + 1.5 * actions[t]
        for _ in range(4):
            mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - t0)


def bench_dmcontrol_wrapper(steps: int) -> float:
    env = DMControlWrapper(solo12.load("walk", random=0))
    policy = NoisePolicy((12,))
    env.rollout(10, policy, break_when_any_done=False)
    t0 = time.perf_counter()
    env.rollout(steps, policy, break_when_any_done=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (a few seconds)")
    args = parser.parse_args()
    n_batched = 100 if args.quick else 500  # batched steps of 16 envs
    n_single = 1000 if args.quick else 5000
    repeats = 1 if args.quick else 3
    results = {"solo12_env": [], "raw_mujoco": [], "dmcontrol_wrapper": []}
    for _ in range(repeats):  # interleaved, best of each: robust to a shared, noisy CPU
        results["raw_mujoco"].append(bench_raw_mujoco(n_single * 4))
        results["solo12_env"].append(bench_solo12_env(n_batched))
        results["dmcontrol_wrapper"].append(bench_dmcontrol_wrapper(n_single))
    best = {k: max(v) for k, v in results.items()}
    for k, v in best.items():
        print(f"{k:>18}: {v:10.0f} control steps/s")
    out = {
        "solo12_env_steps_per_s": round(best["solo12_env"], 1),
        "raw_mujoco_steps_per_s": round(best["raw_mujoco"], 1),
        "dmcontrol_wrapper_steps_per_s": round(best["dmcontrol_wrapper"], 1),
        "ratio_vs_raw_mujoco": round(best["solo12_env"] / best["raw_mujoco"], 3),
        "ratio_vs_dmcontrol_wrapper": round(best["solo12_env"] / best["dmcontrol_wrapper"], 3),
        "num_envs": 16,
        "quick": args.quick,
        "machine": platform.processor() or platform.machine(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
