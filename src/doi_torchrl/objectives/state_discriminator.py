"""The expert-vs-offline state discriminator c(s) (Algorithm 1, "pre-compute").

At the BCE optimum the logit is ``log d_E(s) / d_O(s)``, the SMODICE reward R_E(s); the
WGAN-GP penalty (coefficient 10 in SMODICE) flattens it (docs/algorithm.md, "Execution order").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from doi_torchrl.objectives.checks import CachedKeys, finite_float, prefixed

__all__ = ["StateDiscriminatorLoss"]


@torch.compiler.disable
def _interpolated_gradient_penalty(
    discriminator: TensorDictModule,
    expert: TensorDictBase,
    offline: TensorDictBase,
    mix: torch.Tensor,
    logit_key: NestedKey = "logit",
) -> tuple[torch.Tensor, torch.Tensor]:
    """``mean_b (‖∇_x l(x̂_b)‖₂ − 1)²`` and the norms ``[B]`` at ``x̂ = mix·expert + (1 − mix)·
    offline`` (``mix`` ``[B, 1]``; the norm over all in_keys), with ``create_graph=True``.
    Outside ``torch.compile`` (aot_autograd has no double backward)."""
    keys = list(discriminator.in_keys)
    b = mix.shape[0]
    inputs = {}
    for key in keys:
        xe, xo = expert.get(key), offline.get(key)
        m = mix.reshape(b, *([1] * (xe.ndim - 1))).to(xe.dtype)
        inputs[key] = (m * xe + (1.0 - m) * xo).detach().requires_grad_(True)
    td = TensorDict(inputs, batch_size=[b], device=mix.device)
    logit = discriminator(td).get(logit_key)
    grads = torch.autograd.grad(
        logit.sum(), [inputs[k] for k in keys], create_graph=True, retain_graph=True
    )
    flat = torch.cat([g.reshape(b, -1) for g in grads], dim=-1)
    norm = flat.norm(dim=-1)
    return (norm - 1.0).pow(2).mean(), norm


class StateDiscriminatorLoss(CachedKeys, LossModule):
    """BCE expert(1)-vs-offline(0) classifier loss with the WGAN-GP gradient penalty.

    Args:
        discriminator: a ``TensorDictModule`` writing ``"logit"`` ``[B, 1]`` from its in_keys
            (typically projected features Π(s)).

    Keyword Args:
        gradient_penalty: coefficient of ``(‖∇ logit‖ − 1)²`` on random interpolates, finite
            and ≥ 0 (0 disables it).
        generator: optional ``torch.Generator`` for the interpolation weights u ~ U(0, 1).
        check_finite: refuse a batch with a NaN/inf entry in a key the loss reads (``False``
            skips the check).

    Batch: sub-tensordicts ``"expert"`` and ``"offline"`` (same B; ``set_keys``), each holding
    the discriminator's in_keys. Out: ``loss_discriminator`` (mean BCE of each half plus
    ``gradient_penalty ·`` penalty); metadata ``gradient_penalty`` (unscaled, 0 when disabled),
    ``accuracy`` (logit threshold 0), ``logit_expert`` / ``logit_offline`` (mean logits).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from doi_torchrl.objectives import StateDiscriminatorLoss
        >>> _ = torch.manual_seed(0)
        >>> disc = TensorDictModule(torch.nn.Linear(2, 1), ["features"], ["logit"])
        >>> loss = StateDiscriminatorLoss(disc, gradient_penalty=10.0)
        >>> x = {"features": torch.randn(6, 2)}
        >>> batch = TensorDict({"expert": x, "offline": {"features": torch.randn(6, 2)}}, [6])
        >>> sorted(loss(batch).keys()) == sorted(loss.out_keys)
        True
        >>> loss.log_ratio(batch["offline"]).shape  # ≈ log d_E(s) / d_O(s)
        torch.Size([6, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: the ``expert`` and ``offline`` sub-batches and the ``logit``."""

        expert: NestedKey = "expert"
        offline: NestedKey = "offline"
        logit: NestedKey = "logit"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    discriminator: TensorDictModule
    discriminator_params: TensorDictParams
    target_discriminator_params: TensorDictParams

    def __init__(
        self,
        discriminator: TensorDictModule,
        *,
        gradient_penalty: float = 10.0,
        generator: torch.Generator | None = None,
        check_finite: bool = True,
    ) -> None:
        gradient_penalty = finite_float(
            type(self).__name__, "gradient_penalty", gradient_penalty, low=0.0
        )
        super().__init__()
        self.convert_to_functional(discriminator, "discriminator", create_target_params=False)
        self.gradient_penalty = gradient_penalty
        self.generator = generator
        self.check_finite = bool(check_finite)

    def _set_in_keys(self) -> None:
        subs = (self.tensor_keys.expert, self.tensor_keys.offline)
        self._in_keys = [prefixed(sub, k) for sub in subs for k in self.discriminator.in_keys]

    def _default_out_keys(self) -> list[str]:
        return "loss_discriminator gradient_penalty accuracy logit_expert logit_offline".split()

    def _split(self, td: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        who = type(self).__name__
        subs = []
        for name in (self.tensor_keys.expert, self.tensor_keys.offline):
            if name not in td.keys(include_nested=True):
                raise KeyError(f"{who}: sub-tensordict {name!r} missing from the batch")
            sub = td.get(name)
            missing = [k for k in self.discriminator.in_keys if k not in sub.keys(True)]
            if missing:
                raise KeyError(f"{who}: discriminator key(s) {missing} missing under {name!r}")
            if sub.batch_dims != 1:
                raise ValueError(f"{who}: {name!r} must have a flat batch [B], got {sub.shape}")
            subs.append(sub.select(*self.discriminator.in_keys))
        expert, offline = subs
        if expert.shape != offline.shape:
            raise ValueError(
                f"{who}: 'expert' and 'offline' batches differ: {list(expert.shape)} vs "
                f"{list(offline.shape)}"
            )
        for k in self.discriminator.in_keys:
            if expert.get(k).shape != offline.get(k).shape:
                raise ValueError(
                    f"{who}: key {k!r} is {list(expert.get(k).shape)} in expert data and "
                    f"{list(offline.get(k).shape)} in offline data"
                )
        return expert, offline

    def penalty(
        self, tensordict: TensorDictBase, mix: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The unscaled penalty and per-row gradient norms; ``mix`` ``[B, 1]`` fixes the
        interpolation weights (default u ~ U(0, 1) per row, drawn with :attr:`generator`)."""
        expert, offline = self._split(tensordict)
        b = expert.shape[0]
        if mix is None:
            device = expert.get(self.discriminator.in_keys[0]).device
            gen_device = self.generator.device if self.generator is not None else device
            mix = torch.rand(b, 1, generator=self.generator, device=gen_device).to(device)
        elif mix.shape != (b, 1):
            raise ValueError(
                f"{type(self).__name__}.penalty: mix must be [B, 1] = [{b}, 1], "
                f"got {list(mix.shape)}"
            )
        with self.discriminator_params.to_module(self.discriminator):
            return _interpolated_gradient_penalty(
                self.discriminator, expert, offline, mix, self.tensor_keys.logit
            )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        expert, offline = self._split(tensordict)
        self._check(tensordict, self.in_keys)
        b = expert.shape[0]
        with self.discriminator_params.to_module(self.discriminator):
            logits = self.discriminator(torch.cat([expert, offline], 0)).get(self.tensor_keys.logit)
        if logits.shape != (2 * b, 1):
            raise ValueError(
                f"{type(self).__name__}: the discriminator must write "
                f"{self.tensor_keys.logit!r} [B, 1], got {list(logits.shape[1:])} per row"
            )
        le, lo = logits[:b], logits[b:]
        # softplus(-l) = -log σ(l) and softplus(l) = -log(1 - σ(l)), both stable.
        loss = F.softplus(-le).mean() + F.softplus(lo).mean()
        if self.gradient_penalty > 0:
            gp, _ = self.penalty(tensordict)
            loss = loss + self.gradient_penalty * gp
            gp = gp.detach()
        else:
            gp = torch.zeros((), device=logits.device)
        with torch.no_grad():
            accuracy = torch.cat([(le > 0), (lo <= 0)]).float().mean()
        out = TensorDict(
            {
                "loss_discriminator": loss,
                "gradient_penalty": gp,
                "accuracy": accuracy,
                "logit_expert": le.detach().mean(),
                "logit_offline": lo.detach().mean(),
            },
            batch_size=[],
        )
        self._clear_weakrefs(tensordict, out, "discriminator_params")
        return out

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The logit ``[B, 1]`` ≈ ``log d_E(s) / d_O(s)`` at the root (no gradient)."""
        who = type(self).__name__
        missing = [k for k in self.discriminator.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"{who}: discriminator key(s) {missing} missing from the tensordict")
        self._check(tensordict, self.discriminator.in_keys)
        with torch.no_grad(), self.discriminator_params.to_module(self.discriminator):
            out = self.discriminator(tensordict.select(*self.discriminator.in_keys))
        return out.get(self.tensor_keys.logit)
