"""The alternating DOI trainer (Algorithm 1): a plain loop like TorchRL's offline recipes.

Each iteration runs a few gradient steps per phase, every step on a fresh batch from ``sampler``::

    for it in range(num_iterations):
        phase 1  value          (steps_per_phase[0])  V_z on the dual eq. 11 with R_z of eq. 14
        phase 2  discriminator  (steps_per_phase[1])  q on Lemma 3.3, weights η_z
        phase 3  multiplier     (steps_per_phase[2])  μ on Σ σ(μ_z)(ε − φ_z)
                 actor          (steps_per_phase[3])  π on Lemma 3.2 (only reads η_z)

``mode="simultaneous"`` instead takes one step of every optimiser on the sum of all ``loss_*`` per
step (valid because each term only has gradient for its own module, see :class:`DOILoss`).

``sampler`` is any object with ``.sample() -> TensorDict[B]`` (an ``OfflineDataset`` sampler, a
``TensorDictReplayBuffer``, ...). Checkpoints are atomic (temp file + ``os.replace``) and hold
the loss, the optimisers, the iteration, the history and the RNG states (torch, CUDA, the
sampler's ``generator`` and the loss's ``generator`` when they have one), so a resumed run
repeats an uninterrupted one exactly.
"""

from __future__ import annotations

import os
import random
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from doi_torchrl.device import resolve_device
from doi_torchrl.io import atomic_save_torch
from doi_torchrl.objectives.doi import TERMS, DOILoss

__all__ = ["DEFAULT_LRS", "DOITrainer", "default_device"]

_FILE = "doi_torchrl/trainers/doi.py"

#: Calibrated learning rates (DESIGN §4b): Adam, V and π 3e-4, q 1e-3, μ 1e-2.
DEFAULT_LRS = {"value": 3e-4, "actor": 3e-4, "discriminator": 1e-3, "multiplier": 1e-2}
CHECKPOINT_NAME = "checkpoint.pt"


def default_device() -> torch.device:
    """``cuda`` when available, else ``cpu`` (:func:`doi_torchrl.device.resolve_device`)."""
    return resolve_device("auto")


atomic_save = atomic_save_torch


def _sampler_generator(sampler: Any) -> torch.Generator | None:
    gen = getattr(sampler, "generator", None)
    return gen if isinstance(gen, torch.Generator) else None


class DOITrainer:
    """Alternating (or simultaneous) optimisation of a :class:`DOILoss`.

    Args:
        loss: the DOI loss (moved to ``device``).
        sampler: any object whose ``.sample()`` returns a 1-D TensorDict batch.
        optimizers: optional ``{group: optimizer}`` for the groups of
            :meth:`DOILoss.module_parameters` (``value``, ``actor``, ``discriminator``,
            ``multiplier``); missing groups get Adam with ``lrs``.
        lrs: learning rates per group (defaults :data:`DEFAULT_LRS`).
        value_weight_decay: Adam weight decay on V (the official SMODICE code uses 1e-4).
        steps_per_phase: gradient steps per iteration for (value, discriminator, multiplier,
            actor).
        mode: ``"alternating"`` (phases in turn) or ``"simultaneous"`` (sum of all losses, all
            optimisers step; ``steps_per_phase[0]`` steps per iteration).
        logger: a ``torchrl.record.loggers.Logger``; every scalar of the loss output (per-skill
            values as ``"multiplier/<z>"`` etc.) is logged once per iteration, prefixed
            ``"train/"``.
        log_every: log (and append to :attr:`history`) every this many iterations.
        checkpoint_dir: folder for ``checkpoint.pt`` (none when ``None``).
        checkpoint_every: save every this many iterations (0: only at the end of ``train``).
        device: defaults to ``cuda`` when available.

    Attributes:
        history: ``{"iteration": [...], "multiplier": [[Z] ...], "kl_estimate": [[Z] ...],
            "eta_l1": [...], "loss_value": [...], ...}`` (Python lists, for plotting).
        iteration: iterations completed.
    """

    def __init__(
        self,
        loss: DOILoss,
        sampler: Any,
        *,
        optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
        lrs: Mapping[str, float] | None = None,
        value_weight_decay: float = 0.0,
        steps_per_phase: Sequence[int] = (1, 1, 1, 1),
        mode: str = "alternating",
        logger: Any = None,
        log_every: int = 1,
        checkpoint_dir: str | os.PathLike | None = None,
        checkpoint_every: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if not callable(getattr(sampler, "sample", None)):
            raise TypeError(f"DOITrainer: sampler must have a .sample() method ({_FILE})")
        if len(steps_per_phase) != 4 or any(int(s) < 0 for s in steps_per_phase):
            raise ValueError(
                "DOITrainer: steps_per_phase must be 4 non-negative ints (value, discriminator, "
                f"multiplier, actor), got {steps_per_phase}"
            )
        if mode not in ("alternating", "simultaneous"):
            raise ValueError(
                f"DOITrainer: mode must be 'alternating' or 'simultaneous', not {mode}"
            )
        self.device = torch.device(device) if device is not None else default_device()
        self.loss = loss.to(self.device)
        self.sampler = sampler
        self.steps_per_phase = tuple(int(s) for s in steps_per_phase)
        self.mode = mode
        self.logger = logger
        self.log_every = max(1, int(log_every))
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.checkpoint_every = int(checkpoint_every)
        rates = dict(DEFAULT_LRS)
        if lrs is not None:
            unknown = set(lrs) - set(DEFAULT_LRS)
            if unknown:
                raise ValueError(f"DOITrainer: unknown lr groups {sorted(unknown)}")
            rates.update(lrs)
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        given = dict(optimizers or {})
        for name, params in loss.module_parameters().items():
            if name in given:
                self.optimizers[name] = given.pop(name)
            elif params:
                wd = value_weight_decay if name == "value" else 0.0
                self.optimizers[name] = torch.optim.Adam(params, lr=rates[name], weight_decay=wd)
        if given:
            raise ValueError(f"DOITrainer: unknown optimizer groups {sorted(given)}")
        self.iteration = 0
        self.history: dict[str, list] = {}
        self._last: dict[str, Any] = {}

    # ------------------------------------------------------------------ steps
    def _batch(self) -> TensorDictBase:
        return self.sampler.sample().to(self.device)

    def _step(self, terms: Sequence[str]) -> TensorDictBase:
        out = self.loss.compute(self._batch(), terms)
        names = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
        total = 0.0
        for name in names:
            value = out.get(name)
            if not torch.isfinite(value):
                raise FloatingPointError(
                    f"DOITrainer: {name} is {value.item()} at iteration {self.iteration} "
                    f"({_FILE}); check the batch (expert_log_weight, actions at the bounds) and "
                    "the learning rates"
                )
            total = total + value
        groups = [t for t in terms if t in self.optimizers]
        for t in groups:
            self.optimizers[t].zero_grad(set_to_none=True)
        if names and isinstance(total, torch.Tensor) and total.requires_grad:
            total.backward()
            for t in groups:
                self.optimizers[t].step()
        return out

    def train_iteration(self) -> dict[str, float]:
        """One outer iteration of Algorithm 1; returns the logged scalars."""
        scalars: dict[str, float] = {}
        if self.mode == "simultaneous":
            for _ in range(self.steps_per_phase[0]):
                out = self._step(TERMS)
            scalars.update(self._scalars(out))
        else:
            for term, steps in zip(TERMS, self.steps_per_phase, strict=True):
                if term not in self.optimizers:
                    continue  # no actor, or a fixed multiplier (Supplement D)
                for i in range(steps):
                    out = self._step((term,))
                    if i == 0 and term == "value":
                        # φ_z, λ, η l1 measured at the start of the iteration (before its steps)
                        scalars.update(self._scalars(out, losses=False))
                if steps:
                    scalars[f"loss_{term}"] = float(out.get(f"loss_{term}").detach())
        self.iteration += 1
        return scalars

    @staticmethod
    def _scalars(out: TensorDictBase, losses: bool = True) -> dict[str, float]:
        """0-d entries as ``name``; per-skill ``[Z]`` entries (``kl_estimate``, ``multiplier``)
        as ``name/<z>`` scalars, after the others."""
        res, per_skill = {}, {}
        for key, value in out.items():
            if not isinstance(key, str) or value.ndim > 1:
                continue
            if not losses and key.startswith("loss_"):
                continue
            if value.ndim == 0:
                res[key] = float(value.detach())
            else:
                for z, v in enumerate(value.detach().tolist()):
                    per_skill[f"{key}/{z}"] = v
        res.update(per_skill)
        return res

    def _record(self, scalars: Mapping[str, float]) -> None:
        z = self.loss.num_skills
        h = self.history
        h.setdefault("iteration", []).append(self.iteration)
        for name in ("multiplier", "kl_estimate"):
            h.setdefault(name, []).append(
                [scalars.get(f"{name}/{i}", float("nan")) for i in range(z)]
            )
        for name, value in scalars.items():
            if "/" not in name:
                h.setdefault(name, []).append(value)
        if self.logger is not None:
            for name, value in scalars.items():
                self.logger.log_scalar(f"train/{name}", value, step=self.iteration)

    def train(self, num_iterations: int, progress: bool = True) -> dict[str, list]:
        """Train until ``self.iteration == num_iterations`` (a total: resuming continues).

        Returns :attr:`history`.
        """
        bar = tqdm(
            total=num_iterations,
            initial=self.iteration,
            disable=not progress,
            desc="DOI",
            dynamic_ncols=True,
        )
        try:
            while self.iteration < num_iterations:
                scalars = self.train_iteration()
                self._last = scalars
                if self.iteration % self.log_every == 0 or self.iteration == num_iterations:
                    self._record(scalars)
                    bar.set_postfix(
                        phi=f"{self._mean_kl(scalars):.3f}",
                        lam=f"{float(self.loss.multiplier.mean()):.3f}",
                        l1=f"{scalars.get('eta_l1', float('nan')):.3f}",
                        refresh=False,
                    )
                bar.update(1)
                if (
                    self.checkpoint_dir is not None
                    and self.checkpoint_every
                    and self.iteration % self.checkpoint_every == 0
                ):
                    self.save_checkpoint()
        finally:
            bar.close()
        if self.checkpoint_dir is not None:
            self.save_checkpoint()
        return self.history

    def _mean_kl(self, scalars: Mapping[str, float]) -> float:
        values = [scalars.get(f"kl_estimate/{i}", np.nan) for i in range(self.loss.num_skills)]
        return float(np.mean(values))

    # -------------------------------------------------------------- state I/O
    def _rng_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "torch": torch.get_rng_state(),
            "python": random.getstate(),
            "numpy": np.random.get_state(),  # noqa: NPY002 - the legacy global RNG
        }
        if torch.cuda.is_available():
            state["cuda"] = torch.cuda.get_rng_state_all()
        gen = _sampler_generator(self.sampler)
        if gen is not None:
            state["sampler_generator"] = gen.get_state()
        if self.loss.generator is not None:
            state["loss_generator"] = self.loss.generator.get_state()
        return state

    def _set_rng_state(self, state: Mapping[str, Any]) -> None:
        torch.set_rng_state(state["torch"])
        random.setstate(state["python"])
        np.random.set_state(state["numpy"])  # noqa: NPY002
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda"])
        gen = _sampler_generator(self.sampler)
        if gen is not None and "sampler_generator" in state:
            gen.set_state(state["sampler_generator"])
        if self.loss.generator is not None and "loss_generator" in state:
            self.loss.generator.set_state(state["loss_generator"])

    def state_dict(self) -> dict[str, Any]:
        """Loss, optimisers, iteration, history and RNG states (and the sampler's state_dict
        when it has one and is not a replay buffer, whose state would include its storage)."""
        state = {
            "loss": self.loss.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "iteration": self.iteration,
            "history": self.history,
            "rng": self._rng_state(),
        }
        if _has_light_state(self.sampler):
            state["sampler"] = self.sampler.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved."""
        self.loss.load_state_dict(state["loss"])
        missing = set(self.optimizers) ^ set(state["optimizers"])
        if missing:
            raise KeyError(f"DOITrainer: optimizer groups differ from the checkpoint: {missing}")
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        self.iteration = int(state["iteration"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        self._set_rng_state(state["rng"])
        if "sampler" in state and _has_light_state(self.sampler):
            self.sampler.load_state_dict(state["sampler"])

    def checkpoint_path(self) -> Path:
        if self.checkpoint_dir is None:
            raise ValueError("DOITrainer: no checkpoint_dir was given")
        return self.checkpoint_dir / CHECKPOINT_NAME

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path:
        """Write the state atomically to ``path`` (default ``checkpoint_dir/checkpoint.pt``)."""
        return atomic_save(self.state_dict(), path if path is not None else self.checkpoint_path())

    def load_checkpoint(self, path: str | os.PathLike | None = None) -> bool:
        """Resume from ``path`` (default ``checkpoint_dir/checkpoint.pt``); False if absent."""
        path = Path(path) if path is not None else self.checkpoint_path()
        if not path.is_file():
            return False
        try:
            state = torch.load(path, map_location=self.device, weights_only=False)
        except Exception as err:  # noqa: BLE001 - report the file
            raise RuntimeError(f"DOITrainer: cannot read checkpoint {path}: {err}") from err
        if "rng" in state:
            # RNG states must stay on the CPU whatever map_location did
            state["rng"] = _cpu_rng(state["rng"])
        self.load_state_dict(state)
        return True


def _cpu_rng(rng: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(rng)
    for k in ("torch", "sampler_generator", "loss_generator"):
        if k in out and isinstance(out[k], torch.Tensor):
            out[k] = out[k].cpu()
    if "cuda" in out:
        out["cuda"] = [s.cpu() for s in out["cuda"]]
    return out


def _has_light_state(sampler: Any) -> bool:
    try:
        from torchrl.data import ReplayBuffer
    except ImportError:  # pragma: no cover
        ReplayBuffer = ()  # noqa: N806
    return (
        callable(getattr(sampler, "state_dict", None))
        and callable(getattr(sampler, "load_state_dict", None))
        and not isinstance(sampler, ReplayBuffer)
    )
