"""SMODICE expert ratios: the state-occupancy-matching dual (paper eq. 4, 11, 12).

V_E minimises the KL (or χ²) dual with the reward ``R_E(s) = log d_E(s) / d_O(s)``; ``η · d_O``
is the imitating policy's occupancy, and DOI keeps ``log η_Ẽ`` of every offline transition as a
fixed reward term (:func:`dataset_log_weights`; docs/algorithm.md, "Execution order").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.objectives.checks import CachedKeys, column, finite_float, prefixed
from doi_torchrl.objectives.functional import (
    DIVERGENCES,
    bellman_residual,
    dual_loss,
    log_mean_exp,
    normalize_log_weights,
    self_normalized_weights,
    state_values,
)
from doi_torchrl.progress import progress_bar

__all__ = ["SMODICELoss"]


class SMODICELoss(CachedKeys, LossModule):
    """The SMODICE dual loss for a state-value network (KL or χ²).

    Args:
        value_network: a ``TensorDictModule`` writing ``"state_value"`` ``[B, 1]`` from its
            ``in_keys``, called once on the root, ``td["next"]`` and ``td["initial"]``
            concatenated (the user's tensordict is not written to).

    Keyword Args:
        divergence: ``"kl"`` (eq. 11; finite log-weights, what DOI needs) or ``"chi2"``.
        gamma: the discount γ of the dual, in [0, 1).
        check_finite: refuse a batch with a NaN/inf entry in a key the loss reads (``False``
            skips the check).

    Batch (leaf names in :attr:`tensor_keys`, ``set_keys``): the value network's in_keys at the
    root, under ``"next"`` and under ``"initial"`` (s0 ~ μ0, same B); ``("next", reward)``
    ``[B, 1]`` (R_E of the transition's first state) and ``("next", terminated)`` ``[B, 1]``
    (bootstraps to 0; train on :func:`doi_torchrl.data.add_absorbing_states` data instead,
    docs/algorithm.md, "Pitfalls"). :meth:`log_weights` and :meth:`importance_weights` need no
    ``"initial"``. The gradient flows through V(s), V(s') and V(s0).

    Out: ``loss_value``; metadata ``log_partition`` (KL ``log E exp(e)``, χ² ``log E relu(e+1)``),
    ``weight_max`` (largest self-normalised η), ``effective_sample_size``
    (``(Σ η)² / Σ η²``) and ``initial_value`` (``E V(s0)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from doi_torchrl.objectives import SMODICELoss
        >>> _ = torch.manual_seed(0)
        >>> value = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["state_value"])
        >>> loss = SMODICELoss(value, gamma=0.9)
        >>> loss.set_keys(reward="smodice_reward")
        >>> b, no_end = 8, torch.zeros(8, 1, dtype=torch.bool)
        >>> batch = TensorDict(
        ...     {
        ...         "observation": torch.randn(b, 3),
        ...         "next": {
        ...             "observation": torch.randn(b, 3),
        ...             "smodice_reward": torch.randn(b, 1),
        ...             "terminated": no_end,
        ...         },
        ...         "initial": {"observation": torch.randn(b, 3)},
        ...     },
        ...     [b],
        ... )
        >>> sorted(loss(batch).keys()) == sorted(loss.out_keys)
        True
        >>> w = loss.importance_weights(batch.exclude("initial"))  # s, s' suffice
        >>> w.shape, round(w.mean().item(), 4)
        (torch.Size([8, 1]), 1.0)
        >>> batch["next", "smodice_reward"][2] = float("nan")
        >>> loss(batch)
        Traceback (most recent call last):
        ...
        ValueError: SMODICELoss: batch key ('next', 'smodice_reward') has 1 non-finite rows of 8 ...
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (leaf names; ``reward`` and ``terminated`` are read under
        ``"next"``): ``value``, ``reward``, ``terminated`` and the ``initial`` sub-batch."""

        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        initial: NestedKey = "initial"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: TensorDictModule,
        *,
        divergence: str = "kl",
        gamma: float = 0.99,
        check_finite: bool = True,
    ) -> None:
        who = type(self).__name__
        if divergence not in DIVERGENCES:
            raise ValueError(f"{who}: divergence must be one of {DIVERGENCES}, got {divergence!r}")
        gamma = finite_float(who, "gamma", gamma, low=0.0, high=1.0, high_open=True)
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=False)
        self.divergence = divergence
        self.gamma = gamma
        self.check_finite = bool(check_finite)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        for name in ("reward", "terminated"):
            key = getattr(self.tensor_keys, name)
            if isinstance(key, tuple) and len(key) > 1 and key[0] == "next":
                leaf = key[1] if len(key) == 2 else key[1:]
                raise ValueError(
                    f"{type(self).__name__}.set_keys({name}={key!r}): keys are leaf names read "
                    f"under 'next'; use set_keys({name}={leaf!r})"
                )
        self._set_in_keys()

    def _ratio_keys(self, subs: Sequence[NestedKey]) -> list[NestedKey]:
        net_keys = list(self.value_network.in_keys)
        keys = [*net_keys, *(prefixed(sub, k) for sub in subs for k in net_keys)]
        keys += [
            prefixed("next", self.tensor_keys.reward),
            prefixed("next", self.tensor_keys.terminated),
        ]
        return list(dict.fromkeys(keys))

    def _set_in_keys(self) -> None:
        self._in_keys = sorted(self._ratio_keys(("next", self.tensor_keys.initial)), key=str)

    def _default_out_keys(self) -> list[str]:
        return "loss_value log_partition weight_max effective_sample_size initial_value".split()

    def residual(self, td: TensorDictBase, with_initial: bool = True):
        """``(e [B, 1], V(s0) [B, 1])`` with gradients (V(s0) is ``None`` without
        ``with_initial``, which needs no ``"initial"`` sub-batch)."""
        who = type(self).__name__
        if td.batch_dims != 1:
            raise ValueError(f"{who}: expected a flat batch [B], got batch size {td.batch_size}")
        subs = ("next", self.tensor_keys.initial) if with_initial else ("next",)
        self._check(td, self._ratio_keys(subs))
        reward = column(who, td, prefixed("next", self.tensor_keys.reward))
        terminated = column(who, td, prefixed("next", self.tensor_keys.terminated))
        v, v_next, *v0 = state_values(
            self.value_network,
            self.value_network_params,
            td,
            subs,
            value_key=self.tensor_keys.value,
            num_values=1,
            who=who,
        )
        e = bellman_residual(reward.to(v.dtype), v, v_next, terminated, self.gamma)
        return e, (v0[0] if v0 else None)

    def _log_weights_from_residual(self, e: torch.Tensor) -> torch.Tensor:
        if self.divergence == "kl":
            return e
        return torch.log(torch.relu(e + 1.0))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The dual loss ``loss_value`` (scalar) and detached weight diagnostics."""
        e, v0 = self.residual(tensordict)
        loss = dual_loss(e, v0, self.gamma, self.divergence).squeeze(-1)
        with torch.no_grad():
            log_w = self._log_weights_from_residual(e.detach())
            w = self_normalized_weights(log_w)
            log_partition = log_mean_exp(log_w, dim=0).squeeze(-1)
            ess = w.sum().pow(2) / w.pow(2).sum().clamp_min(1e-30)
        out = TensorDict(
            {
                "loss_value": loss,
                "log_partition": log_partition,
                "weight_max": w.max(),
                "effective_sample_size": ess,
                "initial_value": v0.detach().mean(),
            },
            batch_size=[],
        )
        self._clear_weakrefs(tensordict, out, "value_network_params")
        return out

    def log_weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Unnormalised ``log η`` ``[B, 1]`` without gradient (KL: ``e``; χ²: ``log relu(e+1)``,
        −inf where 0). Reads s and s' only."""
        with torch.no_grad():
            e, _ = self.residual(tensordict, with_initial=False)
            return self._log_weights_from_residual(e)

    def importance_weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """η ``[B, 1]`` without gradient: KL self-normalised over the batch (mean 1);
        χ² ``relu(e + 1)`` (not renormalised). No ``"initial"`` sub-batch needed."""
        log_w = self.log_weights(tensordict)
        if self.divergence == "kl":
            return self_normalized_weights(log_w)
        return torch.exp(log_w)


def dataset_log_weights(
    loss: SMODICELoss,
    td: TensorDictBase,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    device: torch.device | str | None = None,
    transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> torch.Tensor:
    """Whole-dataset normalised ``log η`` ``[N, 1]`` on CPU (DOI's ``expert_log_weight``).

    ``loss.log_weights`` chunk by chunk (each moved to ``device``, default the loss's, and passed
    through ``transform``, e.g. to write the SMODICE reward), then one logsumexp over all chunks:
    ``mean(exp(log η)) == 1`` over ``td`` (s and s' only; χ² gives ``-inf`` where η = 0).
    """
    if td.batch_dims != 1 or td.shape[0] == 0:
        raise ValueError(f"dataset_log_weights: expected a non-empty [N] batch, got {td.shape}")
    if chunk_size < 1:
        raise ValueError(f"dataset_log_weights: chunk_size must be >= 1, got {chunk_size}")
    if device is None:
        param = next(iter(loss.parameters()), None)
        device = param.device if param is not None else torch.device("cpu")
    n = td.shape[0]
    n_chunks = math.ceil(n / chunk_size)
    chunks = []
    with torch.no_grad():
        bar = progress_bar(range(n_chunks), desc="log weights", leave=False, disable=n_chunks < 4)
        for i in bar:
            chunk = td[i * chunk_size : (i + 1) * chunk_size].to(device)
            if transform is not None:
                chunk = transform(chunk)
            chunks.append(loss.log_weights(chunk).detach().cpu())
    return torch.cat(normalize_log_weights(chunks), 0)
