"""The exact tabular reference: occupancies, Bellman flow, exact duals against a primal solve."""

import numpy as np
import pytest
import torch
from scipy import optimize

from support.tabular import (
    TabularMDP,
    aggregate_occupancy,
    bellman_flow_violation,
    chain_mdp,
    deterministic_policy,
    empirical_distribution,
    exact_dual,
    grid_mdp,
    initial_state_counts,
    multimodal_branch_policies,
    multimodal_expert,
    multimodal_mdp,
    policy_occupancy,
    smodice_reward,
    state_marginal,
    total_variation,
    transitions_tensordict,
)

MDPS = {
    "chain": lambda: chain_mdp(4, 0.8),
    "grid": lambda: grid_mdp(3, 2, 0.85),
    "multimodal": lambda: multimodal_mdp(3, 2, 0.9),
}


def _random_problem(mdp, seed):
    rng = np.random.default_rng(seed)
    reward = rng.normal(size=mdp.next_state.shape)
    d_o = empirical_distribution(rng.integers(1, 5, size=mdp.next_state.shape))
    return reward, d_o


def _brute_force_primal(mdp, reward, d_o, divergence):
    """max_d Σ d R − D_f(d‖d_O) subject to the flow constraints, d ≥ 0 (SLSQP on d)."""
    b = mdp.flow_matrix()
    c0 = (1 - mdp.gamma) * mdp.initial_distribution
    r, w = reward.reshape(-1), d_o.reshape(-1)

    def neg(d):
        if divergence == "kl":
            dc = np.maximum(d, 1e-300)
            div = np.sum(dc * (np.log(dc) - np.log(w)))
            grad = np.log(dc) - np.log(w) + 1.0
        else:
            div = 0.5 * np.sum(w * (d / w - 1.0) ** 2)
            grad = d / w - 1.0
        return -(r @ d - div), -(r - grad)

    # Without terminal pairs the flow constraints imply Σ d = 1 (the KL primal's normalisation).
    cons = [{"type": "eq", "fun": lambda d: c0 + b.T @ d, "jac": lambda d: b.T}]
    res = optimize.minimize(
        neg,
        w.copy(),
        jac=True,
        method="SLSQP",
        bounds=[(1e-12, None)] * len(w),
        constraints=cons,
        options={"ftol": 1e-14, "maxiter": 2000},
    )
    assert res.success, res.message
    return res.x.reshape(mdp.next_state.shape), -res.fun


def test_mdp_validation():
    with pytest.raises(ValueError, match="initial_distribution"):
        TabularMDP(np.zeros((2, 2), dtype=int), np.array([0.5, 0.6]), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        TabularMDP(np.zeros((2, 2), dtype=int), np.array([1.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="outside"):
        TabularMDP(np.full((2, 2), 2), np.array([1.0, 0.0]), 0.9)


@pytest.mark.parametrize("name", list(MDPS))
def test_policy_occupancy_satisfies_flow(name):
    mdp = MDPS[name]()
    rng = np.random.default_rng(0)
    pol = rng.dirichlet(np.ones(mdp.num_actions), size=mdp.num_states)
    d = policy_occupancy(mdp, pol)
    assert bellman_flow_violation(mdp, d) < 1e-12
    assert d.sum() == pytest.approx(1.0, abs=1e-12)
    # Monte-Carlo-free check: the occupancy of a deterministic chain walk is geometric.
    chain = chain_mdp(4, 0.5)
    d = state_marginal(policy_occupancy(chain, deterministic_policy(chain, np.full(4, 2))))
    np.testing.assert_allclose(d, [1.0, 0, 0, 0])
    d = state_marginal(policy_occupancy(chain, deterministic_policy(chain, np.ones(4, int))))
    np.testing.assert_allclose(d, [0.5, 0.25, 0.125, 0.125])
    # A perturbed occupancy violates the constraints.
    d2 = policy_occupancy(mdp, pol)
    d2[0, 0] += 0.01
    assert bellman_flow_violation(mdp, d2) > 1e-3


def test_terminal_pairs_have_no_outflow():
    mdp = chain_mdp(3, 0.9, terminal_at_end=True)
    pol = deterministic_policy(mdp, np.ones(3, int))  # always right: ends at (2, right)
    d = policy_occupancy(mdp, pol)
    assert bellman_flow_violation(mdp, d) < 1e-12
    # States 0, 1, 2 visited once each at t = 0, 1, 2, then the episode ends.
    np.testing.assert_allclose(state_marginal(d), 0.1 * np.array([1.0, 0.9, 0.81]))


def test_multimodal_expert_is_uniform_mixture_of_modes():
    mdp = multimodal_mdp(3, 3, 0.9)
    modes = np.stack(
        [state_marginal(policy_occupancy(mdp, p)) for p in multimodal_branch_policies(mdp)]
    )
    d_e = multimodal_expert(mdp)
    np.testing.assert_allclose(d_e, modes.mean(0), atol=1e-12)
    # Modes are disjoint outside the start state and equivalent up to relabelling.
    for k in range(3):
        on = mdp.mode == k
        assert modes[k, ~on & (mdp.mode >= 0)].max() == 0
        np.testing.assert_allclose(np.sort(modes[k][on]), np.sort(modes[0][mdp.mode == 0]))


@pytest.mark.parametrize("divergence", ["kl", "chi2"])
@pytest.mark.parametrize("name", list(MDPS))
def test_exact_dual_satisfies_flow_and_matches_primal(name, divergence):
    mdp = MDPS[name]()
    reward, d_o = _random_problem(mdp, seed=1)
    sol = exact_dual(mdp, reward, d_o, divergence)
    assert bellman_flow_violation(mdp, sol.occupancy) < 1e-6
    assert sol.occupancy.min() >= 0
    assert sol.occupancy.sum() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(sol.occupancy, sol.eta * d_o)
    d_star, primal = _brute_force_primal(mdp, reward, d_o, divergence)
    assert sol.objective == pytest.approx(primal, abs=1e-6)  # strong duality
    assert total_variation(sol.occupancy, d_star) < 1e-4


def test_kl_dual_pinning_makes_eta_exp_residual():
    mdp = MDPS["grid"]()
    reward, d_o = _random_problem(mdp, seed=2)
    sol = exact_dual(mdp, reward, d_o, "kl")
    e = reward + (mdp.flow_matrix() @ sol.value).reshape(reward.shape)
    np.testing.assert_allclose(sol.eta, np.exp(e), rtol=1e-8)
    assert float((d_o * np.exp(e)).sum()) == pytest.approx(1.0, abs=1e-10)


def test_reward_free_duals_agree_when_offline_data_is_an_occupancy():
    """R = 0 and d_O = d^π: the best occupancy is d_O itself under both divergences."""
    mdp = MDPS["multimodal"]()
    rng = np.random.default_rng(3)
    pol = rng.dirichlet(np.ones(mdp.num_actions), size=mdp.num_states)
    d_o = policy_occupancy(mdp, pol)
    zero = np.zeros_like(d_o)
    kl, chi2 = exact_dual(mdp, zero, d_o, "kl"), exact_dual(mdp, zero, d_o, "chi2")
    np.testing.assert_allclose(kl.occupancy, d_o, atol=1e-8)
    np.testing.assert_allclose(chi2.occupancy, kl.occupancy, atol=1e-8)
    assert kl.objective == pytest.approx(0.0, abs=1e-9)
    assert chi2.objective == pytest.approx(0.0, abs=1e-9)


def test_kl_dual_rejects_terminal_support_chi2_accepts_it():
    mdp = chain_mdp(3, 0.9, terminal_at_end=True)
    reward, d_o = _random_problem(mdp, seed=4)
    with pytest.raises(ValueError, match="terminal"):
        exact_dual(mdp, reward, d_o, "kl")
    sol = exact_dual(mdp, reward, d_o, "chi2")
    assert bellman_flow_violation(mdp, sol.occupancy) < 1e-6
    assert sol.occupancy.sum() < 1.0  # terminal mass leaves the MDP


def test_smodice_reward_floor_and_coverage():
    d_o = np.full((3, 2), 1 / 6)
    r = smodice_reward(np.array([0.5, 0.5, 0.0]), d_o)
    np.testing.assert_allclose(r[:2], np.log(1.5))
    np.testing.assert_allclose(r[2], -20.0)
    assert r.shape == (3, 2)
    d_o[0] = 0
    with pytest.raises(ValueError, match="coverage"):
        smodice_reward(np.array([0.5, 0.5, 0.0]), d_o / d_o.sum())


def test_transitions_tensordict_layout_and_proportions():
    mdp = chain_mdp(3, 0.9, terminal_at_end=True)
    counts = np.array([[1, 2, 0], [1, 1, 1], [3, 1, 1]])
    reward = np.arange(9, dtype=float).reshape(3, 3)
    td = transitions_tensordict(mdp, counts, reward=reward)
    n = counts.sum()
    assert td.batch_size == (n,)
    assert td["observation"].shape == (n, 3) and td["action"].shape == (n, 3)
    assert td["next", "terminated"].dtype == torch.bool and td["next", "terminated"].shape == (n, 1)
    assert td["next", "terminated"].sum() == counts[2, 1]
    assert not td["next", "truncated"].any()
    torch.testing.assert_close(td["observation"].argmax(-1), td["state"])
    expect_next = torch.as_tensor(mdp.next_state)[td["state"], td["action_index"]]
    torch.testing.assert_close(td["next", "state"], expect_next)
    torch.testing.assert_close(td["next", "observation"].argmax(-1), expect_next)
    torch.testing.assert_close(
        td["next", "reward"].squeeze(-1).double(),
        torch.as_tensor(reward)[td["state"], td["action_index"]],
    )
    assert td["initial"].batch_size == (n,) and (td["initial", "state"] == 0).all()
    d = aggregate_occupancy(mdp, td, torch.ones(n, 1))
    np.testing.assert_allclose(d, empirical_distribution(counts))
    # Initial states in proportion to μ0, exact when N μ0 is integral.
    mu = TabularMDP(mdp.next_state, np.array([0.25, 0.5, 0.25]), 0.9)
    np.testing.assert_array_equal(initial_state_counts(mu, 8), [2, 4, 2])
    assert initial_state_counts(mu, 7).sum() == 7


def test_exact_dual_without_scipy_says_how_to_install_it(monkeypatch):
    """Without scipy the module still imports; the exact solver names the extra to install."""
    import sys

    monkeypatch.setitem(sys.modules, "scipy", None)  # `import scipy` now fails
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)
    monkeypatch.setitem(sys.modules, "scipy.special", None)
    mdp = chain_mdp(3, 0.8)
    reward = np.zeros(mdp.next_state.shape)
    d_o = empirical_distribution(np.ones(mdp.next_state.shape))
    assert transitions_tensordict(mdp).batch_size[0] == reward.size  # no scipy needed
    with pytest.raises(ImportError, match=r"pip install doi-torchrl\[tabular\]"):
        exact_dual(mdp, reward, d_o)
