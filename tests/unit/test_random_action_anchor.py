"""Why the exact SMODICE / DOI weights keep random actions whose next state looks like the
expert's (docs/algorithm.md, "Pitfalls", "Why the weights keep random actions").

``tb.random_action_anchor``: an expert loop in which D_O takes a random action with probability
p = 0.36, either an aliased one (the next state has the expert's projection and continuation)
or, with probability ``fall``, a slip that falls ``slide`` transitions later. The state
discriminator reads only the projection. Run ``python tests/unit/test_random_action_anchor.py`` to
print the numbers quoted in docs/algorithm.md.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doi_torchrl.objectives import SMODICELoss
from support import tabular as tb

SLIDES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48)


def _solve(anchor):
    return tb.exact_dual(anchor.aug, anchor.reward, anchor.d_o, "kl")


def _offline_share(anchor, s):
    rand = anchor.labels[s] == tb.RANDOM_ACTION
    return anchor.d_o[s, rand].sum() / anchor.d_o[s].sum()


def _slip_ratio(anchor, sol, s=0):
    """η(s, slip) / η(s, expert): the slip's weight against the expert action's."""
    return sol.eta[s, 2] / sol.eta[s, 0]


def _slip_gap(anchor, sol, s=0):
    """V*(s'_slip) − V*(s'_expert) in state s."""
    nxt = anchor.aug.next_state[s]
    return sol.value[nxt[2]] - sol.value[nxt[0]]


def _aliased_gap(anchor, sol, s=0):
    """V*(s'_random) − V*(s'_expert) in state s (the aliased random action)."""
    nxt = anchor.aug.next_state[s]
    return sol.value[nxt[1]] - sol.value[nxt[0]]


@pytest.mark.parametrize(("slide", "fall"), [(3, 0.5), (24, 0.5), (1, 0.0), (8, 0.1)])
def test_random_share_is_the_closed_form(slide, fall):
    """Per expert-like state the exact solution's random share is p e^{γΔ} / (p e^{γΔ} + 1 − p),
    and the total random mass is the sum of those shares plus the slides' mass."""
    a = tb.random_action_anchor(slide=slide, fall=fall)
    sol = _solve(a)
    assert tb.bellman_flow_violation(a.aug, sol.occupancy) < 1e-8
    m = tb.random_action_masses(a, sol.occupancy, horizon=slide)
    p = np.array([_offline_share(a, s) for s in a.expert_like])
    closed = tb.random_share(p, tb.value_gap(a, sol.value), a.aug.gamma)
    np.testing.assert_allclose(m["random_share"], closed, rtol=0, atol=1e-8)
    d = sol.occupancy[:-1] / sol.occupancy[:-1].sum()
    like = d[a.expert_like].sum(1)
    slides = np.ones(d.shape[0], dtype=bool)
    slides[a.expert_like] = False
    total = (like * closed).sum() + d[slides].sum()
    assert m["random"] == pytest.approx(total, abs=1e-8)


def test_aliased_random_actions_keep_the_offline_share():
    """Without falls nothing in Π(s) separates D_O from the expert: η ≡ 1 and the random mass
    is D_O's, p = 0.36. With slips that fall soon only the slips lose their weight: the aliased
    random actions keep ≈ p(1 − fall) / (1 − p fall) of every expert-like state, far above the
    0.02 target."""
    a = tb.random_action_anchor(slide=3, fall=0.0)
    sol = _solve(a)
    np.testing.assert_allclose(sol.eta[a.d_o > 0], 1.0, atol=0.02)  # D_O's rows are rounded
    m = tb.random_action_masses(a, sol.occupancy)
    assert m["random"] == pytest.approx(0.36, abs=0.005)
    assert m["expert_like"] == pytest.approx(1.0)

    a = tb.random_action_anchor(slide=3, fall=0.5)
    sol = _solve(a)
    m = tb.random_action_masses(a, sol.occupancy, horizon=3)
    gap = tb.value_gap(a, sol.value)
    aliased = a.p * (1 - a.fall) / (1 - a.p * a.fall)  # 0.2195: the non-slipping share
    assert m["random"] > 0.15 > 0.02
    assert m["random"] == pytest.approx(aliased * m["expert_like"], rel=0.1)
    assert m["before_fall"] < 1e-3 and _slip_ratio(a, sol) < 1e-6
    # the aliased action's gap is ≈ 0 against −18 for the slip, so the soft Δ is
    # γΔ ≈ log(1 − fall) + γΔ_aliased
    assert abs(_aliased_gap(a, sol)) < 0.15 and _slip_gap(a, sol) < -15.0
    assert np.all(np.abs(a.aug.gamma * gap - np.log(1 - a.fall)) < 0.15)

    # a state discriminator reading the whole state tells the aliased states apart
    full = tb.exact_dual(a.aug, tb.smodice_reward(a.expert_states, a.d_o), a.d_o, "kl")
    assert tb.random_action_masses(a, full.occupancy)["random"] < 1e-4


@pytest.mark.parametrize("gamma", [0.8, 0.9])
def test_a_fall_k_steps_later_costs_gamma_to_the_k(gamma):
    """The slip's value gap shrinks by γ per step of slide (Δ_slip(k) ≈ γ^{k−1} Δ_slip(1)),
    so its weight e^{γΔ_slip} against the expert action rises monotonically with the slide's
    length: ≈ 0 while the fall is within a few horizons 1/(1 − γ), back toward D_O's share
    beyond."""
    slides = SLIDES if gamma == 0.9 else (1, 2, 3, 6, 12, 24)
    sols = [(a, _solve(a)) for a in (tb.random_action_anchor(slide=k, gamma=gamma) for k in slides)]
    gaps = np.array([_slip_gap(a, s) for a, s in sols])
    ratios = np.array([_slip_ratio(a, s) for a, s in sols])
    before = np.array(
        [
            tb.random_action_masses(a, s.occupancy, horizon=k)["before_fall"]
            for (a, s), k in zip(sols, slides, strict=True)
        ]
    )
    assert np.all(gaps < 0)
    # the γ^{k−1} law while the fall dominates Δ (|Δ| > 1; beyond it Δ is the aliased offset)
    law = gamma ** (np.array(slides) - 1.0)
    near = law * abs(gaps[0]) > 1.0
    assert near.sum() >= 5
    np.testing.assert_allclose(gaps[near] / gaps[0], law[near], rtol=0.02)
    np.testing.assert_allclose(ratios, np.exp(gamma * gaps), rtol=1e-6)
    assert np.all(np.diff(ratios) > 0) and np.all(np.diff(before) >= -1e-6)
    short = np.array(slides) < 1.0 / (1.0 - gamma)  # a fall within one horizon
    assert np.all(ratios[short] < 1e-3) and np.all(before[short] < 2e-3)
    if gamma == 0.9:
        assert ratios[-1] > 0.8 and before[-1] > 0.5  # k = 48: the fall is out of reach


def test_only_sure_falls_push_the_random_mass_under_two_percent():
    """Sweep the share of slips: the random mass falls monotonically, following the aliased
    actions' closed form, and drops under 0.02 only when every random action falls soon."""
    falls = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)
    masses = []
    for fall in falls:
        a = tb.random_action_anchor(slide=3, fall=fall)
        masses.append(tb.random_action_masses(a, _solve(a).occupancy)["random"])
    masses = np.array(masses)
    assert np.all(np.diff(masses) < 0)
    p = 0.36
    aliased = p * (1 - np.array(falls)) / (1 - p * np.array(falls))
    np.testing.assert_allclose(masses, aliased, atol=0.025)
    assert np.all(masses[:-1] > 0.02) and masses[-1] < 1e-4


def test_at_the_recipes_discount_a_fall_25_steps_later_is_out_of_the_weights():
    """γ = 0.99 (the recipes' default): a slip that falls 25 transitions later keeps
    ~1e-9 of the expert action's weight, the aliased random actions their offline share."""
    a = tb.random_action_anchor(slide=25, fall=0.5, gamma=0.99, rows=4000)
    sol = _solve(a)
    m = tb.random_action_masses(a, sol.occupancy)
    assert _slip_ratio(a, sol) < 1e-6 and m["before_fall"] < 1e-4
    assert m["random"] == pytest.approx(0.20, abs=0.01)


def _fitted_smodice_masses(slide: int, fall: float) -> tuple[dict, dict]:
    """The exact solution's masses and those of SMODICELoss fitted on the anchor's data
    (add_absorbing_states of the tabular rows)."""
    torch.manual_seed(0)
    a = tb.random_action_anchor(slide=slide, fall=fall)
    exact = tb.random_action_masses(a, _solve(a).occupancy, horizon=slide)
    td = tb.absorbing_transitions_tensordict(a.mdp, a.counts, reward=a.reward)
    loss = SMODICELoss(tb.tabular_value_network(td), gamma=a.aug.gamma)
    tb.fit_values(loss, td, steps=1000, lr=0.3)
    got = tb.random_action_masses(
        a, tb.aggregate_occupancy(a.aug, td, loss.importance_weights(td)), horizon=slide
    )
    return exact, got


@pytest.mark.parametrize(("slide", "fall"), [(3, 0.5), (24, 0.5), (1, 0.0)])
def test_smodice_loss_reaches_the_exact_masses(slide, fall):
    """SMODICELoss on the anchor's data (add_absorbing_states of the tabular rows) reaches the
    exact solution's random, before-fall and absorbing masses within 0.01."""
    exact, got = _fitted_smodice_masses(slide, fall)
    for key in ("random", "before_fall", "absorbing", "expert_like"):
        assert got[key] == pytest.approx(exact[key], abs=0.01), key
    np.testing.assert_allclose(got["random_share"], exact["random_share"], atol=0.01)


def _doi_skill_masses(lam: float, alpha: float):
    """Exact and fitted random mass of two DOI skills on the anchor (slide 3, fall 0.5), the
    skill discriminator fixed: skill 0 on the aliased states a random action reaches, skill 1 on
    the expert loop; λ fixed, V_z fitted. Returns (expert's, [(exact, fitted, TV)], φ)."""
    a = tb.random_action_anchor(slide=3, fall=0.5)
    td = tb.absorbing_transitions_tensordict(a.mdp, a.counts)
    problem = tb.doi_problem(a.aug, td, a.expert_states, a.projection)
    n = len(a.expert_like) // 2
    loss = tb.tabular_doi_loss(
        problem, 2, seed=0, epsilon=1.0, diversity_scale=alpha, fixed_multiplier=[lam, lam]
    )
    with torch.no_grad():
        w = loss.discriminator_loss.discriminator_params["module", "net", "weight"]
        w.zero_()
        w[0, n : 2 * n] = 3.0  # A_i: q(0|s) high where the aliased random actions lead
        w[1, :n] = 3.0  # E_i
        reward = loss._residual(td)[3]  # [B, Z], constant in V
    tb.fit_values(loss, td, steps=1000, lr=0.3)
    eta = loss.skill_weights(td)
    out = []
    for z in range(2):
        exact = tb.exact_dual(a.aug, tb.pair_table(a.aug, td, reward[:, z]), problem.d_o, "kl")
        got = tb.aggregate_occupancy(a.aug, td, eta[:, z])
        out.append(
            (
                tb.random_action_masses(a, exact.occupancy)["random"],
                tb.random_action_masses(a, got)["random"],
                tb.total_variation(got, exact.occupancy),
            )
        )
    expert = tb.random_action_masses(a, problem.expert.occupancy)["random"]
    return expert, out, loss.kl_estimates(td).numpy()


@pytest.mark.parametrize(("lam", "alpha"), [(0.6, 1.0), (0.9, 10.0)])
def test_a_skill_can_hold_more_random_mass_than_the_expert_weights(lam, alpha):
    """With a KL budget above 0 (φ_z > 0) a skill whose discriminator region holds the states
    the aliased random actions reach puts more of its mass on random actions than η_Ẽ does;
    DOILoss's value phase reaches the exact masses (within 0.01, TV < 0.02)."""
    expert, skills, phi = _doi_skill_masses(lam, alpha)
    assert expert == pytest.approx(0.20, abs=0.01)
    (exact0, got0, tv0), (exact1, got1, tv1) = skills
    assert phi[0] > 0.005
    assert exact0 > expert + 0.04 and exact1 < expert
    assert got0 == pytest.approx(exact0, abs=0.01) and got1 == pytest.approx(exact1, abs=0.01)
    assert tv0 < 0.02 and tv1 < 0.02


def main() -> None:  # pragma: no cover - prints the numbers quoted in docs/algorithm.md
    torch.set_num_threads(1)
    print("slide k, fall: exact random / before-fall(<=k) / expert-like, slip weight, Δ_slip")
    for k in SLIDES:
        a = tb.random_action_anchor(slide=k, fall=0.5)
        sol = _solve(a)
        m = tb.random_action_masses(a, sol.occupancy, horizon=k)
        print(
            f"  k={k:2d} fall=0.5  random {m['random']:.4f}  before_fall {m['before_fall']:.4f}"
            f"  expert_like {m['expert_like']:.4f}  η_slip/η_expert {_slip_ratio(a, sol):.2e}"
            f"  Δ_slip {_slip_gap(a, sol):7.3f}  Δ_aliased {_aliased_gap(a, sol):.3f}"
            f"  Δ (soft) {tb.value_gap(a, sol.value)[0]:.3f}"
        )
    a = tb.random_action_anchor(slide=25, fall=0.5, gamma=0.99, rows=4000)
    sol = _solve(a)
    m = tb.random_action_masses(a, sol.occupancy)
    print(
        f"γ=0.99 k=25 fall=0.5: random {m['random']:.4f}  before_fall(<=25) "
        f"{m['before_fall']:.2e}  η_slip/η_expert {_slip_ratio(a, sol):.2e}"
    )
    print("fall sweep (slide 3): exact random mass, closed form p(1-q)/(1-pq)")
    for fall in (0.0, 0.25, 0.5, 0.75, 0.9, 1.0):
        a = tb.random_action_anchor(slide=3, fall=fall)
        m = tb.random_action_masses(a, _solve(a).occupancy)
        aliased = 0.36 * (1 - fall) / (1 - 0.36 * fall)
        print(f"  fall={fall:.2f}  random {m['random']:.4f}  p(1-q)/(1-pq) {aliased:.4f}")
    a = tb.random_action_anchor(slide=3, fall=0.5)
    full = tb.exact_dual(a.aug, tb.smodice_reward(a.expert_states, a.d_o), a.d_o, "kl")
    m = tb.random_action_masses(a, full.occupancy)
    print(f"full-state c(s), slide 3, fall 0.5: random {m['random']:.2e}")
    print("SMODICELoss fitted vs exact (random, before_fall, absorbing)")
    for k, fall in ((3, 0.5), (24, 0.5), (1, 0.0)):
        ex, got = _fitted_smodice_masses(k, fall)
        print(
            f"  k={k:2d} fall={fall}: "
            + "  ".join(f"{x} {ex[x]:.4f}/{got[x]:.4f}" for x in ("random", "before_fall"))
            + f"  absorbing {ex['absorbing']:.4f}/{got['absorbing']:.4f}"
        )
    print("DOI value phase (slide 3, fall 0.5), random mass: η_Ẽ, skill exact/fitted, φ")
    for lam, alpha in ((0.6, 1.0), (0.9, 10.0)):
        expert, skills, phi = _doi_skill_masses(lam, alpha)
        print(
            f"  λ={lam} α={alpha}: η_Ẽ {expert:.4f}  "
            + "  ".join(
                f"skill {z} {e:.4f}/{g:.4f} (TV {tv:.4f})" for z, (e, g, tv) in enumerate(skills)
            )
            + f"  φ {np.round(phi, 4)}"
        )


if __name__ == "__main__":
    main()
