"""SMODICE expert ratios: the state-occupancy-matching dual (paper eq. 4, 11, 12).

With the SMODICE reward ``R_E(s) = log d_E(s) / d_O(s)`` (the state discriminator's logit), the
value function V_E minimises the dual

    L(V) = (1-γ) E_{s0~μ0}[V(s0)] + log E_{D_O}[exp(e)]        (KL, eq. 11)
    L(V) = (1-γ) E_{s0~μ0}[V(s0)] + E_{D_O}[f*(e)]             (χ², f*(y) = ½ relu(y+1)² − ½)

with ``e = R + γ (1 - terminated) V(s') − V(s)``, and the primal ratios are
``η = exp(e) / E_{D_O}[exp(e)]`` (KL, eq. 12) or ``η = relu(e + 1)`` (χ²). ``η · d_O`` is the
occupancy of the imitating policy; DOI keeps ``log η_Ẽ`` of every offline transition as a fixed
reward term (:func:`dataset_log_weights`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule
from tqdm.auto import tqdm

from doi_torchrl.data.chunking import DEFAULT_CHUNK_SIZE
from doi_torchrl.objectives.functional import (
    DIVERGENCES,
    bellman_residual,
    dual_loss,
    log_mean_exp,
    normalize_log_weights,
    self_normalized_weights,
)

__all__ = ["SMODICELoss", "dataset_log_weights"]


def _get(td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    if key not in td.keys(include_nested=True):
        raise KeyError(f"{who}: key {key!r} missing from the input tensordict")
    return td.get(key)


def _check_column(x: torch.Tensor, key: NestedKey, batch: int, who: str) -> None:
    if x.shape != (batch, 1):
        raise ValueError(
            f"{who}: {key!r} must have shape [B, 1] = [{batch}, 1], got {list(x.shape)}"
        )


class SMODICELoss(LossModule):
    """The SMODICE dual loss for a state-value network (KL or χ²).

    Args:
        value_network: a ``TensorDictModule`` writing ``"state_value"`` ``[B, 1]`` from its
            ``in_keys``. It is called on the root, on ``td["next"]`` and on ``td["initial"]``
            (one concatenated ``[3B]`` forward pass; the user's tensordict is not written to).

    Keyword Args:
        divergence: ``"kl"`` (eq. 11; finite log-weights, what DOI needs) or ``"chi2"``.
        gamma: the discount γ of the dual (a constructor argument because it is part of the
            objective, not of a value estimator).

    Batch (keys are full paths, remap with :meth:`set_keys`): the value network's in_keys at the
    root, under ``"next"`` and under ``"initial"`` (s0 ~ μ0, same batch size);
    ``reward = ("next", "reward")`` ``[B, 1]``, the SMODICE reward of the transition's *first*
    state (``set_keys(reward=...)`` rather than overwriting a dataset's task reward);
    ``terminated = ("next", "terminated")`` ``[B, 1]`` (terminated transitions bootstrap from an
    absorbing state of value 0).

    The gradient flows through V(s), V(s') and V(s0) (no stop-gradient: the exact dual needs it).

    Note: with terminated transitions in the data the KL dual has no finite minimiser — raising
    every V by c lowers it (``∂L/∂c = −γ · Σ_terminal η / N``) — so V drifts up while the weight
    of terminated transitions decays; SMODICE's official code adds an absorbing state instead.

    Output: ``loss_value`` and detached metadata ``log_partition`` (KL: ``log E exp(e)``;
    χ²: ``log E relu(e+1)``), ``weight_max`` (largest self-normalised η), ``effective_sample_size``
    (``(Σ η)² / Σ η²``, between 1 and B) and ``initial_value`` (``E V(s0)``).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (full nested paths).

        Attributes:
            value: where the value network writes V, default ``"state_value"``.
            reward: the SMODICE reward R_E, default ``("next", "reward")``.
            terminated: default ``("next", "terminated")``.
            initial: the sub-tensordict of initial states, default ``"initial"``.
        """

        value: NestedKey = "state_value"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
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
    ) -> None:
        if divergence not in DIVERGENCES:
            raise ValueError(f"SMODICELoss: divergence must be one of {DIVERGENCES}")
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"SMODICELoss: gamma must lie in (0, 1), got {gamma}")
        self._in_keys = None
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=False)
        self.divergence = divergence
        self.gamma = float(gamma)

    # ------------------------------------------------------------------ keys
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # recomputed from the remapped keys

    def _set_in_keys(self) -> None:
        net_keys = list(self.value_network.in_keys)
        init = self.tensor_keys.initial
        init = (init,) if isinstance(init, str) else tuple(init)
        keys = set(net_keys)
        keys.update(("next", *((k,) if isinstance(k, str) else k)) for k in net_keys)
        keys.update((*init, *((k,) if isinstance(k, str) else k)) for k in net_keys)
        keys.add(self.tensor_keys.reward)
        keys.add(self.tensor_keys.terminated)
        self._in_keys = sorted(keys, key=str)

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return [
            "loss_value",
            "log_partition",
            "weight_max",
            "effective_sample_size",
            "initial_value",
        ]

    @out_keys.setter
    def out_keys(self, values):
        pass

    # ------------------------------------------------------------------ core
    def _values(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``V(s), V(s'), V(s0)``, each ``[B, 1]``, from one forward pass on ``[3B]`` inputs."""
        who = type(self).__name__
        if td.batch_dims != 1:
            raise ValueError(f"{who}: expected a flat batch [B], got batch size {td.batch_size}")
        b = td.shape[0]
        keys = list(self.value_network.in_keys)
        parts = []
        for name, sub in (
            ("root", td),
            ("next", _get(td, "next", who)),
            (self.tensor_keys.initial, _get(td, self.tensor_keys.initial, who)),
        ):
            missing = [k for k in keys if k not in sub.keys(include_nested=True)]
            if missing:
                raise KeyError(f"{who}: value network key(s) {missing} missing under {name!r}")
            if sub.batch_size != td.batch_size:
                raise ValueError(
                    f"{who}: sub-tensordict {name!r} has batch {list(sub.batch_size)}, the root "
                    f"{list(td.batch_size)} (sample it with the same size)"
                )
            parts.append(sub.select(*keys))
        inputs = torch.cat(parts, 0)
        with self.value_network_params.to_module(self.value_network):
            out = self.value_network(inputs)
        value = out.get(self.tensor_keys.value)
        if value.shape != (3 * b, 1):
            raise ValueError(
                f"{who}: the value network must write {self.tensor_keys.value!r} [B, 1], got "
                f"{list(value.shape[1:])} per row"
            )
        return value[:b], value[b : 2 * b], value[2 * b :]

    def residual(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(e [B, 1], V(s0) [B, 1])`` with gradients (the dual's two ingredients)."""
        who = type(self).__name__
        if td.batch_dims != 1:
            raise ValueError(f"{who}: expected a flat batch [B], got batch size {td.batch_size}")
        b = td.shape[0]
        reward = _get(td, self.tensor_keys.reward, who)
        terminated = _get(td, self.tensor_keys.terminated, who)
        _check_column(reward, self.tensor_keys.reward, b, who)
        _check_column(terminated, self.tensor_keys.terminated, b, who)
        v, v_next, v0 = self._values(td)
        e = bellman_residual(reward.to(v.dtype), v, v_next, terminated, self.gamma)
        return e, v0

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
        """Unnormalised ``log η`` ``[B, 1]`` (KL: ``e``; χ²: ``log relu(e+1)``, −inf where 0).

        Constants: computed without gradient.
        """
        with torch.no_grad():
            e, _ = self.residual(tensordict)
            return self._log_weights_from_residual(e)

    def importance_weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """η ``[B, 1]`` without gradient: KL self-normalised over the batch (mean 1);
        χ² ``relu(e + 1)`` (not renormalised)."""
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

    Calls ``loss.log_weights`` chunk by chunk under ``torch.no_grad`` (each chunk moved to
    ``device``, default the loss's parameter device, and passed through ``transform`` first, e.g.
    to write the SMODICE reward from a discriminator), then normalises with one logsumexp over
    all chunks (:func:`~doi_torchrl.objectives.functional.normalize_log_weights`), so that
    ``mean(exp(log η)) == 1`` over the whole dataset. Every sub-batch (``"next"``, ``"initial"``)
    of ``td`` must have the root's batch size ``[N]``.

    With χ² the entries where ``relu(e+1) = 0`` are ``-inf``; DOI needs KL (finite log η).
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
        for i in tqdm(range(n_chunks), desc="log weights", leave=False, disable=n_chunks < 4):
            chunk = td[i * chunk_size : (i + 1) * chunk_size].to(device)
            if transform is not None:
                chunk = transform(chunk)
            chunks.append(loss.log_weights(chunk).detach().cpu())
    return torch.cat(normalize_log_weights(chunks), 0)
