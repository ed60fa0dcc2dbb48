"""The dataset card (``metadata.json`` beside the memory-mapped data) and :class:`DatasetError`.

Fields (``format_version`` 1): ``kind`` (``"offline"``, or ``"expert"``: states only);
``num_transitions`` and ``num_episodes`` (checked against the data); ``episode_length`` (the time
limit or ``None``); ``observation_keys`` (the feature keys concatenated into ``"observation"``,
in order); ``sources`` (one :class:`Source` per collection policy, indexed by the ``"source"``
key); ``seed``; ``versions``; ``normalization`` (per observation key ``{"mean", "std"}`` over the
root states); ``extra`` (free-form); ``action_dim`` and ``entries`` (per data key, nested keys
joined by ``"/"``, its dtype and feature shape), both checked against the data. Every field is
type-checked when a card is read; a wrong type names the field and the file.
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

__all__ = ["DatasetCard", "DatasetError", "Source"]

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
KINDS = ("offline", "expert")


class DatasetError(ValueError):
    """Data that does not have the layout of docs/algorithm.md, "Data layout".

    The message names the key, what was expected, what was found and the dataset's path
    (``"<in-memory>"`` for one not saved); the same pieces are attributes.
    """

    def __init__(
        self, problem: str, *, key: Any = None, expected: Any = None, found: Any = None, path=None
    ) -> None:
        self.problem, self.key, self.expected, self.found = problem, key, expected, found
        self.path = "<in-memory>" if path is None else str(path)
        parts = [problem]
        if key is not None:
            parts.append(f"key {key!r}")
        if expected is not None or found is not None:
            parts.append(f"expected {expected}, found {found}")
        parts.append(f"dataset: {self.path}")
        super().__init__("; ".join(parts))


@dataclass
class Source:
    """One collection policy: its ``params``, its share ``fraction`` and ``transitions`` count."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)
    fraction: float | None = None
    transitions: int | None = None


@dataclass
class DatasetCard:
    """The metadata of one dataset (the fields: the module docstring)."""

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
        """Parse a card, refusing unknown format versions, missing or ill-typed fields (each
        refusal names ``path``)."""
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
        """Write ``<path>/metadata.json`` atomically."""
        atomic_write_text(json.dumps(self.to_dict(), indent=2), Path(path) / METADATA_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DatasetCard:
        """Read ``<path>/metadata.json``; anything unreadable or ill-typed names the file."""
        target = Path(path) / METADATA_FILE
        if not target.is_file():
            raise DatasetError(f"no {METADATA_FILE} found", path=path)
        try:
            data = json.loads(target.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as err:
            raise DatasetError(
                f"{METADATA_FILE} is not UTF-8 text (byte {err.start}: {err.reason})", path=target
            ) from err
        except OSError as err:
            raise DatasetError(f"{METADATA_FILE} cannot be read ({err})", path=target) from err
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
    return _is_number(x) or (isinstance(x, list) and all(_is_number_array(v) for v in x))


def _optional(check: Any) -> Any:
    return lambda x: x is None or check(x)


def _dict_of(check: Any) -> Any:
    return lambda x: isinstance(x, dict) and all(check(v) for v in x.values())


def _is_str(x: Any) -> bool:
    return isinstance(x, str)


def _is_dict(x: Any) -> bool:
    return isinstance(x, dict)


_FIELD_TYPES = (
    ("num_transitions", _is_int, "int"),
    ("num_episodes", _is_int, "int"),
    ("kind", _is_str, "str"),
    ("episode_length", _optional(_is_int), "int or null"),
    ("observation_keys", lambda x: _is_list(x, _is_str), "list of str"),
    ("sources", lambda x: isinstance(x, list), "list of objects"),
    ("seed", _optional(_is_int), "int or null"),
    ("versions", _dict_of(_is_str), "object of str"),
    ("normalization", _dict_of(_is_dict), "object of {mean, std}"),
    ("extra", _is_dict, "object"),
    ("action_dim", _optional(_is_int), "int or null"),
    ("entries", _dict_of(_is_dict), "object of {dtype, shape}"),
)
_SOURCE_TYPES = (
    ("name", _is_str, "str"),
    ("params", _is_dict, "object"),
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
