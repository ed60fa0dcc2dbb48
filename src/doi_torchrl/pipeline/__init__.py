"""The DOI pipeline's stages, the same for every task and shared by ``recipes/doi.py`` and
``recipes/smodice_solo12.py``: expert ratios (c(s), SMODICE) → DOI → policy extraction →
outputs, on the working copy a task builds (:class:`~doi_torchrl.data.task_data.TaskData`).
The stages never import a task: the recipes compose the two."""

from doi_torchrl.pipeline.expert import ExpertRatios, PairedSampler, train_expert_ratios
from doi_torchrl.pipeline.outputs import (
    atomic_write_json,
    export_policies,
    plot_source_mass,
    plot_training,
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
    "atomic_write_json",
    "build_doi_loss",
    "doi_loss_from_config",
    "dataset_skill_log_weights",
    "export_policies",
    "plot_source_mass",
    "plot_training",
    "skill_weight_report",
    "train_expert_ratios",
]
