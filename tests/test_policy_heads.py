"""Policy heads of the skill policies: the mixture density, its deterministic action and export,
and one network per skill."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal

from doi_torchrl.distributions import TanhGaussianMixture
from doi_torchrl.models import DeployablePolicy, make_actor
from doi_torchrl.objectives import WeightedBCLoss


def test_density_integrates_to_one_on_the_bounds():
    logits = torch.tensor([[0.3, -0.2, 1.0]])
    loc = torch.tensor([[[-1.5], [0.2], [1.1]]])
    scale = torch.tensor([[[0.4], [0.8], [0.3]]])
    dist = TanhGaussianMixture(logits, loc, scale, low=-2.0, high=3.0)
    grid = torch.linspace(-2.0, 3.0, 200_001)[1:-1].reshape(-1, 1, 1)  # [G, 1, A=1]
    density = dist.log_prob(grid).exp().reshape(-1)
    integral = torch.trapezoid(density, grid.reshape(-1))
    assert integral == pytest.approx(1.0, abs=1e-3)


def test_identical_components_are_one_tanh_normal():
    loc = torch.randn(4, 3)
    scale = torch.rand(4, 3) + 0.2
    single = TanhNormal(loc, scale, low=-1.0, high=1.0)
    mixture = TanhGaussianMixture(
        torch.zeros(4, 2), loc.unsqueeze(1).expand(4, 2, 3), scale.unsqueeze(1).expand(4, 2, 3)
    )
    action = torch.rand(4, 3) * 1.8 - 0.9
    expected = single.log_prob(action)
    expected = expected.sum(-1) if expected.dim() == 2 else expected
    torch.testing.assert_close(mixture.log_prob(action), expected, atol=1e-4, rtol=1e-4)


def test_deterministic_action_is_the_heaviest_components_mean():
    logits = torch.tensor([[2.0, 0.0], [0.0, 2.0]])
    loc = torch.tensor([[[-1.0, 0.5], [1.0, -0.5]], [[-1.0, 0.5], [1.0, -0.5]]])
    dist = TanhGaussianMixture(logits, loc, torch.full((2, 2, 2), 0.1))
    torch.testing.assert_close(dist.deterministic_sample, torch.tanh(loc[[0, 1], [0, 1]]))
    sample = dist.sample((1000,))
    assert sample.shape == (1000, 2, 2) and sample.abs().max() < 1


def test_malformed_parameters_are_refused_with_their_shapes():
    with pytest.raises(ValueError, match=r"logits \[\*B, K\].*\[3, 2\], \[3, 4, 2\]"):
        TanhGaussianMixture(torch.zeros(3, 2), torch.zeros(3, 4, 2), torch.ones(3, 4, 2))
    with pytest.raises(ValueError, match="components must be an integer >= 1"):
        make_actor(3, 2, 2, components=0)


def _bimodal_batch(n: int = 512) -> TensorDict:
    """One state, actions at +0.6 (70%) or -0.6 (30%): the mean of the data is a non-action."""
    gen = torch.Generator().manual_seed(0)
    heavy = torch.rand(n, generator=gen) < 0.7
    action = torch.where(heavy, 0.6, -0.6).unsqueeze(-1) + 0.02 * torch.randn(n, 1, generator=gen)
    return TensorDict(
        {
            "observation": torch.zeros(n, 2),
            "skill": torch.ones(n, 1),
            "action": action,
            "weight": torch.ones(n, 1),
        },
        [n],
    )


@pytest.mark.parametrize("components, expected", [(1, 0.24), (3, 0.6)])
def test_weighted_bc_on_bimodal_actions(components, expected):
    """A Gaussian head's deterministic action lands between the modes (≈ the data's mean 0.24);
    the mixture's lands on the heavier mode."""
    torch.manual_seed(0)
    actor = make_actor(2, 1, 1, hidden=(32,), components=components)
    loss = WeightedBCLoss(actor)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    batch = _bimodal_batch()
    for _ in range(600):
        opt.zero_grad()
        loss(batch.clone())["loss_actor"].backward()
        opt.step()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(batch[:1].clone())["action"].item()
    assert action == pytest.approx(expected, abs=0.12)


def test_exported_mixture_policy_is_the_deterministic_actor():
    torch.manual_seed(0)
    actor = make_actor(5, 2, 3, hidden=(16,), components=4)
    obs = torch.randn(6, 5)
    skill = torch.nn.functional.one_hot(torch.tensor([1] * 6), 3).float()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        eager = actor(TensorDict({"observation": obs, "skill": skill}, [6]))["action"]
    program = torch.export.export(
        DeployablePolicy(actor, 1, 3).eval(),
        (torch.zeros(2, 5),),
        dynamic_shapes=({0: torch.export.Dim.DYNAMIC},),
    )
    torch.testing.assert_close(program.module()(obs), eager)


def test_per_skill_networks_share_no_parameters():
    """With ``per_skill=True`` a loss on skill 0's rows leaves skill 1's network untouched, and
    the batched pass equals running each member alone."""
    torch.manual_seed(0)
    actor = make_actor(4, 2, 2, hidden=(8, 8), per_skill=True, components=2)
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


def test_copy_member_takes_one_skills_network_from_another_fit():
    torch.manual_seed(0)
    a = make_actor(4, 2, 3, hidden=(8,), per_skill=True).module[0].module.body
    b = make_actor(4, 2, 3, hidden=(8,), per_skill=True).module[0].module.body
    obs = torch.randn(5, 4)
    skills = torch.eye(3)
    before = [a(obs, skills[z].expand(5, 3)) for z in range(3)]
    a.copy_member(1, b)
    torch.testing.assert_close(a(obs, skills[1].expand(5, 3)), b(obs, skills[1].expand(5, 3)))
    for z in (0, 2):
        torch.testing.assert_close(a(obs, skills[z].expand(5, 3)), before[z])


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
