"""The files a recipe run leaves in its ``out_dir`` for other tools: ``metrics.json`` and
``history.json``, as typed records.

* :class:`RunMetrics` is the ``metrics.json`` of ``recipes/doi.py`` (one DOI run, any task);
* :class:`SMODICERunMetrics` is the ``metrics.json`` of ``recipes/smodice_solo12.py`` (one
  SMODICE policy);
* :class:`SkillMetrics` is one entry of ``RunMetrics.per_skill`` (what
  :func:`doi_torchrl.evaluation.evaluate_skills` reports per skill);
* :class:`RunHistory` is ``history.json``: the DOI trainer's curves, per-skill values as
  ``[iterations, Z]`` lists.

Each has ``to_dict()`` (the JSON object, keys in the order the recipes write them; optional
entries that are ``None`` left out), ``write(path)`` (atomic) and ``read(path)`` /
``from_dict(d, path=)``, which check every key's type and shape and raise
:class:`MetricsFileError` naming the file and the key. Keys a newer writer adds are kept in
``extra`` and written back unchanged. The meaning of the numbers is in docs/algorithm.md,
"Evaluation protocol".
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from doi_torchrl.io import ReadBackError, atomic_write_json, read_json

__all__ = [
    "DOI_MARKERS",
    "MetricsFileError",
    "RunHistory",
    "RunMetrics",
    "SMODICERunMetrics",
    "SkillMetrics",
    "is_doi_metrics",
]

#: Keys of which a DOI ``metrics.json`` holds at least one (the SMODICE recipe's holds none).
DOI_MARKERS = ("epsilon", "num_skills", "eta_l1_distance")


class MetricsFileError(ValueError):
    """A ``metrics.json`` / ``history.json`` that does not match its schema (file and key named)."""


# ------------------------------------------------------------------------------ type checks
def _where(path: str | os.PathLike | None) -> str:
    return f"{os.fspath(path)}: " if path is not None else ""


def _fail(path, key: str, expected: str, value: Any) -> MetricsFileError:
    got = (
        f"{type(value).__name__} {value!r}"
        if not isinstance(value, list | dict)
        else (f"{type(value).__name__} of length {len(value)}")
    )
    return MetricsFileError(f"{_where(path)}key {key!r} must be {expected}, got {got}")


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


def _vector(value: Any, path, key: str, length: int | None) -> list:
    if not isinstance(value, list) or (length is not None and len(value) != length):
        n = "" if length is None else f"{length} "
        raise _fail(path, key, f"a list of {n}numbers", value)
    return [_number(v, path, f"{key}[{i}]") for i, v in enumerate(value)]


def _matrix(value: Any, path, key: str, rows: int, cols: int | None) -> list[list]:
    if not isinstance(value, list) or len(value) != rows:
        got = len(value) if isinstance(value, list) else type(value).__name__
        raise MetricsFileError(
            f"{_where(path)}key {key!r} must have shape [iterations={rows}, "
            f"num_skills={cols}], got {got} rows"
        )
    out = []
    for i, row in enumerate(value):
        if not isinstance(row, list) or (cols is not None and len(row) != cols):
            shape = [rows, len(row) if isinstance(row, list) else type(row).__name__]
            raise MetricsFileError(
                f"{_where(path)}key {key!r} must have shape [iterations={rows}, "
                f"num_skills={cols}], got {shape} (row {i})"
            )
        out.append(_vector(row, path, f"{key}[{i}]", cols))
    return out


def _source_mass(value: Any, path, key: str, length: int | None) -> dict[str, list]:
    value = _mapping(value, path, key)
    return {name: _vector(v, path, f"{key}.{name}", length) for name, v in value.items()}


# --------------------------------------------------------------------------------- the base
class _JSONRecord:
    """Shared ``to_dict`` / ``write`` / ``read`` of the records below (dataclasses)."""

    #: What the file is called in error messages.
    WHAT: ClassVar[str] = "metrics.json"

    #: The keys always written, and the order the recipes write all keys in.
    REQUIRED: ClassVar[tuple[str, ...]] = ()
    _ORDER: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: keys in the recipes' order, optional ``None`` entries left out, then
        ``extra``."""
        out: dict[str, Any] = {}
        for key in self._ORDER:
            value = getattr(self, key)
            if value is None and key not in self.REQUIRED:
                continue
            if isinstance(value, list) and value and isinstance(value[0], _JSONRecord):
                value = [v.to_dict() for v in value]
            out[key] = value
        out.update(getattr(self, "extra", {}) or {})
        return out

    def write(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as indented JSON, atomically (a temporary name, then renamed)."""
        return atomic_write_json(self.to_dict(), path)

    @classmethod
    def read(cls, path: str | os.PathLike):
        """Read and validate ``path``; any failure names the file (and the key)."""
        try:
            raw = read_json(path, cls.WHAT)
        except ReadBackError as err:
            raise MetricsFileError(str(err)) from err
        return cls.from_dict(raw, path=path)

    @classmethod
    def _check_object(cls, d: Any, path) -> dict:
        if not isinstance(d, Mapping):
            raise MetricsFileError(
                f"{_where(path)}expected a JSON object ({cls.WHAT}), got {type(d).__name__}"
            )
        return dict(d)

    @classmethod
    def _require(cls, d: Mapping, keys, path) -> None:
        for key in keys:
            if key not in d:
                raise MetricsFileError(
                    f"{_where(path)}missing required key {key!r} ({cls.WHAT} of "
                    f"{cls.__name__}; has {sorted(d)})"
                )

    @classmethod
    def _extra(cls, d: Mapping) -> dict:
        names = {f.name for f in dataclasses.fields(cls)}
        return {k: v for k, v in d.items() if k not in names}


# ------------------------------------------------------------------------------ per skill
@dataclasses.dataclass
class SkillMetrics(_JSONRecord):
    """One skill's evaluation: return as % of the expert's; SOLO12 adds velocities (m/s), mean
    base height (m), falls (count over its rollouts) and mean episode length (steps); optionally
    where its weights η_z go in D_O: share per behaviour (``{behaviour: share}``), share on the
    transitions shortly before a fall, the η_z-weighted mean base height of the data (m)
    (:mod:`doi_torchrl.metrics.behavior`), the share of η_z on data no higher than the policy's
    own mean base height (``policy_height_rank``: 0.5 at the weights' median height), and, with
    absorbing states, the share of η_z on the
    absorbing-state rows (``eta_mass_absorbing``; the other shares are over D_O's transitions,
    renormalised on them). A task's own entries (e.g. ``success_rate``) are kept in ``extra``,
    after the schema's keys."""

    return_pct_expert: float | None  # None: evaluate=false
    base_height: float | None = None
    skill: int | None = None
    forward_velocity: float | None = None
    world_velocity: float | None = None
    falls: int | None = None
    episode_length: float | None = None
    eta_mass_by_behavior: dict[str, float] | None = None
    eta_mass_before_fall: float | None = None
    weighted_data_height: float | None = None
    policy_height_rank: float | None = None
    eta_mass_absorbing: float | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    REQUIRED: ClassVar[tuple[str, ...]] = ("return_pct_expert",)
    _ORDER: ClassVar[tuple[str, ...]] = (
        "skill",
        "return_pct_expert",
        "forward_velocity",
        "world_velocity",
        "base_height",
        "falls",
        "episode_length",
        "eta_mass_by_behavior",
        "eta_mass_before_fall",
        "weighted_data_height",
        "policy_height_rank",
        "eta_mass_absorbing",
    )

    @classmethod
    def from_dict(cls, d: Any, *, path=None, key: str = "per_skill[?]") -> SkillMetrics:
        """Validate one ``per_skill`` entry; errors name ``key`` (e.g. ``per_skill[1]``)."""
        if not isinstance(d, Mapping):
            raise _fail(path, key, "a JSON object", d)
        for name in cls.REQUIRED:
            if name not in d:
                raise MetricsFileError(f"{_where(path)}missing required key '{key}.{name}'")

        def opt(name, check):
            return None if d.get(name) is None else check(d[name], path, f"{key}.{name}")

        return cls(
            return_pct_expert=opt("return_pct_expert", _number),
            base_height=opt("base_height", _number),
            skill=opt("skill", _integer),
            forward_velocity=opt("forward_velocity", _number),
            world_velocity=opt("world_velocity", _number),
            falls=opt("falls", _integer),
            episode_length=opt("episode_length", _number),
            eta_mass_by_behavior=opt("eta_mass_by_behavior", _number_map),
            eta_mass_before_fall=opt("eta_mass_before_fall", _number),
            weighted_data_height=opt("weighted_data_height", _number),
            policy_height_rank=opt("policy_height_rank", _number),
            eta_mass_absorbing=opt("eta_mass_absorbing", _number),
            extra={k: v for k, v in d.items() if k not in cls._ORDER},
        )


# ------------------------------------------------------------------------------ DOI run
@dataclasses.dataclass
class RunMetrics(_JSONRecord):
    """``metrics.json`` of one DOI run (``recipes/doi.py``, any task).

    Required: the run's setting (``epsilon``, ``num_skills``, ``seed``), ``eta_l1_distance``,
    ``return_pct_expert`` and ``per_skill``. Everything else the recipe writes is optional here,
    so that files of older runs (without e.g. ``extraction``) still read, and so that tasks
    without SOLO12's body quantities (``sf_l2_distance``, ``base_height_std``, each skill's
    ``base_height``) leave them out.

    Attributes:
        epsilon: the KL budget ε.
        num_skills: |Z|.
        seed: the run's seed.
        eta_l1_distance: offline diversity, mean pairwise ``E_{D_O}|η_zi − η_zj|`` (0 … 2).
        return_pct_expert: mean over skills of the return as % of the expert's (``None``:
            a run with ``evaluate=false``).
        per_skill: one :class:`SkillMetrics` per skill, in skill order.
        sf_l2_distance: online diversity, mean pairwise successor-feature distance.
        base_height_std: std over skills of each skill's mean base height (m) (SOLO12).
        diversity_scale: α.
        preset: the preset's name.
        kl_estimate: φ_z on the whole dataset, ``[Z]``.
        kl_estimate_batch: φ_z on the last training batch, ``[Z]``.
        multiplier: final σ(μ_z), ``[Z]``.
        expert_return: the scripted expert's mean return.
        eta_mass_by_source: share of each skill's η_z per data source, ``{source: [Z]}``.
        expert_eta_mass_by_source: the same for η_Ẽ, ``{source: [1]}``.
        expert_ratios: diagnostics of the expert-ratio stage (free-form object).
        weights: weight diagnostics (ESS, max weight) as a flat object.
        features: the projections the discriminators read.
        extraction: the policy-extraction settings.
        device: the device the run used.
        timings_s: seconds per stage.
        total_time_s: seconds for the whole run.
        expert_eta_mass_by_behavior: share of η_Ẽ per behaviour, ``{behaviour: [1]}``.
        expert_eta_mass_before_fall: share of η_Ẽ shortly before a fall, ``[1]``.
        expert_eta_mass_absorbing: share of η_Ẽ on the absorbing-state rows, ``[1]`` (runs with
            absorbing states only; every other share is over D_O's transitions).
        extra: keys not in this schema, kept as read.
        path: the file this record was read from (not written).
    """

    epsilon: float
    num_skills: int
    seed: int
    eta_l1_distance: float
    return_pct_expert: float | None  # None: evaluate=false
    per_skill: list[SkillMetrics]
    sf_l2_distance: float | None = None
    base_height_std: float | None = None
    diversity_scale: float | None = None
    preset: str | None = None
    kl_estimate: list[float] | None = None
    kl_estimate_batch: list[float] | None = None
    multiplier: list[float] | None = None
    expert_return: float | None = None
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

    #: The keys every DOI ``metrics.json`` must hold.
    REQUIRED: ClassVar[tuple[str, ...]] = (
        "epsilon",
        "num_skills",
        "seed",
        "eta_l1_distance",
        "return_pct_expert",
        "per_skill",
    )
    #: The order the recipe writes the keys in.
    _ORDER: ClassVar[tuple[str, ...]] = (
        "epsilon",
        "num_skills",
        "diversity_scale",
        "seed",
        "preset",
        "eta_l1_distance",
        "sf_l2_distance",
        "return_pct_expert",
        "base_height_std",
        "kl_estimate",
        "kl_estimate_batch",
        "multiplier",
        "expert_return",
        "per_skill",
        "eta_mass_by_source",
        "expert_eta_mass_by_source",
        "expert_ratios",
        "weights",
        "features",
        "extraction",
        "device",
        "timings_s",
        "total_time_s",
        "expert_eta_mass_by_behavior",
        "expert_eta_mass_before_fall",
        "expert_eta_mass_absorbing",
    )

    def __post_init__(self) -> None:
        self.per_skill = [
            s if isinstance(s, SkillMetrics) else SkillMetrics.from_dict(s, key=f"per_skill[{i}]")
            for i, s in enumerate(self.per_skill)
        ]

    @classmethod
    def from_dict(cls, d: Any, *, path: str | os.PathLike | None = None) -> RunMetrics:
        """Validate a parsed ``metrics.json``; errors name ``path`` and the key."""
        d = cls._check_object(d, path)
        cls._require(d, cls.REQUIRED, path)
        z = _integer(d["num_skills"], path, "num_skills")
        per_skill = d["per_skill"]
        if not isinstance(per_skill, list) or len(per_skill) != z:
            got = len(per_skill) if isinstance(per_skill, list) else type(per_skill).__name__
            raise MetricsFileError(
                f"{_where(path)}key 'per_skill' must list num_skills={z} skills, got {got}"
            )

        def opt(key, check, *args):
            return None if d.get(key) is None else check(d[key], path, key, *args)

        return cls(
            epsilon=_number(d["epsilon"], path, "epsilon"),
            num_skills=z,
            seed=_integer(d["seed"], path, "seed"),
            eta_l1_distance=_number(d["eta_l1_distance"], path, "eta_l1_distance"),
            return_pct_expert=None
            if d["return_pct_expert"] is None
            else _number(d["return_pct_expert"], path, "return_pct_expert"),
            sf_l2_distance=opt("sf_l2_distance", _number),
            base_height_std=opt("base_height_std", _number),
            per_skill=[
                SkillMetrics.from_dict(s, path=path, key=f"per_skill[{i}]")
                for i, s in enumerate(per_skill)
            ],
            diversity_scale=opt("diversity_scale", _number),
            preset=opt("preset", _string),
            kl_estimate=opt("kl_estimate", _vector, z),
            kl_estimate_batch=opt("kl_estimate_batch", _vector, z),
            multiplier=opt("multiplier", _vector, z),
            expert_return=opt("expert_return", _number),
            eta_mass_by_source=opt("eta_mass_by_source", _source_mass, z),
            expert_eta_mass_by_source=opt("expert_eta_mass_by_source", _source_mass, None),
            expert_ratios=opt("expert_ratios", _mapping),
            weights=opt("weights", _mapping),
            features=opt("features", _mapping),
            extraction=opt("extraction", _mapping),
            device=opt("device", _string),
            timings_s=opt("timings_s", _number_map),
            total_time_s=opt("total_time_s", _number),
            expert_eta_mass_by_behavior=opt("expert_eta_mass_by_behavior", _source_mass, None),
            expert_eta_mass_before_fall=opt("expert_eta_mass_before_fall", _vector, None),
            expert_eta_mass_absorbing=opt("expert_eta_mass_absorbing", _vector, None),
            extra=cls._extra(d),
            path=None if path is None else Path(path),
        )

    @property
    def skill_heights(self) -> list[float]:
        """Each skill's mean base height (m), skill order; ``[]`` when a skill has none (a task
        without SOLO12's body quantities)."""
        if any(s.base_height is None for s in self.per_skill):
            return []
        return [float(s.base_height) for s in self.per_skill]

    @property
    def skill_returns(self) -> list[float]:
        """Each skill's return (% of the expert), skill order."""
        if any(s.return_pct_expert is None for s in self.per_skill):
            return []  # a run with evaluate=false
        return [float(s.return_pct_expert) for s in self.per_skill]


def _number_map(value: Any, path, key: str) -> dict[str, float]:
    value = _mapping(value, path, key)
    return {k: _number(v, path, f"{key}.{k}") for k, v in value.items()}


def is_doi_metrics(d: Any) -> bool:
    """Whether a parsed ``metrics.json`` is a DOI run's (holds a key of :data:`DOI_MARKERS`)."""
    return isinstance(d, Mapping) and any(k in d for k in DOI_MARKERS)


# --------------------------------------------------------------------------- SMODICE run
@dataclasses.dataclass
class SMODICERunMetrics(_JSONRecord):
    """``metrics.json`` of one single-policy SMODICE run (``recipes/smodice_solo12.py``): the
    policy's evaluation (the fields of :class:`SkillMetrics`) against the scripted expert."""

    seed: int
    return_pct_expert: float
    preset: str | None = None
    expert_return: float | None = None
    forward_velocity: float | None = None
    world_velocity: float | None = None
    base_height: float | None = None
    falls: int | None = None
    expert_ratios: dict[str, Any] | None = None
    device: str | None = None
    total_time_s: float | None = None
    expert_eta_mass_by_behavior: dict[str, list[float]] | None = None
    expert_eta_mass_before_fall: list[float] | None = None
    expert_eta_mass_absorbing: list[float] | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    path: Path | None = dataclasses.field(default=None, compare=False, repr=False)

    REQUIRED: ClassVar[tuple[str, ...]] = ("seed", "return_pct_expert")
    _ORDER: ClassVar[tuple[str, ...]] = (
        "seed",
        "preset",
        "return_pct_expert",
        "expert_return",
        "forward_velocity",
        "world_velocity",
        "base_height",
        "falls",
        "expert_ratios",
        "device",
        "total_time_s",
        "expert_eta_mass_by_behavior",
        "expert_eta_mass_before_fall",
        "expert_eta_mass_absorbing",
    )

    @classmethod
    def from_dict(cls, d: Any, *, path: str | os.PathLike | None = None) -> SMODICERunMetrics:
        """Validate a parsed SMODICE ``metrics.json``; errors name ``path`` and the key."""
        d = cls._check_object(d, path)
        cls._require(d, cls.REQUIRED, path)

        def opt(key, check, *args):
            return None if d.get(key) is None else check(d[key], path, key, *args)

        return cls(
            seed=_integer(d["seed"], path, "seed"),
            return_pct_expert=_number(d["return_pct_expert"], path, "return_pct_expert"),
            preset=opt("preset", _string),
            expert_return=opt("expert_return", _number),
            forward_velocity=opt("forward_velocity", _number),
            world_velocity=opt("world_velocity", _number),
            base_height=opt("base_height", _number),
            falls=opt("falls", _integer),
            expert_ratios=opt("expert_ratios", _mapping),
            device=opt("device", _string),
            total_time_s=opt("total_time_s", _number),
            expert_eta_mass_by_behavior=opt("expert_eta_mass_by_behavior", _source_mass, None),
            expert_eta_mass_before_fall=opt("expert_eta_mass_before_fall", _vector, None),
            expert_eta_mass_absorbing=opt("expert_eta_mass_absorbing", _vector, None),
            extra=cls._extra(d),
            path=None if path is None else Path(path),
        )


# ------------------------------------------------------------------------------ history
@dataclasses.dataclass
class RunHistory(_JSONRecord):
    """``history.json`` of a DOI run: one entry per logged iteration.

    Attributes:
        iteration: ``[T]`` the DOI iteration of each entry.
        multiplier: ``[T, Z]`` σ(μ_z).
        kl_estimate: ``[T, Z]`` φ_z on the batch.
        columns: every other curve the trainer logged (e.g. ``eta_l1``, ``loss_value``), as read.
    """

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
        d = cls._check_object(d, path)
        cls._require(d, cls.REQUIRED, path)
        it = _vector(d["iteration"], path, "iteration", None)
        return cls(
            iteration=it,
            multiplier=_matrix(d["multiplier"], path, "multiplier", len(it), num_skills),
            kl_estimate=_matrix(d["kl_estimate"], path, "kl_estimate", len(it), num_skills),
            columns={k: v for k, v in d.items() if k not in cls.REQUIRED},
            path=None if path is None else Path(path),
        )

    @classmethod
    def read(cls, path: str | os.PathLike, *, num_skills: int | None = None) -> RunHistory:
        """Read and validate ``path`` (``num_skills`` fixes Z when given)."""
        try:
            raw = read_json(path, cls.WHAT)
        except ReadBackError as err:
            raise MetricsFileError(str(err)) from err
        return cls.from_dict(raw, path=path, num_skills=num_skills)
