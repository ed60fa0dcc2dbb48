"""Observation-normalisation statistics and a module that applies them.

:func:`mean_std` is the in-memory statistic of one tensor (what the training pipeline uses);
:func:`compute_normalization` computes per-key mean and std (floored at ``min_std``) over a
dataset's root states in chunks (float64 accumulation, Chan's parallel variance update). The
statistics of an :class:`~doi_torchrl.data.OfflineDataset` are computed once and stored in its
card (``dataset.normalization``).

:class:`ObservationNormalizer` is a ``TensorDictModuleBase`` with the statistics as registered
buffers, so it is saved in the ``state_dict`` of any policy or network it is part of. Its
statistics may come from a *different* dataset than the one it normalises: the recipe
standardises the expert discriminator's inputs with the expert data's statistics
(docs/algorithm.md, "Pitfalls").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Compose, ObservationNorm

from .chunking import DEFAULT_CHUNK_SIZE, chunks

if TYPE_CHECKING:
    from torchrl.envs.transforms import Compose

    from .dataset import OfflineDataset

__all__ = ["DEFAULT_MIN_STD", "ObservationNormalizer", "compute_normalization", "mean_std"]

DEFAULT_MIN_STD = 1e-6
Stats = Mapping[NestedKey, tuple[torch.Tensor, torch.Tensor]]


def mean_std(
    x: torch.Tensor, min_std: float = DEFAULT_MIN_STD
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and population std (floored at ``min_std``) over the rows of ``x``.

    The in-memory statistic the training pipeline standardises with (one pass of torch's own
    reductions in ``x``'s dtype). :func:`compute_normalization` computes the same quantity in
    chunks with float64 accumulation for the dataset card; the two agree to about one float32
    ulp, not bit for bit, so a pipeline that must reproduce earlier results keeps this one.
    """
    return x.mean(0), x.std(0, unbiased=False).clamp_min(min_std)


def compute_normalization(
    data: TensorDictBase | OfflineDataset,
    keys: Sequence[NestedKey],
    *,
    min_std: float = DEFAULT_MIN_STD,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> dict[NestedKey, tuple[torch.Tensor, torch.Tensor]]:
    """Per-key ``(mean, std)`` (float32, shape = the key's feature shape) over all rows.

    ``std`` is the population standard deviation, floored at ``min_std`` so that constant
    features do not divide by zero.
    """
    if min_std <= 0:
        raise ValueError(f"min_std must be positive, got {min_std}")
    count = 0
    mean: dict[NestedKey, torch.Tensor] = {}
    m2: dict[NestedKey, torch.Tensor] = {}
    for chunk in chunks(data, chunk_size):
        n_b = chunk.shape[0]
        if n_b == 0:
            continue
        for key in keys:
            x = chunk.get(key).to(torch.float64)
            mean_b = x.mean(0)
            m2_b = (x - mean_b).pow(2).sum(0)
            if key not in mean:
                mean[key], m2[key] = mean_b, m2_b
                continue
            delta = mean_b - mean[key]
            total = count + n_b
            mean[key] = mean[key] + delta * (n_b / total)
            m2[key] = m2[key] + m2_b + delta.pow(2) * (count * n_b / total)
        count += n_b
    if count == 0:
        raise ValueError("cannot compute normalisation statistics of an empty dataset")
    return {
        key: (
            mean[key].to(torch.float32),
            (m2[key] / count).sqrt().clamp_min(min_std).to(torch.float32),
        )
        for key in keys
    }


def _buffer_name(key: NestedKey) -> str:
    parts = (key,) if isinstance(key, str) else tuple(key)
    return "__".join(parts).replace(".", "_")


class ObservationNormalizer(TensorDictModuleBase):
    """Writes ``(td[in_key] - mean) / std`` to ``out_key`` for each key.

    Args:
        stats: ``{key: (mean, std)}``, e.g. ``dataset.normalization`` or
            :func:`compute_normalization` of another dataset. ``std`` is floored at ``min_std``.
            A nested in_key missing from ``stats`` uses the stats of its last component, so
            ``("next", "pos")`` and ``("initial", "pos")`` are standardised like ``"pos"``.
        in_keys: the keys to standardise (default: all keys of ``stats``).
        out_keys: where to write them (default: ``in_keys``, i.e. in place). In place is what
            TorchRL's ``ObservationNorm`` does; it means calling the module twice on the same
            tensordict standardises twice, so prefer new keys where a tensordict may be reused.

    Statistics are buffers named after the keys (``"<key>_loc"``, ``"<key>_scale"``; nested keys
    joined with ``"__"``), so they travel in ``state_dict`` and follow ``.to(device)``.
    """

    def __init__(
        self,
        stats: Stats,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        min_std: float = DEFAULT_MIN_STD,
    ) -> None:
        super().__init__()
        in_keys = list(stats.keys()) if in_keys is None else list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        if len(in_keys) != len(out_keys):
            raise ValueError(f"{len(in_keys)} in_keys but {len(out_keys)} out_keys")
        lookup = {}
        for key in in_keys:
            if key in stats:
                lookup[key] = stats[key]
            elif isinstance(key, tuple) and key[-1] in stats:
                lookup[key] = stats[key[-1]]  # ("next", "pos") uses the stats of "pos"
            else:
                raise KeyError(f"no normalisation statistics for key {key!r}")
        self.in_keys = in_keys
        self.out_keys = out_keys
        self._names = [_buffer_name(k) for k in in_keys]
        for key, name in zip(in_keys, self._names, strict=True):
            mean, std = lookup[key]
            mean = torch.as_tensor(mean, dtype=torch.float32)
            std = torch.as_tensor(std, dtype=torch.float32)
            if mean.shape != std.shape:
                raise ValueError(
                    f"statistics of {key!r}: mean shape {tuple(mean.shape)} != "
                    f"std shape {tuple(std.shape)}"
                )
            if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
                raise ValueError(f"statistics of {key!r} are not finite")
            self.register_buffer(f"{name}_loc", mean.clone())
            self.register_buffer(f"{name}_scale", std.clamp_min(min_std).clone())

    @classmethod
    def from_dataset(
        cls,
        dataset: OfflineDataset,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> ObservationNormalizer:
        """A normaliser with the statistics stored in ``dataset``'s card."""
        return cls(dataset.normalization, in_keys, out_keys)

    def stats(self) -> dict[NestedKey, tuple[torch.Tensor, torch.Tensor]]:
        """The ``(mean, std)`` buffers per in_key."""
        return {
            key: (getattr(self, f"{name}_loc"), getattr(self, f"{name}_scale"))
            for key, name in zip(self.in_keys, self._names, strict=True)
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key, name in zip(self.in_keys, self.out_keys, self._names, strict=True):
            loc = getattr(self, f"{name}_loc")
            scale = getattr(self, f"{name}_scale")
            x = tensordict.get(in_key)
            tensordict.set(out_key, (x.to(loc.dtype) - loc) / scale)
        return tensordict

    def to_transform(self) -> Compose:
        """The same standardisation as TorchRL env transforms (``ObservationNorm`` per key).

        Use it to standardise an environment's observations at evaluation time. Only in-place
        normalisation (``out_keys == in_keys``) has an ``ObservationNorm`` equivalent here.
        """
        if self.out_keys != self.in_keys:
            raise ValueError("to_transform() supports in-place normalisation only")
        transforms = [
            ObservationNorm(
                loc=loc.clone(), scale=scale.clone(), in_keys=[key], standard_normal=True
            )
            for key, (loc, scale) in self.stats().items()
        ]
        return Compose(*transforms)
