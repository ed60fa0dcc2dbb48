"""DOI's evaluation metrics (docs/algorithm.md, "Evaluation protocol"): tensor functions of the
weights η and of rollouts (:mod:`~doi_torchrl.metrics.weights`), where the weights go in D_O
(:mod:`~doi_torchrl.metrics.behavior`), and the records of ``metrics.json`` / ``history.json``
(:mod:`~doi_torchrl.metrics.run`)."""

from doi_torchrl.metrics.run import (
    RunHistory,
    RunMetrics,
    SkillMetrics,
)
from doi_torchrl.metrics.weights import (
    effective_sample_size,
    eta_l1_distance,
    kl_estimate,
    return_percent_of_expert,
    successor_feature_distance,
    successor_features,
    weight_diagnostics,  # noqa: F401  (imported by the pipeline)
)

__all__ = [
    "RunHistory",
    "RunMetrics",
    "SkillMetrics",
    "effective_sample_size",
    "eta_l1_distance",
    "kl_estimate",
    "return_percent_of_expert",
    "successor_feature_distance",
    "successor_features",
]
