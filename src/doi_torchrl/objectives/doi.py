"""Diverse Offline Imitation (DOI) loss: all phases of Algorithm 1 in one ``LossModule``.

Per skill z, with λ_z = σ(μ_z) and α = ``diversity_scale``, the reward (eq. 14) is::

    R_z(s, a) = (1 − λ_z) · α · [log(|Z| q̄(z|s)) + c_IG · IG(s)] / |Z| + λ_z · log η_Ẽ(s, a)

V(s) ``[B, Z]`` minimises the KL dual per column (Phase 1), ``η_z = exp(e_z) / mean_B exp(e_z)``
(eq. 12) weight the skill discriminator (Phase 2) and the policy (Lemma 3.2), and
``φ_z = mean_B[η_z (log η_z − log η_Ẽ)]`` drives the multipliers (Phase 3). Each ``loss_*``
reaches only its own module, so one summed step and phase-by-phase steps are both valid.
Execution order, floors and the symmetric collapse at α = 1: docs/algorithm.md, "Execution
order" and "Pitfalls".
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from doi_torchrl.metrics.weights import eta_l1_distance
from doi_torchrl.objectives.checks import (
    CachedKeys,
    column,
    finite_float,
    positive_int,
    prefixed,
    warn_epsilon_beyond_batch,
)
from doi_torchrl.objectives.functional import (
    EXPERT_LOG_WEIGHT_FLOOR,
    LOG_Q_FLOOR,
    bellman_residual,
    dual_loss,
    log_mean_exp,
    state_values,
)
from doi_torchrl.objectives.kl_constraint import KLConstraintLoss
from doi_torchrl.objectives.skill_discriminator import SkillDiscriminatorLoss

__all__ = ["DOILoss"]

_ACTOR_SKILL_MODES = ("sample", "all")
#: The loss terms, in the order of Algorithm 1's phases (the actor only reads η_z).
TERMS = ("value", "discriminator", "multiplier", "actor")


class DOILoss(CachedKeys, LossModule):
    """DOI's value, skill-discriminator, multiplier and (optional) policy losses.

    Args:
        value_network: ``TensorDictModule`` writing ``"state_value"`` ``[B, Z]`` (one value per
            skill; one forward pass for s, s' and s0 together).
        actor_network: ``None`` (ratios only) or a ``ProbabilisticActor`` reading its observation
            keys plus ``"skill"`` (one-hot float ``[B, Z]``, written by this loss).
        skill_discriminator: ``TensorDictModule`` (or a list of ``ensemble_size`` modules)
            writing ``"logits"`` ``[B, Z]`` from its own ``in_keys`` (the projection Π).

    Keyword Args:
        num_skills: |Z|, an integer ≥ 1.
        epsilon: the KL budget ε (float or ``[Z]``), finite and ≥ 0; the first forward warns
            when ε > log B (the constraint can then never bind).
        gamma: discount γ of the dual, in [0, 1).
        diversity_scale: α ≥ 0 (1.0 = the paper; ≈10 breaks the symmetric collapse).
        ensemble_size: members (≥ 1) of the skill-discriminator ensemble (DISDAIN).
        info_gain_coef: weight c_IG (finite) of DISDAIN's information gain in the reward.
        fixed_multiplier: λ itself (float or ``[Z]`` in [0, 1], Supplement D; 1.0 = SMODICE†).
        log_q_floor: floor on ``log q̄(z|s)`` in the reward (default ``log 1e-3``).
        expert_log_weight_floor: floor on ``log η_Ẽ`` in the reward and φ_z (default −20).
        actor_skills: ``"sample"`` (default) draws one skill per transition,
            ``z̃ ~ η_z / Σ_z' η_z'``, and weighs ``log π(a|s, z̃)`` by ``mean_z η_z`` (unbiased,
            cost independent of |Z|); ``"all"`` evaluates π for every skill (exact). Draws use
            ``generator`` (on the batch's device) or the global RNG.
        check_finite: refuse a batch with a NaN/inf entry in a key the loss reads (``-inf`` is
            allowed in ``expert_log_weight``); ``False`` skips the check.

    Batch (1-D, size B; leaf names in :attr:`tensor_keys`, :meth:`set_keys`): the value
    network's in_keys at the root, under ``"next"`` and under ``"initial"`` (s0 ~ μ0);
    ``("next", terminated)`` ``[B, 1]``; ``expert_log_weight`` ``[B, 1]``; the discriminator's
    in_keys; with an actor its observation keys and ``action``. :meth:`log_weights`,
    :meth:`skill_weights` and :meth:`kl_estimates` need no ``"initial"``.

    Out: ``loss_value``, ``loss_discriminator``, ``loss_multiplier``, ``loss_actor`` (with an
    actor); metadata ``kl_estimate`` ``[Z]`` (φ_z before any step), ``multiplier`` ``[Z]`` (λ),
    ``eta_l1`` (mean pairwise ``E|η_zi − η_zj|``), ``diversity_reward``, ``value_initial``,
    ``discriminator_entropy`` and ``discriminator_accuracy``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from doi_torchrl.objectives import DOILoss
        >>> _ = torch.manual_seed(0)
        >>> b, d, z = 8, 4, 3
        >>> value = TensorDictModule(torch.nn.Linear(d, z), ["observation"], ["state_value"])
        >>> disc = TensorDictModule(torch.nn.Linear(d, z), ["observation"], ["logits"])
        >>> loss = DOILoss(value, None, disc, num_skills=z, epsilon=1.0, gamma=0.9)
        >>> obs, no_end = {"observation": torch.randn(b, d)}, torch.zeros(b, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     {
        ...         **obs,
        ...         "expert_log_weight": torch.randn(b, 1),
        ...         "next": {"observation": torch.randn(b, d), "terminated": no_end},
        ...         "initial": {"observation": torch.randn(b, d)},
        ...     },
        ...     [b],
        ... )
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_")), out["kl_estimate"].shape
        (['loss_discriminator', 'loss_multiplier', 'loss_value'], torch.Size([3]))
        >>> eta = loss.skill_weights(batch.exclude("initial"))  # s, s' suffice
        >>> eta.shape, torch.allclose(eta.mean(0), torch.ones(z))
        (torch.Size([8, 3]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (leaf names; ``terminated`` is read under ``"next"``): ``value``
        and ``logits`` (``[B, Z]``), ``skill``, ``action``, ``terminated``,
        ``expert_log_weight`` (``[B, 1]``) and the ``initial`` sub-batch."""

        value: NestedKey = "state_value"
        logits: NestedKey = "logits"
        skill: NestedKey = "skill"
        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
        expert_log_weight: NestedKey = "expert_log_weight"
        initial: NestedKey = "initial"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    actor_network: TensorDictModule | None
    actor_network_params: TensorDictParams | None
    target_actor_network_params: TensorDictParams | None

    def __init__(
        self,
        value_network: TensorDictModule,
        actor_network: TensorDictModule | None,
        skill_discriminator: TensorDictModule | list[TensorDictModule],
        *,
        num_skills: int,
        epsilon: float | Sequence[float] | torch.Tensor,
        gamma: float = 0.99,
        diversity_scale: float = 1.0,
        ensemble_size: int = 1,
        info_gain_coef: float = 0.0,
        fixed_multiplier: float | Sequence[float] | torch.Tensor | None = None,
        log_q_floor: float = LOG_Q_FLOOR,
        expert_log_weight_floor: float = EXPERT_LOG_WEIGHT_FLOOR,
        actor_skills: str = "sample",
        generator: torch.Generator | None = None,
        check_finite: bool = True,
    ) -> None:
        who = type(self).__name__
        gamma = finite_float(who, "gamma", gamma, low=0.0, high=1.0, high_open=True)
        if actor_skills not in _ACTOR_SKILL_MODES:
            raise ValueError(
                f"{who}: actor_skills must be one of {_ACTOR_SKILL_MODES}, got {actor_skills!r}"
            )
        num_skills = positive_int(who, "num_skills", num_skills)
        ensemble_size = positive_int(who, "ensemble_size", ensemble_size)
        diversity_scale = finite_float(who, "diversity_scale", diversity_scale, low=0.0)
        info_gain_coef = finite_float(who, "info_gain_coef", info_gain_coef)
        log_q_floor = finite_float(who, "log_q_floor", log_q_floor)
        expert_log_weight_floor = finite_float(
            who, "expert_log_weight_floor", expert_log_weight_floor
        )
        if info_gain_coef and ensemble_size == 1:
            warnings.warn(
                f"{who}: info_gain_coef > 0 with ensemble_size=1 has no effect (the information "
                "gain of a single discriminator is 0)",
                stacklevel=2,
            )
        super().__init__()
        self.num_skills = num_skills
        self.gamma = gamma
        self.diversity_scale = diversity_scale
        self.info_gain_coef = info_gain_coef
        self.log_q_floor = log_q_floor
        self.expert_log_weight_floor = expert_log_weight_floor
        self.actor_skills = actor_skills
        self.generator = generator
        self.check_finite = bool(check_finite)
        self._epsilon_checked = False

        self.convert_to_functional(value_network, "value_network")
        if actor_network is not None:
            self.convert_to_functional(actor_network, "actor_network")
        else:
            self.__dict__["actor_network"] = None
            self.actor_network_params = None
        self.discriminator_loss = SkillDiscriminatorLoss(
            skill_discriminator,
            num_skills=num_skills,
            ensemble_size=ensemble_size,
            check_finite=check_finite,
        )
        self.constraint_loss = KLConstraintLoss(
            num_skills, epsilon, fixed_multiplier=fixed_multiplier, check_finite=check_finite
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if "logits" in kwargs:
            self.discriminator_loss.set_keys(logits=self.tensor_keys.logits)
        self._set_in_keys()

    def _ratio_keys(self, with_initial: bool) -> list[NestedKey]:
        """The keys V, q, log η_Ẽ and the residual read (without ``"initial"`` if asked)."""
        subs = ["next", self.tensor_keys.initial] if with_initial else ["next"]
        v_keys = list(self.value_network.in_keys)
        keys = [
            *v_keys,
            *[prefixed(sub, k) for sub in subs for k in v_keys],
            prefixed("next", self.tensor_keys.terminated),
            self.tensor_keys.expert_log_weight,
            *self.discriminator_loss.discriminator.in_keys,
        ]
        return list(dict.fromkeys(keys))

    def _actor_keys(self) -> list[NestedKey]:
        skill = self.tensor_keys.skill
        return [*(k for k in self.actor_network.in_keys if k != skill), self.tensor_keys.action]

    def _set_in_keys(self) -> None:
        keys = self._ratio_keys(with_initial=True)
        if self.actor_network is not None:
            keys += self._actor_keys()
        self._in_keys = list(dict.fromkeys(keys))

    def _default_out_keys(self) -> list[str]:
        keys = ["loss_value", "loss_discriminator", "loss_multiplier"]
        if self.actor_network is not None:
            keys.append("loss_actor")
        return keys + ["kl_estimate", "multiplier"]

    def _check_batch(self, td: TensorDictBase, keys: list[NestedKey]) -> None:
        self._check(td, keys, log_keys=[self.tensor_keys.expert_log_weight])

    @property
    def multiplier(self) -> torch.Tensor:
        """λ = σ(μ) ``[Z]`` (detached)."""
        return self.constraint_loss.multiplier.detach()

    @property
    def epsilon(self) -> torch.Tensor:
        """The KL budget ε ``[Z]``."""
        return self.constraint_loss.epsilon

    def module_parameters(self) -> dict[str, list[nn.Parameter]]:
        """Parameters per module (``value``, ``actor``, ``discriminator``, ``multiplier``; empty
        lists without an actor or with a fixed λ): one optimiser per group, or one for all."""
        groups = {
            "value": list(self.value_network_params.values(True, True)),
            "actor": []
            if self.actor_network is None
            else list(self.actor_network_params.values(True, True)),
            "discriminator": list(self.discriminator_loss.discriminator_params.values(True, True)),
            "multiplier": [] if self.constraint_loss.mu is None else [self.constraint_loss.mu],
        }
        return {k: [p for p in v if isinstance(p, nn.Parameter)] for k, v in groups.items()}

    def _diversity_reward(self, member_log_probs: torch.Tensor) -> torch.Tensor:
        """``α [log(|Z| q̄) + c_IG IG] / |Z|`` ``[B, Z]`` with log q̄ floored (no gradient)."""
        lp = member_log_probs.detach()
        log_q = SkillDiscriminatorLoss.mean_log_prob(lp).clamp_min(self.log_q_floor)
        div = math.log(self.num_skills) + log_q
        if self.info_gain_coef:
            div = div + self.info_gain_coef * SkillDiscriminatorLoss.information_gain(lp)
        return self.diversity_scale * div / self.num_skills

    def _residual(
        self,
        td: TensorDictBase,
        member_log_probs: torch.Tensor | None = None,
        *,
        with_initial: bool = True,
    ):
        """Bellman residuals e_z ``[B, Z]`` (grad to V only), V(s0) (``None`` without
        ``with_initial``), the floored log η_Ẽ and the reward."""
        who = type(self).__name__
        subs = ("next", self.tensor_keys.initial) if with_initial else ("next",)
        v, v_next, *v0 = state_values(
            self.value_network,
            self.value_network_params,
            td,
            subs,
            value_key=self.tensor_keys.value,
            num_values=self.num_skills,
            who=who,
        )
        if member_log_probs is None:
            with torch.no_grad():
                member_log_probs = self.discriminator_loss.member_log_probs(td)
        log_eta_e = column(
            who, td, self.tensor_keys.expert_log_weight, " (log η_Ẽ, whole-dataset normalised)"
        )
        log_eta_e = log_eta_e.detach().clamp_min(self.expert_log_weight_floor)
        lam = self.constraint_loss.multiplier.detach()
        reward = (1.0 - lam) * self._diversity_reward(member_log_probs) + lam * log_eta_e
        term_key = prefixed("next", self.tensor_keys.terminated)
        terminated = column(who, td, term_key, " (termination flags)")
        e = bellman_residual(reward, v, v_next, terminated, self.gamma)
        return e, (v0[0] if v0 else None), log_eta_e, reward

    def _bare_residual(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(e, log η_Ẽ)`` from s and s' only, checked, without gradient."""
        self._check_batch(td, self._ratio_keys(with_initial=False))
        with torch.no_grad():
            e, _, log_eta_e, _ = self._residual(td, with_initial=False)
        return e, log_eta_e

    def log_weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Unnormalised log η_z = e_z ``[B, Z]`` (no gradient; s and s' only)."""
        return self._bare_residual(tensordict)[0]

    def skill_weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """η_z ``[B, Z]``, each column self-normalised over ``tensordict`` (mean 1)."""
        e = self.log_weights(tensordict)
        return torch.exp(e - log_mean_exp(e, dim=0, keepdim=True))

    def kl_estimates(self, tensordict: TensorDictBase) -> torch.Tensor:
        """φ_z = mean[η_z (log η_z − log η_Ẽ)] ``[Z]`` over ``tensordict`` (Lemma 3.4)."""
        with torch.no_grad():
            return self._kl_from_residual(*self._bare_residual(tensordict))[1]

    @staticmethod
    def _kl_from_residual(e: torch.Tensor, log_eta_e: torch.Tensor):
        e = e.detach()
        log_eta = e - log_mean_exp(e, dim=0, keepdim=True)
        eta = log_eta.exp()
        phi = (eta * (log_eta - log_eta_e)).mean(0)
        return eta, phi

    def _actor_log_prob(self, actor_td: TensorDictBase) -> torch.Tensor:
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(actor_td)
        log_prob = dist.log_prob(actor_td.get(self.tensor_keys.action))
        while log_prob.ndim > actor_td.ndim:
            log_prob = log_prob.sum(-1)
        return log_prob

    def actor_loss(self, tensordict: TensorDictBase, eta: torch.Tensor) -> torch.Tensor:
        """``−E_{p(z)} E_B[η_z log π(a|s, z)]`` (Lemma 3.2); see ``actor_skills``."""
        keys = self._actor_keys()
        missing = [k for k in keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"{type(self).__name__}: batch is missing the actor's keys {missing}")
        actor_td = tensordict.select(*keys)
        eta = eta.detach()
        z_count = self.num_skills
        dtype = eta.dtype
        if self.actor_skills == "sample":
            total = eta.sum(-1, keepdim=True)
            probs = torch.where(
                total > 0, eta / total.clamp_min(1e-30), torch.full_like(eta, 1.0 / z_count)
            )
            skill = torch.multinomial(probs, 1, generator=self.generator).squeeze(-1)
            actor_td.set(self.tensor_keys.skill, nn.functional.one_hot(skill, z_count).to(dtype))
            log_prob = self._actor_log_prob(actor_td)
            return -((total.squeeze(-1) / z_count) * log_prob).mean()
        batch = tensordict.batch_size[0]
        expanded = actor_td.unsqueeze(0).expand(z_count, batch).clone(False)
        eye = torch.eye(z_count, device=eta.device, dtype=dtype)
        expanded.set(self.tensor_keys.skill, eye[:, None, :].expand(z_count, batch, z_count))
        log_prob = self._actor_log_prob(expanded)
        return -(eta.transpose(0, 1) * log_prob).mean()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """All ``loss_*`` terms and the metadata (see the class docstring)."""
        out = self.compute(tensordict)
        params = ("value_network_params", "actor_network_params")
        self._clear_weakrefs(tensordict, out, *params, self.discriminator_loss.discriminator_params)
        return out

    def compute(self, tensordict: TensorDictBase, terms: Sequence[str] = TERMS) -> TensorDictBase:
        """``forward`` with only the ``loss_<term>`` entries named in ``terms`` ⊂
        ``("value", "discriminator", "multiplier", "actor")``, plus all the metadata."""
        unknown = set(terms) - set(TERMS)
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.compute: unknown terms {sorted(unknown)}; use {TERMS}"
            )
        with_actor = self.actor_network is not None and "actor" in terms
        keys = self._ratio_keys(with_initial=True)
        self._check_batch(tensordict, keys + self._actor_keys() if with_actor else keys)
        if not self._epsilon_checked:
            self._epsilon_checked = True
            if not self.constraint_loss.is_fixed and tensordict.ndim == 1:
                warn_epsilon_beyond_batch(
                    type(self).__name__, self.epsilon, tensordict.batch_size[0]
                )
        with torch.set_grad_enabled(torch.is_grad_enabled() and "discriminator" in terms):
            member_lp = self.discriminator_loss.member_log_probs(tensordict)
        with torch.set_grad_enabled(torch.is_grad_enabled() and "value" in terms):
            e, v0, log_eta_e, _ = self._residual(tensordict, member_lp)
        eta, phi = self._kl_from_residual(e, log_eta_e)
        out = {}
        if "value" in terms:
            out["loss_value"] = dual_loss(e, v0, self.gamma, "kl").sum()
        if "discriminator" in terms:
            out["loss_discriminator"] = self.discriminator_loss.weighted_loss(member_lp, eta)
        if "multiplier" in terms:
            out["loss_multiplier"] = self.constraint_loss.multiplier_loss(phi)
        if with_actor:
            out["loss_actor"] = self.actor_loss(tensordict, eta)
        with torch.no_grad():
            out.update(
                kl_estimate=phi,
                multiplier=self.multiplier,
                eta_l1=eta_l1_distance(eta),
                diversity_reward=self._diversity_reward(member_lp).mean(),
                value_initial=v0.detach().mean(),
                **SkillDiscriminatorLoss.diagnostics(member_lp, eta),
            )
        return TensorDict(out, [])
