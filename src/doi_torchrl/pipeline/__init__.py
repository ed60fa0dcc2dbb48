"""What the recipe's stages share: the expert ratios and their cache, DOI's loss and η_z, the
skill policy, the outputs, on the working copy a task builds
(:class:`~doi_torchrl.data.task_data.TaskData`)."""

from doi_torchrl.pipeline.expert import ExpertRatioCache, ExpertRatios, expert_reward
from doi_torchrl.pipeline.outputs import (
    export_policies,
    plot_source_mass,
    plot_training,
    print_run_summary,
)
from doi_torchrl.pipeline.skills import (
    build_doi_loss,
    dataset_skill_log_weights,
    make_skill_actor,
    skill_weight_report,
)

__all__ = [
    "ExpertRatioCache",
    "ExpertRatios",
    "build_doi_loss",
    "dataset_skill_log_weights",
    "expert_reward",
    "export_policies",
    "make_skill_actor",
    "plot_source_mass",
    "plot_training",
    "print_run_summary",
    "skill_weight_report",
]
