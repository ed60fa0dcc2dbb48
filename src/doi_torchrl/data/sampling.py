"""The samplers of every stage, drawn straight from a dataset's (memory-mapped) TensorDict:
transitions with an ``"initial"`` sub-batch of episode starts (s0 ~ μ0 of the dual objectives,
eq. 11; :class:`TransitionSampler`), expert/offline pairs for the state discriminator
(:class:`PairedSampler`), and ``(transition, skill)`` pairs drawn ∝ η_z for weighted BC
(:class:`SkillWeightedSampler`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from doi_torchrl.device import resolve_device

__all__ = ["PairedSampler", "SkillWeightedSampler", "TransitionSampler", "take_rows"]


def take_rows(td: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """``td[index]`` for a 1-D int64 ``index``: the same rows, keys and order, gathered with one
    ``index_select`` per leaf (a plain row copy, cheaper than advanced indexing)."""
    return td.apply(lambda x: x.index_select(0, index), batch_size=index.shape)


class TransitionSampler:
    """Batches ``[B]`` of uniformly drawn transitions, with an independently drawn ``"initial"``
    sub-batch ``[B]`` of episode-start rows.

    The draws are those of a TorchRL ``TensorDictReplayBuffer`` over a ``TensorStorage`` of
    ``td`` with a ``RandomSampler`` and ``generator`` (``torch.randint(0, N, (B,))``), then, for
    ``"initial"``, ``torch.randint(K, (B,))`` into the K episode starts, both from the one
    generator; only the sampled rows are read (:func:`take_rows`).

    Args:
        td: the dataset's TensorDict (batch ``[N]``, possibly memory-mapped), not copied.
        batch_size: B.
        initial_indices: row indices of the episode starts (``is_init``).
        initial_keys: the keys copied into ``"initial"``.
        device: where batches go (:func:`~doi_torchrl.device.resolve_device`).
        seed: seeds the one ``torch.Generator`` both draws share (default: drawn from torch's
            global RNG).
        keys: the keys to sample (default: all; fixed when the sampler is built).
        with_initial: add the ``"initial"`` sub-batch.

    A batch also holds ``"index"``, the sampled rows.
    """

    def __init__(
        self,
        td: TensorDictBase,
        batch_size: int,
        *,
        initial_indices: torch.Tensor | None = None,
        initial_keys: Sequence[NestedKey] = ("observation",),
        device: torch.device | str | None = None,
        seed: int | None = None,
        keys: Sequence[NestedKey] | None = None,
        with_initial: bool = True,
    ) -> None:
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.device = resolve_device(device)
        self.batch_size = batch_size
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self.generator = torch.Generator().manual_seed(seed)
        self.storage_td = td if keys is None else td.select(*keys, strict=True)
        self._initial_td: TensorDictBase | None = None
        if with_initial:
            if initial_indices is None or len(initial_indices) == 0:
                raise ValueError("with_initial=True needs episode-start rows (is_init)")
            self._initial_td = td.select(*initial_keys, strict=True)
            self._initial_rows = torch.as_tensor(initial_indices, dtype=torch.int64).reshape(-1)

    def sample(self) -> TensorDictBase:
        """One batch ``[B]`` on ``self.device``."""
        size, gen = (self.batch_size,), self.generator
        index = torch.randint(0, self.storage_td.shape[0], size, generator=gen)
        batch = take_rows(self.storage_td, index)
        batch.set("index", index)
        if self._initial_td is not None:
            pick = torch.randint(self._initial_rows.numel(), size, generator=gen)
            batch.set("initial", take_rows(self._initial_td, self._initial_rows[pick]))
        return batch.to(self.device, non_blocking=True)


class PairedSampler:
    """``{"expert": [B], "offline": [B]}`` batches for :class:`StateDiscriminatorLoss`."""

    def __init__(self, expert: TransitionSampler, offline: TransitionSampler) -> None:
        self.expert, self.offline = expert, offline

    def sample(self) -> TensorDict:
        e = self.expert.sample().exclude("index")
        o = self.offline.sample().exclude("index")
        return TensorDict({"expert": e, "offline": o}, batch_size=e.batch_size, device=e.device)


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
        # every batch's skill-major one-hot and unit weights (copied into each batch)
        skills = torch.arange(self.num_skills).repeat_interleave(self.per_skill)
        self._skill = torch.nn.functional.one_hot(skills, self.num_skills).float()
        self._weight = torch.ones(skills.shape[0], 1)

    def sample(self) -> TensorDictBase:
        """A batch ``[B]`` with the actor's keys, a one-hot ``"skill"`` ``[B, Z]`` and a
        ``"weight"`` ``[B, 1]``."""
        z_count, per_skill = self.num_skills, self.per_skill
        u = torch.rand(z_count, per_skill, generator=self.generator, dtype=torch.float64)
        # inverse CDF: the first row whose CDF exceeds u, so rows of weight 0 are never drawn
        rows = torch.searchsorted(self.cdf, u, right=True).clamp_max(self.cdf.shape[1] - 1)
        batch = take_rows(self.data, rows.reshape(-1))
        batch.set("skill", self._skill.clone())
        batch.set("weight", self._weight.clone())
        return batch.to(self.device)

    def state_dict(self) -> dict[str, Any]:
        """The generator's state (what a resumed run needs to draw the same batches)."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.generator.set_state(state["generator"])
