"""Policy extraction from fixed DOI weights (Lemma 3.2): weighted behaviour cloning.

After DOI the ratios η_z(s, a) of every transition of D_O are fixed. The skill policy maximises
``E_{p(z)} E_{D_O}[η_z(s, a) log π(a | s, z)]``. Two unbiased estimators of that objective:

* ``"sample"`` (default, weight-proportional sampling): each batch draws B/|Z| rows per skill
  with probability ∝ η_z over the whole dataset and minimises the plain mean of −log π on them.
  Same expectation as the weighted loss (η_z is normalised to mean 1 over D_O), but every row of
  the batch carries information: with concentrated weights the weighted loss spends most of a
  uniform batch on rows of weight ≈ 0.
* ``"weighted"``: uniform rows, loss ``−mean(η_z log π)`` over all skills (the textbook form).

``common_random_numbers`` (``"sample"`` mode): every skill's rows are the inverse CDF of its own
η_z at one shared set of uniforms, instead of independent draws per skill. Each skill's rows keep
their law (∝ η_z), but skills whose weights agree draw the same rows, and where the weights
differ only the rows in between change: with per-skill networks started from one initialisation,
identical weights give identical policies, and the differences between the skills' policies
come from their weights, not from the BC sampling noise.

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
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from doi_torchrl.config import EXTRACTION_MODES, LR_SCHEDULES
from doi_torchrl.device import resolve_device
from doi_torchrl.objectives.checks import positive_int
from doi_torchrl.objectives.weighted_bc import WeightedBCLoss
from doi_torchrl.trainers.loop import optimize, train_loop

__all__ = ["SkillWeightedSampler", "extract_policy", "held_out_log_likelihood"]


class SkillWeightedSampler:
    """Batches of ``(transition, skill)`` pairs for weighted BC.

    Args:
        td: the offline data (batch ``[N]``; only ``keys`` are read).
        log_weights: ``[N, Z]`` log η_z over the whole dataset (any normalisation).
        batch_size: B (a multiple of Z for ``mode="sample"``; rounded down otherwise).
        keys: the keys the actor needs (observation keys and ``"action"``).
        mode: ``"sample"`` or ``"weighted"`` (see the module docstring).
        temperature: τ in ``η_z^τ``.
        device: where batches go.
        seed: the sampler's ``torch.Generator`` seed.
        common_random_numbers: in ``"sample"`` mode, draw every skill's rows from the same
            uniforms (the module docstring).
        fits: in ``"sample"`` mode, draw for this many independent fits at once (F): a batch is
            F blocks of B rows, block f holding fit f's B/Z rows per skill, with ``"skill"``
            one-hot over the F·Z networks ``f·Z + z`` of one network per skill and fit
            (:func:`extract_policy` then trains the F fits in one pass; every fit's rows have
            the law of a single fit's and are independent of the other fits').
    """

    def __init__(
        self,
        td: TensorDictBase,
        log_weights: torch.Tensor,
        batch_size: int,
        *,
        keys: Sequence[NestedKey],
        mode: str = "sample",
        temperature: float = 1.0,
        device: torch.device | str = "cpu",
        seed: int = 0,
        common_random_numbers: bool = False,
        fits: int = 1,
    ) -> None:
        if mode not in EXTRACTION_MODES:
            raise ValueError("SkillWeightedSampler: mode must be 'sample' or 'weighted'")
        fits = positive_int("SkillWeightedSampler", "fits", fits)
        if fits > 1 and mode != "sample":
            raise ValueError(
                f"SkillWeightedSampler: fits > 1 needs mode 'sample', got fits={fits} in mode "
                f"{mode!r}"
            )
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
        self.fits = fits
        self.mode = mode
        self.device = resolve_device(device)
        self.generator = torch.Generator().manual_seed(int(seed))
        log_w = temperature * log_weights.float().cpu()
        # η_z normalised to mean 1 per column (softmax · N), computed in log space
        self.weights = torch.softmax(log_w, dim=0) * log_w.shape[0]
        per_skill = batch_size // self.num_skills if mode == "sample" else batch_size
        if per_skill < 1:
            raise ValueError(
                f"SkillWeightedSampler: batch_size {batch_size} < num_skills {self.num_skills}"
            )
        self.per_skill = per_skill
        self.common_random_numbers = bool(common_random_numbers) and mode == "sample"
        if mode == "sample":  # [Z, N] CDF of each skill's η_z, in float64, computed once
            cdf = torch.cumsum(self.weights.T.double(), dim=1)
            self.cdf = (cdf / cdf[:, -1:]).contiguous()

    def sample(self) -> TensorDictBase:
        """A batch ``[F·B]`` with the actor's keys, a one-hot ``"skill"`` ``[F·B, F·Z]`` and a
        ``"weight"`` (F = ``fits``, 1 by default)."""
        z_count, fits, per_skill = self.num_skills, self.fits, self.per_skill
        width = fits * z_count  # the networks the one-hot "skill" indexes
        if self.mode == "sample":  # inverse CDF: rows ∝ η_z, B/Z per skill and fit
            shared = self.common_random_numbers  # one uniform per slot for all skills of a fit
            u = torch.rand(
                fits,
                1 if shared else z_count,
                per_skill,
                generator=self.generator,
                dtype=torch.float64,
            ).expand(fits, z_count, per_skill)
            # [Z, F·B/Z]: row z holds skill z's uniforms of every fit
            u = u.transpose(0, 1).reshape(z_count, fits * per_skill).contiguous()
            # the first row whose CDF exceeds u: rows of weight 0 are never drawn
            rows = torch.searchsorted(self.cdf, u, right=True).clamp_max(self.cdf.shape[1] - 1)
            rows = rows.reshape(z_count, fits, per_skill).transpose(0, 1).reshape(-1)
            # fit-major, then skill-major: network f·Z + z reads block f·Z + z of B/Z rows
            skills = torch.arange(width).repeat_interleave(per_skill)
            weight = torch.ones(rows.shape[0], 1)
        else:
            rows = torch.randint(
                0, self.weights.shape[0], (self.per_skill,), generator=self.generator
            )
            skills = torch.randint(0, z_count, (self.per_skill,), generator=self.generator)
            weight = self.weights[rows, skills].unsqueeze(-1)
        batch = self.data[rows].clone()
        batch.set("skill", torch.nn.functional.one_hot(skills, width).float())
        batch.set("weight", weight)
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
    lr_schedule: str = "constant",
    progress: bool = True,
    logger: Any = None,
    log_every: int = 100,
    averaging: str = "none",
    ema_decay: float = 0.999,
    swa_start: float = 0.5,
) -> dict[str, list[float]]:
    """Train ``actor`` (a ``ProbabilisticActor`` reading ``"skill"``) by weighted BC.

    ``lr_schedule``: ``"constant"`` keeps Adam's rate at ``lr``; ``"cosine"`` anneals it from
    ``lr`` to 0 over ``steps`` (``CosineAnnealingLR``), so the last updates are small and the
    returned policy is not one noisy iterate of a constant-rate Adam.

    A sampler with ``fits`` F > 1 trains F fits at once (``actor`` then has one network per
    skill and fit, F·Z of them): the backward pass takes the sum of the fits' batch means, so
    each fit gets the gradient, and (Adam being elementwise) the updates, it would get alone.

    Logs ``extraction/loss_actor`` (the mean over the fits of their batch losses) and
    ``extraction/lr`` every ``log_every`` steps and at the last; returns a history with
    ``"step"``, ``"loss_actor"`` and ``"lr"``.
    """
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be constant | cosine, got {lr_schedule!r}")
    loss = WeightedBCLoss(actor)
    loss.to(sampler.device)
    # fused: one kernel per parameter for the whole Adam update (about 3x faster than the
    # default multi-tensor form on CPU, where the update is memory-bound)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=lr, fused=True)
    schedule = (
        torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(int(steps), 1))
        if lr_schedule == "cosine"
        else None
    )

    fits = sampler.fits
    # iterate averaging (extraction study only): "ema" keeps an exponential moving average of
    # the parameters, "swa" their plain mean from step swa_start·steps on; the actor ends with
    # the averaged parameters
    averaged = None
    if averaging == "ema":
        averaged = AveragedModel(actor, multi_avg_fn=get_ema_multi_avg_fn(ema_decay))
    elif averaging == "swa":
        averaged = AveragedModel(actor)
    first_avg = int(swa_start * steps) if averaging == "swa" else 0

    def update(step: int) -> TensorDictBase:
        rate = optimizer.param_groups[0]["lr"]  # this step's learning rate
        out = loss(sampler.sample())  # the mean over all F·B rows
        out.set("loss_actor", out.get("loss_actor") * fits)  # Σ over fits of their means
        out = optimize(out, [optimizer], who="extract_policy", where=f"step {step}")
        if schedule is not None:
            schedule.step()
        if averaged is not None and step >= first_avg:
            averaged.update_parameters(actor)
        metrics = out.select("loss_actor")
        metrics.set("loss_actor", metrics.get("loss_actor") / fits)
        metrics.set("lr", torch.tensor(rate))
        return metrics

    history = train_loop(
        update,
        steps,
        logger=logger,
        prefix="extraction",
        log_every=log_every,
        desc="policy extraction",
        progress=progress,
    )
    if averaged is not None:
        with torch.no_grad():
            for p, q in zip(actor.parameters(), averaged.module.parameters(), strict=True):
                p.copy_(q)
    return history


@torch.no_grad()
def held_out_log_likelihood(
    actor: torch.nn.Module,
    td: TensorDictBase,
    log_weights: torch.Tensor,
    rows: torch.Tensor,
    *,
    keys: Sequence[NestedKey] = ("observation", "action"),
    device: torch.device | str = "cpu",
    per_skill: bool = False,
) -> float | list[float]:
    """``(1/|Z|) Σ_z E[η_z log π(a|s, z)]`` on held-out ``rows`` of ``td`` (η_z renormalised on
    them): Lemma 3.2's objective on data the policy did not see, for selecting among BC runs.
    ``per_skill=True``: the ``[Z]`` terms ``E[η_z log π(a|s, z)]`` as a list."""
    loss = WeightedBCLoss(actor)
    z_count = log_weights.shape[1]
    data = td[rows].select(*keys).to(device)
    eta = (torch.softmax(log_weights[rows].float(), 0) * rows.numel()).to(device)
    batch = data.unsqueeze(0).expand(z_count, rows.numel()).clone()  # one row block per skill
    eye = torch.eye(z_count, device=device)
    batch.set("skill", eye[:, None, :].expand(z_count, rows.numel(), z_count))
    log_prob = loss.log_prob(batch).reshape(z_count, rows.numel())
    terms = (eta.T * log_prob).mean(1)
    return [float(t) for t in terms] if per_skill else float(terms.mean())
