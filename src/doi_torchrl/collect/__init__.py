"""doi_torchrl.collect: the SOLO12 offline datasets of Supplement C
(docs/algorithm.md, "SOLO12 facts").

- :func:`collect_datasets` ``(out_dir, preset="quick", seed=0, overwrite=False,
  progress=True) -> (expert_path, offline_path)``: collect D_E (the reference gait's states,
  no actions) and D_O (1/2 random, 1/4 strongly and 1/8 mildly noisy gaits, ≈ 0.12 a gait
  family, 1/160 expert) on the batched :class:`~doi_torchrl.envs.Solo12Env`, write them as
  :class:`~doi_torchrl.data.OfflineDataset` directories with dataset cards, plots and a
  per-source table.
- :func:`ensure_datasets` ``(data_dir, preset, seed, cache=False)``: the datasets in
  ``data_dir`` if valid and made with the same configuration; an absent or empty folder is
  collected into; anything else is refused with the reason, never replaced (a project-made
  cache folder, ``cache=True``, is refreshed after saying why).
- :data:`PRESETS` (``tiny``, ``quick``, ``paper``) of :class:`CollectPreset` sizes.
- :func:`offline_sources`, :func:`expert_sources`, :class:`SourceSpec`,
  :func:`allocate_budgets`: the composition; :func:`collect_transitions`: the batched loop;
  :func:`source_table`, :func:`format_table`, :func:`plot_summary`: looking at the data.

``python recipes/collect_solo12.py preset=quick out_dir=... seed=0 overwrite=false`` is the
command line.
"""

from .pipeline import (
    CACHE_MARKER,
    COLLECTION_FILE,
    DEFAULT_CONFIG,
    collect_datasets,
    ensure_datasets,
    resolve_config,
)
from .presets import PRESETS, CollectPreset, get_preset
from .rollout import CollectResult, collect_transitions, source_grid
from .sources import (
    SourceSpec,
    allocate_budgets,
    expert_sources,
    family_members,
    offline_sources,
)
from .summary import format_table, plot_summary, source_table

__all__ = [
    "CACHE_MARKER",
    "COLLECTION_FILE",
    "DEFAULT_CONFIG",
    "PRESETS",
    "CollectPreset",
    "CollectResult",
    "SourceSpec",
    "allocate_budgets",
    "collect_datasets",
    "collect_transitions",
    "ensure_datasets",
    "expert_sources",
    "family_members",
    "format_table",
    "get_preset",
    "offline_sources",
    "plot_summary",
    "resolve_config",
    "source_grid",
    "source_table",
]
