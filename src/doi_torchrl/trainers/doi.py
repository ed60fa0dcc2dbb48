"""The alternating DOI trainer (Algorithm 1), a plain loop like TorchRL's offline recipes.

Each iteration runs, per phase, a few gradient steps on fresh ``sampler.sample()`` batches:
value V_z (eq. 11 with R_z of eq. 14), discriminator q (Lemma 3.3), multiplier μ, actor π
(Lemma 3.2). ``mode="simultaneous"`` instead steps every optimiser on the sum of all ``loss_*``.
A checkpoint (one atomic file) holds the loss, optimisers, iteration, history and RNG states, so
a resumed run repeats an uninterrupted one exactly.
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

__all__ = ["DOITrainer"]

#: Adam learning rates per parameter group.
_DEFAULT_LRS = {"value": 3e-4, "actor": 3e-4, "discriminator": 1e-3, "multiplier": 1e-2}
_CHECKPOINT_KEYS = ("loss", "optimizers", "iteration", "history", "rng")


class DOITrainer:
    """Alternating (or simultaneous) optimisation of a :class:`DOILoss` (moved to ``device``,
    ``None``/``"auto"``: CUDA when available).

    ``sampler.sample()`` returns a 1-D TensorDict batch. Each group of
    :meth:`DOILoss.module_parameters` with parameters gets Adam with ``lrs`` (defaults: V and π
    3e-4, q 1e-3, μ 1e-2; ``value_weight_decay`` on V). ``steps_per_phase``: steps per iteration
    for (value, discriminator, multiplier, actor); simultaneous mode takes ``steps_per_phase[0]``.
    Every ``log_every`` iterations the metrics go to :attr:`history` (``{"iteration": [...],
    "multiplier": [[Z] ...], "kl_estimate", "eta_l1", "loss_value", ...}``) and to ``logger``
    as ``"train/<name>"`` (a ``[Z]`` tensor as ``"train/<name>/<z>"``). ``checkpoint_dir``
    receives ``checkpoint.pt`` every ``checkpoint_every`` iterations (0: at the end only).
    """

    def __init__(
        self,
        loss: DOILoss,
        sampler: Any,
        *,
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
        unknown = set(lrs or {}) - set(_DEFAULT_LRS)
        if unknown:
            raise ValueError(f"DOITrainer: unknown lr groups {sorted(unknown)}")
        rates = {**_DEFAULT_LRS, **(lrs or {})}
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            name: torch.optim.Adam(
                params, lr=rates[name], weight_decay=value_weight_decay if name == "value" else 0.0
            )
            for name, params in loss.module_parameters().items()
            if params
        }
        self.iteration = 0
        self.history: dict[str, list] = {}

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
        """One iteration of Algorithm 1; returns its metrics: the metadata (φ_z, λ, ...) of its
        first step, before any update, and each ``loss_<term>`` of the term's last step."""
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
        """Train until ``self.iteration == num_iterations`` (a total); returns :attr:`history`."""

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

    def _generators(self) -> dict[str, torch.Generator]:
        gens = {}
        sampler_gen = getattr(self.sampler, "generator", None)
        if isinstance(sampler_gen, torch.Generator):
            gens["sampler"] = sampler_gen
        if self.loss.generator is not None:
            gens["loss"] = self.loss.generator
        return gens

    def state_dict(self) -> dict[str, Any]:
        """Loss, optimisers, iteration, history, RNG states (``GlobalRNGState``, the sampler's
        and the loss's generators) and the sampler's ``state_dict`` (not a replay buffer's)."""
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

    def _checkpoint_file(self, path: str | os.PathLike | None) -> Path:
        if path is not None:
            return Path(path)
        if self.checkpoint_dir is None:
            raise ValueError("DOITrainer: no checkpoint_dir was given")
        return self.checkpoint_dir / "checkpoint.pt"

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path:
        """Write the state atomically to ``path`` (default ``checkpoint_dir/checkpoint.pt``)."""
        return atomic_save_torch(self.state_dict(), self._checkpoint_file(path))

    def load_checkpoint(self, path: str | os.PathLike | None = None) -> bool:
        """Resume from ``path`` (default ``checkpoint_dir/checkpoint.pt``); False if absent."""
        path = self._checkpoint_file(path)
        if not path.is_file():
            return False
        what = "DOI checkpoint"  # read onto the CPU: RNG states must stay there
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
