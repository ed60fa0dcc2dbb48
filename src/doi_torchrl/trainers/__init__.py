"""DOI training loops (plain loops in the style of TorchRL's offline recipes).

* :class:`DOITrainer` — Algorithm 1's alternating phases over a ``DOILoss``, with
  logging, atomic checkpoints that resume exactly and a history for plots.
* :func:`train_state_discriminator`, :func:`train_smodice`, :func:`precompute_expert_log_weights`
  — the pre-computation of the expert ratios log η_Ẽ.
"""

from doi_torchrl.trainers.doi import DEFAULT_LRS, DOITrainer, atomic_save, default_device
from doi_torchrl.trainers.pretrain import (
    precompute_expert_log_weights,
    train_loss,
    train_smodice,
    train_state_discriminator,
)

__all__ = [
    "DEFAULT_LRS",
    "DOITrainer",
    "atomic_save",
    "default_device",
    "precompute_expert_log_weights",
    "train_loss",
    "train_smodice",
    "train_state_discriminator",
]
