"""DOI on tabular MDPs whose expert has several equivalent modes (exact references).

Run ``python tests/unit/test_doi_tabular.py`` to print the ε × α results table (3 seeds).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from support import tabular as tb
from support.tabular import (
    multimodal_doi_problem,
    run_tabular_doi,
    tabular_doi_loss,
)


@pytest.fixture(scope="module")
def problem():
    return multimodal_doi_problem(num_modes=3, length=3, gamma=0.9)


def test_value_phase_reaches_exact_dual(problem):
    """Exactness anchor: with q and λ fixed, V_z trained on loss_value gives the exact η_z."""
    z = 3
    loss = tabular_doi_loss(
        problem, z, seed=0, epsilon=1.0, diversity_scale=10.0, fixed_multiplier=[0.2, 0.5, 0.8]
    )
    with torch.no_grad():  # a sharper fixed discriminator (some log q below the floor)
        loss.discriminator_loss.discriminator_params["module", "weight"].mul_(4.0)
    td = problem.td
    with torch.no_grad():
        reward = loss._residual(td)[3]  # [B, Z], constant in V
    tb.fit_values(loss, td)
    eta = loss.skill_weights(td)
    for k in range(z):
        r = tb.pair_table(problem.mdp, td, reward[:, k])
        exact = tb.exact_dual(problem.mdp, r, problem.d_o, "kl")
        got = tb.aggregate_occupancy(problem.mdp, td, eta[:, k])
        assert tb.total_variation(got, exact.occupancy) < 0.02, k
        assert tb.bellman_flow_violation(problem.mdp, got) < 0.02


def test_fixed_multiplier_one_is_smodice_dagger(problem):
    """λ = 1 (SMODICE†): every skill gets the expert's ratios, η ℓ1 ≈ 0, φ ≈ 0."""
    r = run_tabular_doi(2.0, 10.0, seed=0, problem=problem, iterations=100, fixed_multiplier=1.0)
    assert r["eta_l1"] < 0.02
    assert np.all(np.abs(r["phi"]) < 0.01)
    eta_e = torch.exp(problem.td["expert_log_weight"])
    assert torch.allclose(r["eta"], eta_e.expand_as(r["eta"]), atol=0.05)
    assert np.allclose(r["multiplier"], 1.0)


def test_zero_budget_raises_multipliers(problem):
    """ε = 0: σ(μ) rises from ½ toward 1 and the skills stay on the expert (φ ≈ 0)."""
    r = run_tabular_doi(0.0, 10.0, seed=0, problem=problem, iterations=150)
    lam = np.array(r["history"]["multiplier"])
    assert np.all(lam[-1] > 0.8)
    assert np.all(lam[-1] >= lam[len(lam) // 2] - 1e-6)  # still rising (or flat) at the end
    assert np.all(r["phi"] < 0.01)
    assert r["eta_l1"] < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_large_budget_separates_skills_onto_modes(problem, seed):
    """ε = 2 ≥ log|Z|, α = 10: each skill concentrates on its own branch, φ_z ≤ ε."""
    eps = 2.0
    r = run_tabular_doi(eps, 10.0, seed=seed, problem=problem, iterations=120)
    mass = r["branch_mass"]
    assert np.all(mass.max(1) > 0.9), mass
    assert sorted(mass.argmax(1).tolist()) == [0, 1, 2], mass  # distinct branches
    assert r["eta_l1"] > 1.5
    assert np.all(r["phi"] <= eps + 0.05)
    assert np.all(r["phi"] > math.log(3) - 0.1)  # a full branch costs KL ≈ log 3
    assert np.all(r["multiplier"] < 0.2)  # slack constraint: λ falls


def test_disdain_ensemble_also_separates(problem):
    """Same with a 3-member discriminator ensemble and the information-gain bonus."""
    r = run_tabular_doi(
        2.0, 10.0, seed=0, problem=problem, iterations=120, ensemble_size=3, info_gain_coef=1.0
    )
    assert np.all(r["branch_mass"].max(1) > 0.9)
    assert sorted(r["branch_mass"].argmax(1).tolist()) == [0, 1, 2]
    assert np.all(r["phi"] <= 2.0 + 0.05)


def test_paper_scale_alpha_one_collapses(problem):
    """α = 1 (the paper's scale): symmetric collapse, skills stay ~equal even with ε = 2."""
    r = run_tabular_doi(2.0, 1.0, seed=0, problem=problem, iterations=120)
    assert r["eta_l1"] < 0.1
    assert np.all(r["branch_mass"].max(1) < 0.45)


def test_problem_holds_the_exact_expert_ratios(problem):
    """The problem's log η_Ẽ are the exact SMODICE ratios: mean 1 over the uniform d_O, the
    expert's three loops weighted alike, and η_Ẽ · d_O satisfying the Bellman flow."""
    eta = torch.exp(problem.td["expert_log_weight"]).squeeze(-1).double()
    assert abs(float(eta.mean()) - 1.0) < 1e-5
    occupancy = tb.aggregate_occupancy(problem.mdp, problem.td, eta)
    assert tb.bellman_flow_violation(problem.mdp, occupancy) < 1e-5
    assert tb.total_variation(occupancy, problem.expert.occupancy) < 1e-5
    share = tb.branch_mass(problem, eta.unsqueeze(-1).float())[0]
    np.testing.assert_allclose(share, [1 / 3] * 3, atol=1e-4)


def main() -> None:
    """Print the ε × α table (η ℓ1, φ_z, σ(μ_z)) over 3 seeds, 300 iterations each."""
    torch.set_num_threads(1)
    problem = multimodal_doi_problem()
    print(f"multimodal_mdp(3 modes, length 3, γ 0.9), Z = 3, log|Z| = {math.log(3):.3f}")
    print("| α | ε | seed | η ℓ1 | φ_z | σ(μ_z) | max branch share per skill |")
    print("|---|---|---|---|---|---|---|")
    for alpha in (1.0, 10.0):
        for eps in (0.0, 0.5, 1.0, 2.0):
            for seed in range(3):
                r = run_tabular_doi(eps, alpha, seed, problem=problem)
                fmt = lambda a: "/".join(f"{x:.2f}" for x in a)  # noqa: E731
                print(
                    f"| {alpha:g} | {eps:g} | {seed} | {r['eta_l1']:.3f} | {fmt(r['phi'])} | "
                    f"{fmt(r['multiplier'])} | {fmt(r['branch_mass'].max(1))} |"
                )


if __name__ == "__main__":
    main()
