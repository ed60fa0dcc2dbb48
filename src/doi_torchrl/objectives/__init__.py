"""TorchRL losses for SMODICE and Diverse Offline Imitation (DESIGN §2)."""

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
