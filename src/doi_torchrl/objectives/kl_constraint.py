"""Bounded Lagrange multipliers λ_z = σ(μ_z) of DOI's KL constraint (Lemma 3.4, Phase 3).

φ_z (from :class:`DOILoss`) above ε raises μ_z under gradient descent, so the reward (eq. 14)
leans toward the expert term; below ε diversity wins (docs/algorithm.md, "Execution order").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from doi_torchrl.objectives.checks import CachedKeys, per_skill_values, positive_int, require

__all__ = ["KLConstraintLoss"]


class KLConstraintLoss(CachedKeys, LossModule):
    """Multiplier loss ``Σ_z σ(μ_z)(ε − φ_z)`` (φ detached), μ initialised at 0 (λ = ½).

    Args:
        num_skills: |Z|, an integer ≥ 1.
        epsilon: the KL budget ε (a float, or one value per skill), finite and ≥ 0.

    Keyword Args:
        fixed_multiplier: if given, λ itself (float or ``[Z]`` in [0, 1], Supplement D; 1.0 is
            SMODICE†); no parameter is created and ``loss_multiplier`` is 0 with no gradient.
        check_finite: refuse a non-finite ``kl_estimate`` (``False`` skips the check).

    Keys (``set_keys``): ``kl_estimate`` (φ, ``[Z]``). Out: ``loss_multiplier``; metadata
    ``multiplier`` (λ, ``[Z]``) and ``constraint_violation`` (φ − ε, ``[Z]``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from doi_torchrl.objectives import KLConstraintLoss
        >>> loss = KLConstraintLoss(3, epsilon=0.5)
        >>> out = loss(TensorDict({"kl_estimate": torch.tensor([0.1, 0.5, 2.0])}, []))
        >>> out["multiplier"]
        tensor([0.5000, 0.5000, 0.5000])
        >>> round(out["loss_multiplier"].item(), 4)  # 0.5 * (0.4 + 0.0 - 1.5)
        -0.55
        >>> KLConstraintLoss(3, epsilon=float("nan"))
        Traceback (most recent call last):
        ...
        ValueError: KLConstraintLoss: epsilon must be finite, got [nan, nan, nan]
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``kl_estimate`` (φ_z, ``[Z]``)."""

        kl_estimate: NestedKey = "kl_estimate"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        num_skills: int,
        epsilon: float | Sequence[float] | torch.Tensor,
        *,
        fixed_multiplier: float | Sequence[float] | torch.Tensor | None = None,
        check_finite: bool = True,
    ) -> None:
        who = type(self).__name__
        num_skills = positive_int(who, "num_skills", num_skills)
        eps = per_skill_values(who, "epsilon", epsilon, num_skills, low=0.0)
        lam = None
        if fixed_multiplier is not None:
            lam = per_skill_values(
                who, "fixed_multiplier", fixed_multiplier, num_skills, low=0.0, high=1.0
            )
        super().__init__()
        self.num_skills = num_skills
        self.check_finite = bool(check_finite)
        self.register_buffer("epsilon", eps)
        if lam is None:
            self.mu = nn.Parameter(torch.zeros(num_skills))
            self.register_buffer("fixed", None)
        else:
            self.register_parameter("mu", None)
            self.register_buffer("fixed", lam)

    @property
    def is_fixed(self) -> bool:
        """Whether λ is a fixed hyper-parameter (Supplement D)."""
        return self.fixed is not None

    @property
    def multiplier(self) -> torch.Tensor:
        """λ = σ(μ) ``[Z]`` (with gradient to μ in learned mode; the fixed λ otherwise)."""
        if self.fixed is not None:
            return self.fixed
        return torch.sigmoid(self.mu)

    def _set_in_keys(self) -> None:
        self._in_keys = [self.tensor_keys.kl_estimate]

    def _default_out_keys(self) -> list[str]:
        return ["loss_multiplier", "multiplier", "constraint_violation"]

    def multiplier_loss(self, kl_estimate: torch.Tensor) -> torch.Tensor:
        """``Σ_z σ(μ_z)(ε − φ_z)`` with φ detached; a constant 0 in fixed mode."""
        if kl_estimate.shape != (self.num_skills,):
            raise ValueError(
                f"{type(self).__name__}: {self.tensor_keys.kl_estimate!r} has shape "
                f"{tuple(kl_estimate.shape)}, expected [{self.num_skills}]"
            )
        if self.fixed is not None:
            return torch.zeros((), device=kl_estimate.device, dtype=kl_estimate.dtype)
        phi = kl_estimate.detach()
        return (torch.sigmoid(self.mu) * (self.epsilon - phi)).sum()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.tensor_keys.kl_estimate
        phi = require(type(self).__name__, tensordict, key, f" (φ_z, [{self.num_skills}])")
        self._check(tensordict, [key])
        out = TensorDict(
            {
                "loss_multiplier": self.multiplier_loss(phi),
                "multiplier": self.multiplier.detach(),
                "constraint_violation": (phi.detach() - self.epsilon),
            },
            [],
        )
        self._clear_weakrefs(tensordict, out)
        return out
