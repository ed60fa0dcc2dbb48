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
``TensorDictReplayBuffer``, ...). Checkpoints are one file written atomically
(:func:`doi_torchrl.io.atomic_save_torch`) holding the loss, the optimisers, the iteration, the
history and the RNG states (Python, NumPy, torch and CUDA through
``torchrl.checkpoint.GlobalRNGState``; the sampler's and the loss's ``generator`` when they have
one), so a resumed run repeats an uninterrupted one exactly.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.checkpoint import GlobalRNGState
from torchrl.data import ReplayBuffer

from doi_torchrl.device import resolve_device
from doi_torchrl.io import ReadBackError, atomic_save_torch, load_torch
from doi_torchrl.objectives.doi import TERMS, DOILoss
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = ["DEFAULT_LRS", "DOITrainer", "default_device"]

#: Adam learning rates per parameter group: V and π 3e-4, q 1e-3, μ 1e-2.
DEFAULT_LRS = {"value": 3e-4, "actor": 3e-4, "discriminator": 1e-3, "multiplier": 1e-2}
CHECKPOINT_NAME = "checkpoint.pt"
_CHECKPOINT_KEYS = ("loss", "optimizers", "iteration", "history", "rng")


def default_device() -> torch.device:
    """``cuda`` when available, else ``cpu`` (:func:`doi_torchrl.device.resolve_device`)."""
    return resolve_device("auto")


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
        logger: a ``torchrl.record.loggers.Logger``; the iteration's metrics are logged prefixed
            ``"train/"``, a ``[Z]`` tensor such as ``multiplier`` as the scalars
            ``"train/multiplier/<z>"`` (:func:`~doi_torchrl.trainers.loop.logged_scalars`).
        log_every: log (and append to :attr:`history`) every this many iterations.
        checkpoint_dir: folder for ``checkpoint.pt`` (none when ``None``).
        checkpoint_every: save every this many iterations (0: only at the end of ``train``).
        device: ``None``/``"auto"``: ``cuda`` when available
            (:func:`~doi_torchrl.device.resolve_device`).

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
            raise TypeError("DOITrainer: sampler must have a .sample() method")
        if len(steps_per_phase) != 4 or any(int(s) < 0 for s in steps_per_phase):
            raise ValueError(
                "DOITrainer: steps_per_phase must be 4 non-negative ints (value, discriminator, "
                f"multiplier, actor), got {steps_per_phase}"
            )
        if mode not in ("alternating", "simultaneous"):
            raise ValueError(
                f"DOITrainer: mode must be 'alternating' or 'simultaneous', not {mode}"
            )
        self.device = resolve_device(device)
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

    # ------------------------------------------------------------------ steps
    def _step(self, terms: Sequence[str]) -> TensorDictBase:
        out = self.loss.compute(self.sampler.sample().to(self.device), terms)
        return optimize(
            out,
            [self.optimizers[t] for t in terms if t in self.optimizers],
            who="DOITrainer",
            where=f"iteration {self.iteration}",
            hint="check the batch (expert_log_weight, actions at the bounds) and the learning "
            "rates",
        )

    def train_iteration(self) -> dict[str, torch.Tensor]:
        """One outer iteration of Algorithm 1; returns its metrics (0-d and ``[Z]`` tensors).

        The metadata (φ_z, λ, η l1, ...) is the one measured by the iteration's first step,
        before any update; each ``loss_<term>`` is the one of the term's last step.
        """
        metrics: dict[str, torch.Tensor] = {}
        if self.mode == "simultaneous":
            for _ in range(self.steps_per_phase[0]):
                out = self._step(TERMS)
            metrics.update(out.items())
        else:
            for term, steps in zip(TERMS, self.steps_per_phase, strict=True):
                if term not in self.optimizers:
                    continue  # no actor, or a fixed multiplier (Supplement D)
                for _ in range(steps):
                    out = self._step((term,))
                    if not metrics:
                        metrics.update((k, v) for k, v in out.items() if not k.startswith("loss_"))
                if steps:
                    metrics[f"loss_{term}"] = out.get(f"loss_{term}")
        self.iteration += 1
        return metrics

    def train(self, num_iterations: int, progress: bool = True) -> dict[str, list]:
        """Train until ``self.iteration == num_iterations`` (a total: resuming continues).

        Returns :attr:`history`.
        """

        def checkpoint(iteration: int) -> None:
            if self.checkpoint_dir is not None and self.checkpoint_every:
                if iteration % self.checkpoint_every == 0:
                    self.save_checkpoint()

        train_loop(
            lambda _: self.train_iteration(),
            num_iterations,
            start=self.iteration,
            first=1,
            count="iteration",
            history=self.history,
            logger=self.logger,
            prefix="train",
            log_every=self.log_every,
            desc="DOI",
            progress=progress,
            postfix=_postfix,
            after_step=checkpoint,
        )
        if self.checkpoint_dir is not None:
            self.save_checkpoint()
        return self.history

    # -------------------------------------------------------------- state I/O
    def _generators(self) -> dict[str, torch.Generator]:
        """The private generators whose draws a resumed run must repeat."""
        gens = {}
        sampler_gen = getattr(self.sampler, "generator", None)
        if isinstance(sampler_gen, torch.Generator):
            gens["sampler"] = sampler_gen
        if self.loss.generator is not None:
            gens["loss"] = self.loss.generator
        return gens

    def state_dict(self) -> dict[str, Any]:
        """Loss, optimisers, iteration, history and RNG states (the process-global ones through
        ``torchrl.checkpoint.GlobalRNGState``, and the sampler's and the loss's
        ``torch.Generator``), plus the sampler's ``state_dict`` when it has one and is not a
        replay buffer, whose state would include its storage."""
        state = {
            "loss": self.loss.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "iteration": self.iteration,
            "history": self.history,
            "rng": {
                "global": GlobalRNGState().state_dict(),
                "generators": {k: g.get_state() for k, g in self._generators().items()},
            },
        }
        if _has_light_state(self.sampler):
            state["sampler"] = self.sampler.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved (RNG states last)."""
        self.loss.load_state_dict(state["loss"])
        missing = set(self.optimizers) ^ set(state["optimizers"])
        if missing:
            raise KeyError(f"DOITrainer: optimizer groups differ from the checkpoint: {missing}")
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        self.iteration = int(state["iteration"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        if "sampler" in state and _has_light_state(self.sampler):
            self.sampler.load_state_dict(state["sampler"])
        global_rng = dict(state["rng"]["global"])
        if not torch.cuda.is_available():
            global_rng.pop("torch_cuda", None)  # a CUDA run resumed on the CPU
        GlobalRNGState().load_state_dict(global_rng)
        generators = self._generators()
        for name, gen_state in state["rng"]["generators"].items():
            if name in generators:
                generators[name].set_state(gen_state.cpu())

    def checkpoint_path(self) -> Path:
        if self.checkpoint_dir is None:
            raise ValueError("DOITrainer: no checkpoint_dir was given")
        return self.checkpoint_dir / CHECKPOINT_NAME

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path:
        """Write the state atomically to ``path`` (default ``checkpoint_dir/checkpoint.pt``)."""
        path = path if path is not None else self.checkpoint_path()
        return atomic_save_torch(self.state_dict(), path)

    def load_checkpoint(self, path: str | os.PathLike | None = None) -> bool:
        """Resume from ``path`` (default ``checkpoint_dir/checkpoint.pt``); False if absent.

        Tensors are read onto the CPU (RNG states must stay there); ``load_state_dict`` copies
        parameters and optimiser states onto the devices of the live ones.
        """
        path = Path(path) if path is not None else self.checkpoint_path()
        if not path.is_file():
            return False
        what = "DOI checkpoint"
        state = load_torch(path, what=what, map_location="cpu", weights_only=False)
        state = state if isinstance(state, Mapping) else {}
        missing = [k for k in _CHECKPOINT_KEYS if k not in state]
        missing += [f"rng/{k}" for k in ("global", "generators") if k not in state.get("rng", {})]
        if missing:
            raise ReadBackError(
                f"{what} {os.fspath(path)!r} lacks {missing} (not written by this version of "
                "DOITrainer); delete it to train from the start"
            )
        self.load_state_dict(state)
        return True


def _postfix(metrics: Mapping[str, torch.Tensor]) -> dict[str, str]:
    nan = torch.tensor(float("nan"))
    return {
        "phi": f"{float(metrics.get('kl_estimate', nan).float().mean()):.3f}",
        "lam": f"{float(metrics.get('multiplier', nan).float().mean()):.3f}",
        "l1": f"{float(metrics.get('eta_l1', nan)):.3f}",
    }


def _has_light_state(sampler: Any) -> bool:
    return (
        callable(getattr(sampler, "state_dict", None))
        and callable(getattr(sampler, "load_state_dict", None))
        and not isinstance(sampler, ReplayBuffer)
    )
