"""Loading the runs of an ε sweep: :class:`RunRecord`, :func:`load_run`, :func:`load_wandb_run`,
:func:`discover_runs`.

A *run* is any folder holding a ``metrics.json`` written by the DOI recipe (a Hydra multirun job
``multirun/doi_solo12/<sweep>/epsilon=<ε>-seed=<seed>/``, a default
``outputs/doi_solo12/<preset>/eps<ε>-z<Z>-a<α>-s<seed>/``, or any other ``out_dir``), with its
``history.json`` beside it when present; both are read through
:class:`~doi_torchrl.metrics.RunMetrics` and :class:`~doi_torchrl.metrics.RunHistory`, so the
per-skill lists come straight from the files. A W&B run folder with no ``metrics.json`` above it
(``wandb/[offline-]run-*/files/`` holding ``wandb-summary.json`` and ``config.yaml``, as a synced
run leaves them) is read from the scalars the recipe logs (``eval/*``, ``train/multiplier/<z>``,
``train/kl_estimate/<z>``, one scalar per skill since loggers take scalars only); it has a
training history only if a ``history.json`` sits in its ``files/``. Folders whose
``metrics.json`` holds none of DOI's keys (e.g. the single-policy SMODICE recipe) are skipped
with a note; a DOI ``metrics.json`` missing a required key is an error.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from doi_torchrl.io import ReadBackError, read_json
from doi_torchrl.metrics.run import MetricsFileError, RunHistory, RunMetrics, is_doi_metrics

__all__ = [
    "METRIC_COLUMNS",
    "REQUIRED_METRICS",
    "RunRecord",
    "SweepError",
    "discover_runs",
    "load_run",
    "load_wandb_run",
]

#: Keys a DOI ``metrics.json`` must hold (the schema's own list).
REQUIRED_METRICS = RunMetrics.REQUIRED
#: The final metrics a sweep compares: (metric key, table header, factor applied for display).
#: A run that does not report one (a task without SOLO12's body quantities: ``sf_l2_distance``,
#: ``base_height_std``) holds NaN for it.
METRIC_COLUMNS = (
    ("eta_l1_distance", "η ℓ1", 1.0),
    ("sf_l2_distance", "SF ℓ2", 1.0),
    ("return_pct_expert", "return % expert", 1.0),
    ("base_height_std", "std_z(h) cm", 100.0),
)


class SweepError(ValueError):
    """A sweep that cannot be plotted: no runs, or a run file missing a key / of a bad shape."""


@dataclass
class RunRecord:
    """One DOI run: its settings, final metrics and (when present) its training history."""

    path: Path
    source: str  # "metrics.json" or "wandb"
    epsilon: float
    num_skills: int
    seed: int
    diversity_scale: float | None
    preset: str | None
    metrics: dict[str, float]  # the four METRIC_COLUMNS keys, NaN where not reported
    skill_heights: list[float]  # metres, skill order; [] where not reported
    skill_returns: list[float]  # % of the expert, skill order
    multiplier: list[float]  # final σ(μ_z), [] when not recorded
    kl_estimate: list[float]  # final φ_z, [] when not recorded
    history: dict[str, np.ndarray] | None = None  # iteration [T], multiplier/kl_estimate [T, Z]

    @property
    def setting(self) -> tuple:
        """``(preset, num_skills, diversity_scale)``: the runs of one setting differ only in ε
        and seed."""
        return (self.preset, self.num_skills, self.diversity_scale)


def _history_arrays(history: RunHistory) -> dict[str, np.ndarray]:
    return {
        "iteration": np.asarray(history.iteration, dtype=float),
        "multiplier": np.asarray(history.multiplier, dtype=float),
        "kl_estimate": np.asarray(history.kl_estimate, dtype=float),
    }


def _read_history(path: Path, num_skills: int) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    try:
        return _history_arrays(RunHistory.read(path, num_skills=num_skills))
    except MetricsFileError as err:
        raise SweepError(str(err)) from err


def _read(path: Path) -> Any:
    try:
        return read_json(path, path.name)
    except ReadBackError as err:
        raise SweepError(str(err)) from err


def _preset_name(preset: Any) -> str | None:
    if isinstance(preset, dict):
        preset = preset.get("name")
    return None if preset is None else str(preset)


def load_run(run_dir: str | os.PathLike) -> RunRecord | None:
    """Read ``run_dir/metrics.json`` (and ``history.json`` when present).

    Returns ``None`` for a ``metrics.json`` that is not a DOI run's (none of ``epsilon``,
    ``num_skills``, ``eta_l1_distance``); raises :class:`SweepError` naming the file and key when
    a DOI run's file lacks a key of :data:`REQUIRED_METRICS` or has a bad value.
    """
    run_dir = Path(run_dir)
    path = run_dir / "metrics.json"
    raw = _read(path)
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    if not is_doi_metrics(raw):
        return None
    try:
        m = RunMetrics.from_dict(raw, path=path)
    except MetricsFileError as err:
        raise SweepError(str(err)) from err
    config_file = run_dir / "config.json"
    config = _read(config_file) if config_file.exists() else {}
    alpha = m.diversity_scale if m.diversity_scale is not None else config.get("diversity_scale")
    preset = m.preset if m.preset is not None else config.get("preset")
    return RunRecord(
        path=run_dir,
        source="metrics.json",
        epsilon=float(m.epsilon),
        num_skills=m.num_skills,
        seed=m.seed,
        diversity_scale=None if alpha is None else float(alpha),
        preset=_preset_name(preset),
        metrics={k: _reported(getattr(m, k)) for k, _, _ in METRIC_COLUMNS},
        skill_heights=m.skill_heights,
        skill_returns=m.skill_returns,
        multiplier=[float(x) for x in m.multiplier or []],
        kl_estimate=[float(x) for x in m.kl_estimate or []],
        history=_read_history(run_dir / "history.json", m.num_skills),
    )


def _reported(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _wandb_config(path: Path) -> dict[str, Any]:
    import yaml

    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise SweepError(f"{path}: cannot be read as YAML ({err})") from err
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: expected a mapping, got {type(raw).__name__}")
    # W&B stores each key as {"value": v} (older versions add "desc")
    return {
        k: (v["value"] if isinstance(v, dict) and "value" in v else v)
        for k, v in raw.items()
        if not str(k).startswith("_")
    }


def _number(value: Any, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SweepError(f"{path}: key {key!r} must be a number, got {value!r}")
    return float(value)


def load_wandb_run(files_dir: str | os.PathLike) -> RunRecord | None:
    """Read a W&B run's ``files/wandb-summary.json`` + ``files/config.yaml``.

    The final scalars come from the summary (``eval/<metric>``, ``eval/<metric>/<z>``,
    ``train/multiplier/<z>``, ``train/kl_estimate/<z>``: the logger's one scalar per skill,
    gathered back into ``[Z]`` lists here); the settings from the config (the recipe logs its
    resolved config); the curves from ``files/history.json`` when the run saved one. ``None``
    when the config is not a DOI run's.
    """
    files_dir = Path(files_dir)
    summary_file, config_file = files_dir / "wandb-summary.json", files_dir / "config.yaml"
    config = _wandb_config(config_file)
    if "epsilon" not in config or "num_skills" not in config:
        return None
    if "seed" not in config:
        raise SweepError(f"{config_file}: missing required key 'seed'")
    summary = _read(summary_file)
    if not isinstance(summary, dict):
        raise SweepError(f"{summary_file}: expected a JSON object, got {type(summary).__name__}")
    z = int(_number(config["num_skills"], config_file, "num_skills"))

    def get(key: str, required: bool = True) -> float:
        if key not in summary:
            if not required:
                return math.nan
            raise SweepError(f"{summary_file}: missing required key {key!r}")
        return _number(summary[key], summary_file, key)

    def per_skill(prefix: str, required: bool = True) -> list[float]:
        if not required and f"{prefix}/0" not in summary:
            return []
        return [get(f"{prefix}/{i}") for i in range(z)]

    alpha = config.get("diversity_scale")
    return RunRecord(
        path=files_dir.parent,
        source="wandb",
        epsilon=_number(config["epsilon"], config_file, "epsilon"),
        num_skills=z,
        seed=int(_number(config["seed"], config_file, "seed")),
        diversity_scale=None if alpha is None else float(alpha),
        preset=_preset_name(config.get("preset")),
        metrics={k: get(f"eval/{k}", k in REQUIRED_METRICS) for k, _, _ in METRIC_COLUMNS},
        skill_heights=per_skill("eval/base_height", required=False),
        skill_returns=per_skill("eval/return_pct_expert"),
        multiplier=per_skill("train/multiplier", required=False),
        kl_estimate=per_skill("train/kl_estimate", required=False),
        history=_read_history(files_dir / "history.json", z),
    )


def _setting_key(setting: tuple) -> tuple:
    return tuple((v is None, "" if v is None else v) for v in setting)


def discover_runs(dirs: Iterable[str | os.PathLike], *, verbose: bool = True) -> list[RunRecord]:
    """Every DOI run under ``dirs`` (recursively), sorted by setting, ε, seed and path.

    A folder with ``metrics.json`` is a run; a W&B run folder counts only when no folder above
    it (up to the searched directory) is a run. The same folder reached twice counts once.
    Raises :class:`SweepError` when a directory is missing or no run is found.
    """
    dirs = [Path(d) for d in dirs]
    if not dirs:
        raise SweepError("no directories given")
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise SweepError(f"not a directory: {', '.join(missing)}")
    found: dict[Path, RunRecord] = {}
    skipped: list[Path] = []
    run_dirs: set[Path] = set()

    def visible(files: Iterable[Path], d: Path) -> list[Path]:
        # hidden folders (staging of a writer, a copy set aside) hold no run to report
        return sorted(
            f for f in files if not any(p.startswith(".") for p in f.relative_to(d).parts)
        )

    for d in dirs:
        for metrics_file in visible(d.rglob("metrics.json"), d):
            run_dir = metrics_file.parent.resolve()
            run_dirs.add(run_dir)
            if run_dir in found:
                continue
            record = load_run(metrics_file.parent)
            if record is None:
                skipped.append(metrics_file)
            else:
                found[run_dir] = record
    for d in dirs:
        for summary in visible(d.rglob("wandb-summary.json"), d):
            files_dir = summary.parent
            if files_dir.name != "files" or not (files_dir / "config.yaml").exists():
                continue
            key = files_dir.parent.resolve()
            if key in found or any(p in run_dirs for p in key.parents):
                continue
            record = load_wandb_run(files_dir)
            if record is None:
                skipped.append(summary)
            else:
                found[key] = record
    if verbose and skipped:
        print(f"skipped {len(skipped)} non-DOI result file(s): " + ", ".join(map(str, skipped)))
    if not found:
        raise SweepError(
            "no DOI runs (folders with metrics.json, or W&B runs with wandb-summary.json) under "
            + ", ".join(str(d) for d in dirs)
        )
    return sorted(
        found.values(), key=lambda r: (_setting_key(r.setting), r.epsilon, r.seed, str(r.path))
    )
