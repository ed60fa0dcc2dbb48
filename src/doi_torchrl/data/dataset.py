"""The offline dataset type (docs/algorithm.md, "Data layout"): :class:`OfflineDataset`.

On disk a dataset is one directory, the memory-mapped TensorDict (``meta.json``, ``*.memmap``,
``next/...``: ``TensorDict.load_memmap(path)`` reads it) and the card ``metadata.json``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from doi_torchrl.io import remove_stale_staging, replace_dir, staging_dir

from .card import METADATA_FILE, DatasetCard, DatasetError, Source, package_versions
from .layout import (
    ACTION,
    EPISODE,
    IS_INIT,
    OBSERVATION,
    SOURCE,
    _episode_starts,
    _has,
    canonicalize,
    card_entries,
    observation_keys,
    validate_tensordict,
)
from .normalization import compute_normalization

__all__ = ["OfflineDataset"]


def _check_memmap_sizes(path: Path, prefix: Path | None = None) -> None:
    """Refuse a ``.memmap`` file whose size differs from its shape and dtype in ``meta.json``,
    before anything is mapped (a damaged or truncated copy)."""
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


class OfflineDataset:
    """N transitions (or, ``expert``, states only: no ``action``, the reward optional) with their
    :class:`~doi_torchrl.data.DatasetCard`: ``dataset.td`` (batch ``[N]``; memory-mapped
    read-only once loaded), ``dataset.card``, ``dataset.path``, ``len(dataset)``."""

    def __init__(
        self, td: TensorDictBase, card: DatasetCard, *, path=None, validate: bool = True
    ) -> None:
        self.td = td
        self.card = card
        self.path = None if path is None else Path(path)
        if validate:
            validate_tensordict(td, card, path=self.path)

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
    ) -> OfflineDataset:
        """Build and validate a dataset from a TensorDict of batch ``[N]`` (not modified).

        The input is brought to the layout (:func:`~doi_torchrl.data.layout.canonicalize`);
        a missing ``"observation"`` is the concatenation of ``observation_keys`` (also under
        ``"next"``); ``sources`` without ``transitions`` / ``fraction`` get them from the
        ``source`` key; the card's normalisation statistics are computed here, once.
        """
        td = canonicalize(td.apply(lambda x: x))  # new structure, same leaves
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
        action = td.get(ACTION) if _has(td, ACTION) else None
        card = DatasetCard(
            num_transitions=n,
            num_episodes=int(td.get(IS_INIT).sum()) if _has(td, IS_INIT) else 0,
            kind="expert" if expert else "offline",
            episode_length=episode_length,
            observation_keys=list(feats),
            sources=src_list,
            seed=seed,
            versions=package_versions(),
            extra=dict(extra or {}),
            entries=card_entries(td),
            action_dim=int(action.shape[1]) if action is not None and action.ndim == 2 else None,
        )
        validate_tensordict(td, card)  # the structure first, then statistics over it
        stats = compute_normalization(td, [OBSERVATION, *feats])
        card.normalization = {
            key: {"mean": mean.tolist(), "std": std.tolist()} for key, (mean, std) in stats.items()
        }
        return cls(td, card, validate=False)

    @classmethod
    def from_replay_buffer(cls, buffer: Any, **kwargs: Any) -> OfflineDataset:
        """Build from a TorchRL replay buffer's content (e.g. filled by a ``Collector``).

        Storages are flattened; ``("collector", "traj_ids")`` becomes a missing ``episode``, and
        interleaved episodes are stably sorted by it; ``"index"`` and ``"collector"`` are
        dropped. Keyword arguments are those of :meth:`from_tensordict`.
        """
        if len(buffer) == 0:
            raise DatasetError("empty replay buffer", key="batch_size", expected="N > 0", found=0)
        td = buffer[:]
        if td.batch_dims > 1:
            td = td.reshape(-1)
        traj = ("collector", "traj_ids")
        if not _has(td, EPISODE) and _has(td, traj):
            td.set(EPISODE, td.get(traj).reshape(-1).to(torch.int64))
        td = td.exclude("index", "collector")
        if _has(td, EPISODE):
            episode = td.get(EPISODE).reshape(-1)
            if int(_episode_starts(episode).sum()) != int(torch.unique(episode).numel()):
                td = td[torch.sort(episode, stable=True).indices]
            td = td.exclude(IS_INIT)  # re-derived: sorting or a wrapped buffer moves the starts
        return cls.from_tensordict(td, **kwargs)

    @classmethod
    def load(cls, path: str | os.PathLike, *, expert: bool | None = None) -> OfflineDataset:
        """Map the dataset at ``path`` read-only (copy-on-write: in-place changes to ``td`` never
        reach the files) and validate it; ``expert`` (optional) asserts the card's kind. A
        missing directory or card, a ``.memmap`` file of the wrong size, unreadable data or any
        layout violation raises :class:`DatasetError`."""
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
            td = TensorDict.load_memmap(path, mode="r")
        except Exception as err:  # tensordict raises various errors for broken directories
            raise DatasetError(f"cannot read the memory-mapped data ({err})", path=path) from err
        if not isinstance(td, TensorDictBase):
            raise DatasetError("data is not a TensorDict", path=path)
        return cls(td.lock_(), card, path=path)

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> OfflineDataset:
        """Write the dataset to directory ``path`` atomically and return it loaded from there.

        It is written into a staging directory beside ``path`` (removed on any error; those of
        killed saves are removed first), then renamed into place. An existing ``path`` is
        refused unless ``overwrite``, and then only if it is empty or holds a dataset and
        nothing else (a file of the user's is never deleted).
        """
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
            if not path.is_dir() or (any(path.iterdir()) and not (path / METADATA_FILE).is_file()):
                raise FileExistsError(f"{path} exists and is not a dataset; refusing to replace")
            foreign = sorted(
                p
                for p in path.rglob("*")
                if not p.is_dir()
                and p.suffix != ".memmap"
                and p.name not in ("meta.json", METADATA_FILE)
            )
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
            self.td.memmap(prefix=tmp, copy_existing=True)
            self.card.save(tmp)
            replace_dir(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return type(self).load(path)

    @property
    def expert(self) -> bool:
        """``True`` for a states-only expert dataset."""
        return self.card.expert

    @property
    def observation_keys(self) -> list[str]:
        """``"observation"`` then the card's feature keys (all also under ``"next"``)."""
        return observation_keys(self.card)

    def __len__(self) -> int:
        return self.td.shape[0]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(kind={self.card.kind!r}, transitions={len(self)}, "
            f"episodes={self.card.num_episodes}, path={str(self.path) if self.path else None!r})"
        )
