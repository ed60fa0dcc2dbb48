"""Collect the SOLO12 datasets D_E and D_O into one directory (the recipe's API).

:func:`collect_datasets` writes ``out_dir/expert`` and ``out_dir/offline`` (each an
:class:`~doi_torchrl.data.OfflineDataset` directory with its ``metadata.json`` card),
``out_dir/expert.png`` and ``out_dir/offline.png`` (summary plots) and
``out_dir/collection.json`` (config, seed, per-source tables, timings). Everything is written
into a hidden staging directory beside ``out_dir`` (``.<name>.tmp-<pid>-<token>``; the next
collection into ``out_dir`` removes those a killed run left) and moved into place at the end,
so an interrupted run leaves no ``out_dir`` that loads as valid. An existing non-empty
``out_dir`` is refused unless ``overwrite=True``; even then only the entries a collection
writes are replaced, and any other file in ``out_dir`` is left as it is.

:func:`ensure_datasets` returns the datasets in ``data_dir`` when they load, validate and were
made with the same preset, seed and configuration. A ``data_dir`` that is absent or empty is
collected into. Anything else is refused with the reason (the loader's message, or the
configuration fields that differ), never replaced, except in a cache folder the project created
itself (``cache=True``, marked by :data:`CACHE_MARKER`), which is refreshed after saying why.
Jobs that share a ``data_dir`` wait for one another (an OS lock on the folder) instead of
collecting it twice.

Each transition records what produced its action (``"behavior"``, an index into
:data:`~doi_torchrl.data.layout.BEHAVIORS`; the card's ``extra["behaviors"]`` lists the names).
The resolved configuration holds those names under ``"behaviors"``, so a project cache made
before the labels existed is refreshed; a ``data_dir`` of the user's that lacks only the labels
is still used as it is (the behaviour diagnostics of a run are then left out).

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

from doi_torchrl.data import DatasetError, OfflineDataset
from doi_torchrl.data.layout import BEHAVIORS
from doi_torchrl.envs import Solo12Env, TrotGait
from doi_torchrl.io import (
    DirLock,
    atomic_write_text,
    remove_stale_staging,
    remove_stale_staging_tree,
    replace_dir,
    staging_dir,
)

from .presets import CollectPreset, get_preset
from .rollout import GAIT_PARAMS, CollectResult, collect_transitions
from .sources import SourceSpec, expert_sources, family_members, offline_sources
from .summary import format_table, plot_summary, source_table

__all__ = [
    "CACHE_MARKER",
    "COLLECTION_FILE",
    "DEFAULT_CONFIG",
    "collect_datasets",
    "ensure_datasets",
    "resolve_config",
]

COLLECTION_FILE = "collection.json"
#: Written into a data cache folder the project creates: only such a folder may be refreshed.
CACHE_MARKER = ".doi_torchrl_cache"
#: What a collection writes into ``out_dir`` (nothing else there is ever touched).
_OUTPUTS = ("expert", "offline", "expert.png", "offline.png", COLLECTION_FILE)
#: Files of the project's own that may sit in a ``data_dir`` without making it non-empty.
_BOOKKEEPING = (DirLock.FILE, CACHE_MARKER)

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
    cfg[_LABELS] = list(BEHAVIORS)
    return cfg


#: The configuration entry naming the per-transition behaviour labels the data holds.
_LABELS = "behaviors"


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
    extra = {
        "collection": {
            "preset": cfg["preset"],
            "seed": cfg["seed"],
            "config_hash": _config_hash(cfg),
            "config": _plain(cfg),
        },
        "env_options": info["env_options"],
        "behaviors": list(BEHAVIORS),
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


def _is_empty(folder: Path) -> bool:
    """No entries besides the project's lock and cache marker (and stale staging of them)."""
    return not folder.exists() or all(p.name in _BOOKKEEPING for p in folder.iterdir())


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise FileExistsError(f"{out_dir} exists and is not a directory")
        if not _is_empty(out_dir) and not overwrite:
            raise FileExistsError(
                f"{out_dir} exists; pass overwrite=True (recipe: overwrite=true) to replace it"
            )


def _move_into(staged: Path, out_dir: Path) -> None:
    """Move the collection's entries from ``staged`` into ``out_dir``; nothing else is touched.

    ``collection.json`` is removed first and moved last, so a crash in between leaves a folder
    without it, which :func:`ensure_datasets` does not take for a complete collection.
    """
    if not out_dir.exists():
        os.rename(staged, out_dir)
        return
    (out_dir / COLLECTION_FILE).unlink(missing_ok=True)
    for name in _OUTPUTS:
        src, dst = staged / name, out_dir / name
        if not src.exists():
            continue
        if src.is_dir():
            replace_dir(src, dst)
        else:
            os.replace(src, dst)
    shutil.rmtree(staged, ignore_errors=True)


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
            ``overwrite``, which replaces only the entries a collection writes).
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
    remove_stale_staging(out_dir)  # what a killed collection left beside out_dir
    remove_stale_staging_tree(out_dir)  # and inside it (an old dataset a crash set aside)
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
        # Move into place only now that everything is complete.
        _check_out_dir(out_dir, overwrite)
        _move_into(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / "expert", out_dir / "offline"


def _flatten(x: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(x, Mapping) and x:
        out: dict[str, Any] = {}
        for k, v in x.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: x}


def _config_differences(want: Mapping[str, Any], found: Mapping[str, Any]) -> list[str]:
    """``"<field>: expected <a>, found <b>"`` for each configuration field that differs."""
    a = _flatten({k: v for k, v in _plain(want).items() if k != "num_threads"})
    b = _flatten({k: v for k, v in _plain(found).items() if k != "num_threads"})
    missing = object()
    return [
        f"{key}: expected {a.get(key, 'nothing')!r}, found {b.get(key, 'nothing')!r}"
        for key in sorted(set(a) | set(b))
        if a.get(key, missing) != b.get(key, missing)
    ]


def _mismatch(data_dir: Path, cfg: dict[str, Any], *, labels_optional: bool = False) -> str | None:
    """Why the datasets in ``data_dir`` are not the collection ``cfg`` (``None``: they are).

    ``labels_optional``: data collected with ``cfg`` before the behaviour labels existed (no
    ``"behaviors"`` entry in its record) counts as the same collection.
    A dataset that does not load raises its :class:`~doi_torchrl.data.DatasetError`.
    """
    want = _config_hash(cfg)
    unlabelled = _config_hash({k: v for k, v in cfg.items() if k != _LABELS})
    for name, expert in (("expert", True), ("offline", False)):
        ds = OfflineDataset.load(data_dir / name, expert=expert)
        record = ds.card.extra.get("collection")
        if not isinstance(record, Mapping) or not isinstance(record.get("config"), Mapping):
            return f"{name}: its card has no collection record (not made by doi_torchrl.collect)"
        if (
            labels_optional
            and _LABELS not in record["config"]
            and record.get("config_hash") == unlabelled
        ):
            continue
        if record.get("config_hash") != want:
            diffs = _config_differences(cfg, record["config"]) or [
                f"config_hash: expected {want!r}, found {record.get('config_hash')!r}"
            ]
            return f"{name} was collected with another configuration: " + "; ".join(diffs)
    return None


def _refusal(data_dir: Path, reason: str, cache: bool) -> Exception:
    if cache:
        advice = (
            f"it holds no {CACHE_MARKER} file, so it was not created as a cache by doi_torchrl "
            "and is never replaced: move it away or name another folder"
        )
    else:
        advice = (
            "a data_dir you name is read, never replaced: pass the matching preset/seed, "
            "fix or move the data, or name another folder"
        )
    return DatasetError(f"cannot use the datasets in data_dir ({reason}); {advice}", path=data_dir)


def _check_existing(data_dir: Path, cfg: dict[str, Any], cache: bool) -> str | None:
    """``None`` if ``data_dir`` holds the collection ``cfg``; otherwise why it does not, for a
    cache folder of the project's; any other folder raises the refusal."""
    ours = cache and (data_dir / CACHE_MARKER).is_file()
    try:
        reason = _mismatch(data_dir, cfg, labels_optional=not ours)
        if reason is None and not (data_dir / COLLECTION_FILE).is_file():
            reason = f"no {COLLECTION_FILE}: an interrupted collection"
    except DatasetError as err:
        reason = f"the data does not load: {err}"
    if reason is None:
        return None
    if ours:
        return reason
    raise _refusal(data_dir, reason, cache)


def ensure_datasets(
    data_dir: str | os.PathLike,
    preset: str | CollectPreset = "quick",
    seed: int = 0,
    progress: bool = True,
    *,
    config: Mapping[str, Any] | None = None,
    device: Any = None,
    verbose: bool = True,
    cache: bool = False,
) -> tuple[Path, Path]:
    """``(expert_path, offline_path)`` in ``data_dir``, collected only if it is absent or empty.

    Existing datasets are used when both load and validate and their cards' configuration
    (preset sizes, seed, composition, env options) matches. Otherwise the call stops with a
    :class:`~doi_torchrl.data.DatasetError` that says why (the loader's own message, or each
    differing field: expected vs found) and leaves ``data_dir`` as it is. Only with
    ``cache=True`` and a folder this function created as a cache (it holds
    :data:`CACHE_MARKER`) is a mismatch refreshed instead, after printing why.

    Datasets that are there and complete are only read: no lock is taken and nothing is
    written, so a read-only ``data_dir`` (a cache folder included) works; a collection into it
    that is still running is waited for first. Collecting (and refreshing) takes an OS lock,
    ``<data_dir>/.lock``: concurrent calls on the same ``data_dir`` take turns, the first one
    collects and the others then find its datasets.
    """
    data_dir = Path(data_dir)
    cfg = resolve_config(preset, seed, config)
    if not _is_empty(data_dir):
        # Read without the lock, never writing (the folder may be read-only), once a collection
        # into it that is still running has finished.
        DirLock(data_dir).wait_released()
        if not cache:  # a folder of the user's: used as it is, or refused with the reason
            _check_existing(data_dir, cfg, cache=False)
            if verbose:
                print(f"using the datasets in {data_dir} (preset {cfg['preset']}, seed {seed})")
            return data_dir / "expert", data_dir / "offline"
        if _check_existing(data_dir, cfg, cache) is None:
            if verbose:
                print(f"using cached datasets in {data_dir} (preset {cfg['preset']}, seed {seed})")
            return data_dir / "expert", data_dir / "offline"
    with DirLock(data_dir, what="data cache").acquire(wait=True):
        if cache and _is_empty(data_dir):
            atomic_write_text(
                "This folder is a data cache created by doi_torchrl: it may be refreshed.\n",
                data_dir / CACHE_MARKER,
            )
        reason = None if _is_empty(data_dir) else _check_existing(data_dir, cfg, cache)
        if not _is_empty(data_dir) and reason is None:
            if verbose:
                print(f"using cached datasets in {data_dir} (preset {cfg['preset']}, seed {seed})")
            return data_dir / "expert", data_dir / "offline"
        if verbose:
            why = f": {reason}" if reason else ""
            print(
                f"{'refreshing' if reason else 'collecting'} the datasets in {data_dir} "
                f"(preset {cfg['preset']}, seed {seed}){why}",
                flush=True,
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
