"""WeightedBCLoss: weights move the solution, key remapping, zero weights, bounded actions."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from doi_torchrl.models import make_actor
from doi_torchrl.objectives import WeightedBCLoss
from doi_torchrl.objectives.weighted_bc import BOUND_MARGIN


class _FreeMean(nn.Module):
    """π(a|s) = N(m, 0.5²): a learnable mean that ignores the state."""

    def __init__(self):
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(1))

    def forward(self, obs):
        loc = self.mean.expand(obs.shape[0], 1)
        return loc, torch.full_like(loc, 0.5)


def _gaussian_actor():
    module = TensorDictModule(_FreeMean(), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal
    )


def _two_clusters(n=64):
    gen = torch.Generator().manual_seed(0)
    left = -1.0 + 0.1 * torch.randn(n, 1, generator=gen)
    right = 2.0 + 0.1 * torch.randn(n, 1, generator=gen)
    action = torch.cat([left, right])
    return TensorDict(
        {"observation": torch.zeros(2 * n, 3), "action": action}, batch_size=[2 * n]
    ), action


def _fit(loss, td, steps=200):
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    for _ in range(steps):
        out = loss(td)
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
    return loss.actor_network_params.flatten_keys(".")


@pytest.mark.parametrize("on_right", [True, False])
def test_weights_move_the_fitted_mean_to_the_weighted_cluster(on_right):
    td, action = _two_clusters()
    n = action.shape[0] // 2
    w = torch.zeros(2 * n, 1)
    w[n:] = 1.0 if on_right else 0.0
    w[:n] = 0.0 if on_right else 1.0
    td["weight"] = w
    params = _fit(WeightedBCLoss(_gaussian_actor()), td)
    mean = next(v for k, v in params.items() if k.endswith("mean")).item()
    target = (w * action).sum() / w.sum()  # the weighted MLE of a Gaussian mean
    assert mean == pytest.approx(target.item(), abs=0.02)
    # Uniform weights give the plain BC mean, in between.
    td["weight"] = torch.ones(2 * n, 1)
    params = _fit(WeightedBCLoss(_gaussian_actor()), td)
    mean_uniform = next(v for k, v in params.items() if k.endswith("mean")).item()
    assert mean_uniform == pytest.approx(action.mean().item(), abs=0.02)
    assert abs(mean_uniform - mean) > 1.0


def test_loss_value_metadata_and_detached_weights():
    td, action = _two_clusters(8)
    w = torch.rand(16, 1, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    td["weight"] = w
    loss = WeightedBCLoss(_gaussian_actor())
    out = loss(td)
    lp = torch.distributions.Normal(0.0, 0.5).log_prob(action)
    torch.testing.assert_close(out["loss_actor"], -(w.detach() * lp).mean())
    torch.testing.assert_close(out["log_prob"], lp.mean())
    torch.testing.assert_close(out["weighted_log_prob"], (w.detach() * lp).sum() / w.sum().detach())
    out["loss_actor"].backward()
    assert w.grad is None  # weights are constants for the actor loss
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss"))
    assert set(td.keys()) == {"observation", "action", "weight"}  # td not written to


def test_zero_weights_give_zero_gradient():
    td, _ = _two_clusters(8)
    td["weight"] = torch.zeros(16, 1)
    loss = WeightedBCLoss(_gaussian_actor())
    out = loss(td)
    out["loss_actor"].backward()
    assert out["loss_actor"].item() == 0.0
    grads = [p.grad for p in loss.parameters()]
    assert grads and all(g is not None and (g == 0).all() for g in grads)


def test_set_keys_remaps_weight():
    td, _ = _two_clusters(8)
    td["eta"] = torch.ones(16, 1)
    loss = WeightedBCLoss(_gaussian_actor())
    with pytest.raises(KeyError, match="weight"):
        loss(td)
    loss.set_keys(weight="eta")
    assert "eta" in loss.in_keys and "weight" not in loss.in_keys
    td2 = td.clone()
    td2["eta"] = torch.zeros(16, 1)
    assert loss(td)["loss_actor"].item() != 0.0
    assert loss(td2)["loss_actor"].item() == 0.0
    td["eta"] = torch.ones(16, 2)
    with pytest.raises(ValueError, match="eta"):
        loss(td)


def _tanh_actor(num_obs=3, num_act=2):
    """A Tanh-Gaussian π(a|s) without TorchRL's own safe atanh (``safe_tanh=False``, as needed
    under ``torch.compile``): its log-density at exactly ±1 is NaN unless the loss clamps."""
    net = nn.Sequential(nn.Linear(num_obs, 2 * num_act), NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0, "safe_tanh": False},
    )


@pytest.mark.parametrize(
    "make", [_tanh_actor, lambda: make_actor(3, 2, num_skills=2, hidden=(16,))]
)
def test_tanh_actor_actions_at_the_bounds_are_clamped(make):
    torch.manual_seed(0)
    actor = make()
    b = 32
    action = torch.rand(b, 2) * 1.8 - 0.9
    action[: b // 2] = torch.sign(action[: b // 2])  # exactly ±1, like clipped random actions
    td = TensorDict(
        {
            "observation": torch.randn(b, 3),
            "skill": torch.eye(2)[torch.arange(b) % 2],
            "action": action,
            "weight": torch.ones(b, 1),
        },
        batch_size=[b],
    )
    loss = WeightedBCLoss(actor)
    out = loss(td)
    assert torch.isfinite(out["loss_actor"])
    out["loss_actor"].backward()
    assert all(torch.isfinite(p.grad).all() for p in loss.parameters())
    with loss.actor_network_params.to_module(loss.actor_network):
        dist = loss.actor_network.get_dist(td.select(*actor.in_keys))
    lp = loss.log_prob(td).squeeze(-1).detach()
    # At the bounds: the log-density of the clamped action |a| = 1 − 1e-6, finite.
    clamped = action[: b // 2] * (1 - BOUND_MARGIN)
    expect = dist.log_prob(torch.cat([clamped, action[b // 2 :]])).detach()
    assert torch.isfinite(lp).all()
    torch.testing.assert_close(lp[: b // 2], expect[: b // 2])
    # The clamp only touches actions at the bound: interior log-probs are unchanged.
    torch.testing.assert_close(lp[b // 2 :], dist.log_prob(action).detach()[b // 2 :])
