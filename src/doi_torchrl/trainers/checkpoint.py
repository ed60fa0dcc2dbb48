"""What a training loop needs to resume exactly, in one atomic file (:class:`Checkpoint`)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.checkpoint import GlobalRNGState

from doi_torchrl.io import ReadBackError, atomic_save_torch, load_torch

__all__ = ["Checkpoint"]

_KEYS = ("modules", "optimizers", "step", "history", "rng")


class Checkpoint:
    """The state of a loop's ``modules`` (anything with ``state_dict`` / ``load_state_dict``: a
    network, a loss, a TorchRL replay buffer), ``optimizers`` and learning-rate ``schedulers``, the
    step it reached (:attr:`step`), its :attr:`history`, the global RNGs (torch's, NumPy's,
    Python's: TorchRL's ``GlobalRNGState``) and its own ``generators`` (a sampler's), saved
    atomically to ``path``: a loop resumed from it repeats an uninterrupted one exactly.

    Example:
        >>> import tempfile
        >>> net = torch.nn.Linear(2, 1)
        >>> opt = torch.optim.Adam(net.parameters())
        >>> path = Path(tempfile.mkdtemp()) / "checkpoint.pt"
        >>> Checkpoint(path, modules={"net": net}, optimizers={"net": opt}).save(3).name
        'checkpoint.pt'
        >>> again = Checkpoint(path, modules={"net": net}, optimizers={"net": opt})
        >>> again.load(), again.step
        (True, 3)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        modules: Mapping[str, torch.nn.Module | Any],
        optimizers: Mapping[str, torch.optim.Optimizer],
        schedulers: Mapping[str, torch.optim.lr_scheduler.LRScheduler] | None = None,
        generators: Mapping[str, torch.Generator] | None = None,
    ) -> None:
        self.path = Path(path)
        self.modules, self.optimizers = dict(modules), dict(optimizers)
        self.schedulers = dict(schedulers or {})
        self.generators = dict(generators or {})
        self.step = 0
        self.history: dict[str, list] = {}

    def save(self, step: int) -> Path:
        """Record ``step`` as reached and write everything to :attr:`path` atomically."""
        self.step = int(step)
        state = {
            "modules": {k: m.state_dict() for k, m in self.modules.items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "schedulers": {k: s.state_dict() for k, s in self.schedulers.items()},
            "step": self.step,
            "history": self.history,
            "rng": {
                "global": GlobalRNGState().state_dict(),
                "generators": {k: g.get_state() for k, g in self.generators.items()},
            },
        }
        return atomic_save_torch(state, self.path)

    def load(self) -> bool:
        """Restore what :meth:`save` wrote (the RNGs last); ``False`` when there is no file. A
        file of other modules, optimisers or generators is refused, naming what differs."""
        if not self.path.is_file():
            return False
        what = "checkpoint"  # read onto the CPU: RNG states must stay there
        state = load_torch(self.path, what, map_location="cpu", weights_only=False)
        state = state if isinstance(state, Mapping) else {}
        missing = [k for k in _KEYS if k not in state]
        for key, mine in (
            ("modules", self.modules),
            ("optimizers", self.optimizers),
            ("schedulers", self.schedulers),
            ("generators", self.generators),
        ):
            saved = state.get("rng", {}) if key == "generators" else state
            if key not in missing and set(saved.get(key, {})) != set(mine):
                missing.append(f"{key} {sorted(mine)} (it holds {sorted(saved.get(key, {}))})")
        if missing:
            raise ReadBackError(
                f"{what} {os.fspath(self.path)!r} lacks {missing}: it was written by another "
                "version or another loop; delete it to train from the start"
            )
        for key, module in self.modules.items():
            module.load_state_dict(state["modules"][key])
        for key, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][key])
        for key, scheduler in self.schedulers.items():
            scheduler.load_state_dict(state["schedulers"][key])
        self.step = int(state["step"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        global_rng = dict(state["rng"]["global"])
        if not torch.cuda.is_available():
            global_rng.pop("torch_cuda", None)  # a CUDA run resumed on the CPU
        GlobalRNGState().load_state_dict(global_rng)
        for key, generator in self.generators.items():
            generator.set_state(state["rng"]["generators"][key].cpu())
        return True
