"""Cost of weighted-BC updates with one network per skill: skill-major batches vs every member,
and one fit per skill against a stack of sixteen.

One update = a batch from ``SkillWeightedSampler`` (``"sample"`` mode: B/|Z| rows per skill,
skill-major), forward of ``WeightedBCLoss`` on a per-skill actor (``make_actor(per_skill=True)``,
256-256 MLPs, Tanh-Gaussian head), backward and one Adam step, at batch 512. The per-skill body
(``SkillEnsembleMLP``) runs such a batch one ``bmm`` per layer, each block of rows through its
own member; the general path it replaces sends every row through every member and keeps its own
skill's output. Both are timed in the same run, on the same batches, and their first update's
losses and gradients are compared. Then, at |Z| = 3, the update the extraction makes (one
network per skill, dropout 0.3) against sixteen fits per skill trained as one stack of 48
networks fed 16 × 512 rows (the mean of sixteen fits that dropout replaced, built here from the
same pieces).

    python benchmarks/bc_step.py [--quick] [--device cuda] [--threads N]

The last line is JSON: ``step_ms`` per |Z| for both paths, ``every_member_vs_skill_major`` per
|Z| (how many times slower the general path is), ``extraction_step_ms`` (one fit with dropout,
sixteen stacked fits) and ``sixteen_fits_vs_one``.
"""

from __future__ import annotations

import json

import torch
from tensordict import TensorDict
from timing import median_ms, parse_benchmark_args

from doi_torchrl.data.sampling import SkillWeightedSampler
from doi_torchrl.models import make_actor
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss

OBS, ACT, ROWS, BATCH, CELLS = 48, 12, 20_000, 512, (256, 256)


def update_fn(
    z: int,
    every_member: bool,
    data: TensorDict,
    device: torch.device,
    fits: int = 1,
    dropout: float = 0.0,
):
    """One weighted-BC update of a fresh per-skill actor (seeded: both paths start equal); with
    ``fits`` F > 1, of a stack of F fits' networks (F·Z members) on F·B rows."""
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, fits * z, hidden=CELLS, per_skill=True, dropout=dropout)
    actor = actor.to(device).train()
    if every_member:  # the general path, for every batch
        actor.module[0].module.body._skill_major = lambda skill: False
    loss = WeightedBCLoss(actor)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4, fused=True)  # as fit_policy
    gen = torch.Generator().manual_seed(1)
    log_weights = torch.randn(ROWS, fits * z, generator=gen)
    sampler = SkillWeightedSampler(
        data,
        log_weights,
        fits * BATCH,
        keys=["observation", "action"],
        device=device,
        seed=0,
    )

    def step() -> tuple[float, list[torch.Tensor]]:
        out = loss(sampler.sample())
        optimizer.zero_grad()
        out["loss_actor"].backward()
        grads = [p.grad.detach().clone() for p in loss.parameters() if p.grad is not None]
        optimizer.step()
        return float(out["loss_actor"].detach()), grads

    return step


def main() -> None:
    args, device = parse_benchmark_args(__doc__.splitlines()[0])
    reps, warmup = (20, 5) if args.quick else (100, 10)
    gen = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            "observation": torch.randn(ROWS, OBS, generator=gen),
            "action": torch.rand(ROWS, ACT, generator=gen) * 1.8 - 0.9,
        },
        [ROWS],
    )
    fast, slow, ratio, agree = {}, {}, {}, {}
    for z in (3, 8):
        skill_major = update_fn(z, False, data, device)
        every_member = update_fn(z, True, data, device)
        (loss_a, grads_a), (loss_b, grads_b) = skill_major(), every_member()
        pairs = zip(grads_a, grads_b, strict=True)
        agree[z] = {
            "loss_abs_diff": abs(loss_a - loss_b),
            "grad_max_abs_diff": max(float((a - b).abs().max()) for a, b in pairs),
        }
        fast[z] = median_ms(skill_major, reps, warmup, device)
        slow[z] = median_ms(every_member, reps, warmup, device)
        ratio[z] = slow[z] / fast[z]
        print(
            f"|Z|={z}  skill-major {fast[z]:7.2f} ms   every member {slow[z]:7.2f} ms   "
            f"ratio {ratio[z]:.2f}   first update: |Δloss| {agree[z]['loss_abs_diff']:.1e}, "
            f"max |Δgrad| {agree[z]['grad_max_abs_diff']:.1e}"
        )
    one = median_ms(update_fn(3, False, data, device, dropout=0.3), reps, warmup, device)
    sixteen = median_ms(update_fn(3, False, data, device, fits=16), reps, warmup, device)
    print(
        f"|Z|=3  one fit per skill, dropout 0.3 {one:7.2f} ms   sixteen stacked fits "
        f"{sixteen:7.2f} ms   ratio {sixteen / one:.2f}"
    )
    result = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch": BATCH,
        "reps": reps,
        "step_ms": {str(z): round(v, 3) for z, v in fast.items()},
        "every_member_step_ms": {str(z): round(v, 3) for z, v in slow.items()},
        "every_member_vs_skill_major": {str(z): round(v, 3) for z, v in ratio.items()},
        "first_update_agreement": {str(z): v for z, v in agree.items()},
        "extraction_step_ms": {
            "one_fit_dropout_0.3": round(one, 3),
            "sixteen_fits": round(sixteen, 3),
        },
        "sixteen_fits_vs_one": round(sixteen / one, 3),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
