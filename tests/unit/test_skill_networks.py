"""The skill policy's networks: one network per skill, run batched."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from doi_torchrl.models import make_actor
from doi_torchrl.objectives import WeightedBCLoss


def test_per_skill_networks_share_no_parameters():
    """With ``per_skill=True`` a loss on skill 0's rows leaves skill 1's network untouched, and
    the batched pass equals running each member alone."""
    torch.manual_seed(0)
    actor = make_actor(4, 2, 2, hidden=(8, 8), per_skill=True)
    obs = torch.randn(5, 4)
    skill0 = torch.nn.functional.one_hot(torch.zeros(5, dtype=torch.long), 2).float()
    batch = TensorDict(
        {
            "observation": obs,
            "skill": skill0,
            "action": torch.rand(5, 2) - 0.5,
            "weight": torch.ones(5, 1),
        },
        [5],
    )
    WeightedBCLoss(actor)(batch)["loss_actor"].backward()
    body = actor.module[0].module.body
    for w in body.weights:
        assert w.grad[0].abs().sum() > 0 and w.grad[1].abs().sum() == 0
    mixed = torch.nn.functional.one_hot(torch.tensor([0, 1, 1, 0, 1]), 2).float()
    out = body(obs, mixed)
    alone = torch.stack([body(obs[i : i + 1], mixed[i : i + 1])[0] for i in range(5)])
    torch.testing.assert_close(out, alone)


def test_per_skill_networks_take_any_leading_batch_shape():
    torch.manual_seed(0)
    body = make_actor(4, 2, 3, hidden=(8,), per_skill=True).module[0].module.body
    obs = torch.randn(3, 5, 4)
    skill = torch.eye(3)[:, None, :].expand(3, 5, 3)
    out = body(obs, skill)
    assert out.shape == (3, 5, 4)
    torch.testing.assert_close(out[1], body(obs[1], skill[1]))


def test_skill_major_batches_take_the_one_member_path_with_the_general_paths_values():
    """A batch of Z equal one-hot blocks in member order runs each block through its own member
    (``bmm``); its outputs and gradients are the every-member path's up to rounding. Any other
    layout (mixed rows, unequal blocks, soft skills) takes the general path."""
    torch.manual_seed(0)
    body = make_actor(4, 2, 3, hidden=(16, 16), per_skill=True).module[0].module.body
    obs = torch.randn(12, 4)
    skill_major = torch.eye(3).repeat_interleave(4, dim=0)
    assert body._skill_major(skill_major)
    for layout in (
        torch.eye(3).repeat(4, 1),  # interleaved
        torch.eye(3)[[0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2]],  # unequal blocks
        torch.eye(3)[[1, 1, 1, 1, 0, 0, 0, 0, 2, 2, 2, 2]],  # blocks out of member order
        torch.full((12, 3), 1.0 / 3.0),  # soft skills
    ):
        assert not body._skill_major(layout)
    assert not body._skill_major(torch.eye(2).repeat_interleave(6, dim=0))  # Z != members

    def grads(fast: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        body.zero_grad()
        out = (
            body._forward_skill_major(obs) if fast else body._forward_every_member(obs, skill_major)
        )
        out.square().sum().backward()
        return out.detach(), [p.grad.clone() for p in body.parameters()]

    (out_fast, g_fast), (out_all, g_all) = grads(True), grads(False)
    torch.testing.assert_close(out_fast, out_all)
    torch.testing.assert_close(body(obs, skill_major), out_all)
    for a, b in zip(g_fast, g_all, strict=True):
        torch.testing.assert_close(a, b)
    body.zero_grad()  # the first block's loss reaches only member 0
    body._forward_skill_major(obs)[:4].sum().backward()
    for w in body.weights:
        assert w.grad[0].abs().sum() > 0 and w.grad[1:].abs().sum() == 0


def test_dropout_acts_while_fitting_and_not_when_acting():
    """``dropout`` p: in ``eval()`` mode the network is the same function as without dropout;
    in ``train()`` mode hidden units are dropped (outputs vary from call to call) and the kept
    ones scaled by 1/(1 − p), so their mean over many draws is close to the eval output on a
    network whose last layer is linear in them."""
    torch.manual_seed(0)
    plain = make_actor(4, 2, 3, hidden=(32, 32), per_skill=True).module[0].module
    torch.manual_seed(0)
    dropped = make_actor(4, 2, 3, hidden=(32, 32), per_skill=True, dropout=0.3).module[0].module
    obs, skill = torch.randn(6, 4), torch.eye(3)[[0, 1, 2, 2, 1, 0]]
    dropped.eval()
    torch.testing.assert_close(dropped(obs, skill)[0], plain(obs, skill)[0])
    dropped.train()
    first, second = dropped(obs, skill)[0], dropped(obs, skill)[0]
    assert not torch.equal(first, second)
    body = dropped.body  # one hidden layer's dropout: the mean of its draws is the eval output
    x = torch.randn(1, 4).expand(20_000, 4)
    h = torch.relu(torch.einsum("bi,zio->bzo", x, body.weights[0]) + body.biases[0])
    kept = body.hidden_activation(h)
    torch.testing.assert_close(kept.mean(0), h.mean(0), atol=0.02, rtol=0.05)
    alive = h > 0  # of the units ReLU keeps, dropout zeroes about p
    assert float((kept[alive] == 0).float().mean()) == pytest.approx(0.3, abs=0.02)


def test_dropout_out_of_range_is_refused():
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="dropout must lie in"):
            make_actor(4, 2, 3, per_skill=True, dropout=bad)
