"""The offline dataset type (docs/algorithm.md, "Data layout"): :class:`OfflineDataset`.

A dataset is a TensorDict of N transitions in the layout of :mod:`doi_torchrl.data.layout`
plus a :class:`~doi_torchrl.data.card.DatasetCard`. On disk it is one directory::

    <path>/meta.json, <path>/*.memmap, <path>/next/...   the memory-mapped TensorDict
    <path>/metadata.json                                  the dataset card

so ``TensorDict.load_memmap(path)`` also reads it. :meth:`OfflineDataset.save` writes into a
temporary directory beside the target and renames it into place: an interrupted save leaves
any previous dataset at ``path`` intact, and the next save to the same ``path`` removes the
staging folder a killed save left behind. :meth:`OfflineDataset.load` opens the files
read-only (copy-on-write: nothing the process does reaches them), refuses a file whose size
differs from what its shape and dtype need, validates everything and refuses bad data with a
:class:`~doi_torchrl.data.DatasetError` before any training starts.

Expert datasets (``kind = "expert"`` in the card, ``expert=True`` when building) hold states
only: no ``action``, and the reward is optional.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from doi_torchrl.io import remove_stale_staging, replace_dir, staging_dir

from .card import METADATA_FILE, DatasetCard, Source, package_versions
from .errors import DatasetError
from .layout import (
    ACTION,
    IS_INIT,
    OBSERVATION,
    SOURCE,
    _has,
    _shape,
    canonicalize,
    card_entries,
    observation_keys,
    validate_tensordict,
)
from .normalization import DEFAULT_MIN_STD, compute_normalization
from .sampling import TransitionSampler

__all__ = ["OfflineDataset"]


def _write_data(td: TensorDictBase, prefix: Path) -> None:
    """Write ``td`` as a memory-mapped TensorDict directory at ``prefix`` (a fresh directory)."""
    td.memmap(prefix=prefix, copy_existing=True)


def _write_card(card: DatasetCard, prefix: Path) -> None:
    card.save(prefix)


#: The files a dataset directory holds (anything else is refused by ``save(overwrite=True)``).
_DATA_FILES = ("meta.json", METADATA_FILE)


def _foreign_files(path: Path) -> list[Path]:
    """Files under ``path`` that are not part of a saved dataset (a user's notes, ...)."""
    return sorted(
        p
        for p in path.rglob("*")
        if not p.is_dir() and p.suffix != ".memmap" and p.name not in _DATA_FILES
    )


def _check_memmap_sizes(path: Path, prefix: Path | None = None) -> None:
    """Refuse a ``.memmap`` file whose size differs from its shape and dtype in ``meta.json``.

    Runs before anything is mapped: a short file would otherwise be grown (with zeros, on
    disk) by a writable mapping, and a long one would hide a damaged copy.
    """
    prefix = path if prefix is None else prefix
    meta_file = prefix / "meta.json"
    if not meta_file.is_file():
        raise DatasetError(f"no meta.json in {prefix}", path=path)
    try:
        meta = json.loads(meta_file.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{meta_file} is not valid JSON ({err})", path=path) from err
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_file} does not hold a JSON object", path=path)
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") is not None:
            if (prefix / key).is_dir():
                _check_memmap_sizes(path, prefix / key)
            continue
        dtype, shape = entry.get("dtype"), entry.get("shape")
        file = prefix / f"{key}.memmap"
        if dtype is None or shape is None or not file.is_file():
            continue  # the loader's own refusal names what is missing
        try:
            itemsize = getattr(torch, str(dtype).removeprefix("torch.")).itemsize
            expected = int(np.prod(shape, dtype=np.int64)) * itemsize
        except (AttributeError, TypeError, ValueError) as err:
            raise DatasetError(
                f"meta.json entry of {key!r} has an unknown dtype or shape",
                key=key,
                expected="a torch dtype and a list of ints",
                found=f"dtype {dtype!r}, shape {shape!r}",
                path=path,
            ) from err
        found = file.stat().st_size
        if found != expected:
            raise DatasetError(
                f"memory-mapped file {os.fspath(file)!r} has the wrong size (truncated or "
                "damaged copy?)",
                key=key,
                expected=f"{expected} bytes (shape {list(shape)} {dtype})",
                found=f"{found} bytes",
                path=path,
            )


def _as_tensor(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _as_tensor(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    return torch.as_tensor(value)


def _action_dim(td: TensorDictBase) -> int | None:
    if not _has(td, ACTION) or td.get(ACTION).ndim != 2:
        return None
    return int(td.get(ACTION).shape[1])


class OfflineDataset:
    """N transitions (or expert states) with their dataset card.

    Build one with :meth:`from_tensordict`, :meth:`from_numpy` or :meth:`from_replay_buffer`,
    or read one with :meth:`load`. ``dataset.td`` is the TensorDict (memory-mapped read-only
    once loaded from disk: in-place writes to its leaves stay in memory), ``len(dataset)`` its row
    count, ``dataset.normalization`` the per-key ``(mean, std)`` observation statistics and
    ``dataset.sampler(B)`` a :class:`~doi_torchrl.data.sampling.TransitionSampler`.
    """

    def __init__(
        self,
        td: TensorDictBase,
        card: DatasetCard,
        *,
        path: str | os.PathLike | None = None,
        validate: bool = True,
    ) -> None:
        self._td = td
        self.card = card
        self.path = None if path is None else Path(path)
        self._initial_indices: torch.Tensor | None = None
        self._writable = path is None
        if validate:
            self.validate()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_tensordict(
        cls,
        td: TensorDictBase,
        *,
        expert: bool = False,
        observation_keys: Sequence[str] = (),
        sources: Iterable[Source | Mapping[str, Any]] = (),
        episode_length: int | None = None,
        seed: int | None = None,
        extra: Mapping[str, Any] | None = None,
        min_std: float = DEFAULT_MIN_STD,
    ) -> OfflineDataset:
        """Build a dataset from a TensorDict of batch ``[N]`` (the input is not modified).

        The input is first brought to the layout by
        :func:`~doi_torchrl.data.layout.canonicalize` (flags ``[N]`` -> ``[N, 1]`` bool, missing
        ``done`` / ``is_init`` / ``episode`` derived). If ``observation_keys`` are given and
        ``"observation"`` is missing, it is built by concatenating them (also under ``"next"``).
        ``sources`` without ``transitions`` / ``fraction`` get them from the ``source`` key.
        Normalisation statistics of every observation key are computed here, once.
        """
        td = td.apply(lambda x: x)  # new structure, same leaves: canonicalize never mutates input
        canonicalize(td)
        n = td.shape[0]
        feats = [k for k in observation_keys if k != OBSERVATION]
        if feats and not _has(td, OBSERVATION):
            for prefix in ((), ("next",)):
                parts = []
                for k in feats:
                    if not _has(td, (*prefix, k)):
                        raise DatasetError(
                            "missing feature key",
                            key=(*prefix, k),
                            expected="present",
                            found="nothing",
                        )
                    parts.append(td.get((*prefix, k)).reshape(n, -1))
                td.set((*prefix, OBSERVATION), torch.cat(parts, -1))
        src_list = [s if isinstance(s, Source) else Source(**s) for s in sources]
        if _has(td, SOURCE) and src_list and not td.get(SOURCE).is_floating_point():
            counts = torch.bincount(
                td.get(SOURCE).reshape(-1).clamp_min(0), minlength=len(src_list)
            ).tolist()
            for i, src in enumerate(src_list):
                if src.transitions is None and i < len(counts):
                    src.transitions = int(counts[i])
                if src.fraction is None and src.transitions is not None and n:
                    src.fraction = src.transitions / n
        num_episodes = int(td.get(IS_INIT).sum()) if _has(td, IS_INIT) else 0
        card = DatasetCard(
            num_transitions=n,
            num_episodes=num_episodes,
            kind="expert" if expert else "offline",
            episode_length=episode_length,
            observation_keys=list(feats),
            sources=src_list,
            seed=seed,
            versions=package_versions(),
            extra=dict(extra or {}),
            entries=card_entries(td),
            action_dim=_action_dim(td),
        )
        dataset = cls(td, card, validate=False)
        # Validate the structure before computing statistics over it (clear errors first).
        validate_tensordict(td, card)
        dataset._refresh_normalization(min_std)
        return dataset

    @classmethod
    def from_numpy(cls, arrays: Mapping[str, Any], **kwargs: Any) -> OfflineDataset:
        """Build from (nested) mappings of numpy arrays: ``{"observation": ..., "next": {...}}``.

        Keys may also be ``"next/<key>"`` strings. Arrays are wrapped without a copy where
        possible. Keyword arguments are those of :meth:`from_tensordict`.
        """
        nested: dict[str, Any] = {}
        for key, value in arrays.items():
            if isinstance(key, str) and "/" in key:
                head, tail = key.split("/", 1)
                nested.setdefault(head, {})[tail] = value
            elif isinstance(value, Mapping):
                nested.setdefault(key, {}).update(value)
            else:
                nested[key] = value
        tensors = _as_tensor(nested)
        leaves = [v for v in TensorDict(tensors, []).values(True, True)]
        if not leaves:
            raise DatasetError("no arrays given", key="arrays", expected="N > 0", found=0)
        n = leaves[0].shape[0] if leaves[0].ndim else 0
        try:
            td = TensorDict(tensors, batch_size=[n])
        except RuntimeError as err:
            raise DatasetError(f"arrays disagree on the number of rows ({err})") from err
        return cls.from_tensordict(td, **kwargs)

    @classmethod
    def from_replay_buffer(cls, buffer: Any, **kwargs: Any) -> OfflineDataset:
        """Build from a TorchRL replay buffer's content (e.g. filled by a ``Collector``).

        Multi-dimensional storages are flattened; TorchRL's ``("collector", "traj_ids")``
        becomes ``episode`` when that key is missing, and rows are stably sorted by episode if
        episodes are interleaved (keeping time order within each). ``"index"`` and the
        ``"collector"`` entries are dropped. Keyword arguments are those of
        :meth:`from_tensordict`.
        """
        if len(buffer) == 0:
            raise DatasetError("empty replay buffer", key="batch_size", expected="N > 0", found=0)
        td = buffer[:]
        if td.batch_dims > 1:
            td = td.reshape(-1)
        traj = ("collector", "traj_ids")
        if not _has(td, "episode") and _has(td, traj):
            td.set("episode", td.get(traj).reshape(-1).to(torch.int64))
        td = td.exclude("index", "collector")
        if _has(td, "episode"):
            episode = td.get("episode").reshape(-1)
            starts = torch.ones_like(episode, dtype=torch.bool)
            starts[1:] = episode[1:] != episode[:-1]
            if int(starts.sum()) != int(torch.unique(episode).numel()):
                td = td[torch.sort(episode, stable=True).indices]
            # re-derived from episode ids: sorting or a wrapped buffer moves episode starts
            td = td.exclude(IS_INIT)
        return cls.from_tensordict(td, **kwargs)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        *,
        expert: bool | None = None,
        validate: bool = True,
        writable: bool = False,
    ) -> OfflineDataset:
        """Map the dataset at ``path`` (no copy into memory) and validate it.

        The files are mapped read-only (copy-on-write): in-place changes to ``td`` stay in this
        process and never reach the files. ``writable=True`` maps them shared instead, for
        :meth:`set` to add or rewrite entries on disk. ``expert`` (optional) asserts the
        card's kind. Raises :class:`DatasetError` for a missing directory or card, a memory-
        mapped file of the wrong size, unreadable data, or any layout violation.
        """
        path = Path(path)
        if not path.is_dir():
            raise DatasetError("no dataset directory", path=path)
        card = DatasetCard.load(path)
        if expert is not None and card.expert != expert:
            raise DatasetError(
                "dataset kind differs from the one requested",
                key="kind",
                expected="expert" if expert else "offline",
                found=card.kind,
                path=path,
            )
        _check_memmap_sizes(path)
        try:
            td = TensorDict.load_memmap(path, mode="r+" if writable else "r")
        except Exception as err:  # tensordict raises various errors for broken directories
            raise DatasetError(f"cannot read the memory-mapped data ({err})", path=path) from err
        if not isinstance(td, TensorDictBase):
            raise DatasetError("data is not a TensorDict", path=path)
        td.lock_()
        dataset = cls(td, card, path=path, validate=validate)
        dataset._writable = writable
        return dataset

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> OfflineDataset:
        """Write the dataset to directory ``path`` atomically and return it loaded from there.

        The data and card are written into a temporary directory beside ``path`` which is then
        renamed to ``path``; on any error it is removed and an existing dataset at ``path``
        stays as it was (staging folders of killed saves to ``path`` are removed first). An
        existing ``path`` is refused unless ``overwrite=True``, and even then only if it is
        empty or holds a dataset and nothing else (a ``metadata.json``, ``meta.json`` and
        ``.memmap`` files: a file of the user's in it is never deleted). (Between the two
        renames that replace an old dataset, ``path`` is briefly missing: a crash exactly
        there leaves the old dataset under ``.<name>.old-*`` beside it.)
        """
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
            if not path.is_dir() or (any(path.iterdir()) and not (path / METADATA_FILE).is_file()):
                raise FileExistsError(f"{path} exists and is not a dataset; refusing to replace")
            foreign = _foreign_files(path)
            if foreign:
                raise FileExistsError(
                    f"{path} holds files that are not part of a dataset ({os.fspath(foreign[0])}"
                    f"{f' and {len(foreign) - 1} more' if len(foreign) > 1 else ''}); refusing "
                    "to replace it: move them away first"
                )
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_staging(path)
        tmp = staging_dir(path)
        try:
            _write_data(self._td, tmp)
            _write_card(self.card, tmp)
            replace_dir(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return type(self).load(path)

    def set(self, key: NestedKey, value: torch.Tensor | np.ndarray) -> None:
        """Add or overwrite a per-transition entry (e.g. ``"expert_log_weight"`` [N, 1]).

        ``value`` must have N rows and be finite. A dataset loaded from disk must have been
        loaded with ``writable=True``: the entry is then written into the memory-mapped
        directory (an existing entry of the same shape and dtype in place, a new one as a new
        file, the card updated) so it persists. Per-transition scalars given as
        ``[N]`` are stored as ``[N, 1]``. Setting an observation key refreshes the card's
        normalisation statistics.
        """
        if not self._writable:
            raise DatasetError(
                "dataset loaded read-only; load it with writable=True to add or change entries "
                "in its files, or save() it to a new path",
                key=key,
                path=self.path,
            )
        value = _as_tensor(value)
        n = len(self)
        if value.ndim == 0 or value.shape[0] != n:
            raise DatasetError(
                "new entry has the wrong number of rows",
                key=key,
                expected=f"shape [{n}, ...]",
                found=_shape(value),
                path=self.path,
            )
        if value.ndim == 1 and value.is_floating_point():
            value = value.unsqueeze(-1)
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise DatasetError(
                "non-finite values (NaN or inf) in new entry",
                key=key,
                expected="finite values",
                found=f"{int((~torch.isfinite(value)).sum())} non-finite",
                path=self.path,
            )
        td = self._td
        current = td.get(key) if _has(td, key) else None
        if self.path is None:
            td.set(key, value)
        elif (
            isinstance(current, MemoryMappedTensor)
            and current.shape == value.shape
            and current.dtype == value.dtype
        ):
            current.copy_(value)
        else:
            td.unlock_()
            if current is not None:
                del td[key]
            td.set(key, value)
            td.memmap_(prefix=self.path)  # writes the new file; existing files are kept
            td.lock_()
        self._initial_indices = None
        if self.card.entries:
            self.card.entries = card_entries(td)
        if key in observation_keys(self.card) or (
            isinstance(key, tuple) and len(key) == 1 and key[0] in observation_keys(self.card)
        ):
            self._refresh_normalization()
        if self.path is not None:
            _write_card(self.card, self.path)

    def _refresh_normalization(self, min_std: float = DEFAULT_MIN_STD) -> None:
        stats = compute_normalization(self._td, observation_keys(self.card), min_std=min_std)
        self.card.normalization = {
            key: {"mean": mean.tolist(), "std": std.tolist()} for key, (mean, std) in stats.items()
        }

    # ------------------------------------------------------------------ access
    @property
    def td(self) -> TensorDictBase:
        """The dataset's TensorDict (batch ``[N]``; memory-mapped when loaded from disk)."""
        return self._td

    @property
    def expert(self) -> bool:
        """``True`` for a states-only expert dataset (card kind ``"expert"``)."""
        return self.card.expert

    @property
    def observation_keys(self) -> list[str]:
        """``"observation"`` followed by the named feature keys (all present under "next")."""
        return observation_keys(self.card)

    @property
    def normalization(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Per observation key ``(mean, std)`` float32 tensors, from the card."""
        return {
            key: (
                torch.tensor(stats["mean"], dtype=torch.float32),
                torch.tensor(stats["std"], dtype=torch.float32),
            )
            for key, stats in self.card.normalization.items()
        }

    @property
    def num_episodes(self) -> int:
        return self.card.num_episodes

    def __len__(self) -> int:
        return self._td.shape[0]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(kind={self.card.kind!r}, transitions={len(self)}, "
            f"episodes={self.num_episodes}, path={str(self.path) if self.path else None!r})"
        )

    def is_memmap(self) -> bool:
        """``True`` if every leaf of ``td`` is a memory-mapped tensor of a file under ``path``."""
        if self.path is None:
            return False
        root = os.path.realpath(self.path)
        for value in self._td.values(include_nested=True, leaves_only=True):
            if not isinstance(value, MemoryMappedTensor) or value.filename is None:
                return False
            if not os.path.realpath(value.filename).startswith(root + os.sep):
                return False
        return True

    def validate(self) -> None:
        """Run every check of :func:`~doi_torchrl.data.layout.validate_tensordict`."""
        validate_tensordict(self._td, self.card, path=self.path)

    def initial_indices(self) -> torch.Tensor:
        """Row indices of episode starts (``is_init``), int64 ``[num_episodes]``."""
        if self._initial_indices is None:
            self._initial_indices = self._td.get(IS_INIT).reshape(-1).nonzero().reshape(-1)
        return self._initial_indices

    def sampler(
        self,
        batch_size: int,
        *,
        device: torch.device | str | None = None,
        seed: int | None = None,
        keys: Sequence[NestedKey] | None = None,
        with_initial: bool = True,
        initial_keys: Sequence[NestedKey] | None = None,
        replacement: bool = True,
    ) -> TransitionSampler:
        """A :class:`~doi_torchrl.data.sampling.TransitionSampler` over this dataset (no copy).

        Batches hold ``keys`` (default: all) of B uniformly drawn transitions and, with
        ``with_initial``, an ``"initial"`` sub-batch of B episode-start states (the observation
        keys, or ``initial_keys``), drawn independently.
        """
        return TransitionSampler(
            self._td,
            batch_size,
            initial_indices=self.initial_indices() if with_initial else None,
            initial_keys=self.observation_keys if initial_keys is None else initial_keys,
            device=device,
            seed=seed,
            keys=keys,
            with_initial=with_initial,
            replacement=replacement,
        )

    def with_card(self, **changes: Any) -> OfflineDataset:
        """A dataset over the same data with card fields replaced (validated)."""
        out = type(self)(self._td, dataclasses.replace(self.card, **changes), path=self.path)
        out._writable = self._writable
        return out
