"""TorchRL losses for SMODICE and Diverse Offline Imitation (docs/algorithm.md, "Loss API").

Each follows TorchRL's conventions (``tensor_keys`` / ``set_keys``, cached ``in_keys`` /
``out_keys``, ``forward`` under ``@dispatch``) and refuses bad hyper-parameters in its
constructor and non-finite batch entries at each call (``check_finite=False`` skips the latter).
"""

from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.kl_constraint import KLConstraintLoss
from doi_torchrl.objectives.skill_discriminator import SkillDiscriminatorLoss
from doi_torchrl.objectives.smodice import SMODICELoss
from doi_torchrl.objectives.state_discriminator import StateDiscriminatorLoss
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss

__all__ = [
    "SMODICELoss",
    "StateDiscriminatorLoss",
    "WeightedBCLoss",
    "DOILoss",
    "KLConstraintLoss",
    "SkillDiscriminatorLoss",
]
