"""Behaviour sources of the SOLO12 datasets (the Supplement C analogue,
docs/algorithm.md, "SOLO12 facts").

Supplement C built D_O from DOMiNO checkpoints of decreasing randomness (1/2 from checkpoint 0,
1/4 from 50, 1/8 from 100, the rest from late checkpoints' diverse skills). Those checkpoints
are not public; our scripted stand-ins, one :class:`SourceSpec` each:

* ``random`` (1/2): Gaussian actions ``N(0, action_std²)`` clipped to the action bounds [-1, 1];
* ``noisy_strong`` (1/4) and ``noisy_mild`` (1/8): a clean gait plus i.i.d. Gaussian action
  noise, clipped;
* ``gait_<k>`` (the rest, ≈ 0.12): a *family* of clean trots that differ in base height (and any
  other style parameter of :class:`~doi_torchrl.envs.gaits.TrotGait` given in the config), one
  source entry per member: the diversity DOI can discover;
* ``expert`` (1/160): the reference gait, so D_O covers the expert (Assumption 2.1); rounded to
  whole episodes.

Warm starts (docs/algorithm.md, "Pitfalls"). Every ``random`` and ``noisy_*`` episode first runs
a clean gait — a family member drawn uniformly per episode — for a warm-up of
``U{0, ..., warmup_max}`` steps, then the noise or the random actions take over. The *whole*
episode, warm-up included, is recorded under the random/noisy source (the card reports each
source's warm-up transitions).
So random and noisy segments start from varied gait states (phases, heights, speeds) instead of
all from the reset stance, where a skill's early-episode weight would otherwise sit largely on
random actions. The noisy sources perturb that same family member after the warm-up.

Each transition also records what produced its action, ``"behavior"`` (an index into
:data:`~doi_torchrl.data.layout.BEHAVIORS`, see :func:`source_behavior`): the warm-up steps of a
random or noisy episode are ``"warmup"``, the steps after it ``"random"`` / ``"noisy"``; clean
family members are ``"gait"`` and the reference gait ``"expert"``.

All gaits share one frequency (the reference gait's, unless the config overrides it for every
member), so a phase clock computed from ``step_count`` means the same in every source.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from doi_torchrl.data.layout import BEHAVIORS

__all__ = [
    "BEHAVIORS",
    "KINDS",
    "SourceSpec",
    "allocate_budgets",
    "expert_sources",
    "family_members",
    "offline_sources",
    "source_behavior",
]

#: Behaviour kinds: a clean scripted gait, a gait plus action noise, clipped Gaussian actions.
KINDS = ("gait", "noisy_gait", "random")


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One behaviour source of a dataset.

    Attributes:
        name: the card's ``sources[i]["name"]`` (``"expert"`` for the reference gait).
        kind: one of :data:`KINDS`.
        params: behaviour parameters. ``gait``: keyword arguments of ``TrotGait`` (empty = the
            reference gait). ``noisy_gait``: ``noise_std`` (std of the added action noise,
            action units) and ``warmup_max``. ``random``: ``action_std`` and ``warmup_max``.
        fraction: target share of the dataset's transitions; ``None`` = share the remainder
            equally with the other ``None`` sources (the gait family).
        whole_episodes: round this source's budget to whole episodes (at least one).
    """

    name: str
    kind: str
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    fraction: float | None = None
    whole_episodes: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(
                f"source {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}"
            )
        if self.fraction is not None and not 0.0 <= self.fraction <= 1.0:
            raise ValueError(
                f"source {self.name!r}: fraction must be in [0, 1], got {self.fraction}"
            )
        p = dict(self.params)
        if self.kind == "noisy_gait" and not p.get("noise_std", 0) > 0:
            raise ValueError(f"source {self.name!r}: noisy_gait needs params.noise_std > 0")
        if self.kind == "random" and not p.get("action_std", 0) > 0:
            raise ValueError(f"source {self.name!r}: random needs params.action_std > 0")
        if int(p.get("warmup_max", 0)) < 0:
            raise ValueError(f"source {self.name!r}: warmup_max must be >= 0")
        object.__setattr__(self, "params", p)

    def card_entry(self) -> dict[str, Any]:
        """``{name, kind, params}``: the static part of the card's ``sources`` entry."""
        return {"name": self.name, "kind": self.kind, "params": _jsonable(self.params)}


def source_behavior(source: SourceSpec) -> str:
    """The :data:`BEHAVIORS` name of ``source``'s actions after any warm-up: ``"expert"`` for
    the source named ``expert``, else ``"gait"``, ``"noisy"`` or ``"random"`` by its kind (the
    warm-up steps of noisy and random episodes are ``"warmup"``)."""
    if source.name == "expert":
        return "expert"
    return {"gait": "gait", "noisy_gait": "noisy", "random": "random"}[source.kind]


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return round(x, 6)
    return x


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

    The family shares ``1 - random - strong - mild - expert`` (≈ 0.12 by default) equally.
    ``expert_params`` are the reference gait's kwargs (``{}``: ``TrotGait()``, 1 m/s).
    """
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
    sources = [
        SourceSpec("random", "random", rand, random_fraction),
        SourceSpec(
            "noisy_strong", "noisy_gait", {"noise_std": strong_noise_std, **noisy}, strong_fraction
        ),
        SourceSpec(
            "noisy_mild", "noisy_gait", {"noise_std": mild_noise_std, **noisy}, mild_fraction
        ),
    ]
    sources += [SourceSpec(f"gait_{i}", "gait", m, None) for i, m in enumerate(members)]
    sources.append(
        SourceSpec(
            "expert", "gait", dict(expert_params or {}), expert_fraction, whole_episodes=True
        )
    )
    return [s for s in sources if s.fraction is None or s.fraction > 0]


def expert_sources(expert_params: Mapping[str, Any] | None = None) -> list[SourceSpec]:
    """D_E: the deterministic reference gait only (``TrotGait()`` at 1 m/s)."""
    return [SourceSpec("expert", "gait", dict(expert_params or {}), 1.0)]


def allocate_budgets(sources: Sequence[SourceSpec], total: int, episode_length: int) -> list[int]:
    """Transitions per source, summing exactly to ``total``.

    Sources with a fraction get ``round(fraction * total)`` (``whole_episodes`` ones a whole
    number of episodes, at least one); the ``fraction=None`` sources share what is left
    equally (the first ones get the extra transition of an uneven split).
    """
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
