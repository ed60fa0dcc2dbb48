"""Bounded Lagrange multipliers of DOI's KL constraint (paper Lemma 3.4, eq. 13-14, Phase 3).

For each skill z the constraint is ``D_KL(d_z ‖ d_Ẽ) ≤ ε`` (eq. 5). Its off-policy estimate
(Lemma 3.4) is ``φ_z = E_{D_O}[η_z (log η_z − log η_Ẽ)]`` (computed by :class:`DOILoss` and read
here from ``"kl_estimate"`` ``[Z]``). The multipliers are bounded, ``λ_z = σ(μ_z)`` (Stooke et al.
2020, paper §4), with μ initialised at 0 (λ = ½), and trained on

    loss_multiplier = Σ_z σ(μ_z) (ε − φ_z)                            (Algorithm 1, Phase 3)

with φ_z a constant: when the constraint is violated (φ_z > ε) gradient descent raises μ_z, so the
reward (eq. 14) leans toward the expert term; when it is slack, μ_z falls and diversity wins.

Supplement D's fixed mode: ``fixed_multiplier`` gives λ itself (a float or ``[Z]`` values in
[0, 1]; 1.0 is the SMODICE† baseline: every skill imitates the expert and ignores diversity). The
module then has no parameters and ``loss_multiplier`` is a constant 0 without gradient.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

__all__ = ["KLConstraintLoss"]

_FILE = "doi_torchrl/objectives/kl_constraint.py"


def _per_skill(value: float | Sequence[float] | torch.Tensor, num_skills: int, name: str):
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.ndim == 0:
        t = t.expand(num_skills).clone()
    if t.shape != (num_skills,):
        raise ValueError(
            f"KLConstraintLoss: {name} must be a float or have shape [{num_skills}], "
            f"got {tuple(t.shape)} ({_FILE})"
        )
    return t


class KLConstraintLoss(LossModule):
    """Multiplier loss ``Σ_z σ(μ_z)(ε − φ_z)`` of Lemma 3.4 with bounded multipliers λ = σ(μ).

    Args:
        num_skills: |Z|.
        epsilon: the KL budget ε (a float, or one value per skill), ≥ 0.
        fixed_multiplier: if given, λ itself (float or ``[Z]`` in [0, 1], Supplement D); no
            parameter is created and ``loss_multiplier`` is 0 with no gradient.

    Keys (``set_keys``): ``kl_estimate`` (φ, ``[Z]``; detached here).
    Out: ``loss_multiplier``; metadata ``multiplier`` (λ, ``[Z]``) and ``constraint_violation``
    (φ − ε, ``[Z]``).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            kl_estimate: the KL estimates φ_z, ``[Z]``. Defaults to ``"kl_estimate"``.
        """

        kl_estimate: NestedKey = "kl_estimate"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_multiplier", "multiplier", "constraint_violation"]

    def __init__(
        self,
        num_skills: int,
        epsilon: float | Sequence[float] | torch.Tensor,
        *,
        fixed_multiplier: float | Sequence[float] | torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if num_skills < 1:
            raise ValueError(f"KLConstraintLoss: num_skills must be >= 1, got {num_skills}")
        self.num_skills = int(num_skills)
        eps = _per_skill(epsilon, num_skills, "epsilon")
        if (eps < 0).any():
            raise ValueError(f"KLConstraintLoss: epsilon must be >= 0, got {eps.tolist()}")
        self.register_buffer("epsilon", eps)
        if fixed_multiplier is None:
            self.mu = nn.Parameter(torch.zeros(num_skills))
            self.register_buffer("fixed", None)
        else:
            lam = _per_skill(fixed_multiplier, num_skills, "fixed_multiplier")
            if ((lam < 0) | (lam > 1)).any():
                raise ValueError(
                    f"KLConstraintLoss: fixed_multiplier must lie in [0, 1], got {lam.tolist()}"
                )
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

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.kl_estimate]

    @in_keys.setter
    def in_keys(self, values) -> None:  # pragma: no cover - LossModule API symmetry
        pass

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def multiplier_loss(self, kl_estimate: torch.Tensor) -> torch.Tensor:
        """``Σ_z σ(μ_z)(ε − φ_z)`` with φ detached; a constant 0 in fixed mode."""
        if kl_estimate.shape != (self.num_skills,):
            raise ValueError(
                f"KLConstraintLoss: {self.tensor_keys.kl_estimate!r} has shape "
                f"{tuple(kl_estimate.shape)}, expected [{self.num_skills}] ({_FILE})"
            )
        if self.fixed is not None:
            return torch.zeros((), device=kl_estimate.device, dtype=kl_estimate.dtype)
        phi = kl_estimate.detach()
        return (torch.sigmoid(self.mu) * (self.epsilon - phi)).sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        phi = tensordict.get(self.tensor_keys.kl_estimate, None)
        if phi is None:
            raise KeyError(
                f"KLConstraintLoss: input is missing key {self.tensor_keys.kl_estimate!r} "
                f"(φ_z, shape [{self.num_skills}]) ({_FILE})"
            )
        return TensorDict(
            {
                "loss_multiplier": self.multiplier_loss(phi),
                "multiplier": self.multiplier.detach(),
                "constraint_violation": (phi.detach() - self.epsilon),
            },
            [],
        )
