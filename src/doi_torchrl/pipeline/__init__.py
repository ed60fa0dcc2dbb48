"""The SOLO12 DOI pipeline's stages, shared by ``recipes/doi_solo12.py`` and
``recipes/smodice_solo12.py``: data and projections → expert ratios (c(s), SMODICE) → DOI →
policy extraction → evaluation → outputs."""

from doi_torchrl.pipeline.data import EXPERT_FEATURES, SKILL_FEATURES, SoloData, load_solo12_data
from doi_torchrl.pipeline.expert import ExpertRatios, PairedSampler, train_expert_ratios
from doi_torchrl.pipeline.outputs import (
    atomic_write_json,
    export_policies,
    plot_source_mass,
    plot_training,
    write_skill_videos,
)
from doi_torchrl.pipeline.skills import (
    build_doi_loss,
    dataset_skill_log_weights,
    skill_weight_report,
)

__all__ = [
    "EXPERT_FEATURES",
    "SKILL_FEATURES",
    "ExpertRatios",
    "PairedSampler",
    "SoloData",
    "atomic_write_json",
    "build_doi_loss",
    "dataset_skill_log_weights",
    "export_policies",
    "load_solo12_data",
    "plot_source_mass",
    "plot_training",
    "skill_weight_report",
    "train_expert_ratios",
    "write_skill_videos",
]
