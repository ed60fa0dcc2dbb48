"""Absorbing states: termination rewritten as entering a state s_abs that loops on itself.

:func:`add_absorbing_states` turns N transitions with terminations into N + K transitions of an
augmented MDP without terminations (K = the number of terminated transitions, one per terminated
episode); :class:`AddAbsorbingStates` is the same as a TorchRL ``Transform`` for a replay
buffer's ``extend``. Why the duals need it: docs/algorithm.md, "Pitfalls".
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from .layout import ACTION, DONE, IS_INIT, OBSERVATION, TERMINATED, TRUNCATED

__all__ = ["ABSORBING", "NEXT_ABSORBING", "AddAbsorbingStates", "add_absorbing_states"]

#: The float flag ``[N, 1]`` of the absorbing state s_abs (1 on s_abs, 0 on real states).
ABSORBING = "absorbing"
NEXT_ABSORBING = ("next", ABSORBING)


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _key(parts: tuple[str, ...]) -> NestedKey:
    return parts[0] if len(parts) == 1 else parts


def add_absorbing_states(
    td: TensorDictBase,
    *,
    state_keys: Sequence[NestedKey] = (),
    action_key: NestedKey = ACTION,
    init_key: NestedKey = IS_INIT,
    absorbing_key: str = ABSORBING,
) -> TensorDictBase:
    """Rewrite each terminated transition (s, a) → s' as (s, a) → s_abs and append, per
    terminated transition, one self-loop s_abs → s_abs: a new tensordict ``[N + K]``.

    Args:
        td: transitions ``[N]`` in the layout of docs/algorithm.md, "Data layout":
            ``"observation"``, ``("next", "observation")``, ``("next", "terminated")``
            ``[N, 1]`` bool, and any other per-row keys.
        state_keys: root keys that describe the state besides ``"observation"`` and the keys
            mirrored under ``"next"`` (e.g. ``"base_height"`` in a working copy that keeps it at
            the root only); they are zeroed on s_abs like the observation.
        action_key, init_key: the action (zero on the appended rows) and the episode-start flag
            (``False`` on them: s_abs is never initial).
        absorbing_key: the name of the flag.

    Returns a new tensordict (``td`` is not written to) whose

    * first N rows are ``td``'s rows in their order (slice ``[:N]`` for per-transition
      quantities); on each terminated row every next-state entry (``("next", k)`` for each
      state key k) is zeroed, ``("next", absorbing_key)`` is 1 and ``("next", "terminated")``
      is ``False``;
    * last K rows are the self-loops s_abs → s_abs, in the order of the terminated rows: state
      and next-state entries zero, ``absorbing_key`` and ``("next", absorbing_key)`` 1, the
      action zero, ``init_key`` ``False``, every other ``"next"`` entry (reward, flags) zero or
      ``False``; every other root key (``"source"``, ``"behavior"``, ``"episode"``, ...) copied
      from the terminated row, so s_abs counts to the episode that fell;
    * flags ``absorbing_key`` and ``("next", absorbing_key)`` ``[N + K, 1]`` are floats (0 on
      real states); no row is terminated; ``("next", "done")``, where present, is
      ``("next", "truncated")`` (or ``False``): termination no longer sets it.

    The distribution over the rows this implies is uniform over the N + K rows: s_abs gets one
    row of data mass per terminated episode. Under the augmented MDP's own flow its occupancy is
    γ/(1−γ) times the mass flowing into it (the loop keeps it there), so its ratio
    d(s_abs)/d_O(s_abs) can be large; the dual weights whatever occupancy it finds on these
    rows. Why this form: the augmented MDP has no terminal pair, so its Bellman flow equation
    has an exact solution and the KL dual ``(1−γ) E[V(s0)] + log E exp(e)`` has a minimiser
    (with terminal pairs raising every V lowers it for ever). The state discriminator c(s)
    sees s_abs through the flag: expert data that never terminates never reaches s_abs, so
    c(s_abs) marks falls as non-expert.

    Raises ``KeyError`` / ``ValueError`` naming the key and its shape for input that is not a
    flat batch with a ``[N, 1]`` bool ``("next", "terminated")``, that already holds the flag,
    or that holds an ``"initial"`` sub-batch (draw initial states after augmenting).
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
    for key in (absorbing_key, ("next", absorbing_key)):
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

    root = [_tuple(k) for k in keys if _tuple(k)[0] != "next"]
    mirrored = {k for k in root if ("next", *k) in {_tuple(x) for x in keys}}
    states = {_tuple(OBSERVATION), *mirrored, *(_tuple(k) for k in state_keys)}
    next_states = [("next", *k) for k in states if ("next", *k) in {_tuple(x) for x in keys}]
    obs = td.get(OBSERVATION)
    flag_dtype = obs.dtype if obs.dtype.is_floating_point else torch.get_default_dtype()
    rows = term.squeeze(-1)
    idx = rows.nonzero().squeeze(-1)
    k = idx.numel()

    head = td.clone()
    for key in next_states:
        value = head.get(_key(key))
        head.set(_key(key), torch.where(_rows_like(rows, value), torch.zeros_like(value), value))
    head.set(absorbing_key, torch.zeros(n, 1, dtype=flag_dtype, device=td.device))
    head.set(("next", absorbing_key), term.to(flag_dtype))
    head.set(TERMINATED, torch.zeros_like(term))
    if DONE in keys:
        truncated = head.get(TRUNCATED) if TRUNCATED in keys else torch.zeros_like(term)
        head.set(DONE, truncated.clone().to(head.get(DONE).dtype))

    tail = head[idx].clone()
    tail_keys = set(tail.keys(include_nested=True, leaves_only=True))
    for key in tail_keys:
        parts = _tuple(key)
        if parts[0] == "next" or parts in states or parts == _tuple(action_key):
            value = tail.get(key)
            tail.set(key, torch.zeros_like(value))
    if init_key in tail_keys:
        tail.set(init_key, torch.zeros_like(tail.get(init_key)))
    ones = torch.ones(k, 1, dtype=flag_dtype, device=td.device)
    tail.set(absorbing_key, ones)
    tail.set(("next", absorbing_key), ones.clone())
    return torch.cat([head, tail], 0)


def _rows_like(rows: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """The ``[N]`` row mask broadcast to ``value``'s shape."""
    return rows.reshape(rows.shape[0], *([1] * (value.dim() - 1))).expand_as(value)


class AddAbsorbingStates(Transform):
    """:func:`add_absorbing_states` as a TorchRL ``Transform``, applied on the way in.

    A replay buffer's ``extend`` calls a transform's inverse, so
    ``ReplayBuffer(storage=LazyTensorStorage(n), transform=AddAbsorbingStates()).extend(td)``
    stores the N + K augmented rows (sampling returns rows as stored). Each ``extend`` call
    augments its own batch: give it whole episodes. Keyword arguments go to
    :func:`add_absorbing_states`.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._kwargs = dict(kwargs)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return add_absorbing_states(tensordict, **self._kwargs)

    def inv(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The augmented rows of ``tensordict`` (a new tensordict)."""
        return self._inv_call(tensordict)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    forward = _call
