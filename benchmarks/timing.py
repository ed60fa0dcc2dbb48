"""The benchmarks' one timer: the median wall time of a step, synchronising CUDA around it."""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from doi_torchrl.device import flush_denormals


def median_ms(step: Callable[[], object], reps: int, warmup: int, device: torch.device) -> float:
    """Median milliseconds of ``step()`` over ``reps`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        step()
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def parse_benchmark_args(
    description: str, extra: Callable[[argparse.ArgumentParser], None] | None = None
) -> tuple[argparse.Namespace, torch.device]:
    """The benchmarks' common options: ``--quick`` (fewer repetitions), ``--device`` (CUDA when
    present) and ``--threads`` (torch threads, 0: the default), applied before returning with
    the recipes' arithmetic (subnormals flushed); ``extra(parser)`` adds a benchmark's own."""
    parser = argparse.ArgumentParser(description=description)
    if extra is not None:
        extra(parser)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    flush_denormals()  # as every recipe does
    return args, torch.device(args.device)
