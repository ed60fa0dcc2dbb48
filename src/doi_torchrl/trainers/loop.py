"""What every trainer shares: :func:`optimize` (one update step), :func:`train_loop`
(progress bar, logging, history, the thread governor's tick) around a trainer's ``update``
closure, and :func:`compiled` (``torch.compile`` of a loss, with an eager fallback).
``loss_*`` entries are minimised; every other entry is metadata, a 0-d tensor or a ``[Z]`` one
logged as the scalars ``name/<z>``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from torch._dynamo.exc import TorchDynamoException

from doi_torchrl import threads
from doi_torchrl.progress import progress_bar

__all__ = ["compiled", "optimize", "train_loop"]

Metrics = Mapping[str, torch.Tensor]


def optimize(
    out: TensorDictBase,
    optimizers: Iterable[torch.optim.Optimizer],
    *,
    who: str,
    where: str,
    hint: str = "check the batch and the learning rates",
) -> TensorDictBase:
    """Backward the sum of the ``loss_*`` entries of ``out`` and step ``optimizers`` (not when
    no entry has a gradient); returns ``out`` detached. A non-finite loss is refused first."""
    names = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
    if not names:
        raise ValueError(f"{who}: the loss returned no 'loss_*' entries (got {list(out.keys())})")
    total = 0.0
    for name in names:
        value = out.get(name)
        if not torch.isfinite(value):
            raise FloatingPointError(f"{who}: {name} is {value.item()} at {where}; {hint}")
        total = total + value
    optimizers = list(optimizers)
    for optimizer in optimizers:
        optimizer.zero_grad(set_to_none=True)
    if total.requires_grad:
        total.backward()
        for optimizer in optimizers:
            optimizer.step()
    return out.detach()


def compiled(fn: Callable, *, enabled: bool, what: str) -> Callable:
    """``torch.compile(fn)`` when ``enabled``, else ``fn`` itself. For a loss's forward this
    compiles its backward too (AOTAutograd); the optimiser step stays eager. Where compiling fails
    (no C++ compiler for inductor's CPU kernels, an operation it cannot trace), the call says
    why in one line and ``fn`` runs eagerly from then on."""
    if not enabled:
        return fn
    current = [torch.compile(fn)]

    def call(*args, **kwargs):
        if current[0] is not fn:
            try:
                return current[0](*args, **kwargs)
            except TorchDynamoException as err:
                lines = str(err).strip().splitlines()
                reason = lines[0] if lines else type(err).__name__
                print(f"{what}: torch.compile failed ({reason}); running it eagerly")
                current[0] = fn
        return fn(*args, **kwargs)

    return call


def logged_scalars(metrics: Metrics) -> dict[str, float]:
    """0-d tensors as scalars ``name``, ``[Z]`` ones as ``name/0`` … ``name/<Z-1>``."""
    scalars: dict[str, float] = {}
    for name, value in metrics.items():
        if value.ndim == 0:
            scalars[name] = float(value)
        elif value.ndim == 1:
            for z, item in enumerate(value.tolist()):
                scalars[f"{name}/{z}"] = item
    return scalars


def train_loop(
    update: Callable[[int], Metrics],
    steps: int,
    *,
    start: int = 0,
    first: int = 0,
    count: str = "step",
    history: dict[str, list] | None = None,
    logger: Any = None,
    prefix: str = "train",
    log_every: int = 100,
    desc: str = "train",
    progress: bool = True,
    postfix: Callable[[Metrics], Mapping[str, str]] | None = None,
    after_step: Callable[[int], None] | None = None,
) -> dict[str, list]:
    """Call ``update(step)`` for ``step`` in ``range(start, steps)`` under a progress bar,
    numbering steps ``step + first``. Every ``log_every``-th number and the last step append the
    number to ``history[count]`` and each metric to ``history[name]`` (a float, or a list for
    ``[Z]``), log ``f"{prefix}/{name}"`` scalars and set the bar's ``postfix(metrics)``;
    ``after_step(done)`` runs after every step with the count of steps done (``step + 1``), and
    so does :func:`doi_torchrl.threads.tick`. Returns ``history``."""
    history = {} if history is None else history
    history.setdefault(count, [])
    log_every = max(1, int(log_every))
    bar = progress_bar(
        total=steps, initial=start, desc=desc, disable=not progress, dynamic_ncols=True
    )
    try:
        for step in range(start, steps):
            metrics = update(step)
            threads.tick()
            number = step + first
            if number % log_every == 0 or step == steps - 1:
                history[count].append(number)
                for name, value in metrics.items():
                    if value.ndim <= 1:
                        entry = float(value) if value.ndim == 0 else value.tolist()
                        history.setdefault(name, []).append(entry)
                if logger is not None:
                    for name, value in logged_scalars(metrics).items():
                        logger.log_scalar(f"{prefix}/{name}", value, step=number)
                if postfix is not None:
                    bar.set_postfix(postfix(metrics), refresh=False)
            bar.update(1)
            if after_step is not None:
                after_step(step + 1)
    finally:
        bar.close()
    return history
