"""Minari datasets in and out: :func:`from_minari` and :func:`to_minari`.

:func:`from_minari` reads a dataset of the local Minari store (``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``) into an :class:`~doi_torchrl.data.OfflineDataset`; it never downloads.
:func:`to_minari` writes an :class:`~doi_torchrl.data.OfflineDataset` as a Minari dataset
(``minari.create_dataset_from_buffers`` with ``minari.data_collector.EpisodeBuffer``; not
``minari.DataCollector``, which needs jax), so other tools (Minari, TorchRL, D4RL-style code)
read our data.

Which reader underneath. We read with ``minari`` itself (``minari.load_dataset(id)``, then its
episodes), not with TorchRL's ``MinariExperienceReplay(id, load_from_local_minari=True)``.
Measured on this machine (torchrl 0.15.0, minari 0.5.4, a local PointMaze dataset):

- ``MinariExperienceReplay(..., load_from_local_minari=True)`` returned all-zero observations
  and all-zero ``episode`` ids: it fills an in-memory TensorDict and then replaces it with
  ``memmap_like`` (same shapes, no content). Besides, it needs ``actions`` in every episode
  (it sizes episodes by them), reads the whole HDF5 file into memory, writes a second copy of
  the data under its own cache root (``~/.cache/torchrl/minari`` by default), and marks
  neither ``is_init`` nor our card's fields. On a 100k-transition PointMaze dataset it took
  7.7-11.8 s against 1.8-4.7 s for :func:`from_minari` (2 shared CPU cores, busy).
- ``minari`` gives each episode as arrays (``observations`` with T+1 rows — the final state
  included, so ``("next", ...)`` is exact —, ``actions``, ``rewards``, ``terminations`` and
  ``truncations`` kept apart, ``infos``), the episode ids, dict observation spaces as dicts,
  and the dataset's metadata (where :func:`to_minari` keeps our card). One copy is made: the
  episode arrays into the dataset's tensors.

Layout of the result (see :mod:`doi_torchrl.data.layout`):

- a flat (``Box``) observation becomes ``"observation"``;
- a dict observation's entries become keys, nested dicts flattened by joining the names with
  ``"_"`` (``{"robot": {"pos": ...}}`` -> ``"robot_pos"``); a name that equals a layout key
  (``observation``, ``action``, ``episode`` ...) gets the prefix ``"obs_"`` (PointMaze's
  ``observation`` entry becomes ``"obs_observation"``). ``"observation"`` is their
  concatenation (each entry flattened) in the order of the dataset's observation space, or of
  the ``observation_keys`` argument; the card records that order as ``observation_keys``;
- every state key also under ``"next"`` (observation row ``t + 1`` of the episode);
  ``"action"`` (not for ``expert=True``: states only), ``("next", "reward")``,
  ``("next", "terminated")``, ``("next", "truncated")``, ``("next", "done")``;
- ``"episode"`` (Minari's episode ids) and ``"is_init"`` (the first row of each episode);
- per-transition ``infos`` entries named in ``info_keys`` (the value after each step).

Floating data is cast to ``dtype`` (float32 by default). Bad input is refused with a
:class:`~doi_torchrl.data.DatasetError` naming the dataset id, the key and the episode: a
missing field, an observation entry without T+1 rows, actions of another length or shape than
the first episode's / the action space's, feature shapes that change between episodes, NaN or
inf anywhere.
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

from .card import Source
from .dataset import OfflineDataset
from .errors import DatasetError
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

__all__ = [
    "CARD_METADATA_KEY",
    "from_minari",
    "minari_dataset_path",
    "observation_entry_names",
    "to_minari",
]

#: The Minari metadata entry where :func:`to_minari` keeps our dataset card.
CARD_METADATA_KEY = "doi_torchrl"
#: Names a dict observation entry may not take as they are (they get the prefix ``"obs_"``).
RESERVED = {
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
OBS_PREFIX = "obs_"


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


# ---------------------------------------------------------------------------- reading
def _flat_names(space: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], str]]:
    """``(path in the observation dict, flattened name)`` of every leaf of a Dict space."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        out = []
        for key, sub in space.spaces.items():
            out += _flat_names(sub, (*path, str(key)))
        return out
    name = "_".join(path)
    if name in RESERVED:
        name = OBS_PREFIX + name
    return [(path, name)]


def observation_entry_names(space: Any) -> list[str]:
    """The keys :func:`from_minari` gives the entries of observation ``space`` (a gym space).

    ``["observation"]`` for a flat space; for a ``Dict`` space its leaves' flattened names
    (nested names joined by ``"_"``, layout names prefixed ``"obs_"``), in the space's order.
    """
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Dict):
        return [OBSERVATION]
    return [name for _, name in _flat_names(space)]


def _entry_name(key: str) -> str:
    """The Minari dict entry for feature ``key`` (undoing the ``"obs_"`` prefix)."""
    if key.startswith(OBS_PREFIX) and key[len(OBS_PREFIX) :] in RESERVED:
        return key[len(OBS_PREFIX) :]
    return key


def _leaf(obs: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        obs = obs[key]
    return obs


def _array(value: Any, key: Any, episode: int, where: str, dtype: torch.dtype) -> torch.Tensor:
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
        t = t.to(dtype)
    return t


def _episode_rows(
    value: torch.Tensor, rows: int, key: Any, episode: int, where: str, what: str
) -> None:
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


def _card_entry(metadata: Mapping[str, Any]) -> dict[str, Any]:
    entry = metadata.get(CARD_METADATA_KEY)
    if isinstance(entry, str):  # minari keeps non-scalar metadata as JSON text in some formats
        entry = json.loads(entry)
    return dict(entry) if isinstance(entry, Mapping) else {}


def from_minari(
    dataset_id: str,
    *,
    expert: bool | None = None,
    observation_keys: Sequence[str] | None = None,
    info_keys: Sequence[str] | None = None,
    episode_indices: Sequence[int] | None = None,
    dtype: torch.dtype = torch.float32,
    episode_length: int | None = None,
    sources: Sequence[Source | Mapping[str, Any]] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> OfflineDataset:
    """Read the local Minari dataset ``dataset_id`` as an :class:`OfflineDataset` (no download).

    Args:
        dataset_id: the Minari id (``namespace/name-v0``); it must be in the local store.
        expert: ``True``: a states-only expert dataset (no ``action``; the reward is kept);
            ``False``: transitions with actions; ``None``: as written by :func:`to_minari`
            (its card's kind), else ``False``.
        observation_keys: for a dict observation, the flattened entry names to keep, in the
            order of their concatenation into ``"observation"`` (default: all, in the
            observation space's order).
        info_keys: per-step ``infos`` entries to load as per-transition keys (the value
            after each step). Default: those :func:`to_minari` stored (e.g. ``source``).
        episode_indices: read only these episodes (default: all).
        dtype: floating dtype of the tensors.
        episode_length: the card's time limit (default: the recorded one, else the env
            spec's ``max_episode_steps``).
        sources, extra: the card's ``sources`` / ``extra`` (default: the recorded ones;
            ``extra`` is always given ``minari`` = the id and the env spec).

    Refuses (:class:`DatasetError` naming the id, key and episode) ids not in the local store,
    empty datasets, missing fields, misshapen or non-finite data.
    """
    if not _is_local(dataset_id):
        raise DatasetError(
            f"Minari dataset {dataset_id!r} is not in the local Minari store {_store_root()} "
            "(set MINARI_DATASETS_PATH to the store that holds it); from_minari never downloads: "
            f"create it locally (to_minari, minari.create_dataset_from_buffers) or fetch it "
            f"yourself (`minari download {dataset_id}`)",
            key="dataset_id",
            expected="a dataset of the local store",
            found="nothing",
            path=_where(dataset_id),
        )
    import minari

    where = _where(dataset_id)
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
    ours = _card_entry(metadata)
    card_ours = ours.get("card", {})
    if expert is None:
        expert = card_ours.get("kind") == "expert"
    if not expert and ours and not ours.get("actions_recorded", True):
        raise DatasetError(
            "dataset holds no recorded actions (written from a states-only expert dataset); "
            "read it with expert=True",
            key=ACTION,
            expected="recorded actions",
            found="placeholders",
            path=where,
        )
    if info_keys is None:
        info_keys = list(ours.get("info_keys", []))
    if observation_keys is None and card_ours.get("observation_keys"):
        observation_keys = list(card_ours["observation_keys"])
    space = mds.observation_space
    import gymnasium as gym

    is_dict = isinstance(space, gym.spaces.Dict)
    names = _flat_names(space) if is_dict else [((), OBSERVATION)]
    if is_dict:
        by_name = {name: p for p, name in names}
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
                if name not in by_name:
                    raise DatasetError(
                        "observation key not in the dataset's observation space",
                        key=name,
                        expected=f"one of {sorted(by_name)}",
                        found="nothing",
                        path=where,
                    )
            names = [(by_name[k], k) for k in observation_keys]
    act_shape = tuple(mds.action_space.shape or ()) if mds.action_space is not None else None

    ids = list(episode_indices) if episode_indices is not None else list(mds.episode_indices)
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
            value = getattr(ep, field, None)
            if value is None:
                raise DatasetError(
                    f"episode {e}: missing field", key=field, found="nothing", path=where
                )
            fields[field] = value
        rewards = _array(fields["rewards"], "rewards", e, where, dtype)
        steps = int(rewards.shape[0]) if rewards.ndim else 0
        if steps < 1:
            raise DatasetError(
                f"episode {e}: no steps", key="rewards", expected=">= 1", found=0, path=where
            )
        row = {}
        for path, name in names:
            try:
                raw = _leaf(fields["observations"], path) if path else fields["observations"]
            except (KeyError, TypeError, IndexError):
                raise DatasetError(
                    f"episode {e}: missing observation entry",
                    key=f"observations/{'/'.join(path)}",
                    found="nothing",
                    path=where,
                ) from None
            key = f"observations/{'/'.join(path)}" if path else "observations"
            obs = _array(raw, key, e, where, dtype)
            _episode_rows(
                obs, steps + 1, key, e, where, f"observations need T+1 = {steps + 1} rows"
            )
            _same_shape(obs, shapes, name, e, where)
            row[name] = obs[:-1]
            row[("next", name)] = obs[1:]
        if not expert:
            action = _array(fields["actions"], "actions", e, where, dtype)
            _episode_rows(action, steps, "actions", e, where, f"actions need T = {steps} rows")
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
            flag = _array(fields[field], field, e, where, dtype)
            _episode_rows(flag, steps, field, e, where, f"{field} need T = {steps} rows")
            if flag.dtype != torch.bool:
                flag = flag != 0
            row[key] = flag.reshape(steps, 1)
        row[TRUNCATED] = row[TRUNCATED] & ~row[TERMINATED]
        row[DONE] = row[TERMINATED] | row[TRUNCATED]
        infos = ep.infos or {}
        for name in info_keys:
            if name not in infos:
                raise DatasetError(
                    f"episode {e}: missing infos entry", key=f"infos/{name}", path=where
                )
            value = _array(infos[name], f"infos/{name}", e, where, dtype)
            if value.ndim and value.shape[0] == steps + 1:
                value = value[1:]
            _episode_rows(value, steps, f"infos/{name}", e, where, "infos need T or T+1 rows")
            row[name] = value
        if EPISODE not in info_keys:
            row[EPISODE] = torch.full((steps,), e, dtype=torch.int64)
        is_init = torch.zeros(steps, 1, dtype=torch.bool)
        is_init[0] = True
        row[IS_INIT] = is_init
        td = TensorDict({}, batch_size=[steps])
        for key, value in row.items():
            td.set(key, value)
        parts.append(td)
    td = torch.cat(parts, 0)
    feats = [name for _, name in names] if is_dict else []
    if is_dict:
        n = td.shape[0]
        for prefix in ((), ("next",)):
            cat = torch.cat([td.get((*prefix, k)).reshape(n, -1) for k in feats], -1)
            td.set((*prefix, OBSERVATION), cat)
    spec = metadata.get("env_spec")
    if episode_length is None:
        episode_length = card_ours.get("episode_length")
    if episode_length is None and mds.spec.env_spec is not None:
        episode_length = mds.spec.env_spec.max_episode_steps
    if sources is None:
        sources = [
            {k: v for k, v in s.items() if k in ("name", "params")}
            for s in card_ours.get("sources", [])
        ]
    extra_all = dict(card_ours.get("extra", {})) if extra is None else dict(extra)
    extra_all["minari"] = {"dataset_id": dataset_id, "env_spec": spec}
    # Minari keeps the env's own terminations and truncations apart: a termination on the time
    # limit's last step is real (a goal reached or a failure exactly there)
    extra_all.setdefault(TERMINAL_AT_LIMIT, True)
    try:
        return OfflineDataset.from_tensordict(
            td,
            expert=bool(expert),
            observation_keys=feats,
            sources=sources,
            episode_length=episode_length,
            seed=card_ours.get("seed"),
            extra=extra_all,
        )
    except DatasetError as err:
        raise DatasetError(
            err.problem, key=err.key, expected=err.expected, found=err.found, path=where
        ) from err


# ---------------------------------------------------------------------------- writing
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


def _box(value: torch.Tensor, low: Any = -np.inf, high: Any = np.inf) -> Any:
    import gymnasium as gym

    dtype = np.float32 if value.dtype != torch.float64 else np.float64
    return gym.spaces.Box(low=low, high=high, shape=tuple(value.shape[1:]), dtype=dtype)


def _numpy(value: torch.Tensor) -> np.ndarray:
    return value.detach().cpu().numpy()


def to_minari(
    dataset: OfflineDataset,
    dataset_id: str,
    *,
    env: Any = None,
    algorithm_name: str = "doi_torchrl",
    author: str | None = None,
    description: str | None = None,
    info_keys: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``dataset`` as the Minari dataset ``dataset_id`` in the local store; return its path.

    Observations: the card's feature keys as a Dict observation (one entry per key, in card
    order), or ``"observation"`` alone as a Box when the card names none. Every episode's
    observations hold T+1 rows: its states and the last transition's ``("next", ...)``.
    ``env`` (a ``gym.Env``, ``EnvSpec`` or id) is recorded so ``recover_environment`` works;
    the spaces are always built from the data (unbounded Boxes of its dtypes; the action
    Box takes ``env``'s action bounds when given). ``info_keys`` (default: ``source`` and
    ``episode`` where present) are stored per step in ``infos``. A states-only (expert)
    dataset gets zero placeholder actions, recorded as such (``from_minari`` then reads it
    only with ``expert=True``). The card goes into the Minari metadata under
    :data:`CARD_METADATA_KEY`, so :func:`from_minari` gives back the same dataset.

    The dataset is built in a staging store beside the target and renamed into place; an
    existing dataset id is refused unless ``overwrite`` (and then only one that
    :func:`to_minari` wrote).
    """
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    target = minari_dataset_path(dataset_id)
    where = _where(dataset_id)
    if target.exists():
        if not overwrite:
            raise FileExistsError(
                f"Minari dataset {dataset_id!r} exists at {target}; pass overwrite=True to "
                "replace it"
            )
        meta = target / "data" / "metadata.json"
        if not meta.is_file() or CARD_METADATA_KEY not in meta.read_text(encoding="utf-8"):
            raise FileExistsError(
                f"{target} is not a Minari dataset written by to_minari; refusing to replace it"
            )
    td = dataset.td
    card = dataset.card
    n = td.shape[0]
    feats = [k for k in card.observation_keys if k != OBSERVATION]
    obs_keys = feats or [OBSERVATION]
    if info_keys is None:
        info_keys = [k for k in (SOURCE, EPISODE) if _has(td, k)]
    for key in info_keys:
        if not _has(td, key) or td.get(key).shape[:1] != (n,):
            raise DatasetError("info key missing or not per transition", key=key, path=dataset.path)
    has_action = _has(td, ACTION)
    if has_action:
        action = td.get(ACTION)
    else:
        action = torch.zeros(n, 2 if env is None else 0, dtype=torch.float32)
    env_spec = None
    action_space = None
    if env is not None:
        env_spec = env if isinstance(env, gym.envs.registration.EnvSpec) else None
        if isinstance(env, str):
            env_spec = gym.spec(env)
        elif isinstance(env, gym.Env):
            env_spec = env.spec
            action_space = env.action_space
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
    entry = {
        "card": card_dict,
        "actions_recorded": bool(has_action),
        "info_keys": list(info_keys),
    }
    target.parent.mkdir(parents=True, exist_ok=True)
    _ensure_namespaces(dataset_id)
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
                author=author,
                description=description,
                action_space=action_space,
                observation_space=observation_space,
            )
            created.storage.update_metadata({CARD_METADATA_KEY: entry})
        replace_dir(stage_root / dataset_id, target)
    except Exception as err:
        shutil.rmtree(stage_root, ignore_errors=True)
        if isinstance(err, (DatasetError, FileExistsError)):
            raise
        raise DatasetError(
            f"Minari could not write the dataset ({type(err).__name__}: {err})",
            key="dataset_id",
            path=where,
        ) from err
    shutil.rmtree(stage_root, ignore_errors=True)
    return target


def _ensure_namespaces(dataset_id: str) -> None:
    """Give each namespace folder of ``dataset_id`` minari's ``namespace_metadata.json``."""
    from minari.namespace import NAMESPACE_METADATA_FILENAME

    parts = dataset_id.split("/")[:-1]
    root = _store_root()
    for k in range(1, len(parts) + 1):
        meta = root.joinpath(*parts[:k]) / NAMESPACE_METADATA_FILENAME
        if not meta.is_file():
            atomic_write_json({}, meta)
