"""Eager versus compiled update steps of every stage of ``recipes/doi.py``, on SOLO12 data.

Each stage's loop runs as the recipe runs it (its loss, sampler and Adam: c(s), SMODICE's V_E,
the three DOI phases, weighted BC), first eagerly, then compiled: with ``compile=True``
(``torch.compile`` of SMODICE's and the DOI phases' losses, their backward compiled with them)
and, here only, c(s)'s and BC's losses compiled too, which the recipe leaves eager because
they gain nothing or lose (c(s)'s gradient penalty stays eager). A step's time is
the median of the logged intervals after the first one: the warm-up, compilation included, is
left out and reported apart. A step's FLOPs (matrix products, forward and backward) are counted
once eagerly (``torch.utils.flop_counter``'s formulas) and divided by the step's time
and by the one-thread float32 matmul peak measured in the same run (1024 x 1024 x 1024).

    python benchmarks/compile_step.py [--preset quick] [--threads 1] [--data-dir D] [--quick]

``--data-dir``: a SOLO12 data folder of the preset's ``data_preset`` (default: the recipe's
default folder, collected there on first use). The last line is JSON: per stage ``eager_ms``,
``compiled_ms``, ``speedup``, ``warmup_s``, ``gflop``, ``eager_peak_fraction`` and
``compiled_peak_fraction``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch
from omegaconf import OmegaConf
from timing import median_ms, parse_benchmark_args
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes"))
import doi  # noqa: E402  (the recipe's stage loops)

from doi_torchrl.config import DOIRecipeConfig, TaskConfig, validate_config  # noqa: E402
from doi_torchrl.data.layout import EXPERT_LOG_WEIGHT  # noqa: E402
from doi_torchrl.pipeline import dataset_skill_log_weights  # noqa: E402
from doi_torchrl.tasks.base import Evaluation  # noqa: E402
from doi_torchrl.tasks.solo12 import Solo12Task  # noqa: E402

#: the logger prefix of each stage's loop in recipes/doi.py, and what one logged step is
STAGES = {
    "state_discriminator": "c(s) step",
    "smodice": "SMODICE step",
    "train": "DOI iteration",
    "extraction": "BC step",
}


class MatmulFlops(TorchDispatchMode):
    """FLOPs of the matrix products run under it (``FlopCounterMode``'s formulas, without its
    per-module tracking, which cannot hash a TensorDict parameter container)."""

    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def get_total_flops(self) -> int:
        return self.total

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


class StepClock:
    """A TorchRL-logger stand-in: the wall time (and FLOP count) when each logged step ends."""

    def __init__(self, flops: MatmulFlops | None = None) -> None:
        self.marks: dict[str, list[tuple[int, float, int]]] = {}
        self.flops = flops
        self.start = time.perf_counter()

    def begin(self) -> None:
        self.start = time.perf_counter()

    def log_scalar(self, name: str, value: float, step: int) -> None:
        prefix = name.split("/", 1)[0]
        marks = self.marks.setdefault(prefix, [])
        if not marks or marks[-1][0] != step:  # the first scalar of a logged step
            count = self.flops.get_total_flops() if self.flops is not None else 0
            marks.append((step, time.perf_counter(), count))

    def per_step(self, prefix: str) -> tuple[float, float]:
        """Median seconds per step over the logged intervals after the first; and the seconds
        from the end of the stage before (or the start) to this stage's first logged step."""
        marks = self.marks[prefix]
        pairs = zip(marks, marks[1:], strict=False)
        rates = [(t1 - t0) / (s1 - s0) for (s0, t0, _), (s1, t1, _) in pairs]
        stages = list(self.marks)
        i = stages.index(prefix)
        before = self.marks[stages[i - 1]][-1][1] if i else self.start
        return statistics.median(rates[1:] or rates), marks[0][1] - before

    def flops_per_step(self, prefix: str) -> float:
        (s0, _, f0), (s1, _, f1) = self.marks[prefix][0], self.marks[prefix][-1]
        return (f1 - f0) / (s1 - s0)


def matmul_peak_gflops() -> float:
    """Float32 1024^3 matmul GFLOP/s on one thread (the thread count is restored)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    ms = median_ms(lambda: a @ b, 15, 3, torch.device("cpu"))
    torch.set_num_threads(threads)
    return 2 * 1024**3 / (ms * 1e-3) / 1e9


def run_stages(cfg: DOIRecipeConfig, data, device, *, compile: bool, clock: StepClock) -> None:
    """c(s) + SMODICE, DOI and BC on ``data`` with ``clock`` as the logger (the expert ratios
    of the first call are kept in ``data``)."""
    clock.begin()
    common = {"device": device, "logger": clock, "progress": False}
    with contextlib.ExitStack() as stack:
        if compile:  # the losses the recipe keeps eager, compiled here to show what they would do
            for name in ("StateDiscriminatorLoss", "WeightedBCLoss"):
                loss_class = getattr(doi, name)
                compiled_loss = functools.partial(_compiled_module, loss_class)
                stack.enter_context(mock.patch.object(doi, name, compiled_loss))
        _run_stages(cfg, data, device, compile=compile, common=common)


def _compiled_module(loss_class, *args, **kwargs):
    return torch.compile(loss_class(*args, **kwargs))


def _run_stages(cfg, data, device, *, compile: bool, common: dict) -> None:
    P = cfg.preset
    ratios = doi.fit_expert_ratios(
        data, P, gamma=cfg.gamma, seed=cfg.data_seed, compile=compile, **common
    )
    if EXPERT_LOG_WEIGHT not in data.offline_td.keys(True):
        data.offline_td.set(EXPERT_LOG_WEIGHT, ratios.log_weights)
    with tempfile.TemporaryDirectory() as tmp:
        loss, _ = doi.fit_doi(
            data,
            cfg,
            P,
            gamma=cfg.gamma,
            seed=cfg.seed,
            checkpoint=Path(tmp) / "checkpoint.pt",
            compile=compile,
            **common,
        )
    log_eta = dataset_skill_log_weights(loss, data.offline_td, device=device)
    doi.fit_policy(data, log_eta, P, cfg.extraction, seed=cfg.seed, **common)


def main() -> None:
    args, device = parse_benchmark_args(__doc__.splitlines()[0], extra=_extra_args)
    preset = OmegaConf.load(REPO / "recipes" / "config" / "doi" / "preset" / f"{args.preset}.yaml")
    steps = 300 if args.quick else 600  # c(s), SMODICE and BC steps (logged every 100)
    preset.update(
        state_disc_steps=steps,
        smodice_steps=steps,
        bc_steps=steps,
        doi_iterations=4 if args.quick else 8,
        checkpoint_every=10_000,
    )
    overrides = {"preset": OmegaConf.to_container(preset), "progress": False}
    if args.data_dir:
        overrides["data_dir"] = str(args.data_dir)
    cfg: DOIRecipeConfig = validate_config(overrides, DOIRecipeConfig)
    evaluation = Evaluation.of(cfg.preset, gamma=cfg.gamma, seed=cfg.seed, epsilon=cfg.epsilon)
    task = Solo12Task(
        TaskConfig(), cfg, cfg.preset, evaluation, skill_features=cfg.skill_features, device=device
    )
    data = task.data(absorbing_states=cfg.absorbing_states)
    peak = matmul_peak_gflops()

    # FLOPs of a step (eager, a few steps: the counter slows every op down)
    few = validate_config(
        {
            **overrides,
            "preset": {
                **overrides["preset"],
                "state_disc_steps": 3,
                "smodice_steps": 3,
                "bc_steps": 3,
                "doi_iterations": 2,
            },
        },
        DOIRecipeConfig,
    )
    with MatmulFlops() as counter:
        counted = StepClock(counter)
        run_stages(few, data, device, compile=False, clock=counted)

    clocks = {}
    for compile in (False, True):
        clocks[compile] = StepClock()
        start = time.perf_counter()
        run_stages(cfg, data, device, compile=compile, clock=clocks[compile])
        print(f"compile={compile}: all stages in {time.perf_counter() - start:.1f} s", flush=True)

    result = {"device": str(device), "threads": torch.get_num_threads(), "preset": args.preset}
    result["matmul_peak_gflops_1_thread"] = round(peak, 1)
    result["stages"] = {}
    for prefix, what in STAGES.items():
        flop = counted.flops_per_step(prefix)
        (eager, eager_first), (comp, comp_first) = (clocks[c].per_step(prefix) for c in (0, 1))
        row = {
            "per": what,
            "eager_ms": round(1e3 * eager, 3),
            "compiled_ms": round(1e3 * comp, 3),
            "speedup": round(eager / comp, 3),
            "warmup_s": round(comp_first - eager_first, 2),
            "gflop": round(flop / 1e9, 4),
            "eager_peak_fraction": round(flop / eager / 1e9 / peak, 3),
            "compiled_peak_fraction": round(flop / comp / 1e9 / peak, 3),
        }
        result["stages"][prefix] = row
        print(
            f"{what:14s} eager {row['eager_ms']:9.2f} ms  compiled {row['compiled_ms']:9.2f} ms  "
            f"x{row['speedup']:.2f}  warm-up +{row['warmup_s']:.1f} s  {row['gflop']:.3f} GFLOP  "
            f"peak fraction {row['eager_peak_fraction']:.2f} -> {row['compiled_peak_fraction']:.2f}"
        )
    print(json.dumps(result))


def _extra_args(parser) -> None:
    parser.add_argument("--preset", default="quick", help="tiny | quick | paper")
    parser.add_argument("--data-dir", type=Path, default=None, help="SOLO12 data folder")


if __name__ == "__main__":
    main()
