"""DOI evaluation metrics, pure tensor functions (docs/algorithm.md, "Evaluation protocol").

* offline diversity: :func:`eta_l1_distance` (mean pairwise ``E_{D_O}|η_zi − η_zj|``, Fig. 2b);
* KL estimates and weight diagnostics: :func:`kl_estimate`, :func:`effective_sample_size`,
  :func:`max_weight`, :func:`weight_diagnostics`;
* online diversity: :func:`successor_features`, :func:`successor_feature_distance` (Fig. 3a);
* task: :func:`return_percent_of_expert`, :func:`task_metrics`, :func:`skill_spread` (Fig. 3b);
* what a run leaves for other tools: :class:`RunMetrics` (a DOI run's ``metrics.json``),
  :class:`SMODICERunMetrics`, :class:`SkillMetrics`, :class:`RunHistory` (``history.json``).
"""

from doi_torchrl.metrics.run import (
    DOI_MARKERS,
    MetricsFileError,
    RunHistory,
    RunMetrics,
    SkillMetrics,
    SMODICERunMetrics,
    is_doi_metrics,
)
from doi_torchrl.metrics.successor import successor_feature_distance, successor_features
from doi_torchrl.metrics.task import return_percent_of_expert, skill_spread, task_metrics
from doi_torchrl.metrics.weights import (
    effective_sample_size,
    eta_l1_distance,
    kl_estimate,
    max_weight,
    pairwise_eta_l1,
    weight_diagnostics,
)

__all__ = [
    "DOI_MARKERS",
    "MetricsFileError",
    "RunHistory",
    "RunMetrics",
    "SMODICERunMetrics",
    "SkillMetrics",
    "is_doi_metrics",
    "effective_sample_size",
    "eta_l1_distance",
    "kl_estimate",
    "max_weight",
    "pairwise_eta_l1",
    "return_percent_of_expert",
    "skill_spread",
    "successor_feature_distance",
    "successor_features",
    "task_metrics",
    "weight_diagnostics",
]
