"""Policy extraction from fixed DOI weights (Lemma 3.2): weighted behaviour cloning.

After DOI the ratios η_z(s, a) of every transition of D_O are fixed. The skill policy maximises
``E_{p(z)} E_{D_O}[η_z(s, a) log π(a | s, z)]``. Each batch draws B/|Z| rows per skill with
probability ∝ η_z over the whole dataset and minimises the plain mean of −log π on them: the same
expectation as the weighted loss (η_z is normalised to mean 1 over D_O), but every row of the
batch carries information, where a uniform batch would spend most of its rows on weights ≈ 0.

Dropout: the skill policies are fitted with dropout on their hidden units
(``make_actor(dropout=)``, 0.3 in the recipes) and act without it. The weighted data hold several
self-consistent gaits, and a fit without it settles on one of them by the chance of its
initialisation, so skills with the same weights walk up to 10 cm apart; with dropout one network
per skill walks where its weights are about as faithfully as the mean of sixteen fits did
(docs/RESULTS.md, "Policy extraction").

``temperature`` τ ∈ (0, 1] optionally tempers the weights to η_z^τ (renormalised): τ < 1 lowers
the variance when a few transitions dominate, at the price of a bias towards D_O (τ = 0 would be
plain BC on D_O). The default τ = 1 is unbiased.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from doi_torchrl.device import resolve_device
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = ["SkillWeightedSampler", "extract_policy"]


class SkillWeightedSampler:
    """Batches of ``(transition, skill)`` pairs for weighted BC, B/|Z| rows per skill drawn ∝ η_z.

    A batch is skill-major: |Z| blocks of B/|Z| rows, skill 0 first, with a one-hot ``"skill"``
    ``[B, Z]`` and a ``"weight"`` of ones (the weights are in the sampling).

    Args:
        td: the offline data (batch ``[N]``; only ``keys`` are read).
        log_weights: ``[N, Z]`` log η_z over the whole dataset (any normalisation).
        batch_size: B (rounded down to a multiple of Z).
        keys: the keys the actor needs (observation keys and ``"action"``).
        temperature: τ in ``η_z^τ``.
        device: where batches go.
        seed: the sampler's ``torch.Generator`` seed.
    """

    def __init__(
        self,
        td: TensorDictBase,
        log_weights: torch.Tensor,
        batch_size: int,
        *,
        keys: Sequence[NestedKey],
        temperature: float = 1.0,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        if log_weights.ndim != 2 or log_weights.shape[0] != td.shape[0]:
            raise ValueError(
                f"SkillWeightedSampler: log_weights must be [N={td.shape[0]}, Z], got "
                f"{tuple(log_weights.shape)}"
            )
        if not 0.0 < temperature <= 1.0:
            raise ValueError("SkillWeightedSampler: temperature must lie in (0, 1]")
        if not torch.isfinite(log_weights).any(0).all():
            raise ValueError("SkillWeightedSampler: a skill has no finite weight")
        self.data = td.select(*keys, strict=True)
        self.num_skills = log_weights.shape[1]
        self.per_skill = batch_size // self.num_skills
        if self.per_skill < 1:
            raise ValueError(
                f"SkillWeightedSampler: batch_size {batch_size} < num_skills {self.num_skills}"
            )
        self.device = resolve_device(device)
        self.generator = torch.Generator().manual_seed(int(seed))
        log_w = temperature * log_weights.float().cpu()
        # η_z normalised to mean 1 per column (softmax · N), computed in log space
        self.weights = torch.softmax(log_w, dim=0) * log_w.shape[0]
        cdf = torch.cumsum(self.weights.T.double(), dim=1)  # [Z, N], computed once
        self.cdf = (cdf / cdf[:, -1:]).contiguous()

    def sample(self) -> TensorDictBase:
        """A batch ``[B]`` with the actor's keys, a one-hot ``"skill"`` ``[B, Z]`` and a
        ``"weight"`` ``[B, 1]``."""
        z_count, per_skill = self.num_skills, self.per_skill
        u = torch.rand(z_count, per_skill, generator=self.generator, dtype=torch.float64)
        # inverse CDF: the first row whose CDF exceeds u, so rows of weight 0 are never drawn
        rows = torch.searchsorted(self.cdf, u, right=True).clamp_max(self.cdf.shape[1] - 1)
        rows = rows.reshape(-1)
        skills = torch.arange(z_count).repeat_interleave(per_skill)
        batch = self.data[rows].clone()
        batch.set("skill", torch.nn.functional.one_hot(skills, z_count).float())
        batch.set("weight", torch.ones(rows.shape[0], 1))
        return batch.to(self.device)

    def state_dict(self) -> dict[str, Any]:
        """The generator's state (what a resumed run needs to draw the same batches)."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.generator.set_state(state["generator"])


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
    """Train ``actor`` (a ``ProbabilisticActor`` reading ``"skill"``) by weighted BC.

    Adam's rate anneals from ``lr`` to 0 over ``steps`` (``CosineAnnealingLR``), so the last
    updates are small and the returned policy is not one noisy iterate of a constant-rate Adam.

    The actor is fitted in the mode it is given in (``actor.train()`` for dropout while fitting).
    Logs ``extraction/loss_actor`` and ``extraction/lr`` every ``log_every`` steps and at the
    last; returns a history with ``"step"``, ``"loss_actor"`` and ``"lr"``.
    """
    loss = WeightedBCLoss(actor)
    loss.to(sampler.device)
    # fused: one kernel per parameter for the whole Adam update (about 3x faster than the
    # default multi-tensor form on CPU, where the update is memory-bound)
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
