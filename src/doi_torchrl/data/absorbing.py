"""Absorbing states: termination rewritten as entering a state s_abs that loops on itself (why the
duals need it: docs/algorithm.md, "Pitfalls")."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .layout import ACTION, DONE, IS_INIT, OBSERVATION, TERMINATED, TRUNCATED

__all__ = ["add_absorbing_states"]

#: The float flag ``[N, 1]`` of the absorbing state s_abs (1 on s_abs, 0 on real states).
ABSORBING = "absorbing"
NEXT_ABSORBING = ("next", ABSORBING)


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def add_absorbing_states(
    td: TensorDictBase, *, state_keys: Sequence[NestedKey] = ()
) -> TensorDictBase:
    """N transitions with K terminations → N + K transitions of an MDP without terminations: a
    new tensordict (``td`` is not written to).

    ``td`` is a flat batch in the layout of docs/algorithm.md, "Data layout" (``"observation"``,
    ``("next", "observation")``, ``("next", "terminated")`` ``[N, 1]`` bool). ``state_keys``
    name root keys that describe the state besides ``"observation"`` and the keys mirrored under
    ``"next"``; they are zeroed on s_abs too.

    * Rows ``[:N]`` are ``td``'s in order; on each terminated row (s, a) → s_abs: every
      next-state entry is zeroed, ``("next", "absorbing")`` is 1, ``terminated`` false.
    * Rows ``[N:]`` are one self-loop s_abs → s_abs per terminated row, in order: state,
      next-state, action and every other ``"next"`` entry zero (or false), ``is_init`` false,
      ``"absorbing"`` and ``("next", "absorbing")`` 1; other root keys (``"source"``,
      ``"episode"`` ...) copied from the terminated row, so s_abs counts to the episode that fell.
    * The flags ``"absorbing"`` / ``("next", "absorbing")`` are floats ``[N + K, 1]``; no row is
      terminated; ``("next", "done")`` is ``("next", "truncated")`` (or false).

    Uniform weight over the rows gives s_abs one row of data mass per terminated episode. The
    augmented MDP has no terminal pair, so its Bellman flow has an exact solution and the KL dual
    a minimiser; c(s) sees s_abs through the flag (expert data that never terminates never
    reaches it). Raises ``KeyError`` / ``ValueError`` naming the key for input that is not such
    a batch, already holds the flag, or holds an ``"initial"`` sub-batch.
    """
    who = "add_absorbing_states"
    if not isinstance(td, TensorDictBase):
        raise TypeError(f"{who}: expected a TensorDict of transitions, got {type(td).__name__}")
    if td.batch_dims != 1:
        raise ValueError(f"{who}: expected a flat batch [N], got batch size {list(td.batch_size)}")
    n = td.shape[0]
    keys = set(td.keys(include_nested=True, leaves_only=True))
    present = ", ".join(sorted("/".join(_tuple(k)) for k in keys))
    for key in (OBSERVATION, ("next", OBSERVATION), TERMINATED):
        if key not in keys:
            raise KeyError(f"{who}: key {key!r} missing; present: {present}")
    term = td.get(TERMINATED)
    if term.shape != (n, 1) or term.dtype != torch.bool:
        raise ValueError(
            f"{who}: key {TERMINATED!r} must be [N, 1] = [{n}, 1] bool, got "
            f"{list(term.shape)} {str(term.dtype).removeprefix('torch.')}"
        )
    for key in (ABSORBING, NEXT_ABSORBING):
        if key in keys:
            raise ValueError(
                f"{who}: key {key!r} is already present (shape {list(td.get(key).shape)}): "
                "the data already holds absorbing states"
            )
    if "initial" in td.keys():
        raise ValueError(
            f"{who}: key 'initial' (an initial-state sub-batch of shape "
            f"{list(td.get('initial').batch_size)}) cannot be augmented; draw initial states "
            "from the augmented rows' is_init instead"
        )
    for key in state_keys:
        if key not in keys:
            raise KeyError(f"{who}: state key {key!r} missing; present: {present}")

    all_keys = {_tuple(x) for x in keys}
    root = [_tuple(k) for k in keys if _tuple(k)[0] != "next"]
    mirrored = {k for k in root if ("next", *k) in all_keys}
    states = {_tuple(OBSERVATION), *mirrored, *(_tuple(k) for k in state_keys)}
    next_states = [("next", *k) for k in states if ("next", *k) in all_keys]
    obs = td.get(OBSERVATION)
    flag_dtype = obs.dtype if obs.dtype.is_floating_point else torch.get_default_dtype()
    rows = term.squeeze(-1)
    idx = rows.nonzero().squeeze(-1)

    head = td.clone()
    for key in next_states:
        value = head.get(key)
        mask = rows.reshape(n, *([1] * (value.dim() - 1))).expand_as(value)
        head.set(key, torch.where(mask, torch.zeros_like(value), value))
    head.set(ABSORBING, torch.zeros(n, 1, dtype=flag_dtype, device=td.device))
    head.set(NEXT_ABSORBING, term.to(flag_dtype))
    head.set(TERMINATED, torch.zeros_like(term))
    if DONE in keys:
        truncated = head.get(TRUNCATED) if TRUNCATED in keys else torch.zeros_like(term)
        head.set(DONE, truncated.clone().to(head.get(DONE).dtype))

    tail = head[idx].clone()
    tail_keys = set(tail.keys(include_nested=True, leaves_only=True))
    for key in tail_keys:
        parts = _tuple(key)
        if parts[0] == "next" or parts in states or parts == (ACTION,):
            tail.set(key, torch.zeros_like(tail.get(key)))
    if IS_INIT in tail_keys:
        tail.set(IS_INIT, torch.zeros_like(tail.get(IS_INIT)))
    ones = torch.ones(idx.numel(), 1, dtype=flag_dtype, device=td.device)
    tail.set(ABSORBING, ones)
    tail.set(NEXT_ABSORBING, ones.clone())
    return torch.cat([head, tail], 0)
