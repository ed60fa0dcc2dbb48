"""The files a recipe run leaves for other tools, as typed records: :class:`RunMetrics` (the
``metrics.json`` of ``recipes/doi.py``, any task, DOI or the SMODICE baseline) with a
:class:`SkillMetrics` per skill and :class:`RunHistory`
(``history.json``). The meaning of the numbers: docs/algorithm.md, "Evaluation protocol".

Each record's fields, in the order the recipes write them, are its schema: ``to_dict()`` (the
JSON object; optional ``None`` entries left out, then ``extra``, the keys not in the schema,
as read), ``write(path)`` (atomic) and ``read(path)`` / ``from_dict(d, path=)``, which check
every key's type and shape and raise :class:`ReadBackError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from doi_torchrl.io import ReadBackError, atomic_write_json, read_json

__all__ = ["RunHistory", "RunMetrics", "SkillMetrics"]


def _where(path: str | os.PathLike | None) -> str:
    return f"{os.fspath(path)}: " if path is not None else ""


def _fail(path, key: str, expected: str, value: Any) -> ReadBackError:
    if isinstance(value, list | dict):
        got = f"{type(value).__name__} of length {len(value)}"
    else:
        got = f"{type(value).__name__} {value!r}"
    return ReadBackError(f"{_where(path)}key {key!r} must be {expected}, got {got}")


def _number(value: Any, path, key: str) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, key, "a number", value)
    return value


def _integer(value: Any, path, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _fail(path, key, "an integer", value)
    return value


def _string(value: Any, path, key: str) -> str:
    if not isinstance(value, str):
        raise _fail(path, key, "a string", value)
    return value


def _mapping(value: Any, path, key: str) -> dict:
    if not isinstance(value, dict):
        raise _fail(path, key, "a JSON object", value)
    return value


def _vector(value: Any, path, key: str, length: int | None = None) -> list:
    if not isinstance(value, list) or (length is not None and len(value) != length):
        n = "" if length is None else f"{length} "
        raise _fail(path, key, f"a list of {n}numbers", value)
    return [_number(v, path, f"{key}[{i}]") for i, v in enumerate(value)]


def _number_map(value: Any, path, key: str) -> dict[str, float]:
    return {k: _number(v, path, f"{key}.{k}") for k, v in _mapping(value, path, key).items()}


def _source_mass(value: Any, path, key: str, length: int | None = None) -> dict[str, list]:
    value = _mapping(value, path, key)
    return {name: _vector(v, path, f"{key}.{name}", length) for name, v in value.items()}


def _matrix(value: Any, path, key: str, rows: int, cols: int | None) -> list[list]:
    shape = f"must have shape [iterations={rows}, num_skills={cols}]"
    if not isinstance(value, list) or len(value) != rows:
        got = len(value) if isinstance(value, list) else type(value).__name__
        raise ReadBackError(f"{_where(path)}key {key!r} {shape}, got {got} rows")
    out = []
    for i, row in enumerate(value):
        if not isinstance(row, list) or (cols is not None and len(row) != cols):
            got = [rows, len(row) if isinstance(row, list) else type(row).__name__]
            raise ReadBackError(f"{_where(path)}key {key!r} {shape}, got {got} (row {i})")
        out.append(_vector(row, path, f"{key}[{i}]", cols))
    return out


#: The check of each field type (annotations without ``| None``).
_CHECKS = {
    "float": _number,
    "int": _integer,
    "str": _string,
    "dict[str, Any]": _mapping,
    "dict[str, float]": _number_map,
    "list[float]": _vector,
    "dict[str, list[float]]": _source_mass,
}


class _JSONRecord:
    """``to_dict`` / ``write`` / ``read`` / ``from_dict`` of the records below (dataclasses)."""

    WHAT: ClassVar[str] = "metrics.json"  # the file, in error messages
    REQUIRED: ClassVar[tuple[str, ...]] = ()
    _PER_SKILL: ClassVar[tuple[str, ...]] = ()  # lists / masses of one number per skill

    @classmethod
    def _order(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls) if f.name not in ("extra", "path")]

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: the schema's keys in order (optional ``None`` entries left out), then
        ``extra``."""
        out: dict[str, Any] = {}
        for key in self._order():
            value = getattr(self, key)
            if value is None and key not in self.REQUIRED:
                continue
            if isinstance(value, list) and value and isinstance(value[0], _JSONRecord):
                value = [v.to_dict() for v in value]
            out[key] = value
        out.update(getattr(self, "extra", {}) or {})
        return out

    def write(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as indented JSON, atomically."""
        return atomic_write_json(self.to_dict(), path)

    @classmethod
    def read(cls, path: str | os.PathLike, **kwargs: Any):
        """Read and validate ``path`` (keyword arguments go to ``from_dict``); any failure names
        the file (and the key)."""
        try:
            raw = read_json(path, cls.WHAT)
        except ReadBackError as err:
            raise ReadBackError(str(err)) from err
        return cls.from_dict(raw, path=path, **kwargs)

    @classmethod
    def _object(cls, d: Any, path) -> dict:
        """``d`` as a dict holding every required key."""
        if not isinstance(d, Mapping):
            raise ReadBackError(
                f"{_where(path)}expected a JSON object ({cls.WHAT}), got {type(d).__name__}"
            )
        for key in cls.REQUIRED:
            if key not in d:
                raise ReadBackError(
                    f"{_where(path)}missing required key {key!r} ({cls.WHAT} of "
                    f"{cls.__name__}; has {sorted(d)})"
                )
        return dict(d)

    @classmethod
    def _fields(cls, d: Mapping, path, prefix: str = "", z: int | None = None) -> dict[str, Any]:
        """Every schema key of ``d`` checked against its field's type (``None`` where the field
        allows it), then ``extra``."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            kind, optional = str(f.type).removesuffix(" | None"), str(f.type).endswith("| None")
            if f.name in ("extra", "path") or kind not in _CHECKS:
                continue
            value = d.get(f.name)
            if value is None and optional:
                out[f.name] = None
            else:
                extra = (z,) if f.name in cls._PER_SKILL else ()
                out[f.name] = _CHECKS[kind](value, path, prefix + f.name, *extra)
        out["extra"] = {k: v for k, v in d.items() if k not in cls._order()}
        return out

    @classmethod
    def from_dict(cls, d: Any, *, path: str | os.PathLike | None = None):
        """Validate a parsed file; errors name ``path`` and the key."""
        return cls(**cls._fields(cls._object(d, path), path), path=_path(path))


def _path(path: str | os.PathLike | None) -> Path | None:
    return None if path is None else Path(path)


@dataclasses.dataclass(kw_only=True)
class SkillMetrics(_JSONRecord):
    """One skill's evaluation (``RunMetrics.per_skill``): its return as % of the expert's (None:
    a run with ``evaluate=false``); SOLO12's body-frame and world velocities (m/s), mean base
    height (m), falls (over its rollouts) and mean episode length (steps); where its weights go
    in D_O (:mod:`doi_torchrl.metrics.behavior`): the share per behaviour, shortly before a fall
    and, with absorbing states, on the absorbing-state rows (the other shares are over D_O's
    transitions), the η_z-weighted data height (m) and ``policy_height_rank``, the share on data
    no higher than the policy walks (0.5: the weights' median). A task's own entries (e.g.
    ``success_rate``) are kept in ``extra``."""

    skill: int | None = None
    return_pct_expert: float | None
    forward_velocity: float | None = None
    world_velocity: float | None = None
    base_height: float | None = None
    falls: int | None = None
    episode_length: float | None = None
    eta_mass_by_behavior: dict[str, float] | None = None
    eta_mass_before_fall: float | None = None
    weighted_data_height: float | None = None
    policy_height_rank: float | None = None
    eta_mass_absorbing: float | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    REQUIRED: ClassVar[tuple[str, ...]] = ("return_pct_expert",)

    @classmethod
    def from_dict(cls, d: Any, *, path=None, key: str = "per_skill[?]") -> SkillMetrics:
        """Validate one ``per_skill`` entry; errors name ``key`` (e.g. ``per_skill[1]``)."""
        if not isinstance(d, Mapping):
            raise _fail(path, key, "a JSON object", d)
        for name in cls.REQUIRED:
            if name not in d:
                raise ReadBackError(f"{_where(path)}missing required key '{key}.{name}'")
        return cls(**cls._fields(d, path, f"{key}."))


@dataclasses.dataclass(kw_only=True)
class RunMetrics(_JSONRecord):
    """``metrics.json`` of one run of ``recipes/doi.py`` (any task): DOI's, or with ``method``
    ``"smodice"`` the SMODICE baseline's (one skill, η_Ẽ's weights, ε recorded as 0: its
    occupancy is the expert's estimate itself).

    Required: ``epsilon`` (ε), ``num_skills`` (Z), ``seed``, ``eta_l1_distance`` (offline
    diversity, 0 … 2), ``return_pct_expert`` (the skills' mean return as % of the expert's;
    ``None``: ``evaluate=false``) and ``per_skill`` (a :class:`SkillMetrics` per skill). The rest
    is optional, so that older files read and tasks without SOLO12's body quantities
    (``sf_l2_distance``, ``base_height_std``: the std over skills of their mean base height, m)
    leave them out: ``kl_estimate`` (φ_z on the dataset), ``kl_estimate_batch`` (on the last
    batch) and ``multiplier`` (σ(μ_z)), each ``[Z]``; ``eta_mass_by_source`` (``{source: [Z]}``)
    and, for η_Ẽ, ``expert_eta_mass_by_source`` / ``_by_behavior`` (``{name: [1]}``),
    ``_before_fall`` / ``_absorbing`` (``[1]``); free-form objects; ``timings_s`` (seconds per
    stage). ``path`` is the file the record was read from (not written).
    """

    epsilon: float
    num_skills: int
    diversity_scale: float | None = None
    seed: int
    preset: str | None = None
    method: str | None = None
    eta_l1_distance: float
    sf_l2_distance: float | None = None
    return_pct_expert: float | None
    base_height_std: float | None = None
    kl_estimate: list[float] | None = None
    kl_estimate_batch: list[float] | None = None
    multiplier: list[float] | None = None
    expert_return: float | None = None
    per_skill: list[SkillMetrics]
    eta_mass_by_source: dict[str, list[float]] | None = None
    expert_eta_mass_by_source: dict[str, list[float]] | None = None
    expert_ratios: dict[str, Any] | None = None
    weights: dict[str, Any] | None = None
    features: dict[str, Any] | None = None
    extraction: dict[str, Any] | None = None
    device: str | None = None
    timings_s: dict[str, float] | None = None
    total_time_s: float | None = None
    expert_eta_mass_by_behavior: dict[str, list[float]] | None = None
    expert_eta_mass_before_fall: list[float] | None = None
    expert_eta_mass_absorbing: list[float] | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    path: Path | None = dataclasses.field(default=None, compare=False, repr=False)

    REQUIRED: ClassVar[tuple[str, ...]] = (
        "epsilon",
        "num_skills",
        "seed",
        "eta_l1_distance",
        "return_pct_expert",
        "per_skill",
    )
    _PER_SKILL = ("kl_estimate", "kl_estimate_batch", "multiplier", "eta_mass_by_source")

    def __post_init__(self) -> None:
        self.per_skill = [
            s if isinstance(s, SkillMetrics) else SkillMetrics.from_dict(s, key=f"per_skill[{i}]")
            for i, s in enumerate(self.per_skill)
        ]

    @classmethod
    def from_dict(cls, d: Any, *, path: str | os.PathLike | None = None) -> RunMetrics:
        """Validate a parsed ``metrics.json``; errors name ``path`` and the key."""
        d = cls._object(d, path)
        z = _integer(d["num_skills"], path, "num_skills")
        per_skill = d["per_skill"]
        if not isinstance(per_skill, list) or len(per_skill) != z:
            got = len(per_skill) if isinstance(per_skill, list) else type(per_skill).__name__
            raise ReadBackError(
                f"{_where(path)}key 'per_skill' must list num_skills={z} skills, got {got}"
            )
        skills = [
            SkillMetrics.from_dict(s, path=path, key=f"per_skill[{i}]")
            for i, s in enumerate(per_skill)
        ]
        return cls(**cls._fields(d, path, z=z), per_skill=skills, path=_path(path))

    @property
    def skill_heights(self) -> list[float]:
        """Each skill's mean base height (m); ``[]`` where a skill has none."""
        if any(s.base_height is None for s in self.per_skill):
            return []
        return [float(s.base_height) for s in self.per_skill]

    @property
    def skill_returns(self) -> list[float]:
        """Each skill's return (% of the expert); ``[]`` for a run with ``evaluate=false``."""
        if any(s.return_pct_expert is None for s in self.per_skill):
            return []
        return [float(s.return_pct_expert) for s in self.per_skill]


def is_doi_metrics(d: Any) -> bool:
    """Whether a parsed ``metrics.json`` is a DOI run's: not the SMODICE baseline's
    (``"method": "smodice"``), nor another file without ``epsilon``, ``num_skills`` or
    ``eta_l1_distance``."""
    return (
        isinstance(d, Mapping)
        and d.get("method", "doi") == "doi"
        and any(k in d for k in ("epsilon", "num_skills", "eta_l1_distance"))
    )


@dataclasses.dataclass(kw_only=True)
class RunHistory(_JSONRecord):
    """``history.json`` of a DOI run, one entry per logged iteration: ``iteration`` ``[T]``,
    ``multiplier`` (σ(μ_z)) and ``kl_estimate`` (φ_z on the batch) ``[T, Z]``, and ``columns``,
    every other curve the trainer logged (e.g. ``eta_l1``), as read."""

    WHAT: ClassVar[str] = "history.json"

    iteration: list[float]
    multiplier: list[list[float]]
    kl_estimate: list[list[float]]
    columns: dict[str, Any] = dataclasses.field(default_factory=dict)
    path: Path | None = dataclasses.field(default=None, compare=False, repr=False)

    REQUIRED: ClassVar[tuple[str, ...]] = ("iteration", "multiplier", "kl_estimate")

    def to_dict(self) -> dict[str, Any]:
        """The ``history.json`` object."""
        return {
            "iteration": self.iteration,
            "multiplier": self.multiplier,
            "kl_estimate": self.kl_estimate,
            **self.columns,
        }

    @classmethod
    def from_dict(
        cls, d: Any, *, path: str | os.PathLike | None = None, num_skills: int | None = None
    ) -> RunHistory:
        """Validate a parsed ``history.json``; ``num_skills`` (when given) fixes Z."""
        d = cls._object(d, path)
        it = _vector(d["iteration"], path, "iteration")
        return cls(
            iteration=it,
            multiplier=_matrix(d["multiplier"], path, "multiplier", len(it), num_skills),
            kl_estimate=_matrix(d["kl_estimate"], path, "kl_estimate", len(it), num_skills),
            columns={k: v for k, v in d.items() if k not in cls.REQUIRED},
            path=_path(path),
        )
