"""Collect the SOLO12 datasets D_E and D_O into one directory (the recipe's API): ``expert`` and
``offline`` (:class:`~doi_torchrl.data.OfflineDataset` directories whose cards hold the env
options in ``extra["env_options"]``: build the evaluation env with them), ``expert.png``,
``offline.png`` and ``collection.json``, staged beside ``out_dir`` and moved in when complete.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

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
from doi_torchrl.plotting import pyplot, save_figure

from .rollout import (
    GAIT_PARAMS,
    CollectResult,
    SourceSpec,
    _jsonable,
    collect_transitions,
    family_members,
    offline_sources,
)

__all__ = [
    "CACHE_MARKER",
    "DEFAULT_CONFIG",
    "PRESETS",
    "CollectPreset",
    "collect_datasets",
    "ensure_datasets",
]

COLLECTION_FILE = "collection.json"
#: Written into a data cache folder the project creates: only such a folder may be refreshed.
CACHE_MARKER = ".doi_torchrl_cache"
#: What a collection writes into ``out_dir`` (nothing else there is ever touched).
_OUTPUTS = ("expert", "offline", "expert.png", "offline.png", COLLECTION_FILE)
#: Files of the project's own that may sit in a ``data_dir`` without making it non-empty.
_BOOKKEEPING = (DirLock.FILE, CACHE_MARKER)
#: The configuration entry naming the per-transition behaviour labels the data holds.
_LABELS = "behaviors"


@dataclasses.dataclass(frozen=True)
class CollectPreset:
    """Sizes of one collection, in transitions: ``expert_transitions`` (D_E),
    ``offline_transitions`` (D_O) and ``num_envs`` batched env slots (D_E uses at most one
    slot per 250 steps)."""

    expert_transitions: int
    offline_transitions: int
    num_envs: int

    def __post_init__(self) -> None:
        for name in ("expert_transitions", "offline_transitions", "num_envs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CollectPreset.{name} must be >= 1, got {getattr(self, name)}")


#: ``tiny`` for tests (1 expert episode = 1/80 of D_O), ``quick`` for the CPU default of the main
#: recipe (1/160), ``paper`` for Supplement C's 4000 x 250 = 1 M transitions each.
PRESETS: dict[str, CollectPreset] = {
    "tiny": CollectPreset(2_500, 20_000, 80),
    "quick": CollectPreset(10_000, 40_000, 160),
    "paper": CollectPreset(1_000_000, 1_000_000, 250),
}

#: The default collection configuration (``recipes/config/collect_solo12.yaml`` mirrors it):
#: ``composition`` holds the keywords of :func:`~doi_torchrl.collect.offline_sources` plus
#: ``styles``; ``env_options`` go to ``Solo12Env``.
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
    """The full collection config: the sizes of ``preset``, ``seed`` and the ``config``
    overrides (``composition``, ``env_options``, ``num_threads`` and the three sizes)."""
    p = preset if isinstance(preset, CollectPreset) else PRESETS.get(preset)
    if p is None:
        raise ValueError(f"unknown preset {preset!r}; known presets: {sorted(PRESETS)}")
    cfg = _merge(DEFAULT_CONFIG, _plain(dict(config or {})))
    sizes = dataclasses.asdict(p)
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


def _config_hash(cfg: Mapping[str, Any]) -> str:
    """Hash of everything that shapes the data (not ``num_threads``: results are identical)."""
    text = json.dumps(_plain({k: v for k, v in cfg.items() if k != "num_threads"}), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _save(
    result: CollectResult, card: dict[str, Any], path: Path, *, expert: bool, cfg: dict[str, Any]
) -> None:
    record = {"preset": cfg["preset"], "seed": cfg["seed"], "config_hash": _config_hash(cfg)}
    extra = {
        "collection": {**record, "config": _plain(cfg)},
        **card["extra"],
        "layout": "slot-major: whole episodes contiguous, grouped by source in card order; "
        "episodes cut at a source boundary or the end of a slot are truncated",
        "seconds": round(result.seconds, 3),
    }
    OfflineDataset.from_tensordict(
        result.data,
        expert=expert,
        observation_keys=card["observation_keys"],
        sources=card["sources"],
        episode_length=card["episode_length"],
        seed=cfg["seed"],
        extra=extra,
    ).save(path)


def _source_table(
    data: TensorDictBase, source_names: Sequence[str], warmup: Sequence[int]
) -> list[dict[str, Any]]:
    """Per source: name, fraction, transitions, episodes, mean_vx (base frame), mean_height,
    fall_rate (terminated episodes / episodes), warmup_fraction."""
    n, k = data.shape[0], len(source_names)
    src = data.get("source").reshape(-1)
    count = torch.bincount(src, minlength=k).to(torch.float64)

    def per_source(key: str) -> torch.Tensor:
        values = data.get(key)[:, 0].to(torch.float64)
        return torch.zeros(k, dtype=torch.float64).index_add_(0, src, values)

    vx, h = per_source("base_linvel"), per_source("base_height")
    episodes = torch.bincount(src[data.get("is_init").reshape(-1)], minlength=k)
    falls = torch.bincount(src[data.get(("next", "terminated")).reshape(-1)], minlength=k)
    rows = []
    for i, name in enumerate(source_names):
        c = float(count[i])
        rows.append(
            {
                "name": name,
                "fraction": c / n,
                "transitions": int(c),
                "episodes": int(episodes[i]),
                "mean_vx": float(vx[i] / c) if c else float("nan"),
                "mean_height": float(h[i] / c) if c else float("nan"),
                "fall_rate": float(falls[i]) / int(episodes[i]) if episodes[i] else float("nan"),
                "warmup_fraction": float(warmup[i]) / c if c else 0.0,
            }
        )
    return rows


def _format_table(rows: Sequence[dict[str, Any]], title: str) -> str:
    head = f"{'source':<14}{'fraction':>9}{'transitions':>12}{'episodes':>9}"
    head += f"{'mean v_x':>9}{'mean h':>8}{'fall rate':>10}{'warm-up':>8}"
    lines = [title, head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['name']:<14}{r['fraction']:>9.4f}{r['transitions']:>12d}{r['episodes']:>9d}"
            f"{r['mean_vx']:>9.3f}{r['mean_height']:>8.3f}{r['fall_rate']:>10.3f}"
            f"{r['warmup_fraction']:>8.3f}"
        )
    return "\n".join(lines)


def _plot_summary(data: TensorDictBase, names: Sequence[str], path: Path, title: str) -> None:
    """Histograms of base height and ``v_x`` by source, saved to ``path``."""
    plt = pyplot()
    src = data.get("source").reshape(-1)
    height = data.get("base_height")[:, 0].float()
    vx = data.get("base_linvel")[:, 0].float()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    bins_h = torch.linspace(0.0, max(0.4, float(height.max())), 61).numpy()
    lo, hi = float(vx.quantile(0.001)), float(vx.quantile(0.999))
    bins_v = torch.linspace(min(lo, -0.5), max(hi, 1.5), 61).numpy()
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    for i, name in enumerate(names):
        mask = src == i
        if not bool(mask.any()):
            continue
        style = {"histtype": "step", "density": True, "color": cmap(i % cmap.N), "label": name}
        if name == "expert":
            style.update(color="black", linewidth=2)
        axes[0].hist(height[mask].numpy(), bins=bins_h, **style)
        axes[1].hist(vx[mask].numpy(), bins=bins_v, **style)
    axes[0].set_xlabel("base height (m)")
    axes[1].set_xlabel("forward velocity v_x (m/s, base frame)")
    for ax in axes:
        ax.set_ylabel("density")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def _is_empty(folder: Path) -> bool:
    """No entries besides the project's lock and cache marker."""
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
    """Move the collection's entries from ``staged`` into ``out_dir`` (nothing else there is
    touched); ``collection.json`` goes last, so a crash leaves no complete-looking folder."""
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
    """Collect D_E and D_O into ``out_dir``; return ``(out_dir / "expert", out_dir / "offline")``.

    ``preset``: a name of :data:`PRESETS` or a :class:`CollectPreset`; ``seed`` fixes every
    tensor of both datasets. A non-empty ``out_dir`` is refused unless ``overwrite`` (then only
    the entries a collection writes are replaced, once the new data is complete). ``config``:
    overrides of :data:`DEFAULT_CONFIG` and of the preset's sizes. ``device``: of the env's
    tensordicts (physics runs on the CPU). ``plots``: ``expert.png`` / ``offline.png``;
    ``verbose``: print the per-source tables.
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    cfg = resolve_config(preset, seed, config)
    sizes = cfg["sizes"]
    # independent sub-seeds: expert env, expert noise, offline env, offline noise
    seeds = [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(4)]
    comp = dict(cfg["composition"])
    styles = comp.pop("styles", None)
    expert_params = comp.pop("expert_params", {}) or {}
    off_sources = offline_sources(**comp, styles=styles, expert_params=expert_params)
    exp_sources = [SourceSpec("expert", "gait", dict(expert_params), 1.0)]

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
        n_exp, n_off = sizes["expert_transitions"], sizes["offline_transitions"]
        expert_envs = min(sizes["num_envs"], max(1, math.ceil(n_exp / 250)))
        runs = (
            ("expert", exp_sources, n_exp, expert_envs, seeds[0], seeds[1]),
            ("offline", off_sources, n_off, sizes["num_envs"], seeds[2], seeds[3]),
        )
        comp = cfg["composition"]
        family = family_members(comp["heights"], comp.get("styles"))
        for name, sources, total, n_envs, env_seed, gen_seed in runs:
            threads = int(cfg.get("num_threads", 1))
            env = Solo12Env(n_envs, device, env_seed, num_threads=threads, **cfg["env_options"])
            try:
                make_gait = functools.partial(TrotGait.for_env, env)
                with torch.no_grad():
                    result = collect_transitions(
                        env,
                        sources,
                        total,
                        family=family,
                        make_gait=make_gait,
                        generator=torch.Generator(device=env.device).manual_seed(gen_seed),
                        episode_length=env.config.episode_length,
                        with_actions=name == "offline",
                        progress=progress,
                        desc=f"collect {name}",
                    )
                entries = []
                for s, n, w in zip(sources, result.budgets, result.warmup, strict=True):
                    params: dict[str, Any] = {"kind": s.kind, **_jsonable(s.params)}
                    if s.kind == "gait":
                        gait = make_gait(**dict(s.params))
                        params.update({k: round(float(getattr(gait, k)), 6) for k in GAIT_PARAMS})
                    else:
                        params["warmup_transitions"] = int(w)
                    entry = {"name": s.name, "params": params, "fraction": n / total}
                    entries.append({**entry, "transitions": n})
                gaits = [*family, *(dict(s.params) for s in sources if s.kind == "gait")]
                frequencies = sorted({float(make_gait(**p).frequency) for p in gaits})
                if len(frequencies) == 1:
                    frequencies = frequencies[0]
                grid = {"num_envs": result.num_envs, "steps_per_env": result.steps_per_env}
                card = {
                    "observation_keys": list(env.observation_keys),
                    "sources": entries,
                    "episode_length": env.config.episode_length,
                    "extra": {
                        "env_options": _plain(dict(cfg["env_options"])),
                        "behaviors": list(BEHAVIORS),
                        "gait_frequency_hz": frequencies,
                        "gait_family": _plain(family),
                        "grid": grid,
                    },
                }
            finally:
                env.close()
            result.data = result.data.to("cpu")
            _save(result, card, tmp / name, expert=name == "expert", cfg=cfg)
            names = [s.name for s in sources]
            rows = _source_table(result.data, names, result.warmup)
            rate = total / max(result.seconds, 1e-9)
            if verbose:
                title = (
                    f"{name}: {total} transitions, {result.num_envs} envs x "
                    f"{result.steps_per_env} steps, {result.seconds:.1f} s "
                    f"({rate:.0f} transitions/s)"
                )
                print(_format_table(rows, title), flush=True)
            if plots:
                _plot_summary(
                    result.data,
                    names,
                    tmp / f"{name}.png",
                    f"D_{name[0].upper()} ({name}, preset {cfg['preset']}, seed {seed}): "
                    f"{total} transitions",
                )
            summary[name] = {
                "transitions": total,
                "seconds": round(result.seconds, 3),
                "transitions_per_second": round(rate, 1),
                "grid": grid,
                "table": rows,
            }
            del result
        with open(tmp / COLLECTION_FILE, "w") as f:
            json.dump(_plain(summary), f, indent=2)
        _check_out_dir(out_dir, overwrite)  # move into place only now that all is complete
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


def _mismatch(data_dir: Path, cfg: dict[str, Any], *, labels_optional: bool = False) -> str | None:
    """Why the datasets in ``data_dir`` are not the collection ``cfg`` (``None``: they are; a
    dataset that does not load raises its :class:`~doi_torchrl.data.DatasetError`).

    ``labels_optional``: data collected with ``cfg`` before the behaviour labels existed (no
    ``"behaviors"`` in its record) counts as the same collection."""
    want = _config_hash(cfg)
    unlabelled = _config_hash({k: v for k, v in cfg.items() if k != _LABELS})
    for name, expert in (("expert", True), ("offline", False)):
        record = OfflineDataset.load(data_dir / name, expert=expert).card.extra.get("collection")
        if not isinstance(record, Mapping) or not isinstance(record.get("config"), Mapping):
            return f"{name}: its card has no collection record (not made by doi_torchrl.collect)"
        found = record.get("config_hash")
        if labels_optional and _LABELS not in record["config"] and found == unlabelled:
            continue
        if found != want:
            a = _flatten({k: v for k, v in _plain(cfg).items() if k != "num_threads"})
            b = _flatten({k: v for k, v in _plain(record["config"]).items() if k != "num_threads"})
            missing = object()
            diffs = [
                f"{key}: expected {a.get(key, 'nothing')!r}, found {b.get(key, 'nothing')!r}"
                for key in sorted(set(a) | set(b))
                if a.get(key, missing) != b.get(key, missing)
            ] or [f"config_hash: expected {want!r}, found {found!r}"]
            return f"{name} was collected with another configuration: " + "; ".join(diffs)
    return None


def _check_existing(data_dir: Path, cfg: dict[str, Any], cache: bool) -> str | None:
    """``None`` if ``data_dir`` holds the collection ``cfg``; otherwise why not, for a cache
    folder of the project's; any other folder raises the refusal."""
    ours = cache and (data_dir / CACHE_MARKER).is_file()
    try:
        reason = _mismatch(data_dir, cfg, labels_optional=not ours)
        if reason is None and not (data_dir / COLLECTION_FILE).is_file():
            reason = f"no {COLLECTION_FILE}: an interrupted collection"
    except DatasetError as err:
        reason = f"the data does not load: {err}"
    if reason is None or ours:
        return reason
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
    raise DatasetError(f"cannot use the datasets in data_dir ({reason}); {advice}", path=data_dir)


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

    Existing datasets are used when both load and their cards' configuration (sizes, seed,
    composition, env options) matches; otherwise a :class:`~doi_torchrl.data.DatasetError` says
    why (the loader's message, or each differing field) and ``data_dir`` is left as it is. Only
    with ``cache=True`` and a folder this function created as a cache (it holds
    :data:`CACHE_MARKER`) is a mismatch refreshed instead, after printing why. Complete datasets
    are only read (a read-only ``data_dir`` works), once a running collection into it is done;
    collecting takes the OS lock ``<data_dir>/.lock``, so concurrent calls take turns.
    """
    data_dir = Path(data_dir)
    cfg = resolve_config(preset, seed, config)
    where = f"{data_dir} (preset {cfg['preset']}, seed {seed})"
    if not _is_empty(data_dir):
        DirLock(data_dir).wait_released()  # then read without the lock, never writing
        # a folder of the user's (not cache) is used as it is, or refused with the reason
        if _check_existing(data_dir, cfg, cache) is None:
            if verbose:
                print(f"using {'cached' if cache else 'the'} datasets in {where}")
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
                print(f"using cached datasets in {where}")
            return data_dir / "expert", data_dir / "offline"
        if verbose:
            verb, why = ("refreshing", f": {reason}") if reason else ("collecting", "")
            print(f"{verb} the datasets in {where}{why}", flush=True)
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
