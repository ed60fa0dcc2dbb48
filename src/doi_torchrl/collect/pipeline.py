"""Collect the SOLO12 datasets D_E and D_O into one directory (the recipe's API).

:func:`collect_datasets` writes ``out_dir/expert`` and ``out_dir/offline`` (each an
:class:`~doi_torchrl.data.OfflineDataset` directory with its ``metadata.json`` card),
``out_dir/expert.png`` and ``out_dir/offline.png`` (summary plots) and
``out_dir/collection.json`` (config, seed, per-source tables, timings). Everything is written
into a hidden temporary directory beside ``out_dir`` and renamed into place at the end, so an
interrupted run leaves no ``out_dir`` that loads as valid. An existing ``out_dir`` is refused
unless ``overwrite=True``.

:func:`ensure_datasets` returns the datasets cached in ``data_dir`` when they load, validate and
were made with the same preset, seed and configuration; otherwise it (re)collects them.

The env options the data was collected with (``phase_clock`` by default, so ``"observation"``
ends with the gait-phase clock) are stored in each card's ``extra["env_options"]``: build the
evaluation env with them so that its observation matches the data's.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doi_torchrl.data.atomic import replace_dir, staging_dir

from .presets import CollectPreset, get_preset
from .rollout import GAIT_PARAMS, CollectResult, collect_transitions
from .sources import SourceSpec, expert_sources, family_members, offline_sources
from .summary import format_table, plot_summary, source_table

__all__ = [
    "COLLECTION_FILE",
    "DEFAULT_CONFIG",
    "collect_datasets",
    "ensure_datasets",
    "resolve_config",
]

COLLECTION_FILE = "collection.json"

#: The default collection configuration (the Hydra config mirrors it). ``composition`` holds the
#: keyword arguments of :func:`~doi_torchrl.collect.sources.offline_sources` plus ``styles``;
#: ``env_options`` go to ``Solo12Env``.
DEFAULT_CONFIG: dict[str, Any] = {
    "composition": {
        "random_fraction": 0.5,
        "strong_fraction": 0.25,
        "mild_fraction": 0.125,
        "expert_fraction": 1.0 / 160.0,
        "action_std": 0.5,
        "strong_noise_std": 0.3,
        "mild_noise_std": 0.1,
        "random_warmup_max": 30,
        "noisy_warmup_max": 50,
        "heights": [0.16, 0.20, 0.24, 0.27, 0.30],
        "styles": [{"swing_height": 0.05}, {"swing_height": 0.03}],
        "expert_params": {},
    },
    "env_options": {"phase_clock": True},
    "num_threads": 1,
}


def _merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in override.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict) and k != "expert_params":
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _plain(x: Any) -> Any:
    """JSON-able plain Python (OmegaConf containers, tuples, tensors -> lists/dicts/floats)."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)) or type(x).__name__ == "ListConfig":
        return [_plain(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, np.generic):
        return _plain(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def resolve_config(
    preset: str | CollectPreset = "quick",
    seed: int = 0,
    config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The full collection config: sizes of ``preset``, ``seed`` and ``config`` overrides.

    ``config`` may override ``composition``/``env_options``/``num_threads`` and the sizes
    (``expert_transitions``, ``offline_transitions``, ``num_envs``).
    """
    p = get_preset(preset)
    cfg = _merge(DEFAULT_CONFIG, _plain(dict(config or {})))
    sizes = p.to_dict()
    sizes.pop("description", None)
    for key in ("expert_transitions", "offline_transitions", "num_envs"):
        if cfg.get(key) is not None:
            sizes[key] = int(cfg[key])
        cfg.pop(key, None)
    CollectPreset(**sizes)  # validates
    cfg["sizes"] = sizes
    cfg["preset"] = preset if isinstance(preset, str) else "custom"
    cfg["seed"] = int(seed)
    return cfg


def _config_hash(cfg: Mapping[str, Any]) -> str:
    """Hash of everything that shapes the data (not ``num_threads``: results are identical)."""
    text = json.dumps(_plain({k: v for k, v in cfg.items() if k != "num_threads"}), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _seeds(seed: int) -> list[int]:
    """Independent sub-seeds: expert env, expert noise, offline env, offline noise."""
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(4)]


def _gait_card_params(gait: Any) -> dict[str, float]:
    return {name: round(float(getattr(gait, name)), 6) for name in GAIT_PARAMS}


def _run(
    sources: list[SourceSpec],
    total: int,
    num_envs: int,
    env_seed: int,
    gen_seed: int,
    cfg: Mapping[str, Any],
    *,
    with_actions: bool,
    device: Any,
    progress: bool,
    desc: str,
) -> tuple[CollectResult, Any, list[dict[str, Any]]]:
    from doi_torchrl.envs import Solo12Env, TrotGait

    env = Solo12Env(
        num_envs=num_envs,
        device=device,
        seed=env_seed,
        num_threads=int(cfg.get("num_threads", 1)),
        **dict(cfg["env_options"]),
    )
    try:
        comp = cfg["composition"]
        family = family_members(comp["heights"], comp.get("styles"))

        def make_gait(**params: Any) -> Any:
            return TrotGait.for_env(env, **params)

        generator = torch.Generator(device=env.device).manual_seed(gen_seed)
        with torch.no_grad():
            result = collect_transitions(
                env,
                sources,
                total,
                family=family,
                make_gait=make_gait,
                generator=generator,
                episode_length=env.config.episode_length,
                with_actions=with_actions,
                progress=progress,
                desc=desc,
            )
        entries = []
        for s, n, w in zip(sources, result.budgets, result.warmup, strict=True):
            params: dict[str, Any] = {"kind": s.kind, **s.card_entry()["params"]}
            if s.kind == "gait":
                params.update(_gait_card_params(make_gait(**dict(s.params))))
            else:
                params["warmup_transitions"] = int(w)
            entries.append(
                {"name": s.name, "params": params, "fraction": n / total, "transitions": n}
            )
        frequencies = sorted(
            {float(make_gait(**m).frequency) for m in family}
            | {float(make_gait(**dict(s.params)).frequency) for s in sources if s.kind == "gait"}
        )
        info = {
            "env_options": _plain(dict(cfg["env_options"])),
            "episode_length": env.config.episode_length,
            "observation_keys": list(env.observation_keys),
            "gait_frequencies": frequencies,
            "family": _plain(family),
            "grid": {"num_envs": result.num_envs, "steps_per_env": result.steps_per_env},
            "env_seed": env_seed,
            "noise_seed": gen_seed,
        }
    finally:
        env.close()
    result.data = result.data.to("cpu")
    return result, info, entries


def _save(
    result: CollectResult,
    info: dict[str, Any],
    entries: list[dict[str, Any]],
    path: Path,
    *,
    expert: bool,
    cfg: dict[str, Any],
) -> None:
    from doi_torchrl.data import OfflineDataset

    extra = {
        "collection": {
            "preset": cfg["preset"],
            "seed": cfg["seed"],
            "config_hash": _config_hash(cfg),
            "config": _plain(cfg),
        },
        "env_options": info["env_options"],
        "gait_frequency_hz": info["gait_frequencies"][0]
        if len(info["gait_frequencies"]) == 1
        else info["gait_frequencies"],
        "gait_family": info["family"],
        "grid": info["grid"],
        "layout": "slot-major: whole episodes contiguous, grouped by source in card order; "
        "episodes cut at a source boundary or the end of a slot are truncated",
        "seconds": round(result.seconds, 3),
    }
    ds = OfflineDataset.from_tensordict(
        result.data,
        expert=expert,
        observation_keys=info["observation_keys"],
        sources=entries,
        episode_length=info["episode_length"],
        seed=cfg["seed"],
        extra=extra,
    )
    ds.save(path)


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise FileExistsError(f"{out_dir} exists and is not a directory")
        if any(out_dir.iterdir()) and not overwrite:
            raise FileExistsError(
                f"{out_dir} exists; pass overwrite=True (recipe: overwrite=true) to replace it"
            )


def collect_datasets(
    out_dir: str | os.PathLike,
    preset: str | CollectPreset = "quick",
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    *,
    config: Mapping[str, Any] | None = None,
    device: Any = None,
    plots: bool = True,
    verbose: bool = True,
) -> tuple[Path, Path]:
    """Collect D_E and D_O (Supplement C analogue) into ``out_dir``; return their paths.

    Args:
        out_dir: target directory (created; refused if it exists and is not empty, unless
            ``overwrite``).
        preset: ``"tiny"``, ``"quick"``, ``"paper"`` (:data:`~doi_torchrl.collect.PRESETS`)
            or a :class:`~doi_torchrl.collect.CollectPreset`.
        seed: fixes every tensor of both datasets (same seed -> identical data).
        overwrite: replace an existing ``out_dir`` (only after the new data is complete).
        progress: tqdm bars.
        config: overrides of :data:`DEFAULT_CONFIG` and of the preset's sizes
            (see :func:`resolve_config`).
        device: device of the env's tensordicts (default: ``"cuda"`` if available, else
            ``"cpu"``; physics runs on the CPU and the data is saved from the CPU).
        plots: save ``expert.png`` / ``offline.png`` beside the datasets.
        verbose: print the per-source tables.

    Returns:
        ``(out_dir / "expert", out_dir / "offline")``.
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    cfg = resolve_config(preset, seed, config)
    sizes = cfg["sizes"]
    s_e_env, s_e_gen, s_o_env, s_o_gen = _seeds(seed)
    comp = dict(cfg["composition"])
    styles = comp.pop("styles", None)
    expert_params = comp.pop("expert_params", {}) or {}
    off_sources = offline_sources(**comp, styles=styles, expert_params=expert_params)
    exp_sources = expert_sources(expert_params)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_dir(out_dir)
    tmp.mkdir()
    summary: dict[str, Any] = {
        "preset": cfg["preset"],
        "seed": seed,
        "config": _plain(cfg),
        "config_hash": _config_hash(cfg),
    }
    try:
        episode_length = 250
        n_exp = sizes["expert_transitions"]
        expert_envs = min(sizes["num_envs"], max(1, math.ceil(n_exp / episode_length)))
        runs = (
            ("expert", exp_sources, n_exp, expert_envs, s_e_env, s_e_gen, False),
            (
                "offline",
                off_sources,
                sizes["offline_transitions"],
                sizes["num_envs"],
                s_o_env,
                s_o_gen,
                True,
            ),
        )
        for name, sources, total, n_envs, env_seed, gen_seed, with_actions in runs:
            result, info, entries = _run(
                sources,
                total,
                n_envs,
                env_seed,
                gen_seed,
                cfg,
                with_actions=with_actions,
                device=device,
                progress=progress,
                desc=f"collect {name}",
            )
            episode_length = info["episode_length"]
            _save(result, info, entries, tmp / name, expert=not with_actions, cfg=cfg)
            names = [s.name for s in sources]
            rows = source_table(result.data, names, result.warmup)
            title = (
                f"{name}: {total} transitions, {result.num_envs} envs x "
                f"{result.steps_per_env} steps, {result.seconds:.1f} s "
                f"({total / max(result.seconds, 1e-9):.0f} transitions/s)"
            )
            if verbose:
                print(format_table(rows, title), flush=True)
            if plots:
                plot_summary(
                    result.data,
                    names,
                    tmp / f"{name}.png",
                    title=f"D_{name[0].upper()}"
                    f" ({name}, preset {cfg['preset']}, seed {seed}): {total} transitions",
                )
            summary[name] = {
                "transitions": total,
                "seconds": round(result.seconds, 3),
                "transitions_per_second": round(total / max(result.seconds, 1e-9), 1),
                "grid": info["grid"],
                "table": rows,
            }
            del result
        with open(tmp / COLLECTION_FILE, "w") as f:
            json.dump(_plain(summary), f, indent=2)
        # Swap into place only now that everything is complete.
        if out_dir.exists():
            _check_out_dir(out_dir, overwrite)
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / "expert", out_dir / "offline"


def _cached(data_dir: Path, cfg: dict[str, Any]) -> bool:
    from doi_torchrl.data import DatasetError, OfflineDataset

    want = _config_hash(cfg)
    try:
        for name, expert in (("expert", True), ("offline", False)):
            ds = OfflineDataset.load(data_dir / name, expert=expert)
            got = ds.card.extra.get("collection", {}).get("config_hash")
            if got != want:
                return False
    except (DatasetError, FileNotFoundError, OSError):
        return False
    return True


def ensure_datasets(
    data_dir: str | os.PathLike,
    preset: str | CollectPreset = "quick",
    seed: int = 0,
    progress: bool = True,
    *,
    config: Mapping[str, Any] | None = None,
    device: Any = None,
    verbose: bool = True,
) -> tuple[Path, Path]:
    """``(expert_path, offline_path)`` in ``data_dir``, collected only if needed.

    Returns the cached datasets when both load and validate and their cards' config hash
    (preset sizes, seed, composition, env options) matches; otherwise collects them. A
    non-empty ``data_dir`` that is not a collection (no ``collection.json``) is never replaced.
    """
    data_dir = Path(data_dir)
    cfg = resolve_config(preset, seed, config)
    if _cached(data_dir, cfg):
        if verbose:
            print(f"using cached datasets in {data_dir} (preset {cfg['preset']}, seed {seed})")
        return data_dir / "expert", data_dir / "offline"
    if data_dir.exists() and any(data_dir.iterdir()) and not (data_dir / COLLECTION_FILE).exists():
        raise FileExistsError(
            f"{data_dir} is not empty and holds no {COLLECTION_FILE}; refusing to replace it"
        )
    return collect_datasets(
        data_dir,
        preset,
        seed,
        overwrite=True,
        progress=progress,
        config=config,
        device=device,
        verbose=verbose,
    )
