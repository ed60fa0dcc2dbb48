"""Offline datasets for DOI (docs/algorithm.md, "Data layout"): :class:`OfflineDataset` (built
from a TensorDict or a TorchRL replay buffer, validated, saved atomically, loaded memory-mapped
and read-only) with its :class:`DatasetCard`, Minari datasets in and out, absorbing states,
:class:`DatasetError` for bad data, and TaskData (``task_data.py``), the working copy with Π
that the tasks and the stages share."""

from .absorbing import add_absorbing_states
from .card import DatasetCard, DatasetError, Source
from .dataset import OfflineDataset
from .layout import validate_pair  # noqa: F401  (imported by task_data)
from .minari import from_minari, to_minari

__all__ = [
    "DatasetCard",
    "DatasetError",
    "OfflineDataset",
    "Source",
    "add_absorbing_states",
    "from_minari",
    "to_minari",
]
