"""What the recipes' training loops share: one update step (:func:`optimize`), the loop around
an update closure (:func:`train_loop`), a compiled loss (:func:`compiled`), exact resume
(:class:`Checkpoint`) and the whole-dataset expert log-weights
(:func:`precompute_expert_log_weights`)."""

from doi_torchrl.trainers.checkpoint import Checkpoint
from doi_torchrl.trainers.loop import compiled, optimize, train_loop
from doi_torchrl.trainers.pretrain import precompute_expert_log_weights

__all__ = ["Checkpoint", "compiled", "optimize", "precompute_expert_log_weights", "train_loop"]
