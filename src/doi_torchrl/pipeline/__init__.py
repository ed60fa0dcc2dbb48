"""The DOI pipeline's stages, shared by the recipes: expert ratios → DOI → policy extraction →
outputs, on the working copy a task builds (:class:`~doi_torchrl.data.task_data.TaskData`)."""

from doi_torchrl.pipeline.expert import ExpertRatios, train_expert_ratios
from doi_torchrl.pipeline.outputs import (
    export_policies,
    plot_source_mass,
    plot_training,
    print_run_summary,
)
from doi_torchrl.pipeline.skills import (
    build_doi_loss,
    dataset_skill_log_weights,
    skill_weight_report,
)

__all__ = [
    "ExpertRatios",
    "build_doi_loss",
    "dataset_skill_log_weights",
    "export_policies",
    "plot_source_mass",
    "plot_training",
    "print_run_summary",
    "skill_weight_report",
    "train_expert_ratios",
]
