"""Weighted behaviour cloning: policy extraction from importance weights (Lemma 3.2)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from doi_torchrl.objectives.checks import CachedKeys, require

__all__ = ["WeightedBCLoss"]

#: Relative margin kept from a bounded support: on [-1, 1] actions are clamped to
#: ``|a| ≤ 1 - 1e-6``, where a Tanh-Gaussian's log-density is finite.
BOUND_MARGIN = 1e-6


def _clamp_to_support(dist: torch.distributions.Distribution, action: torch.Tensor):
    """Clamp ``action`` inside a finite ``[dist.low, dist.high]`` shrunk by ``BOUND_MARGIN``."""
    low, high = getattr(dist, "low", None), getattr(dist, "high", None)
    if not (isinstance(low, torch.Tensor) and isinstance(high, torch.Tensor)):
        return action
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        return action
    low, high = low.to(action), high.to(action)
    margin = BOUND_MARGIN * (high - low) / 2
    return torch.maximum(torch.minimum(action, high - margin), low + margin)


class WeightedBCLoss(CachedKeys, LossModule):
    """``loss_actor = −mean(w · log π(a|s))`` over the batch, w detached.

    Args:
        actor_network: a ``ProbabilisticActor`` (anything with ``get_dist(td)``). Actions are
            clamped inside a bounded support (``|a| ≤ 1 − 1e-6`` on [-1, 1]); a per-dimension
            log-probability ``[B, A]`` is summed over the last dimension.

    Keyword Args:
        check_finite: refuse a batch with a NaN/inf entry in a key the loss reads (``False``
            skips the check).

    Batch: the actor's in_keys, ``action`` ``[B, A]`` and ``weight`` ``[B, 1]`` (``set_keys``).
    Out: ``loss_actor``; metadata ``log_prob`` (unweighted mean) and ``weighted_log_prob``
    (``mean(w log π) / mean(w)``, 0 if all w = 0).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> from doi_torchrl.objectives import WeightedBCLoss
        >>> _ = torch.manual_seed(0)
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"],
        ...     distribution_class=TanhNormal,
        ... )
        >>> loss = WeightedBCLoss(actor)
        >>> batch = TensorDict(
        ...     {
        ...         "observation": torch.randn(5, 3),
        ...         "action": torch.tensor([[1.0, -1.0]]).expand(5, 2),  # at the bounds
        ...         "weight": torch.rand(5, 1),
        ...     },
        ...     [5],
        ... )
        >>> out = loss(batch)
        >>> sorted(out.keys()), bool(out["loss_actor"].isfinite())
        (['log_prob', 'loss_actor', 'weighted_log_prob'], True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``action`` and ``weight`` (``[B, 1]``)."""

        action: NestedKey = "action"
        weight: NestedKey = "weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor_network: ProbabilisticTensorDictSequential
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self, actor_network: ProbabilisticTensorDictSequential, *, check_finite: bool = True
    ) -> None:
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                f"{type(self).__name__} needs a probabilistic actor with get_dist(td), got "
                f"{type(actor_network).__name__}"
            )
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network", create_target_params=False)
        self.check_finite = bool(check_finite)

    def _set_in_keys(self) -> None:
        keys = set(self.actor_network.in_keys)
        keys.update([self.tensor_keys.action, self.tensor_keys.weight])
        self._in_keys = sorted(keys, key=str)

    def _default_out_keys(self) -> list[str]:
        return ["loss_actor", "log_prob", "weighted_log_prob"]

    def log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log π(a|s)`` ``[B, 1]`` of the batch's (clamped) actions, with gradient."""
        return self._log_prob(tensordict, self.check_finite)

    def _log_prob(self, tensordict: TensorDictBase, check_finite: bool) -> torch.Tensor:
        who = type(self).__name__
        for key in (self.tensor_keys.action, *self.actor_network.in_keys):
            require(who, tensordict, key)
        if check_finite:
            self._check(tensordict, [*self.actor_network.in_keys, self.tensor_keys.action])
        action = tensordict.get(self.tensor_keys.action)
        td = tensordict.select(*self.actor_network.in_keys)
        with self.actor_network_params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(td)
        lp = dist.log_prob(_clamp_to_support(dist, action))
        if lp.shape == action.shape:  # per-dimension (non-Independent) distribution
            lp = lp.sum(-1)
        if lp.shape != action.shape[:-1]:
            raise ValueError(
                f"{who}: log_prob has shape {list(lp.shape)} for actions {list(action.shape)}"
            )
        return lp.unsqueeze(-1)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        who = type(self).__name__
        weight = require(who, tensordict, self.tensor_keys.weight)
        self._check(tensordict, self.in_keys)
        weight = weight.detach()
        lp = self._log_prob(tensordict, check_finite=False)
        if weight.shape != lp.shape:
            raise ValueError(
                f"{who}: {self.tensor_keys.weight!r} must be [B, 1] = {list(lp.shape)}, "
                f"got {list(weight.shape)}"
            )
        weight = weight.to(lp.dtype)
        loss = -(weight * lp).mean()
        with torch.no_grad():
            w_mean = weight.mean()
            wlp = torch.where(w_mean > 0, (weight * lp).mean() / w_mean.clamp_min(1e-30), 0.0)
        out = TensorDict(
            {"loss_actor": loss, "log_prob": lp.detach().mean(), "weighted_log_prob": wlp},
            batch_size=[],
        )
        self._clear_weakrefs(tensordict, out, "actor_network_params")
        return out
