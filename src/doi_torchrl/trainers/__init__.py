"""DOI training loops: :class:`DOITrainer` (Algorithm 1), the pre-computation of the expert
ratios (:func:`train_loss`, :func:`precompute_expert_log_weights`), :func:`extract_policy`
(weighted BC) and what they share (:mod:`~doi_torchrl.trainers.loop`)."""

from doi_torchrl.trainers.doi import DOITrainer
from doi_torchrl.trainers.extraction import extract_policy
from doi_torchrl.trainers.pretrain import precompute_expert_log_weights, train_loss

__all__ = ["DOITrainer", "extract_policy", "precompute_expert_log_weights", "train_loss"]
