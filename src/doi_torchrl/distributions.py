"""Action distributions for skill policies beyond TorchRL's ``TanhNormal``.

:class:`TanhGaussianMixture` is a mixture of K diagonal Gaussians squashed by ``tanh`` onto
``[low, high]``. Weighted BC on a skill's weights fits ``π(·|s, z)`` to the η_z-weighted
conditional of D_O's actions; where that conditional has several modes (two corridors of a maze,
several gaits with the same base state), a single Gaussian's mean lies between them, and the
deterministic policy ``tanh(loc)`` takes an action none of the data took. A mixture keeps the
modes apart, and its deterministic action is the mean of the most probable component: one of
the modes the data shows, not their average (docs/algorithm.md, "Pitfalls").
"""

from __future__ import annotations

import math

import torch
from torch import distributions as D

__all__ = ["TanhGaussianMixture", "most_probable_mean"]


def most_probable_mean(logits: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """``loc[..., argmax(logits), :]``: the mean ``[*B, A]`` of the component with the largest
    weight (``logits [*B, K]``, ``loc [*B, K, A]``), before any squashing."""
    best = logits.argmax(-1, keepdim=True).unsqueeze(-1)  # [*B, 1, 1]
    return loc.gather(-2, best.expand(*best.shape[:-1], loc.shape[-1])).squeeze(-2)


class TanhGaussianMixture(D.Distribution):
    """``a = low + (high − low)(tanh(u) + 1)/2`` with ``u ~ Σ_k w_k N(loc_k, diag(scale_k²))``.

    Args:
        logits: ``[*B, K]`` unnormalised log-weights of the components.
        loc: ``[*B, K, A]`` component means (pre-squash).
        scale: ``[*B, K, A]`` component standard deviations (pre-squash), > 0.
        low, high: the action bounds (scalars or ``[A]``; default ``[-1, 1]``).

    ``log_prob(a)`` is the exact density on ``(low, high)`` (change of variables through
    ``tanh``, computed as ``2 (log 2 − u − softplus(−2u))`` for stability); actions at the bounds
    give ``−inf``, so callers clamp them inside (:func:`doi_torchrl.objectives.weighted_bc.
    clamp_to_support` reads ``low``/``high``). ``deterministic_sample`` is the squashed mean of
    the component with the largest weight.

    Examples:
        >>> import torch
        >>> logits, loc = torch.tensor([[0.0, 2.0]]), torch.tensor([[[-1.0], [1.0]]])
        >>> dist = TanhGaussianMixture(logits, loc, torch.full((1, 2, 1), 0.1))
        >>> dist.deterministic_sample
        tensor([[0.7616]])
        >>> dist.log_prob(torch.tensor([[0.7616]])).shape
        torch.Size([1])
    """

    arg_constraints = {}
    has_rsample = False

    def __init__(
        self,
        logits: torch.Tensor,
        loc: torch.Tensor,
        scale: torch.Tensor,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
    ) -> None:
        if loc.shape != scale.shape or loc.dim() < 2 or logits.shape != loc.shape[:-1]:
            raise ValueError(
                "TanhGaussianMixture: expected logits [*B, K], loc and scale [*B, K, A], got "
                f"{list(logits.shape)}, {list(loc.shape)}, {list(scale.shape)}"
            )
        self.logits, self.loc, self.scale = logits, loc, scale
        self.low = torch.as_tensor(low, dtype=loc.dtype, device=loc.device)
        self.high = torch.as_tensor(high, dtype=loc.dtype, device=loc.device)
        self._base = D.MixtureSameFamily(
            D.Categorical(logits=logits, validate_args=False),
            D.Independent(D.Normal(loc, scale, validate_args=False), 1),
            validate_args=False,
        )
        super().__init__(loc.shape[:-2], loc.shape[-1:], validate_args=False)

    @property
    def num_components(self) -> int:
        return self.loc.shape[-2]

    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        return self.low + (self.high - self.low) * (torch.tanh(u) + 1) / 2

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        half = (self.high - self.low) / 2
        y = (value - self.low) / half - 1  # in (-1, 1)
        u = torch.atanh(y)
        log_det = 2 * (math.log(2) - u - torch.nn.functional.softplus(-2 * u)) + torch.log(half)
        return self._base.log_prob(u) - log_det.sum(-1)

    def sample(self, sample_shape: tuple[int, ...] = ()) -> torch.Tensor:
        with torch.no_grad():
            return self._squash(self._base.sample(torch.Size(sample_shape)))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The squashed mean of the most probable component ``[*B, A]``."""
        return self._squash(most_probable_mean(self.logits, self.loc))

    @property
    def mode(self) -> torch.Tensor:
        return self.deterministic_sample

    @property
    def component_weights(self) -> torch.Tensor:
        """``[*B, K]`` mixture weights (softmax of the logits)."""
        return torch.softmax(self.logits, -1)
