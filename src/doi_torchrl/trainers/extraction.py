"""Policy extraction from fixed DOI weights (Lemma 3.2): weighted behaviour cloning.

Maximises ``E_{p(z)} E_{D_O}[η_z(s, a) log π(a | s, z)]``: each batch draws B/|Z| rows per skill
with probability ∝ η_z (``SkillWeightedSampler``) and minimises the plain mean of −log π, the
same expectation with every row informative. Dropout while fitting (``make_actor(dropout=)``)
and the tempering ``temperature`` τ ∈ (0, 1] are in docs/RESULTS.md ("Policy extraction").
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from doi_torchrl.data.sampling import SkillWeightedSampler
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = ["extract_policy"]


def extract_policy(
    actor: torch.nn.Module,
    sampler: SkillWeightedSampler,
    steps: int,
    *,
    lr: float = 3e-4,
    progress: bool = True,
    logger: Any = None,
    log_every: int = 100,
) -> dict[str, list[float]]:
    """Fit ``actor`` (a ``ProbabilisticActor`` reading ``"skill"``, in the mode it is given in)
    by weighted BC with fused Adam, its rate cosine-annealed from ``lr`` to 0 over ``steps``.
    Logs ``extraction/loss_actor`` and ``extraction/lr`` every ``log_every`` steps and at the
    last; returns the history (``"step"``, ``"loss_actor"``, ``"lr"``)."""
    loss = WeightedBCLoss(actor)
    loss.to(sampler.device)
    # fused: about 3x faster than the multi-tensor Adam on CPU
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=lr, fused=True)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(int(steps), 1))

    def update(step: int) -> TensorDictBase:
        rate = optimizer.param_groups[0]["lr"]  # this step's learning rate
        out = optimize(
            loss(sampler.sample()), [optimizer], who="extract_policy", where=f"step {step}"
        )
        schedule.step()
        metrics = out.select("loss_actor")
        metrics.set("lr", torch.tensor(rate))
        return metrics

    return train_loop(
        update,
        steps,
        logger=logger,
        prefix="extraction",
        log_every=log_every,
        desc="policy extraction",
        progress=progress,
    )
