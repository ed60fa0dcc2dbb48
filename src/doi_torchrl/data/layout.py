"""The transition layout (docs/algorithm.md, "Data layout"), its canonicalisation and validation.

N transitions, batch ``[N]``: the state keys (``"observation"``, the concatenation of the card's
``observation_keys`` in order, and those keys) at the root and under ``"next"``; ``"action"``
(not in states-only expert data); ``("next", "reward")`` ``[N, 1]``; bool ``[N, 1]`` flags
``("next", "done" | "terminated" | "truncated")`` with ``done = terminated | truncated``
(``terminated`` is a true end, a time limit is ``truncated``); ``"episode"`` int64 ``[N]``
(contiguous rows) and ``"is_init"`` bool ``[N, 1]`` (each episode's first row); optionally
``"source"`` int64 ``[N]`` (index into the card's ``sources``), ``"behavior"`` int64 ``[N]``
(index into :data:`BEHAVIORS`), ``"expert_log_weight"`` ``[N, 1]`` and ``"step_count"``
int ``[N, 1]``. Other keys are kept as they are (finite if floating point).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NoReturn

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .card import DatasetCard, DatasetError
from .chunking import DEFAULT_CHUNK_SIZE, chunks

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
#: The values of ``"behavior"``: the clean-gait warm-up that opens a random or noisy episode,
#: random actions, a gait plus action noise, a clean gait-family member, the expert gait.
BEHAVIORS = ("warmup", "random", "noisy", "gait", "expert")
EXPERT_LOG_WEIGHT = "expert_log_weight"
STEP_COUNT = "step_count"
#: Card ``extra`` flag: terminations are the env's own, also on the time limit's last step (as
#: Minari records them). Without it, a termination there, or together with a truncation, is
#: refused as a time-limit end recorded as a termination.
TERMINAL_AT_LIMIT = "terminal_at_limit"


def observation_keys(card: DatasetCard) -> list[str]:
    """All state keys: ``"observation"`` then the card's feature keys."""
    return [OBSERVATION, *[k for k in card.observation_keys if k != OBSERVATION]]


def _entry_key(name: str) -> NestedKey:
    parts = tuple(name.split("/"))
    return parts[0] if len(parts) == 1 else parts


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def card_entries(td: TensorDictBase) -> dict[str, dict[str, Any]]:
    """The card's ``entries``: per leaf (nested keys joined by ``"/"``) dtype and feature shape."""
    return {
        (key if isinstance(key, str) else "/".join(key)): {
            "dtype": _dtype_name(value.dtype),
            "shape": list(value.shape[1:]),
        }
        for key, value in td.items(include_nested=True, leaves_only=True)
        if isinstance(value, torch.Tensor)
    }


def _shape(t: torch.Tensor) -> str:
    return f"shape {list(t.shape)} dtype {t.dtype}"


def _has(td: TensorDictBase, key: NestedKey) -> bool:
    return key in td.keys(include_nested=True, leaves_only=True)


def _episode_starts(episode: torch.Tensor) -> torch.Tensor:
    starts = torch.ones_like(episode, dtype=torch.bool)
    starts[1:] = episode[1:] != episode[:-1]
    return starts


def _one_batch_dim(td: TensorDictBase, path: Any = None) -> None:
    if td.batch_dims != 1:
        raise DatasetError(
            "transitions must have one batch dimension",
            key="batch_size",
            expected="[N]",
            found=list(td.batch_size),
            path=path,
        )


def canonicalize(td: TensorDictBase) -> TensorDictBase:
    """Bring a loosely shaped transition TensorDict to the layout, in place: ``[N]`` flags,
    ``reward``, ``is_init``, ``expert_log_weight`` and ``step_count`` become ``[N, 1]`` and 0/1
    flags bool; a missing ``done`` is ``terminated | truncated``, a missing ``truncated``
    ``done & ~terminated`` (or false); ``is_init`` comes from ``episode`` boundaries (else from
    the previous row's ``done``), ``episode`` from ``is_init``; ``episode``, ``source`` int64."""
    _one_batch_dim(td)
    n = td.shape[0]
    for key in (REWARD, EXPERT_LOG_WEIGHT, STEP_COUNT, ("next", STEP_COUNT)):
        if _has(td, key) and td.get(key).shape == (n,):
            td.set(key, td.get(key).unsqueeze(-1))
    for key in (*FLAG_KEYS, IS_INIT):
        if not _has(td, key):
            continue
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


def validate_tensordict(
    td: TensorDictBase, card: DatasetCard, *, path: Any = None, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> None:
    """Refuse (:class:`DatasetError`) data that does not follow the layout or its card: required
    keys (``action`` and ``reward`` for offline data), ``("next", k)`` shaped as ``k``, the
    feature keys concatenating to ``observation``, flags consistent, no termination on a
    time-limit end, contiguous episodes marked by ``is_init``, ``source`` / ``behavior`` in
    range, no NaN/inf, and the card's counts, normalisation shapes, entries and action width."""

    def bad(problem: str, key: Any, expected: Any = None, found: Any = None) -> NoReturn:
        raise DatasetError(problem, key=key, expected=expected, found=found, path=path)

    def get(key: NestedKey, expected: str) -> torch.Tensor:
        if not _has(td, key):
            bad("missing key", key, expected, "nothing")
        return td.get(key)

    def floating(key: NestedKey, expected: str, kind: str, shape: tuple | None = None):
        value = get(key, expected)
        if not value.is_floating_point():
            bad("wrong dtype", key, kind, _shape(value))
        if shape is not None and tuple(value.shape) != shape:
            bad("wrong shape", key, f"floating shape {list(shape)}", _shape(value))
        return value

    def exact(key: NestedKey, dtype: torch.dtype, shape: tuple, problem: str) -> torch.Tensor:
        value = get(key, f"{_dtype_name(dtype)} {list(shape)}")
        if value.dtype != dtype or tuple(value.shape) != shape:
            bad(problem, key, f"{_dtype_name(dtype)} shape {list(shape)}", _shape(value))
        return value

    def in_range(key: str, names: Sequence, problem: str, what: str) -> torch.Tensor:
        value = exact(key, torch.int64, (n,), f"wrong {what} ids")
        lo, hi = int(value.min()), int(value.max())
        if lo < 0 or hi >= len(names):
            bad(problem, key, f"values in [0, {len(names)})", f"values in [{lo}, {hi}]")
        return value

    def check_entries(missing: bool) -> None:
        for name, entry in card.entries.items():
            key = _entry_key(name)
            shape = [n, *entry["shape"]]
            expected = f"{entry['dtype']} shape {shape} (recorded in the card)"
            if missing or _has(td, key):
                value = get(key, expected)
                if _dtype_name(value.dtype) != entry["dtype"] or list(value.shape) != shape:
                    bad("data differs from its card's entries", key, expected, _shape(value))

    _one_batch_dim(td, path)
    n = td.shape[0]
    if n == 0:
        bad("empty dataset", "batch_size", "N > 0", [0])
    if card.num_transitions != n:
        bad("metadata inconsistent with data", "num_transitions", n, card.num_transitions)
    check_entries(missing=False)
    if card.action_dim is not None and _has(td, ACTION):
        action = td.get(ACTION)
        if list(action.shape) != [n, card.action_dim]:
            expected = f"shape [{n}, {card.action_dim}]"
            bad("action width differs from the card's action_dim", ACTION, expected, _shape(action))
    # states
    obs_keys = observation_keys(card)
    for key in obs_keys:
        value = floating(key, "floating [N, ...]", "floating point")
        nxt = get(("next", key), f"same as {key!r}: {_shape(value)}")
        if nxt.shape != value.shape or nxt.dtype != value.dtype:
            as_key = f"as {key!r}: {_shape(value)}"
            bad("next state differs from state", ("next", key), as_key, _shape(nxt))
    _check_finite(td, path, chunk_size)
    features = obs_keys[1:]
    if features:
        obs = td.get(OBSERVATION)
        widths = [td.get(k).reshape(n, -1).shape[1] for k in features]
        if obs.ndim != 2 or sum(widths) != obs.shape[1]:
            expected = f"shape [N, {sum(widths)}] ({dict(zip(features, widths, strict=True))})"
            msg = "observation is not the concatenation of observation_keys"
            bad(msg, OBSERVATION, expected, _shape(obs))
        head = td[: min(n, 1024)]
        for prefix in ((), ("next",)):
            parts = [head.get((*prefix, k)).reshape(head.shape[0], -1) for k in features]
            if not torch.equal(
                torch.cat(parts, -1).to(obs.dtype), head.get((*prefix, OBSERVATION))
            ):
                key = (*prefix, OBSERVATION) if prefix else OBSERVATION
                msg = "observation differs from the concatenation of observation_keys"
                bad(msg, key, f"cat({features})", "different values")
    if not card.expert or _has(td, ACTION):
        floating(ACTION, "floating [N, ...]", "floating point")
    # reward and flags
    if not card.expert or _has(td, REWARD):
        floating(REWARD, "floating [N, 1]", "floating point [N, 1]", (n, 1))
    flags = {key: exact(key, torch.bool, (n, 1), "wrong flag").reshape(n) for key in FLAG_KEYS}
    either = flags[TERMINATED] | flags[TRUNCATED]
    if not torch.equal(flags[DONE], either):
        row = int((flags[DONE] != either).nonzero()[0, 0])
        msg = f"done differs from terminated | truncated at row {row}"
        bad(msg, DONE, "terminated | truncated", f"done={bool(flags[DONE][row])}")
    limit_terminals = card.extra.get(TERMINAL_AT_LIMIT, False)
    if not isinstance(limit_terminals, bool):
        found = f"{type(limit_terminals).__name__} {limit_terminals!r}"
        bad("card field has the wrong type", f"extra.{TERMINAL_AT_LIMIT}", "bool", found)
    both = flags[TERMINATED] & flags[TRUNCATED]
    if both.any() and not limit_terminals:
        row = int(both.nonzero()[0, 0])
        msg = (
            f"terminated on a time-limit end (terminated and truncated both true at row {row}); "
            "time-limit ends must be truncated only"
        )
        bad(msg, TERMINATED, "terminated & truncated never both true", f"{int(both.sum())} rows")
    # episodes
    episode = exact(EPISODE, torch.int64, (n,), "wrong episode ids")
    init = exact(IS_INIT, torch.bool, (n, 1), "wrong is_init").reshape(n)
    starts = _episode_starts(episode)
    num_runs, num_ids = int(starts.sum()), int(torch.unique(episode).numel())
    if num_runs != num_ids:
        msg = "episodes are not contiguous (an episode id appears in separate runs of rows)"
        bad(msg, EPISODE, f"{num_runs} distinct ids in {num_runs} runs", f"{num_ids} distinct ids")
    if not torch.equal(init, starts):
        row = int((init != starts).nonzero()[0, 0])
        msg = f"is_init does not mark the first row of each episode (row {row})"
        found = f"is_init[{row}]={bool(init[row])}"
        bad(msg, IS_INIT, f"is_init[{row}]={bool(starts[row])}", found)
    if card.num_episodes != num_runs:
        bad("metadata inconsistent with data", "num_episodes", num_runs, card.num_episodes)
    if card.episode_length is not None:
        idx = torch.arange(n)
        first = torch.cummax(torch.where(starts, idx, torch.zeros_like(idx)), 0).values
        step = idx - first  # 0-based step of each transition inside its episode
        too_long = step >= card.episode_length
        if too_long.any():
            row = int(too_long.nonzero()[0, 0])
            msg = f"episode longer than episode_length (row {row})"
            bad(msg, EPISODE, f"at most {card.episode_length} steps", f"step {int(step[row]) + 1}")
        at_limit = flags[TERMINATED] & (step == card.episode_length - 1)
        if at_limit.any() and not limit_terminals:
            row = int(at_limit.nonzero()[0, 0])
            msg = (
                f"terminated on a time-limit end (row {row} is step {card.episode_length} of "
                "its episode); time-limit ends must be truncated, not terminated"
            )
            bad(msg, TERMINATED, "truncated at the episode_length step", "terminated")
    # optional keys
    if _has(td, SOURCE):
        problem = "source index out of range of the card's sources"
        source = in_range(SOURCE, card.sources, problem, "source")
        counts = torch.bincount(source, minlength=len(card.sources)).tolist()
        for i, (src, count) in enumerate(zip(card.sources, counts, strict=True)):
            if src.transitions is not None and src.transitions != count:
                msg = f"metadata inconsistent with data (sources[{i}] {src.name!r})"
                bad(msg, "sources.transitions", count, src.transitions)
    if _has(td, BEHAVIOR):
        in_range(BEHAVIOR, BEHAVIORS, f"behaviour index out of range of {BEHAVIORS}", "behaviour")
    if _has(td, EXPERT_LOG_WEIGHT):
        floating(EXPERT_LOG_WEIGHT, "", "floating point [N, 1]", (n, 1))
    for key in (STEP_COUNT, ("next", STEP_COUNT)):
        if _has(td, key):
            value = td.get(key)
            if value.is_floating_point() or tuple(value.shape) != (n, 1):
                bad("wrong step count", key, f"integer shape [{n}, 1]", _shape(value))
    for key, stats in card.normalization.items():
        if key in obs_keys:
            feat = list(td.get(key).shape[1:])
            for part in ("mean", "std"):
                found = list(torch.as_tensor(stats.get(part, [])).shape)
                if found != feat:
                    msg = f"normalisation {part} shaped differently from the data"
                    bad(msg, f"normalization.{key}.{part}", feat, found)
    check_entries(missing=True)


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


def validate_pair(
    expert: Any, offline: Any, keys: Sequence[NestedKey], *, paths: tuple[Any, Any] = (None, None)
) -> None:
    """Refuse a discriminator's feature ``keys`` missing from, or of other feature shapes or
    dtypes in, the two datasets (:class:`~doi_torchrl.data.OfflineDataset` or TensorDicts);
    ``paths`` name datasets that are not files of their own (Minari ids) in the errors."""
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
