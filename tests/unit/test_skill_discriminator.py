"""SkillDiscriminatorLoss: weighted cross-entropy, fresh ensembles, DISDAIN information gain."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from doi_torchrl.objectives.skill_discriminator import SkillDiscriminatorLoss, _fresh_copies

B, D, Z = 16, 4, 3


def _disc(hidden: int = 8) -> TensorDictModule:
    net = nn.Sequential(nn.Linear(D, hidden), nn.Tanh(), nn.Linear(hidden, Z))
    return TensorDictModule(net, ["feat"], ["logits"])


def _batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(B, Z, generator=g)
    return TensorDict({"feat": torch.randn(B, D, generator=g), "skill_weights": w}, [B])


def test_loss_is_weighted_cross_entropy_single_member():
    torch.manual_seed(0)
    disc = _disc()
    loss = SkillDiscriminatorLoss(disc, num_skills=Z)
    td = _batch()
    out = loss(td)
    logp = torch.log_softmax(disc(td.clone())["logits"], -1)
    expected = -(td["skill_weights"] * logp).sum(-1).mean()
    torch.testing.assert_close(out["loss_discriminator"], expected)
    # the single member keeps the user's parameters
    assert loss.discriminator_params["module", "0", "weight"] is disc.module[0].weight
    out["loss_discriminator"].backward()
    assert disc.module[0].weight.grad is not None


def test_ensemble_members_are_fresh_inits_and_one_vmapped_loss():
    torch.manual_seed(0)
    loss = SkillDiscriminatorLoss(_disc(), num_skills=Z, ensemble_size=4)
    w = loss.discriminator_params["module", "0", "weight"]
    assert w.shape == (4, 8, D)
    # fresh kaiming-uniform inits: members differ, none is a copy of another
    for i in range(4):
        for j in range(i + 1, 4):
            assert not torch.allclose(w[i], w[j])
    td = _batch()
    lp = loss.member_log_probs(td)
    assert lp.shape == (4, B, Z)
    expected = -(td["skill_weights"].unsqueeze(0) * lp).sum(-1).mean()
    torch.testing.assert_close(loss(td)["loss_discriminator"], expected)
    loss(td)["loss_discriminator"].backward()
    grad = loss.discriminator_params["module", "0", "weight"].grad
    assert grad is not None and (grad.flatten(1).abs().sum(1) > 0).all()


def test_log_prob_averages_probabilities_and_info_gain_formula():
    torch.manual_seed(1)
    loss = SkillDiscriminatorLoss(_disc(), num_skills=Z, ensemble_size=3)
    td = _batch()
    lp = loss.member_log_probs(td).detach()
    p = lp.exp()
    mean_p = p.mean(0)
    torch.testing.assert_close(loss.log_prob(td), mean_p.log())
    h = lambda q: -(q * q.log()).sum(-1, keepdim=True)  # noqa: E731
    ig = h(mean_p) - torch.stack([h(p[i]) for i in range(3)]).mean(0)
    torch.testing.assert_close(loss.info_gain(td), ig)
    assert (loss.info_gain(td) > 0).all()  # distinct members disagree


def test_single_member_has_zero_info_gain():
    loss = SkillDiscriminatorLoss(_disc(), num_skills=Z)
    assert torch.all(loss.info_gain(_batch()) == 0)


def test_list_of_modules_keeps_each_init():
    torch.manual_seed(0)
    mods = [_disc() for _ in range(2)]
    loss = SkillDiscriminatorLoss(mods, num_skills=Z, ensemble_size=2)
    w = loss.discriminator_params["module", "0", "weight"]
    torch.testing.assert_close(w[0], mods[0].module[0].weight)
    torch.testing.assert_close(w[1], mods[1].module[0].weight)


def test_fresh_copies_refuses_modules_without_reset():
    class Custom(nn.Module):
        def __init__(self):
            super().__init__()
            self.table = nn.Parameter(torch.zeros(D, Z))

        def forward(self, x):
            return x @ self.table

    with pytest.raises(ValueError, match="reset_parameters"):
        _fresh_copies(TensorDictModule(Custom(), ["feat"], ["logits"]), 2)


def test_bad_inputs_fail_with_the_key_name():
    loss = SkillDiscriminatorLoss(_disc(), num_skills=Z)
    td = _batch()
    with pytest.raises(KeyError, match="skill_weights"):
        loss(td.exclude("skill_weights"))
    with pytest.raises(KeyError, match="feat"):
        loss(td.exclude("feat"))
    with pytest.raises(ValueError, match="logits"):
        SkillDiscriminatorLoss(_disc(), num_skills=Z + 1)(td)
    with pytest.raises(ValueError, match="skill_weights"):
        td2 = td.clone()
        td2["skill_weights"] = torch.ones(B, Z + 1)
        loss(td2)


def test_training_recovers_weighted_labels():
    """Disjoint weight supports: the discriminator learns q(z|s) ≈ 1 on skill z's states."""
    torch.manual_seed(0)
    feats = torch.eye(D)[torch.arange(B) % D]
    skill = torch.arange(B) % Z
    td = TensorDict(
        {"feat": feats, "skill_weights": nn.functional.one_hot(torch.arange(B) % D % Z, Z).float()},
        [B],
    )
    del skill
    loss = SkillDiscriminatorLoss(_disc(16), num_skills=Z, ensemble_size=2)
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    for _ in range(200):
        opt.zero_grad()
        loss(td)["loss_discriminator"].backward()
        opt.step()
    # states 0 and 3 are both labelled skill 0, state 1 -> 1, state 2 -> 2
    lp = loss.log_prob(td)
    assert (lp.argmax(-1) == torch.arange(B) % D % Z).all()
    assert lp.max(-1).values.exp().min() > 0.9
    assert math.isclose(float(loss(td)["discriminator_accuracy"]), 1.0)
