"""The dataset card: ``metadata.json`` saved beside the memory-mapped data
(docs/algorithm.md, "Data layout").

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
- ``entries`` (optional): per data key (nested keys joined with ``"/"``) its ``dtype`` and its
  feature ``shape`` (all but the batch dimension), recorded at creation; the loader refuses
  data whose dtype or shape differs. ``action_dim`` (optional): the width of ``action``.

Every field is type-checked when a card is read; a wrong type names the field and the file.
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
    action_dim: int | None = None
    entries: dict[str, dict[str, Any]] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    @property
    def expert(self) -> bool:
        return self.kind == "expert"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, path: Any = None) -> DatasetCard:
        """Parse a card, refusing unknown format versions and missing or ill-typed fields.

        ``path`` is the card's file (or the dataset directory), named in every refusal.
        """
        if not isinstance(data, dict):
            raise DatasetError(
                f"{METADATA_FILE} does not hold a JSON object",
                expected="object",
                found=type(data).__name__,
                path=path,
            )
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
            if name not in data:
                raise DatasetError(
                    f"{METADATA_FILE} field missing", key=name, expected="int", path=path
                )
        for name, check, expected in _FIELD_TYPES:
            if name in data and not check(data[name]):
                _wrong_type(name, expected, data[name], path)
        kind = data.get("kind", "offline")
        if kind not in KINDS:
            raise DatasetError(
                "unknown dataset kind", key="kind", expected=KINDS, found=kind, path=path
            )
        sources = []
        for i, entry in enumerate(data.get("sources", [])):
            if not isinstance(entry, dict):
                _wrong_type(f"sources[{i}]", "object", entry, path)
            for name, check, expected in _SOURCE_TYPES:
                if (name in entry or name == "name") and not check(entry.get(name)):
                    _wrong_type(f"sources[{i}].{name}", expected, entry.get(name), path)
            unknown = sorted(set(entry) - {n for n, _, _ in _SOURCE_TYPES})
            if unknown:
                raise DatasetError(
                    f"unknown field in {METADATA_FILE}",
                    key=f"sources[{i}].{unknown[0]}",
                    expected=[n for n, _, _ in _SOURCE_TYPES],
                    found=unknown,
                    path=path,
                )
            sources.append(Source(**entry))
        for key, stats in data.get("normalization", {}).items():
            for part in ("mean", "std"):
                value = stats.get(part) if isinstance(stats, dict) else None
                if not _is_number_array(value):
                    _wrong_type(f"normalization.{key}.{part}", "list of numbers", value, path)
        for key, entry in data.get("entries", {}).items():
            ok = (
                isinstance(entry, dict)
                and isinstance(entry.get("dtype"), str)
                and _is_list(entry.get("shape"), _is_int)
            )
            if not ok:
                _wrong_type(f"entries.{key}", '{"dtype": str, "shape": [int, ...]}', entry, path)
        known = set(cls.__dataclass_fields__)
        kwargs = {k: v for k, v in data.items() if k in known and k != "sources"}
        return cls(**kwargs, sources=sources)

    def save(self, path: str | os.PathLike) -> None:
        """Write ``metadata.json`` into directory ``path`` atomically (temp file, then replace)."""
        atomic_write_text(json.dumps(self.to_dict(), indent=2), Path(path) / METADATA_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DatasetCard:
        """Read ``<path>/metadata.json``; anything unreadable or ill-typed names the file."""
        target = Path(path) / METADATA_FILE
        if not target.is_file():
            raise DatasetError(f"no {METADATA_FILE} found", path=path)
        try:
            text = target.read_bytes().decode("utf-8")
        except UnicodeDecodeError as err:
            raise DatasetError(
                f"{METADATA_FILE} is not UTF-8 text (byte {err.start}: {err.reason})", path=target
            ) from err
        except OSError as err:
            raise DatasetError(f"{METADATA_FILE} cannot be read ({err})", path=target) from err
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise DatasetError(f"{METADATA_FILE} is not valid JSON ({err})", path=target) from err
        return cls.from_dict(data, path=target)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_list(x: Any, item: Any) -> bool:
    return isinstance(x, list) and all(item(v) for v in x)


def _is_number_array(x: Any) -> bool:
    """A number or a (nested) list of numbers."""
    return _is_number(x) or (isinstance(x, list) and all(_is_number_array(v) for v in x))


def _optional(check: Any) -> Any:
    return lambda x: x is None or check(x)


def _dict_of(check: Any) -> Any:
    return lambda x: isinstance(x, dict) and all(check(v) for v in x.values())


_FIELD_TYPES = (
    ("num_transitions", _is_int, "int"),
    ("num_episodes", _is_int, "int"),
    ("kind", lambda x: isinstance(x, str), "str"),
    ("episode_length", _optional(_is_int), "int or null"),
    ("observation_keys", lambda x: _is_list(x, lambda v: isinstance(v, str)), "list of str"),
    ("sources", lambda x: isinstance(x, list), "list of objects"),
    ("seed", _optional(_is_int), "int or null"),
    ("versions", _dict_of(lambda v: isinstance(v, str)), "object of str"),
    ("normalization", _dict_of(lambda v: isinstance(v, dict)), "object of {mean, std}"),
    ("extra", lambda x: isinstance(x, dict), "object"),
    ("action_dim", _optional(_is_int), "int or null"),
    ("entries", _dict_of(lambda v: isinstance(v, dict)), "object of {dtype, shape}"),
)
_SOURCE_TYPES = (
    ("name", lambda x: isinstance(x, str), "str"),
    ("params", lambda x: isinstance(x, dict), "object"),
    ("fraction", _optional(_is_number), "number or null"),
    ("transitions", _optional(_is_int), "int or null"),
)


def _wrong_type(name: str, expected: str, value: Any, path: Any) -> None:
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    raise DatasetError(
        f"{METADATA_FILE} field has the wrong type",
        key=name,
        expected=expected,
        found=f"{type(value).__name__} {text}",
        path=path,
    )


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape a dataset (recorded in the card)."""
    out = {"python": platform.python_version()}
    for name in ("doi-torchrl", "torch", "tensordict", "torchrl", "numpy", "mujoco", "dm-control"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out
