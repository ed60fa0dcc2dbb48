"""Behaviour sources of the SOLO12 datasets (docs/algorithm.md, "Data layout") and the batched
loop that collects them.

Random and noisy episodes first follow a clean gait-family member (drawn per episode) for
``U{0..warmup_max}`` steps; each transition's ``"behavior"`` (an index into
:data:`~doi_torchrl.data.layout.BEHAVIORS`) says what produced its action. One ``Solo12Env``
runs every source at once: its ``num_envs × T`` grid, read slot-major, is cut into consecutive
blocks of each source's budget (:func:`source_grid`); a fall ends an episode as ``terminated``,
the time limit, a block boundary and a slot's end as ``truncated``. One ``ε ~ N(0, I)`` per step
and slot serves noisy (``gait + noise_std·ε``) and random (``action_std·ε``) slots, clipped.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.layout import BEHAVIOR, BEHAVIORS, FLAG_KEYS
from doi_torchrl.envs.gaits import GAIT_PARAMS
from doi_torchrl.progress import progress_bar

__all__ = ["collect_transitions", "family_members", "offline_sources"]

_KINDS = ("gait", "noisy_gait", "random")
#: The :data:`BEHAVIORS` name of each kind's actions after the warm-up (``expert`` by name).
_BEHAVIOR_OF_KIND = {"gait": "gait", "noisy_gait": "noisy", "random": "random"}


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One behaviour source: its card ``name`` (``"expert"`` for the reference gait), ``kind``
    (``gait``, ``noisy_gait`` or ``random``), ``params`` (``gait``: ``TrotGait`` kwargs;
    ``noisy_gait``: ``noise_std``, ``warmup_max``; ``random``: ``action_std``, ``warmup_max``),
    ``fraction`` of the transitions (``None``: an equal share of the remainder) and
    ``whole_episodes`` (round the budget to whole episodes, at least one)."""

    name: str
    kind: str
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    fraction: float | None = None
    whole_episodes: bool = False

    def __post_init__(self) -> None:
        p = dict(self.params)
        if self.kind not in _KINDS:
            problem = f"kind must be one of {_KINDS}, got {self.kind!r}"
        elif self.fraction is not None and not 0.0 <= self.fraction <= 1.0:
            problem = f"fraction must be in [0, 1], got {self.fraction}"
        elif self.kind == "noisy_gait" and not p.get("noise_std", 0) > 0:
            problem = "noisy_gait needs params.noise_std > 0"
        elif self.kind == "random" and not p.get("action_std", 0) > 0:
            problem = "random needs params.action_std > 0"
        elif int(p.get("warmup_max", 0)) < 0:
            problem = "warmup_max must be >= 0"
        else:
            problem = None
        if problem:
            raise ValueError(f"source {self.name!r}: {problem}")
        object.__setattr__(self, "params", p)


def _jsonable(x: Any) -> Any:
    """``x`` with tuples as lists and floats rounded to 6 digits (a card's ``params``)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return round(x, 6) if isinstance(x, float) else x


def family_members(
    heights: Sequence[float], styles: Sequence[Mapping[str, Any]] | None = None
) -> list[dict[str, Any]]:
    """Gait-family parameters: every base height × every style dict (``TrotGait`` kwargs)."""
    styles = list(styles) if styles else [{}]
    return [{"base_height": float(h), **dict(s)} for s in styles for h in heights]


def offline_sources(
    *,
    random_fraction: float = 0.5,
    strong_fraction: float = 0.25,
    mild_fraction: float = 0.125,
    expert_fraction: float = 1.0 / 160.0,
    action_std: float = 0.5,
    strong_noise_std: float = 0.3,
    mild_noise_std: float = 0.1,
    random_warmup_max: int = 30,
    noisy_warmup_max: int = 50,
    heights: Sequence[float] = (0.16, 0.20, 0.24, 0.27, 0.30),
    styles: Sequence[Mapping[str, Any]] | None = None,
    expert_params: Mapping[str, Any] | None = None,
) -> list[SourceSpec]:
    """D_O's sources in card order: random, noisy_strong, noisy_mild, gait family, expert.

    The family shares ``1 - random - strong - mild - expert`` equally; ``expert_params`` are the
    reference gait's ``TrotGait`` kwargs (``{}``: 1 m/s)."""
    rest = 1.0 - random_fraction - strong_fraction - mild_fraction - expert_fraction
    if rest < -1e-9:
        raise ValueError(
            "offline fractions sum past 1: "
            f"random {random_fraction} + strong {strong_fraction} + mild {mild_fraction} "
            f"+ expert {expert_fraction}"
        )
    members = family_members(heights, styles)
    if rest > 1e-9 and not members:
        raise ValueError("the gait family is empty but the fractions leave a remainder for it")
    warm_gait = {"warmup_gait": "gait-family member, uniform per episode"}
    rand = {"action_std": action_std, "warmup_max": int(random_warmup_max), **warm_gait}
    noisy = {"warmup_max": int(noisy_warmup_max), **warm_gait}
    strong = {"noise_std": strong_noise_std, **noisy}
    mild = {"noise_std": mild_noise_std, **noisy}
    sources = [
        SourceSpec("random", "random", rand, random_fraction),
        SourceSpec("noisy_strong", "noisy_gait", strong, strong_fraction),
        SourceSpec("noisy_mild", "noisy_gait", mild, mild_fraction),
        *(SourceSpec(f"gait_{i}", "gait", m, None) for i, m in enumerate(members)),
        SourceSpec("expert", "gait", dict(expert_params or {}), expert_fraction, True),
    ]
    return [s for s in sources if s.fraction is None or s.fraction > 0]


def allocate_budgets(sources: Sequence[SourceSpec], total: int, episode_length: int) -> list[int]:
    """Transitions per source, summing exactly to ``total``: ``round(fraction * total)``
    (``whole_episodes``: whole episodes, at least one); the ``fraction=None`` sources share the
    rest equally (the first ones get the extra transition of an uneven split)."""
    if total < 1:
        raise ValueError(f"total transitions must be >= 1, got {total}")
    budgets: list[int | None] = []
    for s in sources:
        if s.fraction is None:
            budgets.append(None)
        elif s.whole_episodes:
            budgets.append(max(1, round(s.fraction * total / episode_length)) * episode_length)
        else:
            budgets.append(round(s.fraction * total))
    fixed = sum(b for b in budgets if b is not None)
    shared = [i for i, b in enumerate(budgets) if b is None]
    left = total - fixed
    if left < 0 or (left > 0 and not shared):
        # No remainder source: absorb rounding into the largest fixed source.
        if shared or left < -total:
            raise ValueError(
                f"{total} transitions are too few for this composition: the sources with a "
                f"fixed fraction already need {fixed} (budgets {budgets}); collect more"
            )
        i = max(range(len(budgets)), key=lambda j: budgets[j] or 0)
        budgets[i] = int(budgets[i] or 0) + left
        left = 0
    if shared:
        base, extra = divmod(left, len(shared))
        for k, i in enumerate(shared):
            budgets[i] = base + (1 if k < extra else 0)
    out = [int(b or 0) for b in budgets]
    if sum(out) != total or min(out) < 0:
        raise ValueError(f"source budgets {out} do not fit {total} transitions")
    return out


def source_grid(budgets: Sequence[int], num_envs: int) -> torch.Tensor:
    """``[num_envs, T]`` int64 map of grid cell -> source index (``-1`` for padding),
    slot-major: ``budgets[0]`` cells of source 0, then source 1, ..."""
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


@dataclasses.dataclass
class CollectResult:
    """``data`` ``[total]`` in TorchRL's layout (obs keys at the root and under ``"next"``,
    ``action`` unless states-only, the flags, ``episode``, ``is_init``, ``source``,
    ``behavior``), per source its ``budgets`` and ``warmup`` transitions, the grid and the env
    loop's wall time."""

    data: TensorDictBase
    budgets: list[int]
    warmup: list[int]
    num_envs: int
    steps_per_env: int
    seconds: float


class _GaitBank:
    """One ``TrotGait`` whose parameters are per-slot tensors, switched per episode: each
    parameter set's buffers are read once into a ``[K]`` table and indexed into the gait's
    ``[N]`` buffers when slots change gait (one gait evaluation per step for the batch)."""

    def __init__(self, make_gait: Callable[..., Any], params: Sequence[Mapping[str, Any]], device):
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
    progress: bool = True,
    desc: str = "collect",
) -> CollectResult:
    """Run ``sources`` on the seeded batched ``env`` (``Solo12Env``, batch ``[num_envs]``, with
    ``"step_count"``) until each has its share of ``total`` transitions.

    ``family``: the ``TrotGait`` kwargs random/noisy episodes draw their warm-up and base gait
    from; ``make_gait(**params)``: the gait factory; ``generator``: the episode draws and action
    noise; ``with_actions=False``: states only (the expert data)."""
    num_envs = int(env.batch_size[0])
    device = env.device
    budgets = allocate_budgets(sources, total, episode_length)
    grid = source_grid(budgets, num_envs).to(device)
    steps = grid.shape[1]
    obs_keys = list(env.observation_spec.keys(True, True))

    # The gait table (family members first, then each clean source's own gait) and per-source
    # tables (index S = padding, run as the first gait and dropped).
    gait_params: list[dict[str, Any]] = [dict(m) for m in family]
    rows = []
    for s in sources:
        p, gait = dict(s.params), s.kind == "gait"
        if gait and p not in gait_params:
            gait_params.append(p)
        std = float(p.get("action_std", p.get("noise_std", 0.0)))
        warm, index = (0, gait_params.index(p)) if gait else (int(p.get("warmup_max", 0)), 0)
        rows.append((s.kind == "random", s.kind == "noisy_gait", std, warm, index))
    if any(s.kind != "gait" for s in sources) and not family:
        raise ValueError("random / noisy sources need a non-empty gait family for warm-ups")
    bank = _GaitBank(make_gait, gait_params, device)
    n_src = len(sources)
    columns = zip(*rows, (False, False, 0.0, 0, 0), strict=True)
    kind_random, kind_noisy, scale, warm_max, fixed_gait = (
        torch.tensor(c, device=device) for c in columns
    )
    n_family = max(len(family), 1)

    # per slot: gait, warm-up length, step in the episode (replaced each step, never in place)
    gait_idx = warmup = ep_step = torch.zeros(num_envs, dtype=torch.int64, device=device)
    new_episode = torch.ones(num_envs, dtype=torch.bool, device=device)
    buf: TensorDictBase | None = None
    warm_flag = torch.zeros(num_envs, steps, dtype=torch.bool, device=device)
    action_dim = env.action_spec.shape[-1]
    low = env.action_spec.space.low.to(device)
    high = env.action_spec.space.high.to(device)
    done_keys = tuple(key[-1] for key in FLAG_KEYS)

    bar = progress_bar(
        total=num_envs * steps, desc=desc, unit="tr", disable=not progress, leave=False
    )
    start = time.perf_counter()
    td = env.reset()
    for t in range(steps):
        src = grid[:, t]
        src = torch.where(src < 0, torch.full_like(src, n_src), src)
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
        # the format has no ``terminated`` at the time limit (docs/algorithm.md, "Data layout")
        at_limit = nxt.get("step_count") >= episode_length
        terminated = nxt.get("terminated") & ~at_limit
        truncated = nxt.get("truncated") | at_limit | (cut & ~terminated)
        nxt.set("terminated", terminated)
        nxt.set("truncated", truncated)
        nxt.set("done", terminated | truncated)

        record = td.select(*obs_keys, strict=True)
        if with_actions:
            record.set("action", action)
        record.set("next", nxt.select(*obs_keys, "reward", *done_keys, strict=True))
        record.set("is_init", new_episode.unsqueeze(-1))
        if buf is None:  # an uninitialised [num_envs, steps] buffer of record's entries
            buf = record.apply(
                lambda x: torch.empty((*grid.shape, *x.shape[1:]), dtype=x.dtype, device=x.device),
                batch_size=grid.shape,
            )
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
    own = [
        BEHAVIORS.index("expert" if s.name == "expert" else _BEHAVIOR_OF_KIND[s.kind])
        for s in sources
    ]
    warm_id = torch.full_like(src_flat, BEHAVIORS.index("warmup"))
    flat.set(BEHAVIOR, torch.where(warm, warm_id, torch.tensor(own, device=device)[src_flat]))
    warm_per_source = torch.bincount(src_flat[warm], minlength=n_src).tolist()
    return CollectResult(flat, budgets, warm_per_source, num_envs, steps, seconds)
