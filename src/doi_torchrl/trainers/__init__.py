"""DOI training loops (plain loops in the style of TorchRL's offline recipes).

* :class:`DOITrainer` — Algorithm 1's alternating phases over a ``DOILoss``, with
  logging, atomic checkpoints that resume exactly and a history for plots.
* :func:`train_state_discriminator`, :func:`train_smodice`, :func:`precompute_expert_log_weights`
  — the pre-computation of the expert ratios log η_Ẽ.
* :mod:`~doi_torchrl.trainers.extraction` — skill policies by weighted BC on fixed η_z.
* :mod:`~doi_torchrl.trainers.loop` — what they share: :func:`optimize` (one update step),
  :func:`train_loop` (progress bar, logging, history) and :func:`logged_scalars` (the logger's
  view of per-skill ``[Z]`` metrics).
"""

from doi_torchrl.io import atomic_save_torch as atomic_save
from doi_torchrl.trainers.doi import DEFAULT_LRS, DOITrainer, default_device
from doi_torchrl.trainers.extraction import SkillWeightedSampler, extract_policy
from doi_torchrl.trainers.loop import logged_scalars, optimize, train_loop
from doi_torchrl.trainers.pretrain import (
    precompute_expert_log_weights,
    train_loss,
    train_smodice,
    train_state_discriminator,
)

__all__ = [
    "DEFAULT_LRS",
    "DOITrainer",
    "SkillWeightedSampler",
    "atomic_save",
    "default_device",
    "extract_policy",
    "logged_scalars",
    "optimize",
    "precompute_expert_log_weights",
    "train_loop",
    "train_loss",
    "train_smodice",
    "train_state_discriminator",
]
