"""SMODICELoss against the exact tabular dual, weights, whole-dataset normalisation, keys."""

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from doi_torchrl.objectives import SMODICELoss
from doi_torchrl.objectives.functional import normalize_log_weights
from doi_torchrl.objectives.smodice import dataset_log_weights
from support.tabular import (
    aggregate_occupancy,
    bellman_flow_violation,
    deterministic_policy,
    empirical_distribution,
    exact_dual,
    grid_mdp,
    multimodal_expert,
    multimodal_mdp,
    policy_occupancy,
    smodice_reward,
    state_marginal,
    total_variation,
    transitions_tensordict,
)


def tabular_value(num_states: int) -> TensorDictModule:
    lin = torch.nn.Linear(num_states, 1, bias=False)
    torch.nn.init.zeros_(lin.weight)
    return TensorDictModule(lin, in_keys=["observation"], out_keys=["state_value"])


def _multimodal_problem():
    mdp = multimodal_mdp(3, 3, gamma=0.9)
    counts = np.random.default_rng(0).integers(1, 5, size=mdp.next_state.shape)
    counts[mdp.mode == 0] *= 4  # d_O favours one mode; the expert mixes all three uniformly
    return mdp, counts, multimodal_expert(mdp)


def _grid_problem():
    mdp = grid_mdp(3, 3, gamma=0.9)
    # Expert: right, right, then up to the far corner and stay (most cells have d_E = 0: the
    # reward there is the floor -20).
    path = np.array([4, 4, 1, 4, 4, 1, 4, 4, 0])
    d_e = state_marginal(policy_occupancy(mdp, deterministic_policy(mdp, path)))
    counts = np.random.default_rng(1).integers(1, 5, size=mdp.next_state.shape)
    return mdp, counts, d_e


PROBLEMS = {"multimodal": _multimodal_problem, "grid": _grid_problem}


def _train(loss, td, steps, lr=0.1):
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    for _ in range(steps):
        out = loss(td)
        opt.zero_grad()
        out["loss_value"].backward()
        opt.step()
    return out


@pytest.mark.parametrize("divergence", ["kl", "chi2"])
@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_full_batch_training_reaches_exact_dual(problem, divergence):
    torch.manual_seed(0)
    mdp, counts, d_e = PROBLEMS[problem]()
    d_o = empirical_distribution(counts)
    reward = smodice_reward(d_e, d_o)
    assert np.ptp(reward) > 0.5  # a non-uniform reward
    td = transitions_tensordict(mdp, counts, reward=reward)
    exact = exact_dual(mdp, reward, d_o, divergence)
    loss = SMODICELoss(tabular_value(mdp.num_states), divergence=divergence, gamma=mdp.gamma)
    out = _train(loss, td, steps=1000)
    d = aggregate_occupancy(mdp, td, loss.importance_weights(td))
    assert total_variation(d, exact.occupancy) < 0.02
    assert bellman_flow_violation(mdp, d) < 5e-3
    assert out["loss_value"].item() == pytest.approx(exact.objective, abs=5e-3)
    assert total_variation(d_o, exact.occupancy) > 0.1  # the optimum is far from the data


def test_gradient_flows_through_all_values_and_matches_exact_gradient():
    """∂L/∂V of the loss equals the analytic dual gradient (1-γ)μ0 + Bᵀ(η d_O): no stop-grad."""
    mdp, counts, d_e = _multimodal_problem()
    d_o = empirical_distribution(counts)
    reward = smodice_reward(d_e, d_o)
    td = transitions_tensordict(mdp, counts, reward=reward).to(torch.float64)
    for divergence in ("kl", "chi2"):
        net = tabular_value(mdp.num_states).double()
        torch.nn.init.normal_(net.module.weight, std=0.5)
        loss = SMODICELoss(net, divergence=divergence, gamma=mdp.gamma)
        loss(td)["loss_value"].backward()
        v = net.module.weight.detach().numpy().reshape(-1)
        b = mdp.flow_matrix()
        e = reward.reshape(-1) + b @ v
        if divergence == "kl":
            p = d_o.reshape(-1) * np.exp(e - e.max())
            p /= p.sum()
        else:
            p = d_o.reshape(-1) * np.maximum(e + 1, 0)
        expect = (1 - mdp.gamma) * mdp.initial_distribution + b.T @ p
        np.testing.assert_allclose(net.module.weight.grad.numpy().reshape(-1), expect, atol=1e-6)


def test_weights_and_metadata():
    mdp, counts, d_e = _multimodal_problem()
    reward = smodice_reward(d_e, empirical_distribution(counts))
    td = transitions_tensordict(mdp, counts, reward=reward)
    torch.manual_seed(0)
    net = tabular_value(mdp.num_states)
    torch.nn.init.normal_(net.module.weight, std=1.0)
    loss = SMODICELoss(net, divergence="kl", gamma=mdp.gamma)
    out = loss(td)
    assert out.batch_size == ()
    assert set(out.keys()) == set(loss.out_keys)
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss"))
    assert out["loss_value"].requires_grad and out["loss_value"].shape == ()
    log_w = loss.log_weights(td)
    assert log_w.shape == (td.shape[0], 1) and torch.isfinite(log_w).all()
    assert not log_w.requires_grad
    w = loss.importance_weights(td)
    assert w.mean().item() == pytest.approx(1.0, abs=1e-5)
    assert out["weight_max"].item() == pytest.approx(w.max().item(), rel=1e-5)
    ess = w.sum() ** 2 / (w**2).sum()
    assert out["effective_sample_size"].item() == pytest.approx(ess.item(), rel=1e-5)
    assert 1.0 <= ess.item() <= td.shape[0]
    # The user's tensordict is not written to.
    assert "state_value" not in td.keys(True)
    # χ²: η = relu(e + 1), log η = -inf where it is 0.
    chi2 = SMODICELoss(net, divergence="chi2", gamma=mdp.gamma)
    log_w2 = chi2.log_weights(td)
    e = loss.log_weights(td)
    torch.testing.assert_close(chi2.importance_weights(td), torch.relu(e + 1))
    assert torch.isneginf(log_w2[e <= -1]).all() and torch.isfinite(log_w2[e > -1]).all()


def test_dataset_log_weights_chunked_equals_one_shot():
    mdp, counts, d_e = _multimodal_problem()
    reward = smodice_reward(d_e, empirical_distribution(counts))
    td = transitions_tensordict(mdp, counts, reward=reward)
    torch.manual_seed(1)
    net = tabular_value(mdp.num_states)
    torch.nn.init.normal_(net.module.weight, std=2.0)
    loss = SMODICELoss(net, gamma=mdp.gamma)
    one_shot = normalize_log_weights([loss.log_weights(td)])[0]
    chunked = dataset_log_weights(loss, td, chunk_size=7)  # several uneven chunks
    assert chunked.shape == (td.shape[0], 1) and chunked.device.type == "cpu"
    torch.testing.assert_close(chunked, one_shot, rtol=1e-5, atol=1e-5)
    assert chunked.exp().mean().item() == pytest.approx(1.0, abs=1e-5)
    torch.testing.assert_close(chunked.exp(), loss.importance_weights(td), rtol=1e-5, atol=1e-5)

    # transform writes the reward per chunk (e.g. from a discriminator).
    bare = td.exclude(("next", "reward"))

    def add_reward(chunk):
        r = torch.as_tensor(reward, dtype=torch.float32)[chunk["state"], chunk["action_index"]]
        chunk.set(("next", "reward"), r.unsqueeze(-1))
        return chunk

    via_transform = dataset_log_weights(loss, bare, chunk_size=5, transform=add_reward)
    torch.testing.assert_close(via_transform, one_shot, rtol=1e-5, atol=1e-5)


def test_set_keys_remaps_reward_and_default_key():
    assert SMODICELoss.default_keys().reward == "reward"  # a leaf, read under "next"
    mdp, counts, d_e = _multimodal_problem()
    reward = smodice_reward(d_e, empirical_distribution(counts))
    td = transitions_tensordict(mdp, counts, reward=reward)
    torch.manual_seed(2)
    net = tabular_value(mdp.num_states)
    torch.nn.init.normal_(net.module.weight)
    loss = SMODICELoss(net, gamma=mdp.gamma)
    assert ("next", "reward") in loss.in_keys
    assert ("next", "observation") in loss.in_keys and ("initial", "observation") in loss.in_keys
    reference = loss(td)["loss_value"]

    # The dataset's task reward stays; the SMODICE reward lives under another key.
    td2 = td.clone()
    td2.set(("next", "smodice_reward"), td2.get(("next", "reward")))
    td2.set(("next", "reward"), torch.randn_like(td2.get(("next", "reward"))))
    assert not torch.allclose(loss(td2)["loss_value"], reference)
    loss.set_keys(reward="smodice_reward")
    assert ("next", "smodice_reward") in loss.in_keys and ("next", "reward") not in loss.in_keys
    torch.testing.assert_close(loss(td2)["loss_value"], reference)
    with pytest.raises(KeyError, match="smodice_reward"):
        loss(td)
    # A full path under "next" is refused, naming the leaf name to give instead.
    old_style = SMODICELoss(net, gamma=mdp.gamma)
    with pytest.raises(
        ValueError, match=r"leaf names read under 'next'; use set_keys\(reward='smodice_reward'\)"
    ):
        old_style.set_keys(reward=("next", "smodice_reward"))


def test_log_weights_need_no_initial_sub_batch():
    mdp, counts, d_e = _multimodal_problem()
    reward = smodice_reward(d_e, empirical_distribution(counts))
    td = transitions_tensordict(mdp, counts, reward=reward)
    torch.manual_seed(3)
    net = tabular_value(mdp.num_states)
    torch.nn.init.normal_(net.module.weight)
    loss = SMODICELoss(net, gamma=mdp.gamma)
    bare = td.exclude("initial")
    torch.testing.assert_close(loss.log_weights(bare), loss.residual(td)[0].detach())
    torch.testing.assert_close(loss.importance_weights(bare), loss.importance_weights(td))
    torch.testing.assert_close(
        dataset_log_weights(loss, bare, chunk_size=7), dataset_log_weights(loss, td, chunk_size=7)
    )


def test_bad_input_fails_early():
    mdp, counts, d_e = _multimodal_problem()
    td = transitions_tensordict(mdp, counts, reward=np.zeros(mdp.next_state.shape))
    loss = SMODICELoss(tabular_value(mdp.num_states), gamma=mdp.gamma)
    with pytest.raises(KeyError, match="reward"):
        loss(td.exclude(("next", "reward")))
    bad = td.clone()
    bad.set(("next", "reward"), torch.zeros(td.shape[0], 2))
    with pytest.raises(ValueError, match=r"\[B, 1\]"):
        loss(bad)
    with pytest.raises(KeyError, match="initial"):
        loss(td.exclude("initial"))
    with pytest.raises(ValueError, match="divergence"):
        SMODICELoss(tabular_value(3), divergence="tv")
