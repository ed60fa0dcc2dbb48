"""The DOI pipeline's stages, the same for every task (:mod:`doi_torchrl.tasks`) and shared by
``recipes/doi.py`` and ``recipes/smodice_solo12.py``: data and projections → expert ratios
(c(s), SMODICE) → DOI → policy extraction → evaluation → outputs."""

from doi_torchrl.pipeline.data import TaskData, build_task_data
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
    doi_loss_from_config,
    skill_weight_report,
)

__all__ = [
    "ExpertRatios",
    "PairedSampler",
    "TaskData",
    "build_task_data",
    "atomic_write_json",
    "build_doi_loss",
    "doi_loss_from_config",
    "dataset_skill_log_weights",
    "export_policies",
    "plot_source_mass",
    "plot_training",
    "skill_weight_report",
    "train_expert_ratios",
    "write_skill_videos",
]
