"""Minari datasets in and out: :func:`from_minari` and :func:`to_minari`.

We read with ``minari`` itself, not TorchRL's ``MinariExperienceReplay(load_from_local_minari=
True)``, which (torchrl 0.15.0, minari 0.5.4) returned all-zero observations and episode ids,
needs actions in every episode, reads the whole HDF5 file into memory and writes a second copy
of the data. ``minari`` gives each episode's T+1 observations (so ``("next", ...)`` is exact),
terminations and truncations kept apart, and dict observation spaces as dicts. We write with
``minari.create_dataset_from_buffers`` (``minari.DataCollector`` needs jax).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from doi_torchrl.io import atomic_write_json, replace_dir, staging_dir

from .card import DatasetError
from .dataset import OfflineDataset
from .layout import (
    ACTION,
    DONE,
    EPISODE,
    IS_INIT,
    OBSERVATION,
    REWARD,
    SOURCE,
    TERMINAL_AT_LIMIT,
    TERMINATED,
    TRUNCATED,
    _has,
)

__all__ = ["from_minari", "to_minari"]

_CARD_KEY = "doi_torchrl"  # the Minari metadata entry that keeps our card
#: Names a dict observation entry may not take as they are (they get the prefix ``"obs_"``).
_RESERVED = {
    OBSERVATION,
    ACTION,
    EPISODE,
    IS_INIT,
    SOURCE,
    "next",
    "reward",
    "done",
    "terminated",
    "truncated",
    "step_count",
    "expert_log_weight",
}
_PREFIX = "obs_"


def _store_root() -> Path:
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def minari_dataset_path(dataset_id: str) -> Path:
    """Where the local Minari store keeps ``dataset_id`` (``$MINARI_DATASETS_PATH/<id>``)."""
    return _store_root() / dataset_id


def _is_local(dataset_id: str) -> bool:
    return (minari_dataset_path(dataset_id) / "data" / "metadata.json").is_file()


def _where(dataset_id: str) -> str:
    return f"minari:{dataset_id} ({minari_dataset_path(dataset_id)})"


def _flat_names(space: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], str]]:
    """``(path in the observation dict, flattened name)`` of every leaf of a Dict space."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        return [x for key, sub in space.spaces.items() for x in _flat_names(sub, (*path, str(key)))]
    name = "_".join(path)
    return [(path, _PREFIX + name if name in _RESERVED else name)]


def _entry_name(key: str) -> str:
    """The Minari dict entry of feature ``key`` (undoing the ``"obs_"`` prefix)."""
    if key.startswith(_PREFIX) and key[len(_PREFIX) :] in _RESERVED:
        return key[len(_PREFIX) :]
    return key


def _leaf(obs: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        obs = obs[key]
    return obs


def _array(value: Any, key: Any, episode: int, where: str) -> torch.Tensor:
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise DatasetError(
            f"episode {episode}: non-numeric data",
            key=key,
            expected="numeric arrays",
            found=f"dtype {arr.dtype}",
            path=where,
        )
    t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.is_floating_point():
        bad = ~torch.isfinite(t)
        if bad.any():
            row = int(bad.reshape(bad.shape[0], -1).any(-1).nonzero()[0, 0]) if t.ndim else 0
            raise DatasetError(
                f"episode {episode}: non-finite value (NaN or inf) at step {row}",
                key=key,
                expected="finite values",
                found=f"{int(bad.sum())} non-finite",
                path=where,
            )
        t = t.to(torch.float32)
    return t


def _rows(value: torch.Tensor, rows: int, key: Any, episode: int, where: str, what: str) -> None:
    if value.ndim == 0 or value.shape[0] != rows:
        raise DatasetError(
            f"episode {episode}: {what}",
            key=key,
            expected=f"{rows} rows",
            found=f"shape {list(value.shape)}",
            path=where,
        )


def _same_shape(
    value: torch.Tensor, shapes: dict[Any, tuple], key: Any, episode: int, where: str
) -> None:
    feat = tuple(value.shape[1:])
    first = shapes.setdefault(key, feat)
    if feat != first:
        raise DatasetError(
            f"episode {episode}: feature shape differs from the dataset's first episode",
            key=key,
            expected=f"[T, {', '.join(map(str, first))}]",
            found=f"shape {list(value.shape)}",
            path=where,
        )


def from_minari(
    dataset_id: str, *, expert: bool | None = None, observation_keys: Sequence[str] | None = None
) -> OfflineDataset:
    """Read the dataset ``dataset_id`` of the local Minari store (``$MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``) as an :class:`OfflineDataset`; it never downloads.

    ``expert=True`` reads states only (no ``action``; the reward is kept); ``None``: as
    :func:`to_minari` recorded it, else offline. A flat observation becomes ``"observation"``;
    a dict observation's entries become keys (nested names joined by ``"_"``, a layout name
    such as ``observation`` prefixed ``"obs_"``) and ``"observation"`` their concatenation, in
    the space's order or that of ``observation_keys`` (the entries to keep), recorded in the
    card. Every state key is also under ``"next"``; ``"episode"`` holds Minari's episode ids;
    floating data is float32; the ``infos`` entries, card fields and time limit that
    :func:`to_minari` recorded come back. Refuses (:class:`DatasetError` naming the id, key and
    episode) ids not in the store, empty datasets, missing fields, misshapen or non-finite data.
    """
    where = _where(dataset_id)
    if not _is_local(dataset_id):
        raise DatasetError(
            f"Minari dataset {dataset_id!r} is not in the local Minari store {_store_root()} "
            "(set MINARI_DATASETS_PATH to the store that holds it); from_minari never downloads: "
            f"create it locally (to_minari, minari.create_dataset_from_buffers) or fetch it "
            f"yourself (`minari download {dataset_id}`)",
            key="dataset_id",
            expected="a dataset of the local store",
            found="nothing",
            path=where,
        )
    import gymnasium as gym
    import minari

    with _store(_store_root()):
        try:
            mds = minari.load_dataset(dataset_id)
        except Exception as err:  # minari raises various errors for broken datasets
            raise DatasetError(
                f"cannot open the Minari dataset ({type(err).__name__}: {err})",
                key="dataset_id",
                path=where,
            ) from err
    metadata = dict(mds.storage.metadata)
    ours = metadata.get(_CARD_KEY)
    if isinstance(ours, str):  # minari keeps non-scalar metadata as JSON text in some formats
        ours = json.loads(ours)
    ours = dict(ours) if isinstance(ours, Mapping) else {}
    card = ours.get("card", {})
    if expert is None:
        expert = card.get("kind") == "expert"
    if not expert and ours and not ours.get("actions_recorded", True):
        raise DatasetError(
            "dataset holds no recorded actions (written from a states-only expert dataset); "
            "read it with expert=True",
            key=ACTION,
            expected="recorded actions",
            found="placeholders",
            path=where,
        )
    info_keys = list(ours.get("info_keys", []))
    if observation_keys is None and card.get("observation_keys"):
        observation_keys = list(card["observation_keys"])
    space = mds.observation_space
    is_dict = isinstance(space, gym.spaces.Dict)
    names = _flat_names(space) if is_dict else [((), OBSERVATION)]
    if is_dict:
        seen: dict[str, tuple[str, ...]] = {}
        for p, name in names:
            if name in seen:
                raise DatasetError(
                    f"observation entries {'/'.join(seen[name])!r} and {'/'.join(p)!r} flatten "
                    "to the same name",
                    key=name,
                    path=where,
                )
            seen[name] = p
        if observation_keys is not None:
            for name in observation_keys:
                if name not in seen:
                    raise DatasetError(
                        "observation key not in the dataset's observation space",
                        key=name,
                        expected=f"one of {sorted(seen)}",
                        found="nothing",
                        path=where,
                    )
            names = [(seen[k], k) for k in observation_keys]
    act_shape = tuple(mds.action_space.shape or ()) if mds.action_space is not None else None
    ids = list(mds.episode_indices)
    if not ids:
        raise DatasetError(
            "empty Minari dataset", key="episodes", expected="> 0", found=0, path=where
        )
    shapes: dict[Any, tuple] = {}
    parts: list[TensorDict] = []
    for ep in mds.iterate_episodes(ids):
        e = int(ep.id)
        fields = {}
        for field in ("actions", "rewards", "terminations", "truncations", "observations"):
            fields[field] = getattr(ep, field, None)
            if fields[field] is None:
                raise DatasetError(
                    f"episode {e}: missing field", key=field, found="nothing", path=where
                )
        rewards = _array(fields["rewards"], "rewards", e, where)
        steps = int(rewards.shape[0]) if rewards.ndim else 0
        if steps < 1:
            raise DatasetError(
                f"episode {e}: no steps", key="rewards", expected=">= 1", found=0, path=where
            )
        row = {}
        for path, name in names:
            key = f"observations/{'/'.join(path)}" if path else "observations"
            try:
                raw = _leaf(fields["observations"], path)
            except (KeyError, TypeError, IndexError):
                raise DatasetError(
                    f"episode {e}: missing observation entry", key=key, found="nothing", path=where
                ) from None
            obs = _array(raw, key, e, where)
            _rows(obs, steps + 1, key, e, where, f"observations need T+1 = {steps + 1} rows")
            _same_shape(obs, shapes, name, e, where)
            row[name] = obs[:-1]
            row[("next", name)] = obs[1:]
        if not expert:
            action = _array(fields["actions"], "actions", e, where)
            _rows(action, steps, "actions", e, where, f"actions need T = {steps} rows")
            if act_shape is not None and tuple(action.shape[1:]) != act_shape:
                raise DatasetError(
                    f"episode {e}: actions shaped differently from the action space",
                    key="actions",
                    expected=f"[T, {', '.join(map(str, act_shape))}]",
                    found=f"shape {list(action.shape)}",
                    path=where,
                )
            _same_shape(action, shapes, ACTION, e, where)
            row[ACTION] = action
        row[REWARD] = rewards.reshape(steps, 1)
        for field, key in (("terminations", TERMINATED), ("truncations", TRUNCATED)):
            flag = _array(fields[field], field, e, where)
            _rows(flag, steps, field, e, where, f"{field} need T = {steps} rows")
            row[key] = (flag if flag.dtype == torch.bool else flag != 0).reshape(steps, 1)
        row[TRUNCATED] = row[TRUNCATED] & ~row[TERMINATED]
        row[DONE] = row[TERMINATED] | row[TRUNCATED]
        infos = ep.infos or {}
        for name in info_keys:
            if name not in infos:
                raise DatasetError(
                    f"episode {e}: missing infos entry", key=f"infos/{name}", path=where
                )
            value = _array(infos[name], f"infos/{name}", e, where)
            if value.ndim and value.shape[0] == steps + 1:
                value = value[1:]
            _rows(value, steps, f"infos/{name}", e, where, "infos need T or T+1 rows")
            row[name] = value
        if EPISODE not in info_keys:
            row[EPISODE] = torch.full((steps,), e, dtype=torch.int64)
        row[IS_INIT] = torch.arange(steps).unsqueeze(-1) == 0
        td = TensorDict({}, batch_size=[steps])
        for key, value in row.items():
            td.set(key, value)
        parts.append(td)
    td = torch.cat(parts, 0)
    feats = [name for _, name in names] if is_dict else []
    for prefix in ((), ("next",)) if is_dict else ():
        cat = [td.get((*prefix, k)).reshape(td.shape[0], -1) for k in feats]
        td.set((*prefix, OBSERVATION), torch.cat(cat, -1))
    episode_length = card.get("episode_length")
    if episode_length is None and mds.spec.env_spec is not None:
        episode_length = mds.spec.env_spec.max_episode_steps
    extra = dict(card.get("extra", {}))
    extra["minari"] = {"dataset_id": dataset_id, "env_spec": metadata.get("env_spec")}
    # Minari keeps the env's terminations and truncations apart: a termination on the time
    # limit's last step is real (a goal reached or a failure exactly there)
    extra.setdefault(TERMINAL_AT_LIMIT, True)
    sources = [
        {k: v for k, v in s.items() if k in ("name", "params")} for s in card.get("sources", [])
    ]
    try:
        return OfflineDataset.from_tensordict(
            td,
            expert=bool(expert),
            observation_keys=feats,
            sources=sources,
            episode_length=episode_length,
            seed=card.get("seed"),
            extra=extra,
        )
    except DatasetError as err:
        raise DatasetError(
            err.problem, key=err.key, expected=err.expected, found=err.found, path=where
        ) from err


@contextlib.contextmanager
def _store(root: Path) -> Iterator[None]:
    """Point minari at the store ``root`` for the duration (``MINARI_DATASETS_PATH``)."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _box(value: torch.Tensor) -> Any:
    import gymnasium as gym

    dtype = np.float32 if value.dtype != torch.float64 else np.float64
    return gym.spaces.Box(low=-np.inf, high=np.inf, shape=tuple(value.shape[1:]), dtype=dtype)


def _numpy(value: torch.Tensor) -> np.ndarray:
    return value.detach().cpu().numpy()


def to_minari(
    dataset: OfflineDataset,
    dataset_id: str,
    *,
    env: Any = None,
    algorithm_name: str = "doi_torchrl",
    info_keys: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``dataset`` as the Minari dataset ``dataset_id`` of the local store; return its path.

    The observation is a Dict of the card's feature keys (or a Box of ``"observation"`` when it
    names none), T+1 rows per episode. ``env`` (a ``gym.Env``, ``EnvSpec`` or id) is recorded
    so that ``recover_environment`` works; the spaces are unbounded Boxes of the data's dtypes
    (the action Box takes ``env``'s bounds). ``info_keys`` (default: ``source`` and ``episode``
    where present) go per step into ``infos``. A states-only dataset gets zero placeholder
    actions, recorded as such. The card goes into the Minari metadata, so :func:`from_minari`
    gives back the same dataset. It is built in a staging store and renamed into place; an
    existing id is refused unless ``overwrite`` (and then only one :func:`to_minari` wrote).
    """
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer
    from minari.namespace import NAMESPACE_METADATA_FILENAME

    target = minari_dataset_path(dataset_id)
    if target.exists():
        if not overwrite:
            raise FileExistsError(
                f"Minari dataset {dataset_id!r} exists at {target}; pass overwrite=True to "
                "replace it"
            )
        meta = target / "data" / "metadata.json"
        if not meta.is_file() or _CARD_KEY not in meta.read_text(encoding="utf-8"):
            raise FileExistsError(
                f"{target} is not a Minari dataset written by to_minari; refusing to replace it"
            )
    td, card = dataset.td, dataset.card
    n = td.shape[0]
    feats = [k for k in card.observation_keys if k != OBSERVATION]
    obs_keys = feats or [OBSERVATION]
    if info_keys is None:
        info_keys = [k for k in (SOURCE, EPISODE) if _has(td, k)]
    for key in info_keys:
        if not _has(td, key) or td.get(key).shape[:1] != (n,):
            raise DatasetError("info key missing or not per transition", key=key, path=dataset.path)
    has_action = _has(td, ACTION)
    width = 2 if env is None else 0  # placeholder actions of a states-only dataset
    action = td.get(ACTION) if has_action else torch.zeros(n, width, dtype=torch.float32)
    env_spec = action_space = None
    if env is not None:
        env_spec = env if isinstance(env, gym.envs.registration.EnvSpec) else None
        if isinstance(env, str):
            env_spec = gym.spec(env)
        elif isinstance(env, gym.Env):
            env_spec, action_space = env.spec, env.action_space
        if action_space is None and env_spec is not None:
            probe = gym.make(env_spec)
            action_space = probe.action_space
            probe.close()
        if not has_action and action_space is not None:
            action = torch.zeros(n, *action_space.shape, dtype=torch.float32)
    if action_space is None or tuple(action_space.shape or ()) != tuple(action.shape[1:]):
        action_space = _box(action)
    else:
        action_space = gym.spaces.Box(
            low=action_space.low, high=action_space.high, dtype=_box(action).dtype
        )
    if feats:
        observation_space = gym.spaces.Dict({_entry_name(k): _box(td.get(k)) for k in feats})
    else:
        observation_space = _box(td.get(OBSERVATION))

    starts = td.get(IS_INIT).reshape(-1).nonzero().reshape(-1).tolist() + [n]
    arrays = {k: _numpy(td.get(k)) for k in obs_keys}
    nexts = {k: _numpy(td.get(("next", k))) for k in obs_keys}
    act = _numpy(action)
    reward = (
        _numpy(td.get(REWARD)).reshape(n) if _has(td, REWARD) else np.zeros(n, dtype=np.float32)
    )
    term = _numpy(td.get(TERMINATED)).reshape(n)
    trunc = _numpy(td.get(TRUNCATED)).reshape(n)
    infos_all = {k: _numpy(td.get(k)) for k in info_keys}
    buffers = []
    for e, (a, b) in enumerate(zip(starts[:-1], starts[1:], strict=True)):
        obs = {
            _entry_name(k): np.concatenate([arrays[k][a:b], nexts[k][b - 1 : b]]) for k in obs_keys
        }
        infos = {k: np.concatenate([v[a : a + 1], v[a:b]]) for k, v in infos_all.items()}
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations=obs if feats else obs[OBSERVATION],
                actions=act[a:b],
                rewards=list(reward[a:b]),
                terminations=list(term[a:b]),
                truncations=list(trunc[a:b]),
                infos=infos or None,
            )
        )
    card_dict = card.to_dict()
    card_dict.pop("normalization", None)
    entry = {"card": card_dict, "actions_recorded": has_action, "info_keys": list(info_keys)}
    target.parent.mkdir(parents=True, exist_ok=True)
    parts = dataset_id.split("/")[:-1]  # every namespace folder gets minari's metadata file
    for k in range(1, len(parts) + 1):
        meta = _store_root().joinpath(*parts[:k]) / NAMESPACE_METADATA_FILENAME
        if not meta.is_file():
            atomic_write_json({}, meta)
    stage_root = staging_dir(target)
    try:
        with _store(stage_root), warnings.catch_warnings():
            # minari's advice about author / e-mail / eval env metadata, not a problem of ours
            warnings.simplefilter("ignore", UserWarning)
            created = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env_spec,
                algorithm_name=algorithm_name,
                action_space=action_space,
                observation_space=observation_space,
            )
            created.storage.update_metadata({_CARD_KEY: entry})
        replace_dir(stage_root / dataset_id, target)
    except Exception as err:
        shutil.rmtree(stage_root, ignore_errors=True)
        if isinstance(err, (DatasetError, FileExistsError)):
            raise
        raise DatasetError(
            f"Minari could not write the dataset ({type(err).__name__}: {err})",
            key="dataset_id",
            path=_where(dataset_id),
        ) from err
    shutil.rmtree(stage_root, ignore_errors=True)
    return target
