"""KLConstraintLoss: bounded multipliers λ = σ(μ), Lemma 3.4's loss, Supplement D's fixed mode."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from doi_torchrl.objectives.kl_constraint import KLConstraintLoss


def test_learned_multiplier_loss_and_gradient_sign():
    loss = KLConstraintLoss(3, epsilon=0.5)
    torch.testing.assert_close(loss.multiplier, torch.full((3,), 0.5))
    phi = torch.tensor([0.1, 0.5, 2.0], requires_grad=True)
    out = loss(TensorDict({"kl_estimate": phi}, []))
    torch.testing.assert_close(out["loss_multiplier"], (0.5 * (0.5 - phi.detach())).sum())
    out["loss_multiplier"].backward()
    assert phi.grad is None  # φ is a constant for μ
    g = loss.mu.grad
    # slack (φ < ε): descent lowers μ; violated (φ > ε): descent raises μ
    assert g[0] > 0 and g[1] == 0 and g[2] < 0
    torch.testing.assert_close(out["constraint_violation"], phi.detach() - 0.5)


def test_gradient_descent_drives_multiplier_by_constraint():
    loss = KLConstraintLoss(2, epsilon=[0.0, 1.0])
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    phi = torch.tensor([0.3, 0.3])
    for _ in range(100):
        opt.zero_grad()
        loss.multiplier_loss(phi).backward()
        opt.step()
    lam = loss.multiplier
    assert lam[0] > 0.95 and lam[1] < 0.05


def test_fixed_multiplier_has_no_parameters_and_zero_loss():
    loss = KLConstraintLoss(3, epsilon=1.0, fixed_multiplier=1.0)
    assert list(loss.parameters()) == [] and loss.is_fixed
    out = loss(TensorDict({"kl_estimate": torch.rand(3)}, []))
    assert out["loss_multiplier"] == 0 and not out["loss_multiplier"].requires_grad
    torch.testing.assert_close(loss.multiplier, torch.ones(3))
    per_skill = KLConstraintLoss(2, 0.0, fixed_multiplier=[0.25, 0.75])
    torch.testing.assert_close(per_skill.multiplier, torch.tensor([0.25, 0.75]))


def test_state_dict_round_trip_and_set_keys():
    a = KLConstraintLoss(2, 0.5)
    with torch.no_grad():
        a.mu.fill_(1.5)
    b = KLConstraintLoss(2, 0.5)
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b.multiplier, a.multiplier)
    b.set_keys(kl_estimate="phi")
    assert b.in_keys == ["phi"]
    b(TensorDict({"phi": torch.zeros(2)}, []))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"epsilon": -1.0}, "epsilon"),
        ({"epsilon": [0.1, 0.2]}, "epsilon"),
        ({"epsilon": 0.1, "fixed_multiplier": 1.5}, "fixed_multiplier"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        KLConstraintLoss(3, **kwargs)


def test_bad_kl_estimate_shape_and_missing_key():
    loss = KLConstraintLoss(3, 0.1)
    with pytest.raises(ValueError, match="kl_estimate"):
        loss(TensorDict({"kl_estimate": torch.zeros(4)}, []))
    with pytest.raises(KeyError, match="kl_estimate"):
        loss(TensorDict({}, []))
