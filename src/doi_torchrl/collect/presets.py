"""Dataset sizes of the SOLO12 collection (``preset=tiny|quick|paper``).

Sizes are counted in *transitions* (one control step each). Supplement C collects
4000 episodes × 250 steps = 1 M transitions per dataset; falls end episodes early, so the
number of episodes in a dataset is at least ``transitions / 250`` and reported on its card.
"""

from __future__ import annotations

import dataclasses

__all__ = ["PRESETS", "CollectPreset", "get_preset"]


@dataclasses.dataclass(frozen=True)
class CollectPreset:
    """Sizes of one collection.

    Attributes:
        expert_transitions: states in D_E.
        offline_transitions: transitions in D_O.
        num_envs: batched env slots (the larger dataset uses all of them; each slot runs
            ``ceil(transitions / num_envs)`` steps; D_E uses at most one slot per 250 steps).
        description: one line for the logs.
    """

    expert_transitions: int
    offline_transitions: int
    num_envs: int
    description: str = ""

    def __post_init__(self) -> None:
        for name in ("expert_transitions", "offline_transitions", "num_envs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CollectPreset.{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, int | str]:
        return dataclasses.asdict(self)


#: The three presets: ``tiny`` for tests (≤ 40k transitions per dataset, well under a
#: minute), ``quick`` for the CPU default of the main recipe (40-60k offline, 5-10k expert),
#: ``paper`` for Supplement C's 1 M transitions each.
PRESETS: dict[str, CollectPreset] = {
    "tiny": CollectPreset(
        expert_transitions=2_500,
        offline_transitions=20_000,
        num_envs=80,
        description="tests: 20k offline (1 expert episode = 1/80), 2.5k expert",
    ),
    "quick": CollectPreset(
        expert_transitions=10_000,
        offline_transitions=40_000,
        num_envs=160,
        description="CPU default: 40k offline (1 expert episode = 1/160), 10k expert",
    ),
    "paper": CollectPreset(
        expert_transitions=1_000_000,
        offline_transitions=1_000_000,
        num_envs=250,
        description="Supplement C: 4000 x 250 = 1M transitions each",
    ),
}


def get_preset(preset: str | CollectPreset) -> CollectPreset:
    """Look a preset up by name (or pass a :class:`CollectPreset` through)."""
    if isinstance(preset, CollectPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown preset {preset!r}; known presets: {sorted(PRESETS)}") from None
