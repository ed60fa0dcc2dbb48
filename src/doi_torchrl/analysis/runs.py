"""Loading the runs of an ε sweep: folders with a DOI ``metrics.json`` (and ``history.json``),
and W&B run folders (``files/wandb-summary.json`` + ``config.yaml``) with no run above them, read
from the scalars the recipe logs. A non-DOI ``metrics.json`` (the SMODICE recipe's) is skipped
with a note; a DOI one missing a required key is a :class:`ReadBackError`."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from doi_torchrl.io import ReadBackError, read_json
from doi_torchrl.metrics.run import RunHistory, RunMetrics, is_doi_metrics

#: The final metrics a sweep compares: (metric key, table header, display factor); NaN in a run
#: that does not report one (a task without SOLO12's ``sf_l2_distance``, ``base_height_std``).
METRIC_COLUMNS = (
    ("eta_l1_distance", "η ℓ1", 1.0),
    ("sf_l2_distance", "SF ℓ2", 1.0),
    ("return_pct_expert", "return % expert", 1.0),
    ("base_height_std", "std_z(h) cm", 100.0),
)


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
        """``(preset, num_skills, diversity_scale)``: what the runs of one setting share."""
        return (self.preset, self.num_skills, self.diversity_scale)


def _read_history(path: Path, num_skills: int) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    history = RunHistory.read(path, num_skills=num_skills)
    keys = ("iteration", "multiplier", "kl_estimate")
    return {k: np.asarray(getattr(history, k), dtype=float) for k in keys}


def _read(path: Path) -> Any:
    return read_json(path, path.name)


def _preset_name(preset: Any) -> str | None:
    if isinstance(preset, dict):
        preset = preset.get("name")
    return None if preset is None else str(preset)


def load_run(run_dir: str | os.PathLike) -> RunRecord | None:
    """Read ``run_dir/metrics.json`` (and ``history.json``); ``None`` when it is not a DOI
    run's, :class:`ReadBackError` naming the file and key when a required key is missing or bad."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.json"
    raw = _read(path)
    if not isinstance(raw, dict):
        raise ReadBackError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    if not is_doi_metrics(raw):
        return None
    m = RunMetrics.from_dict(raw, path=path)
    reported = {k: getattr(m, k) for k, _, _ in METRIC_COLUMNS}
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
        metrics={k: math.nan if v is None else float(v) for k, v in reported.items()},
        skill_heights=m.skill_heights,
        skill_returns=m.skill_returns,
        multiplier=[float(x) for x in m.multiplier or []],
        kl_estimate=[float(x) for x in m.kl_estimate or []],
        history=_read_history(run_dir / "history.json", m.num_skills),
    )


def _wandb_config(path: Path) -> dict[str, Any]:
    import yaml

    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise ReadBackError(f"{path}: cannot be read as YAML ({err})") from err
    if not isinstance(raw, dict):
        raise ReadBackError(f"{path}: expected a mapping, got {type(raw).__name__}")
    # W&B stores each key as {"value": v} (older versions add "desc")
    return {
        k: (v["value"] if isinstance(v, dict) and "value" in v else v)
        for k, v in raw.items()
        if not str(k).startswith("_")
    }


def _number(value: Any, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ReadBackError(f"{path}: key {key!r} must be a number, got {value!r}")
    return float(value)


def load_wandb_run(files_dir: str | os.PathLike) -> RunRecord | None:
    """Read a W&B run's ``files/``: the final scalars from ``wandb-summary.json`` (one scalar
    per skill, ``<key>/<z>``, gathered into ``[Z]`` lists), the settings from ``config.yaml``,
    the curves from ``history.json`` when saved. ``None`` when the config is not a DOI run's
    (the SMODICE baseline's is not)."""
    files_dir = Path(files_dir)
    summary_file, config_file = files_dir / "wandb-summary.json", files_dir / "config.yaml"
    config = _wandb_config(config_file)
    if "epsilon" not in config or "num_skills" not in config:
        return None
    if config.get("method", "doi") != "doi":  # the SMODICE baseline: not a DOI run
        return None
    if "seed" not in config:
        raise ReadBackError(f"{config_file}: missing required key 'seed'")
    summary = _read(summary_file)
    if not isinstance(summary, dict):
        raise ReadBackError(f"{summary_file}: expected a JSON object, got {type(summary).__name__}")
    z = int(_number(config["num_skills"], config_file, "num_skills"))

    def get(key: str, required: bool = True) -> float:
        if key not in summary:
            if not required:
                return math.nan
            raise ReadBackError(f"{summary_file}: missing required key {key!r}")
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
        metrics={k: get(f"eval/{k}", k in RunMetrics.REQUIRED) for k, _, _ in METRIC_COLUMNS},
        skill_heights=per_skill("eval/base_height", required=False),
        skill_returns=per_skill("eval/return_pct_expert"),
        multiplier=per_skill("train/multiplier", required=False),
        kl_estimate=per_skill("train/kl_estimate", required=False),
        history=_read_history(files_dir / "history.json", z),
    )


def setting_key(setting: tuple) -> tuple:
    """A sort key for settings holding ``None``."""
    return tuple((v is None, "" if v is None else v) for v in setting)


def discover_runs(dirs: Iterable[str | os.PathLike], *, verbose: bool = True) -> list[RunRecord]:
    """Every DOI run under ``dirs`` (recursively, hidden folders skipped, each folder once),
    sorted by setting, ε, seed and path; :class:`ReadBackError` when a directory is missing or no
    run is found."""
    dirs = [Path(d) for d in dirs]
    if not dirs:
        raise ReadBackError("no directories given")
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise ReadBackError(f"not a directory: {', '.join(missing)}")
    found: dict[Path, RunRecord] = {}
    skipped: list[Path] = []
    run_dirs: set[Path] = set()

    def visible(name: str) -> list[Path]:  # hidden folders (staging, a copy set aside): no run
        return [
            f
            for d in dirs
            for f in sorted(d.rglob(name))
            if not any(p.startswith(".") for p in f.relative_to(d).parts)
        ]

    def keep(key: Path, record: RunRecord | None, file: Path) -> None:
        if record is None:
            skipped.append(file)
        else:
            found[key] = record

    for file in visible("metrics.json"):
        key = file.parent.resolve()
        run_dirs.add(key)
        if key not in found:
            keep(key, load_run(file.parent), file)
    for file in visible("wandb-summary.json"):  # a W&B run with no run folder above it
        files_dir, key = file.parent, file.parent.parent.resolve()
        if files_dir.name != "files" or not (files_dir / "config.yaml").exists():
            continue
        if key not in found and not any(p in run_dirs for p in key.parents):
            keep(key, load_wandb_run(files_dir), file)
    if verbose and skipped:
        print(f"skipped {len(skipped)} non-DOI result file(s): " + ", ".join(map(str, skipped)))
    if not found:
        raise ReadBackError(
            "no DOI runs (folders with metrics.json, or W&B runs with wandb-summary.json) under "
            + ", ".join(str(d) for d in dirs)
        )
    return sorted(
        found.values(), key=lambda r: (setting_key(r.setting), r.epsilon, r.seed, str(r.path))
    )
