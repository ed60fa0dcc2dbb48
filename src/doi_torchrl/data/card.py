"""The dataset card: ``metadata.json`` saved beside the memory-mapped data (DESIGN §3).

Fields (``format_version`` 1):

- ``kind``: ``"offline"`` (transitions with actions) or ``"expert"`` (states only, no ``action``).
- ``num_transitions``, ``num_episodes``: must match the data (checked on load).
- ``episode_length``: the time limit (``None`` if there is none); a transition at that step must
  be ``truncated``, never ``terminated``.
- ``observation_keys``: the named feature keys, in the order in which they are concatenated
  into ``"observation"`` (empty if ``"observation"`` is the only state key).
- ``sources``: one :class:`Source` per data-collection policy; the per-transition ``source``
  key (int64) indexes this list.
- ``seed``, ``versions`` (package versions at creation), ``normalization`` (per observation key
  ``{"mean": [...], "std": [...]}`` over the root states, std floored), ``extra`` (free-form).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from doi_torchrl.io import atomic_write_text

from .errors import DatasetError

__all__ = ["FORMAT_VERSION", "METADATA_FILE", "DatasetCard", "Source", "package_versions"]

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
KINDS = ("offline", "expert")


@dataclass
class Source:
    """One data-collection policy of a dataset.

    ``params`` holds its parameters (e.g. gait height, noise scale), ``fraction`` its share of
    the transitions and ``transitions`` its transition count.
    """

    name: str
    params: dict[str, Any] = field(default_factory=dict)
    fraction: float | None = None
    transitions: int | None = None


@dataclass
class DatasetCard:
    """The metadata of one dataset (see the module docstring for the fields)."""

    num_transitions: int
    num_episodes: int
    kind: str = "offline"
    episode_length: int | None = None
    observation_keys: list[str] = field(default_factory=list)
    sources: list[Source] = field(default_factory=list)
    seed: int | None = None
    versions: dict[str, str] = field(default_factory=dict)
    normalization: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    @property
    def expert(self) -> bool:
        return self.kind == "expert"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, path: Any = None) -> DatasetCard:
        """Parse a card, refusing unknown format versions and missing or ill-typed fields."""
        if not isinstance(data, dict):
            raise DatasetError("metadata is not a JSON object", path=path)
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(
                "unsupported dataset format",
                key="format_version",
                expected=FORMAT_VERSION,
                found=version,
                path=path,
            )
        for name in ("num_transitions", "num_episodes"):
            if not isinstance(data.get(name), int):
                raise DatasetError(
                    "metadata field missing or not an integer",
                    key=name,
                    expected="int",
                    found=repr(data.get(name)),
                    path=path,
                )
        kind = data.get("kind", "offline")
        if kind not in KINDS:
            raise DatasetError(
                "unknown dataset kind", key="kind", expected=KINDS, found=kind, path=path
            )
        try:
            sources = [Source(**s) for s in data.get("sources", [])]
        except TypeError as err:
            msg = f"malformed sources entry ({err})"
            raise DatasetError(msg, key="sources", path=path) from err
        known = set(cls.__dataclass_fields__)
        kwargs = {k: v for k, v in data.items() if k in known and k != "sources"}
        return cls(**kwargs, sources=sources)

    def save(self, path: str | os.PathLike) -> None:
        """Write ``metadata.json`` into directory ``path`` atomically (temp file, then replace)."""
        atomic_write_text(json.dumps(self.to_dict(), indent=2), Path(path) / METADATA_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DatasetCard:
        target = Path(path) / METADATA_FILE
        if not target.is_file():
            raise DatasetError(f"no {METADATA_FILE} found", path=path)
        try:
            with open(target) as f:
                data = json.load(f)
        except json.JSONDecodeError as err:
            raise DatasetError(f"{METADATA_FILE} is not valid JSON ({err})", path=path) from err
        return cls.from_dict(data, path=path)


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape a dataset (recorded in the card)."""
    out = {"python": platform.python_version()}
    for name in ("doi-torchrl", "torch", "tensordict", "torchrl", "numpy", "mujoco", "dm-control"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out
