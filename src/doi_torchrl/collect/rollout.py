"""Batched collection of SOLO12 transitions from a list of behaviour sources.

One :class:`~doi_torchrl.envs.Solo12Env` with ``num_envs`` slots runs every source at once:
slot ``k`` runs ``T = ceil(total / num_envs)`` control steps, and the ``num_envs × T`` grid,
read slot-major (slot 0's steps, then slot 1's, ...), is cut into consecutive blocks of exactly
each source's transition budget. So different slots run different sources in the same batched
step, every source gets exactly its budget, and the flattened data is grouped by source with
whole episodes contiguous.

Episodes: a fall ends one as ``terminated`` and the env partially resets that slot (the next
episode starts at once); the env's 250-step time limit ends one as ``truncated`` (a fall on
that very step is recorded as the time limit too: the format forbids ``terminated`` there). Where a
slot's block of one source ends (a block boundary, or the end of the slot's T steps), the
running episode is cut: its last transition is marked ``truncated`` (a time-limit-like end, not
an MDP termination) and the slot is reset. Grid cells past ``total`` (padding of the last slot)
are collected and dropped; the cut before them is a truncation too.

Behaviour per slot (see :mod:`doi_torchrl.collect.sources`): clean ``gait`` sources follow
their gait; ``random`` and ``noisy_gait`` episodes draw a gait-family member and a warm-up
length per episode, follow the clean member for the warm-up, then the noise / random actions
take over. One Gaussian draw ``ε ~ N(0, I)`` per step and slot serves both: noisy slots act
``clip(gait + noise_std·ε)``, random slots ``clip(action_std·ε)``, with ``clip`` to the action
bounds [-1, 1]. All randomness comes from one seeded ``torch.Generator`` and the env's seed,
so a seed fixes every tensor.

Each transition's ``"behavior"`` (an index into :data:`~doi_torchrl.data.layout.BEHAVIORS`)
says what produced its action: ``"warmup"`` for the clean warm-up steps of a random or noisy
episode, otherwise the source's own behaviour
(:func:`~doi_torchrl.collect.sources.source_behavior`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from doi_torchrl.data.layout import BEHAVIOR, BEHAVIORS, FLAG_KEYS
from doi_torchrl.progress import progress_bar

from .sources import SourceSpec, allocate_budgets, source_behavior

__all__ = ["CollectResult", "collect_transitions", "source_grid"]

#: The leaf names of the layout's flags (under ``"next"``).
DONE_KEYS = tuple(key[-1] for key in FLAG_KEYS)


def source_grid(budgets: Sequence[int], num_envs: int) -> torch.Tensor:
    """``[num_envs, T]`` int64 map of grid cell -> source index (``-1`` for padding).

    Slot-major: the flattened grid holds ``budgets[0]`` cells of source 0, then source 1, ...
    """
    total = int(sum(budgets))
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    steps = math.ceil(total / num_envs)
    ids = torch.repeat_interleave(
        torch.arange(len(budgets), dtype=torch.int64), torch.as_tensor(budgets, dtype=torch.int64)
    )
    flat = torch.full((num_envs * steps,), -1, dtype=torch.int64)
    flat[:total] = ids
    return flat.view(num_envs, steps)


class CollectResult:
    """The flattened transitions plus per-source bookkeeping of one collection.

    Attributes:
        data: TensorDict ``[total]`` in TorchRL's layout (obs keys at the root and under
            ``"next"``, ``action`` unless states-only, ``("next", reward/done/terminated/
            truncated)``, ``episode`` int64, ``is_init`` bool ``[total, 1]``, ``source`` int64,
            ``behavior`` int64 indexing :data:`~doi_torchrl.data.layout.BEHAVIORS`).
        budgets: transitions per source.
        warmup: per source, the transitions recorded during clean warm-ups.
        num_envs, steps_per_env: the grid.
        seconds: wall time of the env loop.
    """

    def __init__(
        self,
        data: TensorDictBase,
        budgets: list[int],
        warmup: list[int],
        num_envs: int,
        steps_per_env: int,
        seconds: float,
    ) -> None:
        self.data = data
        self.budgets = budgets
        self.warmup = warmup
        self.num_envs = num_envs
        self.steps_per_env = steps_per_env
        self.seconds = seconds


#: ``TrotGait`` parameters that may differ per env slot (its per-env tensor buffers).
GAIT_PARAMS = (
    "base_height",
    "frequency",
    "stride",
    "swing_height",
    "duty",
    "yaw_gain",
    "yaw_rate_gain",
)


class _GaitBank:
    """One ``TrotGait`` whose parameters are per-slot tensors, switched per episode.

    ``make_gait(**params)`` builds a gait (``TrotGait.for_env``); the bank reads each parameter
    set's buffers once into a ``[K]`` table and, when slots change gait, indexes it into the
    single gait's ``[N]`` buffers, so the whole batch takes one gait evaluation per step.
    """

    def __init__(
        self,
        make_gait: Callable[..., Any],
        params: Sequence[Mapping[str, Any]],
        device: torch.device | str,
    ):
        gaits = [make_gait(**dict(p)) for p in params]
        corr = {float(g.max_correction) for g in gaits}
        if len(corr) > 1:
            raise ValueError(f"gaits must share max_correction, got {sorted(corr)}")
        self.table = {
            name: torch.stack([getattr(g, name).reshape(()) for g in gaits]).to(device)
            for name in GAIT_PARAMS
        }
        self.gait = gaits[0].to(device)
        self._index: torch.Tensor | None = None

    def __call__(self, td: TensorDictBase, index: torch.Tensor) -> torch.Tensor:
        if self._index is None or not torch.equal(index, self._index):
            for name, values in self.table.items():
                setattr(self.gait, name, values[index])
            self._index = index.clone()
        return self.gait(td.select(*self.gait.in_keys).copy()).get("action")


def collect_transitions(
    env: Any,
    sources: Sequence[SourceSpec],
    total: int,
    *,
    family: Sequence[Mapping[str, Any]],
    make_gait: Callable[..., Any],
    generator: torch.Generator,
    episode_length: int = 250,
    with_actions: bool = True,
    obs_keys: Sequence[NestedKey] | None = None,
    progress: bool = True,
    desc: str = "collect",
) -> CollectResult:
    """Run ``sources`` on the batched ``env`` until each has its share of ``total`` transitions.

    Args:
        env: a batched TorchRL env with batch size ``[num_envs]`` (``Solo12Env``), already
            seeded; it must keep ``"step_count"`` in its tensordicts (the gaits' phase).
        sources: the behaviour sources (budgets from :func:`allocate_budgets`).
        total: transitions to record.
        family: gait-family parameters (``TrotGait`` kwargs) the random/noisy sources draw
            their warm-up/base gait from, uniformly per episode.
        make_gait: gait factory, ``make_gait(**params)`` (``TrotGait``).
        generator: the collection's random stream (episode draws and action noise).
        episode_length: the env's time limit (for whole-episode budgets).
        with_actions: keep ``"action"`` (``False`` for the states-only expert data).
        obs_keys: state keys to record at the root and under ``"next"``; default all leaves
            of ``env.observation_spec``.
        progress: show a progress bar (transitions; :func:`doi_torchrl.progress.progress_bar`).
    """
    num_envs = int(env.batch_size[0])
    device = env.device
    budgets = allocate_budgets(sources, total, episode_length)
    grid = source_grid(budgets, num_envs).to(device)
    steps = grid.shape[1]
    if obs_keys is None:
        obs_keys = list(env.observation_spec.keys(True, True))
    obs_keys = list(obs_keys)

    # Gait table: family members first, then each clean source's own gait.
    gait_params: list[dict[str, Any]] = [dict(m) for m in family]
    source_gait = []
    for s in sources:
        if s.kind == "gait":
            p = dict(s.params)
            if p in gait_params:
                source_gait.append(gait_params.index(p))
            else:
                gait_params.append(p)
                source_gait.append(len(gait_params) - 1)
        else:
            source_gait.append(-1)
    needs_family = any(s.kind != "gait" for s in sources)
    if needs_family and not family:
        raise ValueError("random / noisy sources need a non-empty gait family for warm-ups")
    bank = _GaitBank(make_gait, gait_params, device)

    # Per-source tables (index S = padding, run as the first gait and dropped).
    n_src = len(sources)
    kind_random = torch.tensor([s.kind == "random" for s in sources] + [False], device=device)
    kind_noisy = torch.tensor([s.kind == "noisy_gait" for s in sources] + [False], device=device)
    scale = torch.tensor(
        [float(s.params.get("action_std", s.params.get("noise_std", 0.0))) for s in sources]
        + [0.0],
        device=device,
    )
    warm_max = torch.tensor(
        [int(s.params.get("warmup_max", 0)) if s.kind != "gait" else 0 for s in sources] + [0],
        device=device,
    )
    fixed_gait = torch.tensor([max(g, 0) for g in source_gait] + [0], device=device)
    n_family = max(len(family), 1)

    def src_of(t: int) -> torch.Tensor:
        s = grid[:, t]
        return torch.where(s < 0, torch.full_like(s, n_src), s)

    gait_idx = torch.zeros(num_envs, dtype=torch.int64, device=device)
    warmup = torch.zeros(num_envs, dtype=torch.int64, device=device)
    ep_step = torch.zeros(num_envs, dtype=torch.int64, device=device)
    new_episode = torch.ones(num_envs, dtype=torch.bool, device=device)

    buf: TensorDictBase | None = None
    warm_flag = torch.zeros(num_envs, steps, dtype=torch.bool, device=device)
    action_dim = env.action_spec.shape[-1]
    # Action bounds from the env's spec ([-1, 1] for Solo12Env).
    low = env.action_spec.space.low.to(device)
    high = env.action_spec.space.high.to(device)

    bar = progress_bar(
        total=num_envs * steps, desc=desc, unit="tr", disable=not progress, leave=False
    )
    start = time.perf_counter()
    td = env.reset()
    for t in range(steps):
        src = src_of(t)
        if bool(new_episode.any()):
            member = torch.randint(n_family, (num_envs,), generator=generator, device=device)
            wmax = warm_max[src]
            w = (torch.rand(num_envs, generator=generator, device=device) * (wmax + 1)).long()
            w = torch.minimum(w, wmax)
            is_gait = ~(kind_random[src] | kind_noisy[src])
            g = torch.where(is_gait, fixed_gait[src], member)
            gait_idx = torch.where(new_episode, g, gait_idx)
            warmup = torch.where(new_episode, w, warmup)
            ep_step = torch.where(new_episode, torch.zeros_like(ep_step), ep_step)
        active = ep_step >= warmup
        eps = torch.randn(num_envs, action_dim, generator=generator, device=device)
        action = bank(td, gait_idx)
        sd = scale[src].unsqueeze(-1)
        noisy = (kind_noisy[src] & active).unsqueeze(-1)
        rand = (kind_random[src] & active).unsqueeze(-1)
        action = torch.where(noisy, action + sd * eps, action)
        action = torch.where(rand, sd * eps, action)
        action = torch.maximum(torch.minimum(action, high), low)
        warm_flag[:, t] = (kind_random[src] | kind_noisy[src]) & ~active
        td.set("action", action)
        td = env.step(td)

        nxt = td.get("next")
        if t + 1 < steps:
            cut = grid[:, t + 1] != grid[:, t]
        else:
            cut = torch.ones(num_envs, dtype=torch.bool, device=device)
        cut = cut.unsqueeze(-1)
        # A fall on the time-limit step itself is recorded as the time limit (truncated): the
        # dataset format has no ``terminated`` at the time limit (docs/algorithm.md, "Data
        # layout").
        at_limit = nxt.get("step_count") >= episode_length
        terminated = nxt.get("terminated") & ~at_limit
        truncated = nxt.get("truncated") | at_limit | (cut & ~terminated)
        nxt.set("terminated", terminated)
        nxt.set("truncated", truncated)
        nxt.set("done", terminated | truncated)

        record = td.select(*obs_keys, strict=True)
        if with_actions:
            record.set("action", action)
        record.set("next", nxt.select(*obs_keys, "reward", *DONE_KEYS, strict=True))
        record.set("is_init", new_episode.unsqueeze(-1))
        if buf is None:
            buf = _allocate(record, steps)
        buf[:, t] = record

        done = (terminated | truncated).squeeze(-1)
        ep_step = ep_step + 1
        td = env.step_mdp(td)
        td = env.maybe_reset(td)
        new_episode = done
        bar.update(num_envs)
    bar.close()
    seconds = time.perf_counter() - start
    assert buf is not None

    flat = buf.reshape(-1)[:total]
    src_flat = grid.reshape(-1)[:total]
    flat.set("source", src_flat.clone())
    flat.set("episode", torch.cumsum(flat.get("is_init").squeeze(-1).long(), 0) - 1)
    warm = warm_flag.reshape(-1)[:total]
    own = torch.tensor([BEHAVIORS.index(source_behavior(s)) for s in sources], device=device)
    warm_id = torch.full_like(src_flat, BEHAVIORS.index("warmup"))
    flat.set(BEHAVIOR, torch.where(warm, warm_id, own[src_flat]))
    warm_per_source = torch.bincount(src_flat[warm], minlength=n_src).tolist()
    return CollectResult(flat, budgets, warm_per_source, num_envs, steps, seconds)


def _allocate(record: TensorDictBase, steps: int) -> TensorDictBase:
    """An uninitialised ``[num_envs, steps]`` buffer with ``record``'s keys, shapes, dtypes."""
    n = record.batch_size[0]
    return record.apply(
        lambda x: torch.empty((n, steps, *x.shape[1:]), dtype=x.dtype, device=x.device),
        batch_size=[n, steps],
    )
