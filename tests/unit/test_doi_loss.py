"""DOILoss: keys and shapes (docs/algorithm.md, "Loss API"), reward eq. 14, φ_z, gradient isolation,
batching."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor

from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.functional import EXPERT_LOG_WEIGHT_FLOOR, LOG_Q_FLOOR, log_mean_exp

B, D, A, Z = 32, 5, 3, 4


class SkillPolicy(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = MLP(in_features=D + Z, out_features=A, num_cells=[16])

    def forward(self, obs, skill):
        return self.net(torch.cat([obs, skill], -1))


def make_actor() -> ProbabilisticActor:
    module = TensorDictModule(SkillPolicy(), ["observation", "skill"], ["logits"])
    return ProbabilisticActor(
        module, in_keys=["logits"], out_keys=["action"], distribution_class=OneHotCategorical
    )


def make_loss(actor: bool = True, **kwargs) -> DOILoss:
    torch.manual_seed(0)
    value = TensorDictModule(
        MLP(in_features=D, out_features=Z, num_cells=[16]), ["observation"], ["state_value"]
    )
    disc = TensorDictModule(
        MLP(in_features=2, out_features=Z, num_cells=[16]), ["proj"], ["logits"]
    )
    kwargs.setdefault("epsilon", 0.5)
    return DOILoss(value, make_actor() if actor else None, disc, num_skills=Z, **kwargs)


def make_batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = lambda: torch.randn(B, D, generator=g)  # noqa: E731
    o = obs()
    return TensorDict(
        {
            "observation": o,
            "proj": o[:, :2],
            "action": nn.functional.one_hot(torch.randint(A, (B,), generator=g), A).float(),
            "expert_log_weight": torch.randn(B, 1, generator=g),
            "next": {"observation": obs(), "terminated": torch.rand(B, 1, generator=g) < 0.1},
            "initial": {"observation": obs()},
        },
        [B],
    )


def test_outputs_keys_and_shapes():
    loss = make_loss(ensemble_size=3, info_gain_coef=0.5)
    out = loss(make_batch())
    assert out.batch_size == torch.Size([])
    for k in ("loss_value", "loss_discriminator", "loss_multiplier", "loss_actor"):
        assert out[k].shape == () and torch.isfinite(out[k])
    assert out["kl_estimate"].shape == (Z,) and out["multiplier"].shape == (Z,)
    assert not [k for k in out.keys() if "/" in k]  # per-skill values stay [Z] tensors
    meta = [k for k in out.keys() if not k.startswith("loss_")]
    assert all(not out[k].requires_grad for k in meta)
    assert set(loss.out_keys) <= set(out.keys())
    assert "loss_actor" not in make_loss(actor=False)(make_batch()).keys()


def test_reward_eta_and_kl_estimate_follow_the_equations():
    loss = make_loss(actor=False, fixed_multiplier=[0.0, 0.3, 0.7, 1.0], diversity_scale=10.0)
    td = make_batch()
    with torch.no_grad():
        e, v0, log_eta_e, reward = loss._residual(td)
        v = loss.value_network(td.select("observation").clone())["state_value"]
        vn = loss.value_network(td["next"].select("observation").clone())["state_value"]
        logits = loss.discriminator_loss.discriminator(td.select("proj").clone())["logits"]
    log_q = torch.log_softmax(logits, -1).clamp_min(math.log(1e-3))
    assert LOG_Q_FLOOR == math.log(1e-3) and EXPERT_LOG_WEIGHT_FLOOR == -20.0
    lam = torch.tensor([0.0, 0.3, 0.7, 1.0])
    r = (1 - lam) * 10.0 * (math.log(Z) + log_q) / Z + lam * td["expert_log_weight"]
    torch.testing.assert_close(reward, r)
    not_done = 1 - td["next", "terminated"].float()
    torch.testing.assert_close(e, r + 0.99 * not_done * vn - v)
    eta = loss.skill_weights(td)
    torch.testing.assert_close(eta.mean(0), torch.ones(Z))
    torch.testing.assert_close(loss.log_weights(td), e)
    log_eta = e - log_mean_exp(e, 0, keepdim=True)
    phi = (eta * (log_eta - td["expert_log_weight"])).mean(0)
    torch.testing.assert_close(loss(td)["kl_estimate"], phi)
    torch.testing.assert_close(loss.kl_estimates(td), phi)


def test_reward_floors_bound_log_q_and_log_eta_expert():
    loss = make_loss(actor=False, fixed_multiplier=0.5)
    td = make_batch()
    td["expert_log_weight"][:4] = -1e4
    with torch.no_grad():
        loss.discriminator_loss.discriminator_params.apply_(lambda p: p.mul_(1e3))
        reward = loss._residual(td)[3]
    assert torch.isfinite(reward).all()
    lower = 0.5 * (math.log(Z) + math.log(1e-3)) / Z + 0.5 * -20.0
    assert reward.min() >= lower - 1e-4
    assert torch.isfinite(loss(td)["loss_value"])


def test_gradient_isolation_each_loss_reaches_only_its_module():
    loss = make_loss(ensemble_size=2, info_gain_coef=1.0)
    td = make_batch()
    groups = loss.module_parameters()
    owner = {
        "loss_value": "value",
        "loss_discriminator": "discriminator",
        "loss_multiplier": "multiplier",
        "loss_actor": "actor",
    }
    for name, group in owner.items():
        loss.zero_grad(set_to_none=True)
        loss(td)[name].backward()
        for g, params in groups.items():
            grads = [p.grad for p in params]
            if g == group:
                assert all(x is not None for x in grads), (name, g)
                assert sum(float(x.abs().sum()) for x in grads) > 0, (name, g)
            else:
                assert all(x is None for x in grads), (name, g)


def test_summed_losses_equal_sum_of_separate_gradients():
    loss = make_loss()
    td = make_batch()
    torch.manual_seed(3)
    out = loss(td)
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    joint = [p.grad.clone() for p in loss.parameters()]
    sep = [torch.zeros_like(p) for p in loss.parameters()]
    for k in ("loss_value", "loss_discriminator", "loss_multiplier", "loss_actor"):
        loss.zero_grad(set_to_none=True)
        torch.manual_seed(3)
        loss(td)[k].backward()
        for s, p in zip(sep, loss.parameters(), strict=True):
            if p.grad is not None:
                s += p.grad
    for a, b in zip(joint, sep, strict=True):
        torch.testing.assert_close(a, b)


def test_one_value_forward_for_all_skills_and_states():
    loss = make_loss(actor=False)
    calls = []
    loss.value_network.module.register_forward_hook(lambda m, i, o: calls.append(o.shape))
    loss(make_batch())
    assert calls == [torch.Size([3 * B, Z])]
    calls.clear()
    loss.log_weights(make_batch().exclude("initial"))  # s and s' only
    assert calls == [torch.Size([2 * B, Z])]


def test_weights_need_no_initial_sub_batch():
    loss = make_loss(actor=False, diversity_scale=10.0)
    td = make_batch()
    bare = td.exclude("initial")
    e, _, log_eta_e, _ = loss._residual(td)
    torch.testing.assert_close(loss.log_weights(bare), e.detach())
    torch.testing.assert_close(loss.skill_weights(bare), loss.skill_weights(td))
    torch.testing.assert_close(loss.kl_estimates(bare), loss(td)["kl_estimate"])
    with pytest.raises(KeyError, match="initial"):
        loss(bare)  # the dual itself needs s0


def test_sampled_actor_loss_is_unbiased_for_all_skills_loss():
    loss = make_loss()
    td = make_batch()
    eta = loss.skill_weights(td) * torch.rand(B, Z)  # uneven weights across skills
    loss.actor_skills = "all"
    exact = float(loss.actor_loss(td, eta).detach())
    loss.actor_skills = "sample"
    loss.generator = torch.Generator().manual_seed(0)
    draws = torch.tensor([float(loss.actor_loss(td, eta).detach()) for _ in range(400)])
    assert abs(draws.mean() - exact) < 4 * draws.std() / math.sqrt(400) + 1e-3
    # the generator makes the draw reproducible
    loss.generator.manual_seed(5)
    a = loss.actor_loss(td, eta)
    loss.generator.manual_seed(5)
    torch.testing.assert_close(loss.actor_loss(td, eta), a)


def test_compute_subset_of_terms():
    loss = make_loss()
    out = loss.compute(make_batch(), ("value",))
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_value"]
    assert "kl_estimate" in out.keys()
    with pytest.raises(ValueError, match="unknown terms"):
        loss.compute(make_batch(), ("critic",))


def test_set_keys_remaps_inputs():
    loss = make_loss(actor=False)
    loss.set_keys(expert_log_weight="log_eta_e", terminated="term")
    td = make_batch()
    td.rename_key_("expert_log_weight", "log_eta_e")
    td.rename_key_(("next", "terminated"), ("next", "term"))
    assert "log_eta_e" in loss.in_keys and ("next", "term") in loss.in_keys
    assert torch.isfinite(loss(td)["loss_value"])


@pytest.mark.parametrize(
    "mutate, exc, match",
    [
        (lambda td: td.exclude("expert_log_weight"), KeyError, "expert_log_weight"),
        (lambda td: td.exclude("initial"), KeyError, "initial"),
        (lambda td: td.exclude(("next", "observation")), KeyError, "observation"),
        (lambda td: td.exclude("proj"), KeyError, "proj"),
        (lambda td: td.set("expert_log_weight", torch.zeros(B)), ValueError, "expert_log_weight"),
    ],
)
def test_bad_batches_fail_early_with_the_key(mutate, exc, match):
    loss = make_loss(actor=False)
    with pytest.raises(exc, match=match):
        loss(mutate(make_batch()))


def test_value_network_must_write_one_value_per_skill():
    value = TensorDictModule(nn.Linear(D, 1), ["observation"], ["state_value"])
    disc = TensorDictModule(nn.Linear(2, Z), ["proj"], ["logits"])
    loss = DOILoss(value, None, disc, num_skills=Z, epsilon=0.1)
    with pytest.raises(ValueError, match="state_value"):
        loss(make_batch())
