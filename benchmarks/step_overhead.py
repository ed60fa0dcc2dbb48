"""Per-call cost of the training steps' fast paths against the ways they replace, timed in the
same run, alternating, on SOLO12-sized data (N = 40386 rows, 50-dim observations, B = 512).

* ``transition``: ``TransitionSampler.sample()`` with DOI's keys and the ``"initial"``
  sub-batch, against the same draws through TorchRL's ``TensorDictReplayBuffer``.
* ``skill_weighted``: ``SkillWeightedSampler.sample()`` (|Z| = 3), against advanced indexing,
  ``clone`` and a fresh one-hot per batch.
* ``dropout``: the per-skill body's dropout on a ``[3, 170, 256]`` hidden layer, against
  ``nn.functional.dropout``.
* ``finite_check``: ``check_finite_batch`` on a DOI batch (its 8 float keys, one a log-weight),
  against one ``isfinite(x).all()`` per key.

Each case is checked bit-identical first, then timed in ``--rounds`` rounds (each the median of
``reps`` calls, old and new alternating); the ratio old/new is the median over the rounds.

    python benchmarks/step_overhead.py [--quick] [--threads N]

The last line is JSON: per case the median ms per call, old and new, and ``old_vs_new``.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from timing import median_ms, parse_benchmark_args

from doi_torchrl.data.sampling import SkillWeightedSampler, TransitionSampler
from doi_torchrl.models import dropout
from doi_torchrl.objectives.checks import check_finite_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the replaced way
from support.replay_reference import replay_buffer_sampler  # noqa: E402

ROWS, OBS, ACT, FEAT, BATCH = 40_386, 50, 12, 20, 512
DOI_KEYS = [
    "observation",
    ("next", "observation"),
    ("next", "terminated"),
    "skill_features",
    "expert_log_weight",
    "absorbing",
    ("next", "absorbing"),
]
INITIAL_KEYS = ["observation", "absorbing"]


def make_data() -> tuple[TensorDict, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            "observation": torch.randn(ROWS, OBS, generator=gen),
            "action": torch.rand(ROWS, ACT, generator=gen),
            "skill_features": torch.randn(ROWS, FEAT, generator=gen),
            "expert_log_weight": torch.randn(ROWS, 1, generator=gen),
            "absorbing": torch.zeros(ROWS, 1),
            "next": {
                "observation": torch.randn(ROWS, OBS, generator=gen),
                "terminated": torch.zeros(ROWS, 1, dtype=torch.bool),
                "absorbing": torch.zeros(ROWS, 1),
            },
        },
        [ROWS],
    )
    return td, torch.arange(0, ROWS, 73)


def transition_pair(td: TensorDict, starts: torch.Tensor):
    """(old, new): the replay-buffer draws and ``TransitionSampler``, from the same seed."""
    new = TransitionSampler(
        td, BATCH, keys=DOI_KEYS, initial_indices=starts, initial_keys=INITIAL_KEYS, seed=0
    )
    old = replay_buffer_sampler(
        td, BATCH, seed=0, keys=DOI_KEYS, initial=starts, initial_keys=INITIAL_KEYS
    )
    return old, new.sample


def skill_weighted_pair(td: TensorDict):
    z = 3
    log_w = torch.randn(ROWS, z, generator=torch.Generator().manual_seed(1))
    new = SkillWeightedSampler(td, log_w, BATCH, keys=["observation", "action"], seed=0)
    gen = torch.Generator().manual_seed(0)
    data = td.select("observation", "action")

    def old():
        u = torch.rand(z, new.per_skill, generator=gen, dtype=torch.float64)
        rows = torch.searchsorted(new.cdf, u, right=True).clamp_max(ROWS - 1).reshape(-1)
        batch = data[rows].clone()
        skills = torch.arange(z).repeat_interleave(new.per_skill)
        batch.set("skill", torch.nn.functional.one_hot(skills, z).float())
        batch.set("weight", torch.ones(rows.shape[0], 1))
        return batch

    return old, new.sample


def dropout_pair():
    h = torch.randn(3, BATCH // 3, 256)

    def old():
        return torch.nn.functional.dropout(h, 0.3, training=True)

    def new():
        return dropout(h, 0.3)

    return old, new


def finite_check_pair(td: TensorDict, starts: torch.Tensor):
    batch = transition_pair(td, starts)[1]()
    keys = [*DOI_KEYS, ("initial", "observation"), ("initial", "absorbing")]
    log_keys = ["expert_log_weight"]

    def old():  # the replaced clean-batch test: one isfinite(x).all() per key
        flags = []
        for key in keys:
            x = batch.get(key)
            if x.is_floating_point():
                is_log = key in log_keys
                flags.append((x < math.inf).all() if is_log else torch.isfinite(x).all())
        return torch.tensor(bool(torch.stack(flags).all()))

    def new():
        check_finite_batch("benchmark", batch, keys, log_keys=log_keys)
        return torch.tensor(True)

    return old, new


def check_same(old, new, calls: int = 3) -> None:
    state = torch.get_rng_state()
    for _ in range(calls):
        torch.set_rng_state(state)
        a = old()
        torch.set_rng_state(state)
        b = new()
        state = torch.get_rng_state()
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), "not bit-identical"
            continue
        assert list(a.keys(True, True)) == list(b.keys(True, True)), "keys differ"
        for key in a.keys(True, True):
            assert torch.equal(a.get(key), b.get(key)), f"{key} differs"


def main() -> None:
    args, device = parse_benchmark_args(__doc__.splitlines()[0])
    rounds, reps = (3, 50) if args.quick else (7, 200)
    td, starts = make_data()
    cases = {
        "transition": transition_pair(td, starts),
        "skill_weighted": skill_weighted_pair(td),
        "dropout": dropout_pair(),
        "finite_check": finite_check_pair(td, starts),
    }
    result: dict[str, Any] = {"threads": torch.get_num_threads(), "rounds": rounds, "reps": reps}
    for name, pair in cases.items():
        check_same(*pair)
        old_ms, new_ms = [], []
        for _ in range(rounds):
            old_ms.append(median_ms(pair[0], reps, 5, device))
            new_ms.append(median_ms(pair[1], reps, 5, device))
        ratios = [o / n for o, n in zip(old_ms, new_ms, strict=True)]
        entry = {
            "old_ms": round(statistics.median(old_ms), 4),
            "new_ms": round(statistics.median(new_ms), 4),
            "old_vs_new": round(statistics.median(ratios), 3),
        }
        result[name] = entry
        print(
            f"{name:15s} old {entry['old_ms']:7.3f} ms   new {entry['new_ms']:7.3f} ms   "
            f"old/new {entry['old_vs_new']:.2f} (median of {rounds} rounds)"
        )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
