"""TorchRL losses for SMODICE and Diverse Offline Imitation (docs/algorithm.md, "Loss API").

All six follow TorchRL's loss conventions: leaf key names in ``tensor_keys`` (remap with
``set_keys``; the ``"next"``/``"initial"``/``"expert"``/``"offline"`` sub-batches are applied in
code), cached ``in_keys``/``out_keys``, and ``forward`` under ``@dispatch``. Each refuses
non-finite or out-of-range hyper-parameters in its constructor and non-finite batch entries at
each call (``check_finite=False`` skips the batch check; :mod:`doi_torchrl.objectives.checks`).
"""

from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.kl_constraint import KLConstraintLoss
from doi_torchrl.objectives.skill_discriminator import SkillDiscriminatorLoss
from doi_torchrl.objectives.smodice import SMODICELoss, dataset_log_weights
from doi_torchrl.objectives.state_discriminator import StateDiscriminatorLoss
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss

__all__ = [
    "SMODICELoss",
    "StateDiscriminatorLoss",
    "WeightedBCLoss",
    "dataset_log_weights",
    "DOILoss",
    "KLConstraintLoss",
    "SkillDiscriminatorLoss",
]
