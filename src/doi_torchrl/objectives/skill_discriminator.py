"""Skill discriminator q(z|s) of DOI (Lemma 3.3, Phase 2 of Algorithm 1).

Trained by η_z-weighted cross-entropy ``max_q Σ_z E_{D_O}[η_z log q(z|s)]``, optionally as an
ensemble of K independently initialised members (one vmapped call) whose disagreement gives
DISDAIN's bonus ``IG(s) = H(mean_i q_i) − mean_i H(q_i) ≥ 0``; probabilities, not logits, are
averaged over members (docs/algorithm.md, "Execution order").
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _vmap_func

from doi_torchrl.objectives.checks import CachedKeys, positive_int, require

__all__ = ["SkillDiscriminatorLoss"]


def _fresh_copies(module: nn.Module, num: int) -> list[nn.Module]:
    """``module`` and ``num - 1`` deep copies re-initialised by their sub-modules'
    ``reset_parameters()``; refuses lazy parameters and sub-modules without that method."""
    for name, p in module.named_parameters():
        if isinstance(p, nn.parameter.UninitializedParameter):
            raise ValueError(
                f"fresh_copies: parameter {name!r} is lazy/uninitialised; run one forward pass "
                "first or pass a list of initialised modules"
            )
    members = [module]
    for _ in range(num - 1):
        member = copy.deepcopy(module)
        uncovered = []
        for mod_name, sub in member.named_modules():
            if not list(sub.parameters(recurse=False)):
                continue
            reset = getattr(sub, "reset_parameters", None)
            if callable(reset):
                reset()
            else:
                uncovered.append(mod_name or type(sub).__name__)
        if uncovered:
            raise ValueError(
                f"fresh_copies: sub-modules {uncovered} own parameters but have no "
                "reset_parameters(); pass a list of independently initialised modules instead"
            )
        members.append(member)
    return members


class SkillDiscriminatorLoss(CachedKeys, LossModule):
    """``loss_discriminator = − mean_i mean_B Σ_z w_z(s, a) · log q_i(z|s)`` over the K members,
    with ``w = td["skill_weights"]`` ``[B, Z]`` (η_z, detached; the uniform prior is left out).

    Args:
        discriminator: a ``TensorDictModule`` writing ``"logits"`` ``[B, Z]`` from its own
            ``in_keys`` (the projection Π), or a list of ``ensemble_size`` such modules.

    Keyword Args:
        num_skills: |Z|, an integer ≥ 1.
        ensemble_size: members K ≥ 1. With one module and ``K > 1`` the other members are fresh
            re-initialisations (identical members would make the bonus 0). Listed modules are
            not updated in place (the parameters are stacked into new tensors).
        check_finite: refuse a batch with a NaN/inf entry in a key the loss reads (``False``
            skips the check).

    Keys (``set_keys``): ``logits``, ``skill_weights`` (``[B, Z]``). Out: ``loss_discriminator``;
    metadata ``discriminator_entropy`` (mean entropy of q̄) and ``discriminator_accuracy``
    (weighted share of rows whose argmax q̄ is the weighted skill).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from doi_torchrl.objectives import SkillDiscriminatorLoss
        >>> _ = torch.manual_seed(0)
        >>> disc = TensorDictModule(torch.nn.Linear(4, 3), ["features"], ["logits"])
        >>> loss = SkillDiscriminatorLoss(disc, num_skills=3, ensemble_size=2)
        >>> batch = TensorDict(
        ...     {"features": torch.randn(8, 4), "skill_weights": torch.rand(8, 3)}, [8]
        ... )
        >>> sorted(loss(batch).keys())
        ['discriminator_accuracy', 'discriminator_entropy', 'loss_discriminator']
        >>> loss.member_log_probs(batch).shape, bool((loss.info_gain(batch) >= 0).all())
        (torch.Size([2, 8, 3]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: the discriminator's ``logits`` and the ``skill_weights``."""

        logits: NestedKey = "logits"
        skill_weights: NestedKey = "skill_weights"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    discriminator: TensorDictModule
    discriminator_params: TensorDictParams
    target_discriminator_params: TensorDictParams

    def __init__(
        self,
        discriminator: TensorDictModule | list[TensorDictModule],
        *,
        num_skills: int,
        ensemble_size: int = 1,
        check_finite: bool = True,
    ) -> None:
        who = type(self).__name__
        num_skills = positive_int(who, "num_skills", num_skills)
        ensemble_size = positive_int(who, "ensemble_size", ensemble_size)
        super().__init__()
        self.num_skills = num_skills
        self.ensemble_size = ensemble_size
        self.check_finite = bool(check_finite)
        if isinstance(discriminator, (list, tuple)):
            if len(discriminator) != ensemble_size:
                raise ValueError(
                    f"{who}: got {len(discriminator)} modules for ensemble_size={ensemble_size}"
                )
            members = list(discriminator)
        else:
            members = _fresh_copies(discriminator, ensemble_size)
        if ensemble_size == 1:
            self.convert_to_functional(members[0], "discriminator")
            module = self.discriminator

            def call(td: TensorDictBase, params: TensorDictParams) -> TensorDictBase:
                # a single member needs no vmap: call it directly and add the member dim
                with params.to_module(module, preserve_module_state=False):
                    out = module(td)
                return out.unsqueeze(0)

            self._vmap_discriminator = call
        else:
            self.convert_to_functional(members, "discriminator", expand_dim=ensemble_size)
            self._vmap_discriminator = _vmap_func(
                self.discriminator, (None, 0), randomness=self.vmap_randomness
            )

    def _set_in_keys(self) -> None:
        self._in_keys = [*self.discriminator.in_keys, self.tensor_keys.skill_weights]

    def _default_out_keys(self) -> list[str]:
        return ["loss_discriminator", "discriminator_entropy", "discriminator_accuracy"]

    def member_log_probs(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log q_i(z|s)`` for every member, ``[K, B, Z]`` (one vmapped call, with gradient)."""
        td_in = tensordict.select(*self.discriminator.in_keys, strict=False)
        missing = [k for k in self.discriminator.in_keys if k not in td_in.keys(True)]
        if missing:
            raise KeyError(
                f"{type(self).__name__}: batch is missing the discriminator's in_keys {missing}; "
                f"present: {list(tensordict.keys(True, True))}"
            )
        out = self._vmap_discriminator(td_in, self.discriminator_params)
        logits = out.get(self.tensor_keys.logits)
        expected = (self.ensemble_size, *tensordict.batch_size, self.num_skills)
        if tuple(logits.shape) != expected:
            raise ValueError(
                f"{type(self).__name__}: the discriminator's {self.tensor_keys.logits!r} has "
                f"shape {tuple(logits.shape[1:])}, expected {expected[1:]} (batch, num_skills)"
            )
        return torch.log_softmax(logits, dim=-1)

    @staticmethod
    def mean_log_prob(member_log_probs: torch.Tensor) -> torch.Tensor:
        """log of the ensemble-mean probability: ``logsumexp_i log q_i − log K``."""
        return torch.logsumexp(member_log_probs, dim=0) - math.log(member_log_probs.shape[0])

    @staticmethod
    def information_gain(member_log_probs: torch.Tensor) -> torch.Tensor:
        """DISDAIN bonus ``H(mean_i q_i) − mean_i H(q_i)``, ``[B, 1]`` (≥ 0 up to rounding)."""
        log_mean = SkillDiscriminatorLoss.mean_log_prob(member_log_probs)
        entropy_of_mean = -(log_mean.exp() * log_mean).sum(-1, keepdim=True)
        member_entropy = -(member_log_probs.exp() * member_log_probs).sum(-1, keepdim=True)
        return (entropy_of_mean - member_entropy.mean(0)).clamp_min(0.0)

    def log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log q̄(z|s)`` ``[B, Z]``: log of the ensemble-mean probability (no gradient)."""
        with torch.no_grad():
            return self.mean_log_prob(self.member_log_probs(tensordict))

    def info_gain(self, tensordict: TensorDictBase) -> torch.Tensor:
        """DISDAIN information gain ``[B, 1]`` (no gradient); 0 for a single member."""
        with torch.no_grad():
            return self.information_gain(self.member_log_probs(tensordict))

    def weighted_loss(self, member_log_probs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``− mean_i mean_B Σ_z w_z log q_i(z|s)`` from precomputed member log-probs."""
        if weights.shape != member_log_probs.shape[1:]:
            raise ValueError(
                f"{type(self).__name__}: {self.tensor_keys.skill_weights!r} has shape "
                f"{tuple(weights.shape)}, expected {tuple(member_log_probs.shape[1:])} "
                "(batch, num_skills)"
            )
        weights = weights.detach()
        return -(weights.unsqueeze(0) * member_log_probs).sum(-1).mean()

    @staticmethod
    def diagnostics(member_log_probs: torch.Tensor, weights: torch.Tensor) -> dict:
        """Detached entropy of q̄ and η-weighted accuracy (argmax q̄ == weighted skill)."""
        with torch.no_grad():
            log_mean = SkillDiscriminatorLoss.mean_log_prob(member_log_probs.detach())
            entropy = -(log_mean.exp() * log_mean).sum(-1).mean()
            pred = log_mean.argmax(-1)
            w = weights.detach()
            hit = torch.nn.functional.one_hot(pred, w.shape[-1]).to(w.dtype)
            accuracy = (w * hit).sum() / w.sum().clamp_min(1e-12)
        return {"discriminator_entropy": entropy, "discriminator_accuracy": accuracy}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        weights = require(
            type(self).__name__,
            tensordict,
            self.tensor_keys.skill_weights,
            f" ([B, {self.num_skills}] skill weights η_z)",
        )
        self._check(tensordict, self.in_keys)
        lp = self.member_log_probs(tensordict)
        loss = self.weighted_loss(lp, weights)
        out = TensorDict({"loss_discriminator": loss, **self.diagnostics(lp, weights)}, [])
        self._clear_weakrefs(tensordict, out, "discriminator_params")
        return out
