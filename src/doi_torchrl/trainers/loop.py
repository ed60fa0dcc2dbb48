"""The pieces every trainer shares: one update step, one loop, one logger adapter.

A trainer writes its own ``update`` closure (sample → loss → :func:`optimize`) and hands it to
:func:`train_loop`, which draws the progress bar (:func:`doi_torchrl.progress.progress_bar`),
logs, keeps the history and advances the thread governor (:func:`doi_torchrl.threads.tick`)::

    def update(step):
        out = loss(sampler.sample().to(device))
        return optimize(out, [optimizer], who="train_loss", where=f"step {step}")

    history = train_loop(update, steps, logger=logger, prefix="smodice", log_every=100)

Loss outputs follow TorchRL's convention: ``loss_*`` entries are minimised, every other entry
is metadata. Metadata is a 0-d tensor, or a 1-D tensor with one value per skill (``[Z]``), which
:func:`logged_scalars` turns into the scalars ``name/<z>`` a logger can take.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl import threads
from doi_torchrl.progress import progress_bar

__all__ = ["logged_scalars", "optimize", "train_loop"]

Metrics = Mapping[str, torch.Tensor]


def optimize(
    out: TensorDictBase,
    optimizers: Iterable[torch.optim.Optimizer],
    *,
    who: str,
    where: str,
    hint: str = "check the batch and the learning rates",
) -> TensorDictBase:
    """Backward the sum of every ``loss_*`` entry of ``out``, step ``optimizers``; ``out`` detached.

    A non-finite loss is refused before any gradient is taken, naming the entry, ``where``
    (e.g. ``"step 12"``) and ``hint``. When no loss entry carries a gradient (nothing trainable
    in this step) the optimisers are not stepped.
    """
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


def logged_scalars(metrics: Metrics) -> dict[str, float]:
    """The logger's view of loss metrics: a 0-d tensor ``name`` stays the scalar ``name``; a
    1-D ``[Z]`` tensor ``name`` becomes the scalars ``name/0`` … ``name/<Z-1>``."""
    scalars: dict[str, float] = {}
    for name, value in metrics.items():
        if value.ndim == 0:
            scalars[name] = float(value)
        elif value.ndim == 1:
            for z, item in enumerate(value.tolist()):
                scalars[f"{name}/{z}"] = item
    return scalars


def _append_history(history: dict[str, list], metrics: Metrics) -> None:
    for name, value in metrics.items():
        if value.ndim == 0:
            history.setdefault(name, []).append(float(value))
        elif value.ndim == 1:
            history.setdefault(name, []).append(value.tolist())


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
    """Call ``update(step)`` for ``step`` in ``range(start, steps)`` under a progress bar.

    Steps are numbered ``step + first`` in the logs and the history (``first=1`` numbers
    iterations by how many are done). Every ``log_every``-th number and the last step are
    logged: ``history[count]`` gets the number, ``history[name]`` each metric (a float, or a
    list for a ``[Z]`` tensor), and ``logger.log_scalar(f"{prefix}/{name}", ...)`` every scalar
    of :func:`logged_scalars`. ``postfix(metrics)`` sets the bar's postfix when logging;
    ``after_step(number)`` runs after every step (e.g. a checkpoint). After every step the
    process's thread governor is ticked (:func:`doi_torchrl.threads.tick`: the thread policy's
    count follows the machine's load; nothing with an explicit ``num_threads``). Returns
    ``history``.
    """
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
                _append_history(history, metrics)
                if logger is not None:
                    for name, value in logged_scalars(metrics).items():
                        logger.log_scalar(f"{prefix}/{name}", value, step=number)
                if postfix is not None:
                    bar.set_postfix(postfix(metrics), refresh=False)
            bar.update(1)
            if after_step is not None:
                after_step(number)
    finally:
        bar.close()
    return history
