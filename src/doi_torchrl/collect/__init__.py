"""doi_torchrl.collect: the SOLO12 datasets of Supplement C (docs/algorithm.md, "Data layout";
``python recipes/collect_solo12.py``) and those of PointMaze (:mod:`doi_torchrl.collect.pointmaze`).

:func:`collect_datasets` writes D_E and D_O for a preset of :data:`PRESETS` and a seed;
:func:`ensure_datasets` returns those in a ``data_dir`` if made with the same configuration,
collects into an absent or empty folder and refuses anything else with the reason.
"""

from .pipeline import (
    CACHE_MARKER,
    DEFAULT_CONFIG,
    PRESETS,
    CollectPreset,
    collect_datasets,
    ensure_datasets,
)
from .rollout import collect_transitions, family_members, offline_sources

__all__ = [
    "CACHE_MARKER",
    "DEFAULT_CONFIG",
    "PRESETS",
    "CollectPreset",
    "collect_datasets",
    "collect_transitions",
    "ensure_datasets",
    "family_members",
    "offline_sources",
]
