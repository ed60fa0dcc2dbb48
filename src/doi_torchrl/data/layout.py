"""The transition layout (docs/algorithm.md, "Data layout"), its canonicalisation and its
validation.

Keys (N transitions, batch size ``[N]``):

================================  ===============  =========================================
key                               shape / dtype    notes
================================  ===============  =========================================
``"observation"`` + feature keys  ``[N, ...]`` fp  features concatenated into ``observation``
                                                   in the card's ``observation_keys`` order
``"action"``                      ``[N, ...]`` fp  absent in expert (states-only) datasets
``("next", <each obs key>)``      as the root key  s'
``("next", "reward")``            ``[N, 1]`` fp    optional for expert datasets
``("next", "done")``              ``[N, 1]`` bool  ``terminated | truncated``
``("next", "terminated")``        ``[N, 1]`` bool  a true end (absorbing); never a time limit
``("next", "truncated")``         ``[N, 1]`` bool  time limit or any other cut
``"episode"``                     ``[N]`` int64    episode id; episodes are contiguous rows
``"is_init"``                     ``[N, 1]`` bool  first row of each episode (TorchRL's
                                                   ``InitTracker`` shape)
``"source"`` (optional)           ``[N]`` int64    index into the card's ``sources``
``"behavior"`` (optional)         ``[N]`` int64    what produced the action: index into
                                                   :data:`BEHAVIORS`
``"expert_log_weight"`` (opt.)    ``[N, 1]`` fp    log η_Ẽ(s, a), finite
``"step_count"`` (optional)       ``[N, 1]`` int   TorchRL's ``StepCounter`` convention
================================  ===============  =========================================

Other keys are kept as they are (batch size ``[N]``, finite if floating point).
:func:`canonicalize` turns loosely shaped input (flags ``[N]`` or 0/1 floats, missing ``done``,
``is_init`` or ``episode``) into this layout; :func:`validate_tensordict` refuses anything else
with a :class:`~doi_torchrl.data.DatasetError` naming the key, the expected and found shape or
dtype, and the path. :func:`validate_pair` checks that two datasets hold a discriminator's
feature keys with the same shapes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .card import DatasetCard
from .chunking import DEFAULT_CHUNK_SIZE, chunks
from .errors import DatasetError

__all__ = [
    "TERMINAL_AT_LIMIT",
    "BEHAVIOR",
    "BEHAVIORS",
    "DONE",
    "EPISODE",
    "EXPERT_LOG_WEIGHT",
    "ACTION",
    "FLAG_KEYS",
    "IS_INIT",
    "OBSERVATION",
    "REWARD",
    "SOURCE",
    "STEP_COUNT",
    "TERMINATED",
    "TRUNCATED",
    "canonicalize",
    "card_entries",
    "observation_keys",
    "validate_pair",
    "validate_tensordict",
]

OBSERVATION = "observation"
ACTION = "action"
REWARD = ("next", "reward")
DONE = ("next", "done")
TERMINATED = ("next", "terminated")
TRUNCATED = ("next", "truncated")
FLAG_KEYS = (DONE, TERMINATED, TRUNCATED)
EPISODE = "episode"
IS_INIT = "is_init"
SOURCE = "source"
BEHAVIOR = "behavior"
#: The values of ``"behavior"``, by index: ``"warmup"`` the clean-gait warm-up steps that open
#: a random or noisy episode, ``"random"`` random actions, ``"noisy"`` a gait plus action noise,
#: ``"gait"`` a clean gait-family member, ``"expert"`` the reference (expert) gait.
BEHAVIORS = ("warmup", "random", "noisy", "gait", "expert")
EXPERT_LOG_WEIGHT = "expert_log_weight"
STEP_COUNT = "step_count"


def observation_keys(card: DatasetCard) -> list[str]:
    """All state keys: ``"observation"`` then the card's feature keys (each also under next)."""
    return [OBSERVATION, *[k for k in card.observation_keys if k != OBSERVATION]]


def _entry_name(key: NestedKey) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _entry_key(name: str) -> NestedKey:
    parts = tuple(name.split("/"))
    return parts[0] if len(parts) == 1 else parts


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def card_entries(td: TensorDictBase) -> dict[str, dict[str, Any]]:
    """The card's ``entries``: per leaf (nested keys joined by ``"/"``) dtype and feature shape."""
    return {
        _entry_name(key): {"dtype": _dtype_name(value.dtype), "shape": list(value.shape[1:])}
        for key, value in td.items(include_nested=True, leaves_only=True)
        if isinstance(value, torch.Tensor)
    }


def _check_card_entries(
    td: TensorDictBase, card: DatasetCard, path: Any, *, missing: bool = False
) -> None:
    """Refuse data whose dtypes or feature shapes differ from those the card recorded
    (``missing=True``: also entries the card records that the data lacks)."""
    n = td.shape[0]
    for name, entry in card.entries.items():
        key = _entry_key(name)
        shape = [n, *entry["shape"]]
        expected = f"{entry['dtype']} shape {shape} (recorded in the card)"
        if not missing and not _has(td, key):
            continue
        value = _require(td, key, path, expected)
        if _dtype_name(value.dtype) != entry["dtype"] or list(value.shape) != shape:
            raise DatasetError(
                "data differs from its card's entries",
                key=key,
                expected=expected,
                found=_shape(value),
                path=path,
            )
    if card.action_dim is not None and _has(td, ACTION):
        action = td.get(ACTION)
        if list(action.shape) != [n, card.action_dim]:
            raise DatasetError(
                "action width differs from the card's action_dim",
                key=ACTION,
                expected=f"shape [{n}, {card.action_dim}]",
                found=_shape(action),
                path=path,
            )


def _shape(t: torch.Tensor) -> str:
    return f"shape {list(t.shape)} dtype {t.dtype}"


def _has(td: TensorDictBase, key: NestedKey) -> bool:
    return key in td.keys(include_nested=True, leaves_only=True)


def _to_flag(td: TensorDictBase, key: NestedKey, n: int) -> None:
    value = td.get(key)
    if value.shape == (n,):
        value = value.unsqueeze(-1)
    if value.dtype != torch.bool:
        if not bool(((value == 0) | (value == 1)).all()):
            raise DatasetError(
                "flag holds values other than 0/1",
                key=key,
                expected="bool or 0/1",
                found=_shape(value),
            )
        value = value.to(torch.bool)
    td.set(key, value)


def _episode_starts(episode: torch.Tensor) -> torch.Tensor:
    starts = torch.ones_like(episode, dtype=torch.bool)
    starts[1:] = episode[1:] != episode[:-1]
    return starts


def canonicalize(td: TensorDictBase) -> TensorDictBase:
    """Bring a loosely shaped transition TensorDict to the layout (in place; returns ``td``).

    - flags, ``reward``, ``is_init``, ``expert_log_weight`` and ``step_count`` of shape ``[N]``
      become ``[N, 1]``; 0/1 flags of other dtypes become bool;
    - ``("next","done")`` is filled as ``terminated | truncated``; a missing ``truncated`` as
      ``done & ~terminated`` (or all false);
    - ``is_init`` is derived from ``episode`` boundaries, else from the previous row's ``done``;
      ``episode`` from ``is_init`` (cumulative count); ``episode`` / ``source`` become int64.
    """
    if td.batch_dims != 1:
        raise DatasetError(
            "transitions must have one batch dimension",
            key="batch_size",
            expected="[N]",
            found=list(td.batch_size),
        )
    n = td.shape[0]
    for key in (REWARD, EXPERT_LOG_WEIGHT, STEP_COUNT, ("next", STEP_COUNT)):
        if _has(td, key) and td.get(key).shape == (n,):
            td.set(key, td.get(key).unsqueeze(-1))
    for key in (*FLAG_KEYS, IS_INIT):
        if _has(td, key):
            _to_flag(td, key, n)
    if not _has(td, TRUNCATED) and _has(td, TERMINATED):
        if _has(td, DONE):
            td.set(TRUNCATED, td.get(DONE) & ~td.get(TERMINATED))
        else:
            td.set(TRUNCATED, torch.zeros_like(td.get(TERMINATED)))
    if not _has(td, DONE) and _has(td, TERMINATED):
        td.set(DONE, td.get(TERMINATED) | td.get(TRUNCATED))
    if _has(td, EPISODE):
        td.set(EPISODE, td.get(EPISODE).to(torch.int64))
        if not _has(td, IS_INIT):
            td.set(IS_INIT, _episode_starts(td.get(EPISODE)).unsqueeze(-1))
    elif _has(td, IS_INIT) or _has(td, DONE):
        if not _has(td, IS_INIT):
            init = torch.ones(n, dtype=torch.bool)
            init[1:] = td.get(DONE).reshape(-1)[:-1]
            td.set(IS_INIT, init.unsqueeze(-1))
        init = td.get(IS_INIT).reshape(-1)
        td.set(EPISODE, init.to(torch.int64).cumsum(0) - 1)
    if _has(td, SOURCE) and not td.get(SOURCE).is_floating_point():
        td.set(SOURCE, td.get(SOURCE).to(torch.int64))
    return td


def _require(td: TensorDictBase, key: NestedKey, path: Any, expected: str) -> torch.Tensor:
    if not _has(td, key):
        raise DatasetError("missing key", key=key, expected=expected, found="nothing", path=path)
    return td.get(key)


def _check_float(value: torch.Tensor, key: NestedKey, path: Any, expected: str) -> None:
    if not value.is_floating_point():
        raise DatasetError(
            "wrong dtype", key=key, expected=expected, found=_shape(value), path=path
        )


def _check_shape(value: torch.Tensor, key: NestedKey, path: Any, shape: tuple, what: str) -> None:
    if tuple(value.shape) != tuple(shape):
        raise DatasetError(
            "wrong shape",
            key=key,
            expected=f"{what} shape {list(shape)}",
            found=_shape(value),
            path=path,
        )


def _check_exact(
    value: torch.Tensor, key: NestedKey, path: Any, dtype: torch.dtype, shape: tuple, problem: str
) -> None:
    """Refuse ``value`` unless it has exactly ``dtype`` and ``shape``."""
    if value.dtype != dtype or tuple(value.shape) != tuple(shape):
        dims = ", ".join(str(d) for d in shape)
        raise DatasetError(
            problem,
            key=key,
            expected=f"{str(dtype).removeprefix('torch.')} shape [{dims}]",
            found=_shape(value),
            path=path,
        )


def _check_finite(td: TensorDictBase, path: Any, chunk_size: int) -> None:
    keys = [
        k
        for k in td.keys(include_nested=True, leaves_only=True)
        if isinstance(td.get(k), torch.Tensor) and td.get(k).is_floating_point()
    ]
    start = 0
    for chunk in chunks(td.select(*keys), chunk_size):
        for key in keys:
            bad = ~torch.isfinite(chunk.get(key))
            if bad.any():
                row = start + int(bad.reshape(bad.shape[0], -1).any(-1).nonzero()[0, 0])
                raise DatasetError(
                    f"non-finite value (NaN or inf) at row {row}",
                    key=key,
                    expected="finite values",
                    found=f"{int(bad.sum())} non-finite in rows {start}..",
                    path=path,
                )
        start += chunk.shape[0]


#: Card ``extra`` flag: the data's terminations are the env's own, also on the time limit's last
#: step (a goal reached, or a fall, exactly at the limit), as Minari datasets record them. Without
#: it, a termination on the last step of a full-length episode (or a transition both terminated
#: and truncated) is refused as a time-limit end recorded as a termination.
TERMINAL_AT_LIMIT = "terminal_at_limit"


def validate_tensordict(
    td: TensorDictBase,
    card: DatasetCard,
    *,
    path: Any = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> None:
    """Refuse (with :class:`DatasetError`) data that does not follow the layout or its card.

    Checks: one batch dimension and at least one row; every required key (``action`` only for
    offline data, ``reward`` only for offline data); feature shapes of ``("next", k)`` equal to
    ``k``; the feature keys' widths summing to ``observation``'s (and their concatenation equal
    to it on the first rows); ``[N, 1]`` bool flags with ``done == terminated | truncated``;
    no ``terminated`` together with ``truncated`` nor at the ``episode_length``-th step of an
    episode, and no episode longer than ``episode_length``; ``episode`` int64 ``[N]`` with
    contiguous episodes and ``is_init`` bool ``[N, 1]`` set exactly on their first rows;
    ``source`` int64 in ``[0, len(sources))`` and per-source counts equal to the card's;
    ``expert_log_weight`` ``[N, 1]`` float; no NaN/inf in any floating entry; the card's
    ``num_transitions``, ``num_episodes`` and normalisation shapes match the data, and so do
    the dtypes and feature shapes of its ``entries`` and its ``action_dim`` (when recorded).
    """
    if td.batch_dims != 1:
        raise DatasetError(
            "transitions must have one batch dimension",
            key="batch_size",
            expected="[N]",
            found=list(td.batch_size),
            path=path,
        )
    n = td.shape[0]
    if n == 0:
        raise DatasetError(
            "empty dataset", key="batch_size", expected="N > 0", found=[0], path=path
        )
    if card.num_transitions != n:
        raise DatasetError(
            "metadata inconsistent with data",
            key="num_transitions",
            expected=n,
            found=card.num_transitions,
            path=path,
        )
    _check_card_entries(td, card, path)
    # --- states -------------------------------------------------------------------------
    obs_keys = observation_keys(card)
    for key in obs_keys:
        value = _require(td, key, path, "floating [N, ...]")
        _check_float(value, key, path, "floating point")
        nxt = _require(td, ("next", key), path, f"same as {key!r}: {_shape(value)}")
        if nxt.shape != value.shape or nxt.dtype != value.dtype:
            raise DatasetError(
                "next state differs from state",
                key=("next", key),
                expected=f"as {key!r}: {_shape(value)}",
                found=_shape(nxt),
                path=path,
            )
    _check_finite(td, path, chunk_size)
    features = obs_keys[1:]
    if features:
        obs = td.get(OBSERVATION)
        widths = [td.get(k).reshape(n, -1).shape[1] for k in features]
        if obs.ndim != 2 or sum(widths) != obs.shape[1]:
            raise DatasetError(
                "observation is not the concatenation of observation_keys",
                key=OBSERVATION,
                expected=f"shape [N, {sum(widths)}] ({dict(zip(features, widths, strict=True))})",
                found=_shape(obs),
                path=path,
            )
        head = td[: min(n, 1024)]
        for prefix in ((), ("next",)):
            parts = [head.get((*prefix, k)).reshape(head.shape[0], -1) for k in features]
            cat = torch.cat(parts, -1)
            if not torch.equal(cat.to(obs.dtype), head.get((*prefix, OBSERVATION))):
                raise DatasetError(
                    "observation differs from the concatenation of observation_keys",
                    key=(*prefix, OBSERVATION) if prefix else OBSERVATION,
                    expected=f"cat({features})",
                    found="different values",
                    path=path,
                )
    if not card.expert:
        action = _require(td, ACTION, path, "floating [N, ...]")
        _check_float(action, ACTION, path, "floating point")
    elif _has(td, ACTION):
        _check_float(td.get(ACTION), ACTION, path, "floating point")
    # --- reward and flags ---------------------------------------------------------------
    if not card.expert or _has(td, REWARD):
        reward = _require(td, REWARD, path, "floating [N, 1]")
        _check_float(reward, REWARD, path, "floating point [N, 1]")
        _check_shape(reward, REWARD, path, (n, 1), "floating")
    flags = {}
    for key in FLAG_KEYS:
        value = _require(td, key, path, f"bool [{n}, 1]")
        _check_exact(value, key, path, torch.bool, (n, 1), "wrong flag")
        flags[key] = value.reshape(n)
    if not torch.equal(flags[DONE], flags[TERMINATED] | flags[TRUNCATED]):
        row = int((flags[DONE] != (flags[TERMINATED] | flags[TRUNCATED])).nonzero()[0, 0])
        raise DatasetError(
            f"done differs from terminated | truncated at row {row}",
            key=DONE,
            expected="terminated | truncated",
            found=f"done={bool(flags[DONE][row])}",
            path=path,
        )
    limit_terminals = card.extra.get(TERMINAL_AT_LIMIT, False)
    if not isinstance(limit_terminals, bool):
        raise DatasetError(
            "card field has the wrong type",
            key=f"extra.{TERMINAL_AT_LIMIT}",
            expected="bool",
            found=f"{type(limit_terminals).__name__} {limit_terminals!r}",
            path=path,
        )
    both = flags[TERMINATED] & flags[TRUNCATED]
    if both.any() and not limit_terminals:
        row = int(both.nonzero()[0, 0])
        raise DatasetError(
            f"terminated on a time-limit end (terminated and truncated both true at row {row}); "
            "time-limit ends must be truncated only",
            key=TERMINATED,
            expected="terminated & truncated never both true",
            found=f"{int(both.sum())} rows",
            path=path,
        )
    # --- episodes -----------------------------------------------------------------------
    episode = _require(td, EPISODE, path, f"int64 [{n}]")
    _check_exact(episode, EPISODE, path, torch.int64, (n,), "wrong episode ids")
    is_init = _require(td, IS_INIT, path, f"bool [{n}, 1]")
    _check_exact(is_init, IS_INIT, path, torch.bool, (n, 1), "wrong is_init")
    starts = _episode_starts(episode)
    num_runs = int(starts.sum())
    if num_runs != int(torch.unique(episode).numel()):
        raise DatasetError(
            "episodes are not contiguous (an episode id appears in separate runs of rows)",
            key=EPISODE,
            expected=f"{num_runs} distinct ids in {num_runs} runs",
            found=f"{int(torch.unique(episode).numel())} distinct ids",
            path=path,
        )
    init = is_init.reshape(n)
    if not torch.equal(init, starts):
        row = int((init != starts).nonzero()[0, 0])
        raise DatasetError(
            f"is_init does not mark the first row of each episode (row {row})",
            key=IS_INIT,
            expected=f"is_init[{row}]={bool(starts[row])}",
            found=f"is_init[{row}]={bool(init[row])}",
            path=path,
        )
    if card.num_episodes != num_runs:
        raise DatasetError(
            "metadata inconsistent with data",
            key="num_episodes",
            expected=num_runs,
            found=card.num_episodes,
            path=path,
        )
    if card.episode_length is not None:
        idx = torch.arange(n)
        first = torch.cummax(torch.where(starts, idx, torch.zeros_like(idx)), 0).values
        step = idx - first  # 0-based step of each transition inside its episode
        too_long = step >= card.episode_length
        if too_long.any():
            row = int(too_long.nonzero()[0, 0])
            raise DatasetError(
                f"episode longer than episode_length (row {row})",
                key=EPISODE,
                expected=f"at most {card.episode_length} steps",
                found=f"step {int(step[row]) + 1}",
                path=path,
            )
        at_limit = flags[TERMINATED] & (step == card.episode_length - 1)
        if at_limit.any() and not limit_terminals:
            row = int(at_limit.nonzero()[0, 0])
            raise DatasetError(
                f"terminated on a time-limit end (row {row} is step {card.episode_length} of "
                "its episode); time-limit ends must be truncated, not terminated",
                key=TERMINATED,
                expected="truncated at the episode_length step",
                found="terminated",
                path=path,
            )
    # --- optional keys ------------------------------------------------------------------
    if _has(td, SOURCE):
        source = td.get(SOURCE)
        _check_exact(source, SOURCE, path, torch.int64, (n,), "wrong source ids")
        lo, hi = int(source.min()), int(source.max())
        if lo < 0 or hi >= len(card.sources):
            raise DatasetError(
                "source index out of range of the card's sources",
                key=SOURCE,
                expected=f"values in [0, {len(card.sources)})",
                found=f"values in [{lo}, {hi}]",
                path=path,
            )
        counts = torch.bincount(source, minlength=len(card.sources)).tolist()
        for i, (src, count) in enumerate(zip(card.sources, counts, strict=True)):
            if src.transitions is not None and src.transitions != count:
                raise DatasetError(
                    f"metadata inconsistent with data (sources[{i}] {src.name!r})",
                    key="sources.transitions",
                    expected=count,
                    found=src.transitions,
                    path=path,
                )
    if _has(td, BEHAVIOR):
        behavior = td.get(BEHAVIOR)
        _check_exact(behavior, BEHAVIOR, path, torch.int64, (n,), "wrong behaviour ids")
        lo, hi = int(behavior.min()), int(behavior.max())
        if lo < 0 or hi >= len(BEHAVIORS):
            raise DatasetError(
                f"behaviour index out of range of {BEHAVIORS}",
                key=BEHAVIOR,
                expected=f"values in [0, {len(BEHAVIORS)})",
                found=f"values in [{lo}, {hi}]",
                path=path,
            )
    if _has(td, EXPERT_LOG_WEIGHT):
        value = td.get(EXPERT_LOG_WEIGHT)
        _check_float(value, EXPERT_LOG_WEIGHT, path, "floating point [N, 1]")
        _check_shape(value, EXPERT_LOG_WEIGHT, path, (n, 1), "floating")
    for key in (STEP_COUNT, ("next", STEP_COUNT)):
        if _has(td, key):
            value = td.get(key)
            if value.is_floating_point() or tuple(value.shape) != (n, 1):
                raise DatasetError(
                    "wrong step count",
                    key=key,
                    expected=f"integer shape [{n}, 1]",
                    found=_shape(value),
                    path=path,
                )
    for key, stats in card.normalization.items():
        if key not in obs_keys:
            continue
        feat = list(td.get(key).shape[1:])
        for part in ("mean", "std"):
            found = list(torch.as_tensor(stats.get(part, [])).shape)
            if found != feat:
                raise DatasetError(
                    f"normalisation {part} shaped differently from the data",
                    key=f"normalization.{key}.{part}",
                    expected=feat,
                    found=found,
                    path=path,
                )
    _check_card_entries(td, card, path, missing=True)


def validate_pair(
    expert: Any,
    offline: Any,
    keys: Sequence[NestedKey],
    *,
    paths: tuple[Any, Any] = (None, None),
) -> None:
    """Refuse a discriminator's feature ``keys`` missing or shaped differently in the two datasets.

    ``expert`` and ``offline`` are :class:`~doi_torchrl.data.OfflineDataset` instances or
    TensorDicts. Feature shapes (all but the batch dimension) and dtypes must agree, so one
    discriminator can read both (docs/algorithm.md, "Data layout"). ``paths`` name datasets
    that are not files of their own (e.g. Minari ids) in the errors.
    """
    sides = []
    for data, name in zip((expert, offline), paths, strict=True):
        td = data if isinstance(data, TensorDictBase) else data.td
        sides.append((td, getattr(data, "path", None) or name))
    (e_td, e_path), (o_td, o_path) = sides
    pair_path = f"expert {e_path or '<in-memory>'} / offline {o_path or '<in-memory>'}"
    for key in keys:
        for td, path, name in ((e_td, e_path, "expert"), (o_td, o_path, "offline")):
            if not _has(td, key):
                raise DatasetError(
                    f"discriminator key missing from the {name} data",
                    key=key,
                    expected="present in both datasets",
                    found="nothing",
                    path=path,
                )
        e_val, o_val = e_td.get(key), o_td.get(key)
        if e_val.shape[1:] != o_val.shape[1:] or e_val.dtype != o_val.dtype:
            raise DatasetError(
                "discriminator key shaped differently in expert and offline data",
                key=key,
                expected=f"expert feature shape {list(e_val.shape[1:])} dtype {e_val.dtype}",
                found=f"offline feature shape {list(o_val.shape[1:])} dtype {o_val.dtype}",
                path=pair_path,
            )
