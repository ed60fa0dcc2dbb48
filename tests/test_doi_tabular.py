"""DOI on tabular MDPs whose expert has several equivalent modes (exact references).

Run ``python tests/test_doi_tabular.py`` to print the ε × α results table (3 seeds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from doi_torchrl import tabular as tb
from doi_torchrl.metrics import eta_l1_distance
from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.trainers import DOITrainer


class FullBatch:
    """A sampler returning the whole (tiny) dataset every time."""

    def __init__(self, td: TensorDict) -> None:
        self.td = td

    def sample(self) -> TensorDict:
        return self.td


@dataclass
class Problem:
    mdp: tb.TabularMDP
    td: TensorDict
    d_o: np.ndarray
    expert: tb.ExactSolution


def multimodal_problem(num_modes: int = 3, length: int = 3, gamma: float = 0.9) -> Problem:
    """Uniform d_O over all (s, a) of multimodal_mdp; exact SMODICE expert ratios as log η_Ẽ."""
    mdp = tb.multimodal_mdp(num_modes, length=length, gamma=gamma)
    td = tb.transitions_tensordict(mdp)
    d_o = tb.empirical_distribution(np.ones(mdp.next_state.shape))
    expert = tb.exact_dual(mdp, tb.smodice_reward(tb.multimodal_expert(mdp), d_o), d_o, "kl")
    eta = torch.as_tensor(expert.eta, dtype=torch.float32)[td["state"], td["action_index"]]
    td["expert_log_weight"] = torch.log(eta.clamp_min(1e-30)).unsqueeze(-1)
    return Problem(mdp, td, d_o, expert)


def tabular_doi_loss(problem: Problem, num_skills: int, seed: int, **kwargs) -> DOILoss:
    """Tabular V (Linear(S, Z) on one-hot, zero init) and a logit-table discriminator.

    The discriminator's random init (seeded) is what breaks the symmetry between skills.
    """
    torch.manual_seed(seed)
    s = problem.mdp.num_states
    v_net = nn.Linear(s, num_skills, bias=False)
    nn.init.zeros_(v_net.weight)
    value = TensorDictModule(v_net, ["observation"], ["state_value"])
    q_net = nn.Linear(s, num_skills, bias=False)
    disc = TensorDictModule(q_net, ["observation"], ["logits"])
    return DOILoss(value, None, disc, num_skills=num_skills, gamma=problem.mdp.gamma, **kwargs)


def branch_mass(problem: Problem, eta: torch.Tensor) -> np.ndarray:
    """``[Z, K]`` share of each skill's branch-state occupancy in each branch (rows sum to 1)."""
    mode = problem.mdp.mode
    k = int(mode.max()) + 1
    out = []
    for z in range(eta.shape[-1]):
        d = tb.state_marginal(tb.aggregate_occupancy(problem.mdp, problem.td, eta[:, z]))
        m = np.array([d[mode == i].sum() for i in range(k)])
        out.append(m / m.sum())
    return np.stack(out)


def run_doi(
    epsilon: float,
    diversity_scale: float,
    seed: int = 0,
    *,
    num_skills: int = 3,
    iterations: int = 300,
    steps: tuple[int, int, int, int] = (10, 5, 1, 0),
    lrs: dict | None = None,
    problem: Problem | None = None,
    **loss_kwargs,
) -> dict:
    """Alternating DOI on the multimodal MDP; returns final η ℓ1, φ_z, λ_z and branch masses."""
    problem = problem or multimodal_problem()
    loss = tabular_doi_loss(
        problem, num_skills, seed, epsilon=epsilon, diversity_scale=diversity_scale, **loss_kwargs
    )
    rates = {"value": 0.1, "discriminator": 0.1, "multiplier": 0.05}
    rates.update(lrs or {})
    trainer = DOITrainer(
        loss, FullBatch(problem.td), lrs=rates, steps_per_phase=steps, device="cpu"
    )
    trainer.train(iterations, progress=False)
    eta = loss.skill_weights(problem.td)
    return {
        "eta": eta,
        "eta_l1": float(eta_l1_distance(eta)),
        "phi": loss.kl_estimates(problem.td).numpy(),
        "multiplier": loss.multiplier.numpy(),
        "branch_mass": branch_mass(problem, eta),
        "history": trainer.history,
        "loss": loss,
    }


@pytest.fixture(scope="module")
def problem():
    return multimodal_problem(num_modes=3, length=3, gamma=0.9)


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
    opt = torch.optim.Adam(loss.module_parameters()["value"], lr=0.1)
    for _ in range(1500):
        opt.zero_grad()
        loss.compute(td, ("value",))["loss_value"].backward()
        opt.step()
    eta = loss.skill_weights(td)
    s, a = problem.mdp.next_state.shape
    for k in range(z):
        r = np.zeros((s, a))
        r[td["state"].numpy(), td["action_index"].numpy()] = reward[:, k].double().numpy()
        exact = tb.exact_dual(problem.mdp, r, problem.d_o, "kl")
        got = tb.aggregate_occupancy(problem.mdp, td, eta[:, k])
        assert tb.total_variation(got, exact.occupancy) < 0.02, k
        assert tb.bellman_flow_violation(problem.mdp, got) < 0.02


def test_fixed_multiplier_one_is_smodice_dagger(problem):
    """λ = 1 (SMODICE†): every skill gets the expert's ratios, η ℓ1 ≈ 0, φ ≈ 0."""
    r = run_doi(2.0, 10.0, seed=0, problem=problem, iterations=100, fixed_multiplier=1.0)
    assert r["eta_l1"] < 0.02
    assert np.all(np.abs(r["phi"]) < 0.01)
    eta_e = torch.exp(problem.td["expert_log_weight"])
    assert torch.allclose(r["eta"], eta_e.expand_as(r["eta"]), atol=0.05)
    assert np.allclose(r["multiplier"], 1.0)


def test_zero_budget_raises_multipliers(problem):
    """ε = 0: σ(μ) rises from ½ toward 1 and the skills stay on the expert (φ ≈ 0)."""
    r = run_doi(0.0, 10.0, seed=0, problem=problem, iterations=150)
    lam = np.array(r["history"]["multiplier"])
    assert np.all(lam[-1] > 0.8)
    assert np.all(lam[-1] >= lam[len(lam) // 2] - 1e-6)  # still rising (or flat) at the end
    assert np.all(r["phi"] < 0.01)
    assert r["eta_l1"] < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_large_budget_separates_skills_onto_modes(problem, seed):
    """ε = 2 ≥ log|Z|, α = 10: each skill concentrates on its own branch, φ_z ≤ ε."""
    eps = 2.0
    r = run_doi(eps, 10.0, seed=seed, problem=problem, iterations=120)
    mass = r["branch_mass"]
    assert np.all(mass.max(1) > 0.9), mass
    assert sorted(mass.argmax(1).tolist()) == [0, 1, 2], mass  # distinct branches
    assert r["eta_l1"] > 1.5
    assert np.all(r["phi"] <= eps + 0.05)
    assert np.all(r["phi"] > math.log(3) - 0.1)  # a full branch costs KL ≈ log 3
    assert np.all(r["multiplier"] < 0.2)  # slack constraint: λ falls


def test_disdain_ensemble_also_separates(problem):
    """Same with a 3-member discriminator ensemble and the information-gain bonus."""
    r = run_doi(
        2.0, 10.0, seed=0, problem=problem, iterations=120, ensemble_size=3, info_gain_coef=1.0
    )
    assert np.all(r["branch_mass"].max(1) > 0.9)
    assert sorted(r["branch_mass"].argmax(1).tolist()) == [0, 1, 2]
    assert np.all(r["phi"] <= 2.0 + 0.05)


def test_paper_scale_alpha_one_collapses(problem):
    """α = 1 (the paper's scale): symmetric collapse, skills stay ~equal even with ε = 2."""
    r = run_doi(2.0, 1.0, seed=0, problem=problem, iterations=120)
    assert r["eta_l1"] < 0.1
    assert np.all(r["branch_mass"].max(1) < 0.45)


def test_full_batch_sampler_is_used(problem):
    assert FullBatch(problem.td).sample() is problem.td


def main() -> None:
    """Print the ε × α table (η ℓ1, φ_z, σ(μ_z)) over 3 seeds, 300 iterations each."""
    torch.set_num_threads(1)
    problem = multimodal_problem()
    print(f"multimodal_mdp(3 modes, length 3, γ 0.9), Z = 3, log|Z| = {math.log(3):.3f}")
    print("| α | ε | seed | η ℓ1 | φ_z | σ(μ_z) | max branch share per skill |")
    print("|---|---|---|---|---|---|---|")
    for alpha in (1.0, 10.0):
        for eps in (0.0, 0.5, 1.0, 2.0):
            for seed in range(3):
                r = run_doi(eps, alpha, seed, problem=problem)
                fmt = lambda a: "/".join(f"{x:.2f}" for x in a)  # noqa: E731
                print(
                    f"| {alpha:g} | {eps:g} | {seed} | {r['eta_l1']:.3f} | {fmt(r['phi'])} | "
                    f"{fmt(r['multiplier'])} | {fmt(r['branch_mass'].max(1))} |"
                )


if __name__ == "__main__":
    main()
