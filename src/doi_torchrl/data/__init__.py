"""Offline datasets for DOI: layout, card, validation, sampling, normalisation
(docs/algorithm.md, "Data layout").

Public names:

- :class:`OfflineDataset` — N transitions (or expert states) plus a dataset card; built with
  ``from_tensordict`` / ``from_numpy`` / ``from_replay_buffer``, ``save(path)`` (atomic) and
  ``load(path)`` (memory-mapped, validated), ``sampler(B)`` for batches with an ``"initial"``
  sub-batch, ``set(key, value)`` to add per-transition entries such as ``expert_log_weight``,
  ``normalization`` statistics.
- :class:`DatasetError` — the one error (a ``ValueError``) for bad data; names key, expected,
  found and path.
- :func:`validate_pair` — the discriminator's feature keys exist with equal shapes in expert
  and offline data.
- :class:`ObservationNormalizer` — standardises keys with stored statistics (buffers in
  ``state_dict``); :func:`compute_normalization` computes them from any dataset.
- :class:`TransitionSampler`, :class:`SubsetSampler` — the sampling machinery (TorchRL replay
  buffers over the memory-mapped TensorDict, no copy).
- :func:`add_absorbing_states`, :class:`AddAbsorbingStates` — termination rewritten as entering
  an absorbing state (a function and a TorchRL transform for replay buffers).
- :func:`chunks` — iterate a dataset in contiguous chunks (for whole-dataset quantities).
- :class:`DatasetCard`, :class:`Source` — the ``metadata.json`` card; :func:`canonicalize`,
  :func:`validate_tensordict` — the layout functions; key constants (``REWARD``,
  ``TERMINATED``, ``EXPERT_LOG_WEIGHT`` ...).
"""

from .absorbing import ABSORBING, NEXT_ABSORBING, AddAbsorbingStates, add_absorbing_states
from .card import FORMAT_VERSION, METADATA_FILE, DatasetCard, Source, package_versions
from .chunking import chunks
from .dataset import OfflineDataset
from .errors import DatasetError
from .layout import (
    BEHAVIOR,
    BEHAVIORS,
    DONE,
    EPISODE,
    EXPERT_LOG_WEIGHT,
    FLAG_KEYS,
    IS_INIT,
    OBSERVATION,
    REWARD,
    SOURCE,
    STEP_COUNT,
    TERMINATED,
    TRUNCATED,
    canonicalize,
    observation_keys,
    validate_pair,
    validate_tensordict,
)
from .minari import from_minari, to_minari
from .normalization import ObservationNormalizer, compute_normalization
from .sampling import SubsetSampler, TransitionSampler

__all__ = [
    "ABSORBING",
    "NEXT_ABSORBING",
    "AddAbsorbingStates",
    "add_absorbing_states",
    "BEHAVIOR",
    "BEHAVIORS",
    "DONE",
    "EPISODE",
    "EXPERT_LOG_WEIGHT",
    "FLAG_KEYS",
    "FORMAT_VERSION",
    "IS_INIT",
    "METADATA_FILE",
    "OBSERVATION",
    "REWARD",
    "SOURCE",
    "STEP_COUNT",
    "TERMINATED",
    "TRUNCATED",
    "DatasetCard",
    "DatasetError",
    "ObservationNormalizer",
    "OfflineDataset",
    "Source",
    "SubsetSampler",
    "TransitionSampler",
    "canonicalize",
    "chunks",
    "compute_normalization",
    "from_minari",
    "observation_keys",
    "package_versions",
    "validate_pair",
    "to_minari",
    "validate_tensordict",
]
