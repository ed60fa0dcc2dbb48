"""Exact tabular reference for the DICE-family duals (the anchor the neural losses are tested on).

A deterministic tabular MDP is small enough to solve the SMODICE / DOI dual *exactly* (a convex
program over one value per state), so a loss trained by gradient descent on the full batch of
transitions (:func:`transitions_tensordict`) can be compared with the true optimum.

Notation (paper §2-3). The normalised discounted occupancy of a policy π is
``d(s, a) = (1-γ) Σ_t γ^t Pr[s_t = s, a_t = a]``. It satisfies the Bellman flow constraints

    Σ_a d(s, a) = (1-γ) μ0(s) + γ Σ_{s', a'} 1[next(s', a') = s] (1 - terminal(s', a')) d(s', a')

A terminal pair (s', a') sends its mass out of the MDP (no flow back, value 0): with terminal
pairs in d_O's support the KL dual below has no minimiser. :func:`absorbing_mdp` builds the
augmented MDP instead, where every terminal pair leads to an extra absorbing state s_abs that
loops on itself; it has no terminal pair, so its dual has an exact solution, and
:func:`absorbing_transitions_tensordict` gives its data as
:func:`doi_torchrl.data.add_absorbing_states` of the MDP's transitions.

The dual of ``max_d E_d[R] - D_f(d || d_O)`` subject to the flow constraints (eq. 11 for KL) is

    min_V (1-γ) E_{μ0}[V(s0)] + log E_{d_O}[exp(e)]          (KL)
    min_V (1-γ) E_{μ0}[V(s0)] + E_{d_O}[f*(e)]               (χ², f*(y) = ½ relu(y+1)² - ½)

with ``e(s, a) = R(s, a) + γ (1 - terminal(s, a)) V(next(s, a)) - V(s)``; the primal ratios
(eq. 12) are ``η = exp(e) / E_{d_O}[exp(e)]`` (KL) or ``η = relu(e + 1)`` (χ²) and the optimal
occupancy is ``d = η · d_O``.

:func:`exact_dual` needs scipy, which the ``tabular`` extra installs
(``pip install doi-torchrl[tabular]``); the rest of the module does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

__all__ = [
    "DEFAULT_LOG_RATIO_FLOOR",
    "DOIProblem",
    "absorbing_counts",
    "absorbing_mdp",
    "absorbing_transitions_tensordict",
    "doi_problem",
    "falling_chain_mdp",
    "transitions_into_absorbing",
    "ExactSolution",
    "FullBatchSampler",
    "TabularMDP",
    "aggregate_occupancy",
    "bellman_flow_violation",
    "chain_mdp",
    "deterministic_policy",
    "empirical_distribution",
    "exact_dual",
    "grid_mdp",
    "initial_state_counts",
    "branch_mass",
    "multimodal_branch_policies",
    "multimodal_doi_problem",
    "multimodal_expert",
    "multimodal_expert_policy",
    "multimodal_mdp",
    "fit_values",
    "pair_table",
    "policy_occupancy",
    "run_tabular_doi",
    "smodice_reward",
    "state_marginal",
    "tabular_doi_loss",
    "tabular_value_network",
    "total_variation",
    "transitions_tensordict",
    "ANCHOR_ACTIONS",
    "EXPERT_ACTION",
    "NO_DATA",
    "RANDOM_ACTION",
    "RandomActionAnchor",
    "projected_smodice_reward",
    "random_action_anchor",
    "random_action_masses",
    "random_share",
    "value_gap",
]

#: Reward given by :func:`smodice_reward` where the expert never goes (``log 0`` made finite),
#: and the lower clip of every other log ratio. ``exp(-20) ≈ 2e-9``.
DEFAULT_LOG_RATIO_FLOOR = -20.0


@dataclass
class TabularMDP:
    """A finite MDP with deterministic transitions.

    Attributes:
        next_state: ``[S, A]`` int, the state reached by taking action ``a`` in state ``s``.
        initial_distribution: ``[S]`` μ0, non-negative, sums to 1.
        gamma: discount γ in (0, 1).
        terminal: ``[S, A]`` bool or ``None`` (no terminal pair). A terminal pair ends the
            episode: its mass leaves the MDP (value 0); :func:`absorbing_mdp` redirects it
            into an absorbing state of an augmented MDP instead.
        mode: ``[S]`` int or ``None``; for :func:`multimodal_mdp` the branch of each state
            (``-1`` for the shared start state). Only metadata.
    """

    next_state: np.ndarray
    initial_distribution: np.ndarray
    gamma: float
    terminal: np.ndarray | None = None
    mode: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.next_state = np.asarray(self.next_state, dtype=np.int64)
        self.initial_distribution = np.asarray(self.initial_distribution, dtype=np.float64)
        if self.next_state.ndim != 2:
            raise ValueError(f"TabularMDP.next_state must be [S, A], got {self.next_state.shape}")
        s, _ = self.next_state.shape
        if self.next_state.min() < 0 or self.next_state.max() >= s:
            raise ValueError("TabularMDP.next_state holds a state index outside [0, S)")
        if self.initial_distribution.shape != (s,):
            raise ValueError(
                f"TabularMDP.initial_distribution must be [{s}], "
                f"got {self.initial_distribution.shape}"
            )
        if (self.initial_distribution < 0).any() or not math.isclose(
            self.initial_distribution.sum(), 1.0, rel_tol=0, abs_tol=1e-9
        ):
            raise ValueError("TabularMDP.initial_distribution must be non-negative and sum to 1")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"TabularMDP.gamma must lie in (0, 1), got {self.gamma}")
        if self.terminal is not None:
            self.terminal = np.asarray(self.terminal, dtype=bool)
            if self.terminal.shape != self.next_state.shape:
                raise ValueError(
                    f"TabularMDP.terminal must be {self.next_state.shape}, "
                    f"got {self.terminal.shape}"
                )

    @property
    def num_states(self) -> int:
        return int(self.next_state.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.next_state.shape[1])

    @property
    def terminal_mask(self) -> np.ndarray:
        """``[S, A]`` bool, all ``False`` when :attr:`terminal` is ``None``."""
        if self.terminal is None:
            return np.zeros(self.next_state.shape, dtype=bool)
        return self.terminal

    def flow_matrix(self) -> np.ndarray:
        """``B [S·A, S]`` with ``e = R + B V`` (row-major (s, a) order).

        ``B[(s,a), s'] = γ (1 - terminal(s,a)) 1[next(s,a) = s'] - 1[s = s']``. The flow
        constraints read ``(1-γ) μ0 + Bᵀ d = 0``.
        """
        s, a = self.next_state.shape
        b = np.zeros((s * a, s))
        rows = np.arange(s * a)
        not_term = 1.0 - self.terminal_mask.reshape(-1).astype(np.float64)
        np.add.at(b, (rows, self.next_state.reshape(-1)), self.gamma * not_term)
        np.add.at(b, (rows, np.repeat(np.arange(s), a)), -1.0)
        return b


@dataclass
class ExactSolution:
    """Output of :func:`exact_dual`.

    Attributes:
        value: ``[S]`` the optimal V. For KL it is pinned so that ``log E_{d_O} exp(e) = 0``
            (the KL dual without terminal pairs is invariant to ``V → V + c``), so
            ``eta == exp(e)``; for χ² the optimum is unique on visited states.
        eta: ``[S, A]`` primal ratios η (0 outside the support of d_O).
        occupancy: ``[S, A]`` optimal occupancy ``η · d_O``.
        objective: the dual objective at the optimum (= ``max_d E_d[R] - D_f(d||d_O)``).
    """

    value: np.ndarray
    eta: np.ndarray
    occupancy: np.ndarray
    objective: float


def chain_mdp(
    num_states: int = 5, gamma: float = 0.9, *, terminal_at_end: bool = False
) -> TabularMDP:
    """A chain ``0 - 1 - ... - S-1``: action 0 moves left, 1 right, 2 stays; starts in 0.

    Moves past an end bounce (stay). With ``terminal_at_end`` the pair (S-1, right) is terminal.
    """
    if num_states < 2:
        raise ValueError(f"chain_mdp needs num_states >= 2, got {num_states}")
    s = np.arange(num_states)
    next_state = np.stack([np.maximum(s - 1, 0), np.minimum(s + 1, num_states - 1), s], axis=1)
    mu0 = np.zeros(num_states)
    mu0[0] = 1.0
    terminal = None
    if terminal_at_end:
        terminal = np.zeros((num_states, 3), dtype=bool)
        terminal[-1, 1] = True
    return TabularMDP(next_state, mu0, gamma, terminal)


#: Action order of :func:`grid_mdp`.
GRID_ACTIONS = ("stay", "up", "down", "left", "right")


def grid_mdp(width: int = 3, height: int = 3, gamma: float = 0.9) -> TabularMDP:
    """A ``width × height`` grid; state ``x + width·y``; actions :data:`GRID_ACTIONS`.

    Moves into a wall stay in place; "up" increases y. Starts in the corner (0, 0).
    """
    if width < 1 or height < 1 or width * height < 2:
        raise ValueError(f"grid_mdp needs at least 2 cells, got {width}x{height}")
    n = width * height
    x, y = np.arange(n) % width, np.arange(n) // width
    moves = [(0, 0), (0, 1), (0, -1), (-1, 0), (1, 0)]
    next_state = np.stack(
        [
            np.clip(x + dx, 0, width - 1) + width * np.clip(y + dy, 0, height - 1)
            for dx, dy in moves
        ],
        axis=1,
    )
    mu0 = np.zeros(n)
    mu0[0] = 1.0
    return TabularMDP(next_state, mu0, gamma)


def multimodal_mdp(num_modes: int = 3, length: int = 3, gamma: float = 0.9) -> TabularMDP:
    """A start state branching into ``num_modes`` equivalent, disjoint loops.

    State 0 is the start (μ0 = δ_0); branch ``k`` holds states ``1 + k·length … (k+1)·length``,
    a loop. Actions: ``A = max(num_modes, 2)``. In the start state action ``k`` enters branch
    ``k`` (``k mod num_modes``); in a branch state action 0 advances along the loop (the last
    state returns to the branch's first) and every other action stays. Branches never meet, so
    an expert mixing them uniformly has ``num_modes`` equivalent modes
    (:func:`multimodal_expert`). ``mode`` labels each state's branch (-1 for the start).
    """
    if num_modes < 1 or length < 1:
        raise ValueError(f"multimodal_mdp needs num_modes, length >= 1, got {num_modes}, {length}")
    n_actions = max(num_modes, 2)
    n = 1 + num_modes * length
    next_state = np.zeros((n, n_actions), dtype=np.int64)
    mode = np.full(n, -1, dtype=np.int64)
    next_state[0] = 1 + length * (np.arange(n_actions) % num_modes)
    for k in range(num_modes):
        for i in range(length):
            s = 1 + k * length + i
            mode[s] = k
            next_state[s, :] = s
            next_state[s, 0] = 1 + k * length + (i + 1) % length
    mu0 = np.zeros(n)
    mu0[0] = 1.0
    return TabularMDP(next_state, mu0, gamma, mode=mode)


def _num_modes(mdp: TabularMDP) -> int:
    if mdp.mode is None:
        raise ValueError("expected an MDP built by multimodal_mdp (its `mode` labels are None)")
    return int(mdp.mode.max()) + 1


def multimodal_branch_policies(mdp: TabularMDP) -> np.ndarray:
    """``[K, S, A]``: policy k enters branch k from the start and then advances along the loop."""
    k = _num_modes(mdp)
    pol = np.zeros((k, mdp.num_states, mdp.num_actions))
    pol[:, 1:, 0] = 1.0
    pol[np.arange(k), 0, np.arange(k)] = 1.0
    return pol


def multimodal_expert_policy(mdp: TabularMDP) -> np.ndarray:
    """``[S, A]``: the uniform mixture of the branch policies (uniform branch choice at the start).

    Only the start state is shared, and it is visited once, so the expert's occupancy is exactly
    the uniform mixture of the branch occupancies.
    """
    return multimodal_branch_policies(mdp).mean(0)


def multimodal_expert(mdp: TabularMDP) -> np.ndarray:
    """The expert state occupancy ``d_E [S]`` of :func:`multimodal_expert_policy`."""
    return state_marginal(policy_occupancy(mdp, multimodal_expert_policy(mdp)))


def deterministic_policy(mdp: TabularMDP, actions: np.ndarray) -> np.ndarray:
    """``[S, A]`` one-hot policy from ``actions [S]`` (one action index per state)."""
    actions = np.asarray(actions, dtype=np.int64)
    if actions.shape != (mdp.num_states,):
        raise ValueError(f"actions must be [{mdp.num_states}], got {actions.shape}")
    pol = np.zeros((mdp.num_states, mdp.num_actions))
    pol[np.arange(mdp.num_states), actions] = 1.0
    return pol


def state_marginal(d: np.ndarray) -> np.ndarray:
    """``Σ_a d(s, a)``: ``[S, A] → [S]``."""
    return np.asarray(d).sum(axis=-1)


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    """``½ Σ |p - q|`` over all entries."""
    return 0.5 * float(np.abs(np.asarray(p) - np.asarray(q)).sum())


def policy_occupancy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """Exact normalised occupancy ``d^π [S, A]`` by one linear solve.

    ``ρ = (1-γ) μ0 + γ P_πᵀ ρ`` with ``P_π[s, s'] = Σ_a π(a|s)(1 - terminal(s,a)) 1[next = s']``,
    then ``d(s, a) = ρ(s) π(a|s)``. With terminal pairs the total mass is below 1.
    """
    policy = np.asarray(policy, dtype=np.float64)
    s, a = mdp.num_states, mdp.num_actions
    if policy.shape != (s, a):
        raise ValueError(f"policy must be [{s}, {a}], got {policy.shape}")
    if (policy < 0).any() or not np.allclose(policy.sum(1), 1.0, atol=1e-9):
        raise ValueError("policy rows must be non-negative and sum to 1")
    p = np.zeros((s, s))
    w = policy * (1.0 - mdp.terminal_mask)
    np.add.at(p, (np.repeat(np.arange(s), a), mdp.next_state.reshape(-1)), w.reshape(-1))
    rho = np.linalg.solve(np.eye(s) - mdp.gamma * p.T, (1.0 - mdp.gamma) * mdp.initial_distribution)
    return rho[:, None] * policy


def bellman_flow_violation(mdp: TabularMDP, d: np.ndarray) -> float:
    """Max over states of ``|Σ_a d(s,a) - (1-γ) μ0(s) - γ Σ 1[next(s',a')=s](1-term) d(s',a')|``.

    Terminal pairs carry no flow (their mass leaves the MDP).
    """
    d = np.asarray(d, dtype=np.float64)
    if d.shape != mdp.next_state.shape:
        raise ValueError(f"occupancy must be {mdp.next_state.shape}, got {d.shape}")
    residual = (1.0 - mdp.gamma) * mdp.initial_distribution + mdp.flow_matrix().T @ d.reshape(-1)
    return float(np.abs(residual).max())


def empirical_distribution(counts: np.ndarray) -> np.ndarray:
    """``counts / Σ counts`` as float64 (the d_O of :func:`transitions_tensordict`)."""
    counts = np.asarray(counts, dtype=np.float64)
    total = counts.sum()
    if (counts < 0).any() or total <= 0:
        raise ValueError("counts must be non-negative with a positive total")
    return counts / total


def smodice_reward(
    d_e_states: np.ndarray, d_o: np.ndarray, floor: float = DEFAULT_LOG_RATIO_FLOOR
) -> np.ndarray:
    """SMODICE's reward ``R(s, a) = log d_E(s) / d_O(s)`` broadcast to ``[S, A]``.

    ``d_O(s) = Σ_a d_O(s, a)``. Where ``d_E(s) = 0`` (or d_O(s) = 0, a state absent from the
    data) the reward is ``floor`` (default :data:`DEFAULT_LOG_RATIO_FLOOR` = −20, a finite
    stand-in for ``log 0``); every other ratio is clipped below at ``floor`` too. An expert state
    missing from d_O breaks expert coverage (Assumption 2.1) and raises ``ValueError``.
    """
    d_e = np.asarray(d_e_states, dtype=np.float64)
    d_o = np.asarray(d_o, dtype=np.float64)
    if d_o.ndim != 2 or d_e.shape != (d_o.shape[0],):
        raise ValueError(f"expected d_E [S] and d_O [S, A], got {d_e.shape} and {d_o.shape}")
    d_o_s = d_o.sum(1)
    if ((d_e > 0) & (d_o_s <= 0)).any():
        raise ValueError("expert coverage violated: d_E(s) > 0 where d_O(s) = 0 (Assumption 2.1)")
    ok = (d_e > 0) & (d_o_s > 0)
    r = np.full(d_e.shape, float(floor))
    r[ok] = np.maximum(np.log(d_e[ok]) - np.log(d_o_s[ok]), floor)
    return np.repeat(r[:, None], d_o.shape[1], axis=1)


def _scipy():
    """``(scipy.optimize, scipy.special.logsumexp)``, or an ``ImportError`` saying how to get
    them."""
    try:
        from scipy import optimize
        from scipy.special import logsumexp
    except ImportError as err:
        raise ImportError(
            "support.tabular.exact_dual needs scipy, which is not installed: "
            "pip install doi-torchrl[tabular]  (or pip install 'scipy>=1.11')"
        ) from err
    return optimize, logsumexp


def _newton_polish(fun, x: np.ndarray, hess, iters: int = 50) -> np.ndarray:
    """Damped (semi-smooth) Newton steps with a least-squares solve and backtracking."""
    f, g = fun(x)
    for _ in range(iters):
        if np.abs(g).max() < 1e-13:
            break
        step = -np.linalg.lstsq(hess(x), g, rcond=1e-12)[0]
        t = 1.0
        while t > 1e-8:
            f_new, g_new = fun(x + t * step)
            if f_new <= f + 1e-4 * t * float(g @ step) or f_new <= f:
                break
            t *= 0.5
        else:
            break
        x, f, g = x + t * step, f_new, g_new
    return x


def exact_dual(
    mdp: TabularMDP,
    reward: np.ndarray,
    offline_distribution: np.ndarray,
    divergence: str = "kl",
) -> ExactSolution:
    """Solve the SMODICE dual exactly (module docstring; paper eq. 11-12 for KL).

    L-BFGS-B with the analytic gradient, then Newton polishing (the Hessian is
    ``Bᵀ diag(·) B``), to a gradient norm ~1e-12. Only pairs in the support of
    ``offline_distribution`` enter the expectation (η = 0 elsewhere).

    For KL the log-form dual has no minimiser when a terminal pair has d_O mass (shifting V up
    always lowers it while the terminal mass tends to 0); that case raises ``ValueError``:
    solve the augmented MDP (:func:`absorbing_mdp`) instead.
    """
    if divergence not in ("kl", "chi2"):
        raise ValueError(f"divergence must be 'kl' or 'chi2', got {divergence!r}")
    optimize, logsumexp = _scipy()
    shape = mdp.next_state.shape
    reward = np.asarray(reward, dtype=np.float64)
    d_o = np.asarray(offline_distribution, dtype=np.float64)
    if reward.shape != shape or d_o.shape != shape:
        raise ValueError(f"reward and offline_distribution must be {shape}")
    if not np.isfinite(reward).all():
        raise ValueError("reward must be finite (use a floor, see smodice_reward)")
    if (d_o < 0).any() or d_o.sum() <= 0:
        raise ValueError("offline_distribution must be non-negative with positive mass")
    d_o = d_o / d_o.sum()
    supp = d_o.reshape(-1) > 0
    if divergence == "kl" and (mdp.terminal_mask.reshape(-1) & supp).any():
        raise ValueError(
            "exact_dual: the KL dual has no minimiser with terminal pairs in d_O's support; "
            "solve absorbing_mdp(mdp) on absorbing_transitions_tensordict's data instead"
        )
    b = mdp.flow_matrix()[supp]
    r = reward.reshape(-1)[supp]
    w = d_o.reshape(-1)[supp]
    log_w = np.log(w)
    c0 = (1.0 - mdp.gamma) * mdp.initial_distribution
    gamma = mdp.gamma

    if divergence == "kl":

        def fun(v):
            e = r + b @ v
            lz = logsumexp(e + log_w)
            p = np.exp(e + log_w - lz)
            return c0 @ v + lz, c0 + b.T @ p

        def hess(v):
            e = r + b @ v
            p = np.exp(e + log_w - logsumexp(e + log_w))
            bp = b.T @ p
            return (b.T * p) @ b - np.outer(bp, bp)

    else:

        def fun(v):
            e = r + b @ v
            eta = np.maximum(e + 1.0, 0.0)
            return c0 @ v + w @ (0.5 * eta**2 - 0.5), c0 + b.T @ (w * eta)

        def hess(v):
            act = (r + b @ v) > -1.0
            return (b.T * (w * act)) @ b

    v0 = np.zeros(mdp.num_states)
    res = optimize.minimize(
        fun,
        v0,
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": 20000, "ftol": 1e-15, "gtol": 1e-12, "maxcor": 50},
    )
    v = _newton_polish(fun, res.x, hess)
    e = r + b @ v
    if divergence == "kl":
        lz = logsumexp(e + log_w)
        # Pin V: a shift by c changes log E exp(e) by -(1-γ)c (no terminal pairs here).
        v = v + lz / (1.0 - gamma)
        e = r + b @ v
        eta_s = np.exp(e)
    else:
        eta_s = np.maximum(e + 1.0, 0.0)
    objective = float(fun(v)[0])
    eta = np.zeros(shape[0] * shape[1])
    eta[supp] = eta_s
    eta = eta.reshape(shape)
    return ExactSolution(value=v, eta=eta, occupancy=eta * d_o, objective=objective)


def initial_state_counts(mdp: TabularMDP, n: int) -> np.ndarray:
    """``[S]`` integer counts summing to ``n`` proportional to μ0 (largest-remainder rounding).

    Exact whenever ``n · μ0`` is integral (e.g. μ0 = δ_s); otherwise each count is off by < 1.
    """
    raw = mdp.initial_distribution * n
    counts = np.floor(raw + 1e-9).astype(np.int64)
    short = n - int(counts.sum())
    if short > 0:
        order = np.argsort(-(raw - counts), kind="stable")
        counts[order[:short]] += 1
    return counts


def transitions_tensordict(
    mdp: TabularMDP,
    counts: np.ndarray | None = None,
    *,
    reward: np.ndarray | None = None,
    device: torch.device | str | None = None,
) -> TensorDict:
    """All transitions of ``mdp`` as one TorchRL-layout batch ``[N]`` (full-batch training).

    One row per pair (s, a), repeated ``counts[s, a]`` times (default: each pair once, i.e. a
    uniform d_O; :func:`empirical_distribution` gives d_O from ``counts``). Keys:
    ``"observation"`` one-hot float ``[N, S]``, ``"action"`` one-hot float ``[N, A]``,
    ``"state"``/``"action_index"`` int64 ``[N]``, ``("next", "observation" | "state")``,
    ``("next", "terminated" | "done" | "truncated")`` bool ``[N, 1]`` (done = terminated;
    truncated all False), ``("next", "reward")`` float ``[N, 1]`` when ``reward [S, A]`` is given,
    and ``"initial"`` (batch ``[N]``) with ``"observation"``/``"state"`` of initial states in
    proportion to μ0 (:func:`initial_state_counts`: exact when ``N μ0`` is integral).
    """
    s_n, a_n = mdp.num_states, mdp.num_actions
    if counts is None:
        counts = np.ones((s_n, a_n), dtype=np.int64)
    counts = np.asarray(counts)
    if counts.shape != (s_n, a_n):
        raise ValueError(f"counts must be [{s_n}, {a_n}], got {counts.shape}")
    if (counts < 0).any() or not np.all(counts == np.round(counts)) or counts.sum() <= 0:
        raise ValueError("counts must be non-negative integers with a positive total")
    counts = counts.astype(np.int64)
    flat = np.repeat(np.arange(s_n * a_n), counts.reshape(-1))
    n = flat.shape[0]
    state = torch.as_tensor(flat // a_n, dtype=torch.int64)
    action = torch.as_tensor(flat % a_n, dtype=torch.int64)
    nxt = torch.as_tensor(mdp.next_state, dtype=torch.int64)[state, action]
    term = torch.as_tensor(mdp.terminal_mask)[state, action].unsqueeze(-1)
    init_state = torch.as_tensor(
        np.repeat(np.arange(s_n), initial_state_counts(mdp, n)), dtype=torch.int64
    )

    def one_hot(i: torch.Tensor, k: int) -> torch.Tensor:
        return torch.nn.functional.one_hot(i, k).to(torch.get_default_dtype())

    next_td = {
        "observation": one_hot(nxt, s_n),
        "state": nxt,
        "terminated": term,
        "done": term.clone(),
        "truncated": torch.zeros_like(term),
    }
    if reward is not None:
        reward = np.asarray(reward, dtype=np.float64)
        if reward.shape != (s_n, a_n):
            raise ValueError(f"reward must be [{s_n}, {a_n}], got {reward.shape}")
        r = torch.as_tensor(reward, dtype=torch.get_default_dtype())
        next_td["reward"] = r[state, action].unsqueeze(-1)
    td = TensorDict(
        {
            "observation": one_hot(state, s_n),
            "action": one_hot(action, a_n),
            "state": state,
            "action_index": action,
            "next": TensorDict(next_td, batch_size=[n]),
            "initial": TensorDict(
                {"observation": one_hot(init_state, s_n), "state": init_state}, batch_size=[n]
            ),
        },
        batch_size=[n],
    )
    return td.to(device) if device is not None else td


def aggregate_occupancy(
    mdp: TabularMDP,
    td: TensorDict,
    weights: torch.Tensor | np.ndarray,
    *,
    normalize: bool = False,
) -> np.ndarray:
    """Occupancy ``[S, A]`` implied by per-row weights η on a :func:`transitions_tensordict` batch.

    ``d(s, a) = Σ_{rows of (s, a)} η / N`` (= η · d_O for weights constant per pair). With
    self-normalised weights (mean 1) it sums to 1; ``normalize=True`` divides by the total.
    """
    w = torch.as_tensor(weights).detach().reshape(-1).double().cpu()
    if w.shape[0] != td.shape[0]:
        raise ValueError(f"weights have {w.shape[0]} rows, the batch {td.shape[0]}")
    idx = (td["state"] * mdp.num_actions + td["action_index"]).cpu()
    d = torch.zeros(mdp.num_states * mdp.num_actions, dtype=torch.float64)
    d.index_add_(0, idx, w)
    d = d.numpy().reshape(mdp.num_states, mdp.num_actions) / w.shape[0]
    if normalize:
        d = d / d.sum()
    return d


def pair_table(mdp: TabularMDP, td: TensorDict, values: torch.Tensor) -> np.ndarray:
    """``[S, A]`` table of a per-row quantity ``values`` ``[N]`` (e.g. a reward that is a
    function of the pair) over the rows of ``td`` (``"state"``, ``"action_index"``); pairs
    without rows are 0."""
    table = np.zeros(mdp.next_state.shape)
    v = torch.as_tensor(values).detach().reshape(-1).double().cpu().numpy()
    table[td["state"].cpu().numpy(), td["action_index"].cpu().numpy()] = v
    return table


def fit_values(loss, td: TensorDict, steps: int = 1500, lr: float = 0.1) -> None:
    """Full-batch Adam on the value loss alone (``loss_value``) of a
    :class:`~doi_torchrl.objectives.SMODICELoss` or :class:`~doi_torchrl.objectives.DOILoss`
    on ``td``: with a tabular V and everything else fixed this reaches the exact dual."""
    from doi_torchrl.objectives import DOILoss

    if isinstance(loss, DOILoss):
        params = loss.module_parameters()["value"]

        def value_loss():
            return loss.compute(td, ("value",))["loss_value"]

    else:
        params = list(loss.parameters())

        def value_loss():
            return loss(td)["loss_value"]

    opt = torch.optim.Adam(params, lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        value_loss().backward()
        opt.step()


# --------------------------------------------------------------------- absorbing states
def falling_chain_mdp(num_states: int = 4, gamma: float = 0.9) -> TabularMDP:
    """:func:`chain_mdp` with a fourth action, "fall", terminal in every state (a fall ends
    the episode wherever it happens). Actions: left, right, stay, fall; starts in 0."""
    chain = chain_mdp(num_states, gamma)
    s = np.arange(num_states)
    next_state = np.concatenate([chain.next_state, s[:, None]], axis=1)
    terminal = np.zeros(next_state.shape, dtype=bool)
    terminal[:, 3] = True
    return TabularMDP(next_state, chain.initial_distribution, gamma, terminal)


def absorbing_mdp(mdp: TabularMDP) -> TabularMDP:
    """The augmented MDP: states ``0 … S-1`` and the absorbing state ``S`` (s_abs); every
    terminal pair leads to s_abs, every action in s_abs stays there, and nothing is terminal.

    Its occupancies satisfy the ordinary flow constraints (total mass 1): s_abs holds
    ``γ/(1−γ)`` times the mass that enters it per step, the mass a terminating policy loses in
    ``mdp``. μ0 is 0 on s_abs; ``mode`` (if any) labels s_abs ``-1``.
    """
    s, a = mdp.num_states, mdp.num_actions
    next_state = np.where(mdp.terminal_mask, s, mdp.next_state)
    next_state = np.concatenate([next_state, np.full((1, a), s)], axis=0)
    mu0 = np.concatenate([mdp.initial_distribution, [0.0]])
    mode = None if mdp.mode is None else np.concatenate([mdp.mode, [-1]])
    return TabularMDP(next_state, mu0, mdp.gamma, None, mode)


def absorbing_counts(mdp: TabularMDP, counts: np.ndarray | None = None) -> np.ndarray:
    """``[S+1, A]`` counts of :func:`absorbing_transitions_tensordict`'s rows: ``counts``
    (default one per pair) plus, on (s_abs, action 0), one row per terminated transition."""
    if counts is None:
        counts = np.ones(mdp.next_state.shape, dtype=np.int64)
    counts = np.asarray(counts)
    extra = np.zeros((1, mdp.num_actions), dtype=counts.dtype)
    extra[0, 0] = counts[mdp.terminal_mask].sum()
    return np.concatenate([counts, extra], axis=0)


def absorbing_transitions_tensordict(
    mdp: TabularMDP,
    counts: np.ndarray | None = None,
    *,
    reward: np.ndarray | None = None,
    device: torch.device | str | None = None,
) -> TensorDict:
    """:func:`transitions_tensordict` of ``mdp`` passed through
    :func:`~doi_torchrl.data.add_absorbing_states`: its N rows, then one self-loop row of
    s_abs per terminated row, with the flags ``"absorbing"`` / ``("next", "absorbing")``.

    ``"state"`` / ``("next", "state")`` index the states of :func:`absorbing_mdp` (``S`` for
    s_abs, whose one-hot ``"observation"`` is all zeros), ``"action_index"`` is 0 on the
    appended rows, ``reward`` (optional) is ``[S+1, A]`` on the augmented MDP, and
    ``"initial"`` holds ``N + K`` initial states in proportion to μ0 (never s_abs). The rows'
    distribution is :func:`absorbing_counts` (:func:`empirical_distribution` of it is d_O of
    the augmented MDP).
    """
    from doi_torchrl.data.absorbing import add_absorbing_states

    s_n = mdp.num_states
    base = transitions_tensordict(mdp, counts).exclude("initial")
    td = add_absorbing_states(base)
    flag = td["absorbing"].squeeze(-1) > 0
    next_flag = td["next", "absorbing"].squeeze(-1) > 0
    td["state"] = torch.where(flag, s_n, td["state"])
    td["action_index"] = torch.where(flag, 0, td["action_index"])
    td["next", "state"] = torch.where(next_flag, s_n, td["next", "state"])
    aug = absorbing_mdp(mdp)
    total = td.shape[0]
    if reward is not None:
        reward = np.asarray(reward, dtype=np.float64)
        if reward.shape != aug.next_state.shape:
            raise ValueError(f"reward must be {list(aug.next_state.shape)}, got {reward.shape}")
        r = torch.as_tensor(reward, dtype=torch.get_default_dtype())
        td["next", "reward"] = r[td["state"], td["action_index"]].unsqueeze(-1)
    init_state = torch.as_tensor(
        np.repeat(np.arange(s_n + 1), initial_state_counts(aug, total)), dtype=torch.int64
    )
    init_obs = torch.nn.functional.one_hot(init_state, s_n + 1)[:, :s_n]
    td["initial"] = TensorDict(
        {
            "observation": init_obs.to(td["observation"].dtype),
            "absorbing": (init_state == s_n).unsqueeze(-1).to(td["absorbing"].dtype),
            "state": init_state,
        },
        batch_size=[total],
    )
    return td.to(device) if device is not None else td


def transitions_into_absorbing(mdp: TabularMDP, occupancy: np.ndarray) -> float:
    """The occupancy ``[S+1, A]`` of the augmented MDP on the pairs that enter s_abs from a
    real state (the terminal pairs of ``mdp``): the weight of falling."""
    occupancy = np.asarray(occupancy)
    return float(occupancy[: mdp.num_states][mdp.terminal_mask].sum())


# --------------------------------------------------------------------- DOI on a tabular MDP
class FullBatchSampler:
    """A sampler (``sample()``, as :func:`alternate` expects) that returns the whole, tiny
    dataset every time: full-batch training on a tabular MDP."""

    def __init__(self, td: TensorDict) -> None:
        self.td = td

    def sample(self) -> TensorDict:
        """The whole dataset (the same tensordict every call)."""
        return self.td


@dataclass
class DOIProblem:
    """A tabular DOI problem: the MDP, its transitions (one per (s, a), key
    ``"expert_log_weight"`` holding the exact log η_Ẽ), the offline distribution d_O and the
    exact SMODICE solution for the expert."""

    mdp: TabularMDP
    td: TensorDict
    d_o: np.ndarray
    expert: ExactSolution


def multimodal_doi_problem(num_modes: int = 3, length: int = 3, gamma: float = 0.9) -> DOIProblem:
    """:func:`multimodal_mdp` with a uniform d_O over all (s, a) and the exact SMODICE (KL)
    expert ratios of :func:`multimodal_expert` as ``"expert_log_weight"`` (float32, ``log``
    of η clamped at 1e-30 where η is 0)."""
    mdp = multimodal_mdp(num_modes, length=length, gamma=gamma)
    return doi_problem(mdp, transitions_tensordict(mdp), multimodal_expert(mdp))


def doi_problem(
    mdp: TabularMDP,
    td: TensorDict,
    expert_states: np.ndarray,
    projection: np.ndarray | None = None,
) -> DOIProblem:
    """A :class:`DOIProblem` on ``td`` (rows of :func:`transitions_tensordict` or
    :func:`absorbing_transitions_tensordict` of ``mdp``, whose ``"state"`` / ``"action_index"``
    index ``mdp``'s pairs): d_O is the rows' distribution, and ``"expert_log_weight"`` the
    exact SMODICE (KL) ratios of the expert state occupancy ``expert_states`` ``[S]``
    (float32, ``log`` of η clamped at 1e-30 where η is 0). With ``projection`` ``[S]`` the
    expert's reward is that of a state discriminator reading only Π(s)
    (:func:`projected_smodice_reward`)."""
    idx = (td["state"] * mdp.num_actions + td["action_index"]).numpy()
    counts = np.bincount(idx, minlength=mdp.num_states * mdp.num_actions)
    d_o = empirical_distribution(counts.reshape(mdp.next_state.shape))
    if projection is None:
        reward = smodice_reward(expert_states, d_o)
    else:
        reward = projected_smodice_reward(expert_states, d_o, projection)
    expert = exact_dual(mdp, reward, d_o, "kl")
    eta = torch.as_tensor(expert.eta, dtype=torch.float32)[td["state"], td["action_index"]]
    td["expert_log_weight"] = torch.log(eta.clamp_min(1e-30)).unsqueeze(-1)
    return DOIProblem(mdp, td, d_o, expert)


def tabular_value_network(td: TensorDict, num_values: int = 1):
    """V as a table: a bias-free ``Linear`` initialised at 0 on the one-hot ``"observation"``,
    writing ``"state_value"`` ``[B, num_values]``. Where ``td`` holds the absorbing flag
    (:func:`absorbing_transitions_tensordict`) it reads ``["observation", "absorbing"]`` through
    :class:`~doi_torchrl.models.AbsorbingInput`, so s_abs has a value of its own."""
    from tensordict.nn import TensorDictModule

    from doi_torchrl.models import AbsorbingInput

    s = td["observation"].shape[-1]
    if "absorbing" not in td.keys():
        v_net = torch.nn.Linear(s, num_values, bias=False)
        torch.nn.init.zeros_(v_net.weight)
        return TensorDictModule(v_net, ["observation"], ["state_value"])
    v_net = torch.nn.Linear(s + 1, num_values, bias=False)
    torch.nn.init.zeros_(v_net.weight)
    net = AbsorbingInput(torch.nn.Identity(), v_net)
    return TensorDictModule(net, ["observation", "absorbing"], ["state_value"])


def tabular_doi_loss(problem: DOIProblem, num_skills: int, seed: int, **kwargs):
    """A :class:`~doi_torchrl.objectives.DOILoss` with tabular networks and no actor: V is
    :func:`tabular_value_network` (one column per skill, initialised at 0); the skill
    discriminator a bias-free logit table ``Linear(S, Z)`` on the one-hot state (plus the
    absorbing flag where the data has it) with torch's default (seeded) initialisation, which
    is what breaks the symmetry between skills. ``kwargs`` go to ``DOILoss`` (``epsilon``,
    ``diversity_scale``, ...); γ is the MDP's."""
    from tensordict.nn import TensorDictModule

    from doi_torchrl.models import AbsorbingInput
    from doi_torchrl.objectives import DOILoss

    torch.manual_seed(seed)
    td = problem.td
    s = td["observation"].shape[-1]
    value = tabular_value_network(td, num_skills)
    if "absorbing" not in td.keys():
        q_net = torch.nn.Linear(s, num_skills, bias=False)
        disc = TensorDictModule(q_net, ["observation"], ["logits"])
    else:
        q_net = AbsorbingInput(torch.nn.Identity(), torch.nn.Linear(s + 1, num_skills, bias=False))
        disc = TensorDictModule(q_net, ["observation", "absorbing"], ["logits"])
    return DOILoss(value, None, disc, num_skills=num_skills, gamma=problem.mdp.gamma, **kwargs)


def branch_mass(problem: DOIProblem, eta: torch.Tensor) -> np.ndarray:
    """``[Z, K]``: the share of each skill's branch-state occupancy (``eta`` ``[N, Z]`` over
    ``problem.td``) in each of the K branches of the multimodal MDP (rows sum to 1)."""
    mode = problem.mdp.mode
    if mode is None:
        raise ValueError("branch_mass needs a multimodal_mdp (TabularMDP.mode is None)")
    k = int(mode.max()) + 1
    out = []
    for z in range(eta.shape[-1]):
        d = state_marginal(aggregate_occupancy(problem.mdp, problem.td, eta[:, z]))
        m = np.array([d[mode == i].sum() for i in range(k)])
        out.append(m / m.sum())
    return np.stack(out)


#: DOI's default Adam rates on the tabular problems (full batch).
TABULAR_LRS = {"value": 0.1, "discriminator": 0.1, "multiplier": 0.05, "actor": 3e-4}


def alternate(
    loss,
    sampler,
    iterations: int,
    *,
    steps: tuple[int, ...] = (10, 5, 1, 0),
    lrs: dict | None = None,
    checkpoint=None,
    logger=None,
    log_every: int = 1,
) -> dict:
    """Alternating DOI as ``recipes/doi.py``'s stage 3 runs it (its reference on small
    problems): per iteration, ``steps`` Adam steps of each phase of
    :data:`doi_torchrl.objectives.doi.TERMS` with parameters (value, discriminator,
    multiplier, actor) on ``sampler.sample()``, rates :data:`TABULAR_LRS` updated by ``lrs``.
    With a ``checkpoint`` path it resumes from the file (when there is one) and saves there at
    the end. Returns the history (``"iteration"``, the first step's metadata, each phase's last
    loss)."""
    from doi_torchrl.objectives.doi import TERMS
    from doi_torchrl.trainers import Checkpoint, optimize, train_loop

    rates = {**TABULAR_LRS, **(lrs or {})}
    optimizers = {
        t: torch.optim.Adam(p, lr=rates[t]) for t, p in loss.module_parameters().items() if p
    }
    phases = [(t, n) for t, n in zip(TERMS, steps, strict=True) if t in optimizers]
    generator = getattr(sampler, "generator", None)
    state = Checkpoint(
        checkpoint or "unused",
        modules={"loss": loss},
        optimizers=optimizers,
        generators={} if generator is None else {"sampler": generator},
    )
    if checkpoint is not None:
        state.load()

    def iteration(step: int) -> dict:
        metrics = {}
        for term, n in phases:
            for _ in range(n):
                out = optimize(
                    loss.compute(sampler.sample(), (term,)),
                    [optimizers[term]],
                    who="DOI",
                    where=f"iteration {step + 1}",
                )
                if not metrics:
                    metrics.update((k, v) for k, v in out.items() if not k.startswith("loss_"))
            if n:
                metrics[f"loss_{term}"] = out.get(f"loss_{term}")
        return metrics

    train_loop(
        iteration,
        iterations,
        start=state.step,
        first=1,
        count="iteration",
        history=state.history,
        logger=logger,
        log_every=log_every,
        progress=False,
    )
    if checkpoint is not None:
        state.save(iterations)
    return state.history


def run_tabular_doi(
    epsilon: float,
    diversity_scale: float,
    seed: int = 0,
    *,
    num_skills: int = 3,
    iterations: int = 300,
    steps: tuple[int, int, int, int] = (10, 5, 1, 0),
    lrs: dict | None = None,
    problem: DOIProblem | None = None,
    **loss_kwargs,
) -> dict:
    """Alternating DOI, full batch, on a tabular problem (default
    :func:`multimodal_doi_problem`), with :func:`alternate`.

    ``steps`` are the gradient steps per phase (value, discriminator, multiplier, actor); ``lrs``
    override the default Adam rates (value 0.1, discriminator 0.1, multiplier 0.05). Returns the
    final ``eta`` ``[N, Z]``, ``eta_l1``, ``phi`` (φ_z), ``multiplier`` (λ_z), ``branch_mass``,
    the ``history`` and the ``loss``.
    """
    from doi_torchrl.metrics import eta_l1_distance

    problem = problem or multimodal_doi_problem()
    loss = tabular_doi_loss(
        problem, num_skills, seed, epsilon=epsilon, diversity_scale=diversity_scale, **loss_kwargs
    )
    history = alternate(loss, FullBatchSampler(problem.td), iterations, steps=steps, lrs=lrs)
    eta = loss.skill_weights(problem.td)
    return {
        "eta": eta,
        "eta_l1": float(eta_l1_distance(eta)),
        "phi": loss.kl_estimates(problem.td).numpy(),
        "multiplier": loss.multiplier.numpy(),
        "branch_mass": branch_mass(problem, eta),
        "history": history,
        "loss": loss,
    }


# --------------------------------------------------------------------- random actions
#: Action order of :func:`random_action_anchor`'s MDP.
ANCHOR_ACTIONS = ("expert", "random", "slip")
#: Pair labels of :class:`RandomActionAnchor` (``labels``): outside D_O, expert, random.
NO_DATA, EXPERT_ACTION, RANDOM_ACTION = -1, 0, 1


@dataclass
class RandomActionAnchor:
    """Output of :func:`random_action_anchor` (every array is on the augmented MDP ``aug``,
    whose last state is s_abs).

    Attributes:
        mdp: the MDP with terminal pairs (the fall), ``aug = absorbing_mdp(mdp)``.
        aug: the augmented MDP the duals are solved on.
        counts: ``[S, A]`` rows of D_O per pair of ``mdp``
            (:func:`absorbing_transitions_tensordict` adds the rows of s_abs).
        d_o: ``[S+1, A]`` D_O on ``aug``,
            ``empirical_distribution(absorbing_counts(mdp, counts))``.
        expert_states: ``[S+1]`` the expert's state occupancy (the expert loop, never s_abs).
        projection: ``[S+1]`` Π(s), the group of states the state discriminator cannot tell
            apart (s_abs is a group of its own).
        reward: ``[S+1, A]`` the SMODICE reward ``log d_E(Π(s)) / d_O(Π(s))`` (floor on s_abs).
        labels: ``[S+1, A]`` :data:`EXPERT_ACTION`, :data:`RANDOM_ACTION` or :data:`NO_DATA`
            (pairs outside D_O, and the rows of s_abs, which are neither).
        steps_to_fall: ``[S+1, A]`` for pairs on a slide the number of transitions up to and
            including the fall (1 on the falling transition itself), else 0.
        expert_like: indices of the states (``E_i``, ``A_i``) where D_O mixes expert and
            random actions.
        p: D_O's share of random actions in each of them; fall: the share of those that slip.
    """

    mdp: TabularMDP
    aug: TabularMDP
    counts: np.ndarray
    d_o: np.ndarray
    expert_states: np.ndarray
    projection: np.ndarray
    reward: np.ndarray
    labels: np.ndarray
    steps_to_fall: np.ndarray
    expert_like: np.ndarray
    p: float
    fall: float


def projected_smodice_reward(
    d_e_states: np.ndarray,
    d_o: np.ndarray,
    projection: np.ndarray,
    floor: float = DEFAULT_LOG_RATIO_FLOOR,
) -> np.ndarray:
    """:func:`smodice_reward` of a state discriminator that reads only ``projection`` ``[S]``
    (int groups): ``R(s) = log d_E(Π(s)) / d_O(Π(s))``, the masses summed over each group, so
    states with one projection get one reward (``[S, A]``)."""
    projection = np.asarray(projection, dtype=np.int64)
    d_o = np.asarray(d_o, dtype=np.float64)
    if projection.shape != (d_o.shape[0],):
        raise ValueError(f"projection must be [{d_o.shape[0]}], got {projection.shape}")
    g = int(projection.max()) + 1
    d_e_g = np.bincount(projection, weights=np.asarray(d_e_states, dtype=np.float64), minlength=g)
    d_o_g = np.bincount(projection, weights=d_o.sum(1), minlength=g)
    r_g = smodice_reward(d_e_g, d_o_g[:, None], floor)[:, 0]
    return np.repeat(r_g[projection][:, None], d_o.shape[1], axis=1)


def random_action_anchor(
    num_expert_states: int = 3,
    p: float = 0.36,
    fall: float = 0.5,
    slide: int = 3,
    gamma: float = 0.9,
    rows: int = 400,
) -> RandomActionAnchor:
    """A tabular model of random actions at expert-like states whose projection stays
    expert-like (the SOLO12 situation: c(s) reads base velocities only).

    States: an expert loop ``E_0 … E_{n-1}`` (``n = num_expert_states``), aliased copies
    ``A_0 … A_{n-1}`` (Π(A_i) = Π(E_i): a state a random action reaches, which the discriminator
    cannot tell from the expert's), and for each ``i`` a slide ``F_{i,1} … F_{i,slide-1}`` with
    Π(F_{i,j}) = Π(E_{i+j}) (the velocities stay expert-like while the robot tips over) whose
    last transition is terminal (the fall; s_abs in :func:`absorbing_mdp`). Actions
    :data:`ANCHOR_ACTIONS`: in ``E_i`` and ``A_i``, "expert" goes to ``E_{i+1}``, "random" to
    ``A_{i+1}`` and "slip" starts the slide of ``i+1`` (``slide = 1``: the slip itself falls), so
    the fall comes ``slide`` transitions after the slip. On a slide every action moves on.

    D_O is the discounted occupancy of the offline policy from μ0 uniform on the ``E_i``, in
    ``rows`` integer rows (rounded, at least one per pair it visits): expert with probability
    ``1 − p``, random ``p (1 − fall)``, slip ``p · fall`` in ``E_i`` and ``A_i``; one action
    ("expert") on the slides, labelled random (the episode's actions stay random). The expert
    walks the loop and never falls, so ``d_E`` is uniform on the ``E_i``.

    The exact KL solution is a reweighting of D_O, ``η(s, a) = exp(R(s) + γ V*(s') − V*(s))``
    (:func:`exact_dual`); R(s) and V*(s) are shared by the actions of a state, so there the
    random share of the weight is (:func:`random_share`, :func:`value_gap`)

        p e^{γΔ} / (p e^{γΔ} + 1 − p),
        Δ = (1/γ) log E_{a ~ π_O(·|s, random)} e^{γ V*(s'_a)} − V*(s'_expert)

    with p D_O's random share in s (Δ is a soft mean over the random actions' next states; for
    one random action it is ``V*(s'_random) − V*(s'_expert)``). The aliased action reaches a
    state with the expert's reward and continuation: its Δ is ≈ 0 (μ0, which starts only on
    the ``E_i``, leaves ≈ −0.1), so it keeps its offline share. Only the slip's Δ is low, by
    the value of the fall ``slide`` transitions later, discounted as γ^{slide−1}: the random
    share drops toward ``p (1 − fall) / (1 − p fall)`` only while the fall is within a few
    horizons 1 / (1 − γ). See docs/algorithm.md, "Pitfalls".
    """
    n, k = int(num_expert_states), int(slide)
    if n < 1 or k < 1:
        raise ValueError(
            f"random_action_anchor needs num_expert_states >= 1 and slide >= 1, got {n}, {k}"
        )
    if not (0.0 < p < 1.0 and 0.0 <= fall <= 1.0):
        raise ValueError(
            f"random_action_anchor needs 0 < p < 1 and 0 <= fall <= 1, got p={p}, fall={fall}"
        )
    m = k - 1  # slide states per origin

    def slide_state(i: int, j: int) -> int:  # F_{i,j}, j = 1 … k-1
        return 2 * n + i * m + (j - 1)

    num = 2 * n + n * m
    next_state = np.zeros((num, 3), dtype=np.int64)
    terminal = np.zeros((num, 3), dtype=bool)
    projection = np.zeros(num, dtype=np.int64)
    steps = np.zeros((num, 3), dtype=np.int64)
    for i in range(n):
        j = (i + 1) % n
        for s in (i, n + i):
            projection[s] = i
            next_state[s] = [j, n + j, slide_state(j, 1) if k > 1 else s]
            terminal[s, 2] = k == 1
            steps[s, 2] = k
        for t in range(1, k):
            f = slide_state(i, t)
            projection[f] = (i + t) % n
            last = t == k - 1
            next_state[f] = f if last else slide_state(i, t + 1)
            terminal[f] = last
            steps[f] = k - t
    mu0 = np.zeros(num)
    mu0[:n] = 1.0 / n
    mdp = TabularMDP(next_state, mu0, gamma, terminal)
    policy = np.zeros((num, 3))
    policy[: 2 * n] = [1.0 - p, p * (1.0 - fall), p * fall]
    policy[2 * n :, 0] = 1.0
    d = policy_occupancy(mdp, policy)
    counts = np.where(d > 0, np.maximum(np.round(rows * d / d.sum()), 1), 0).astype(np.int64)
    labels = np.where(counts > 0, RANDOM_ACTION, NO_DATA)
    labels[: 2 * n, 0] = np.where(counts[: 2 * n, 0] > 0, EXPERT_ACTION, NO_DATA)
    aug = absorbing_mdp(mdp)
    d_o = empirical_distribution(absorbing_counts(mdp, counts))
    expert_states = np.zeros(num + 1)
    expert_states[:n] = 1.0 / n
    projection = np.concatenate([projection, [n]])
    reward = projected_smodice_reward(expert_states, d_o, projection)
    labels = np.concatenate([labels, np.full((1, 3), NO_DATA)])
    steps = np.concatenate([np.where(counts > 0, steps, 0), np.zeros((1, 3), dtype=np.int64)])
    return RandomActionAnchor(
        mdp=mdp,
        aug=aug,
        counts=counts,
        d_o=d_o,
        expert_states=expert_states,
        projection=projection,
        reward=reward,
        labels=labels,
        steps_to_fall=steps,
        expert_like=np.flatnonzero(counts[: 2 * n].sum(1) > 0),
        p=float(p),
        fall=float(fall),
    )


def random_share(p: float | np.ndarray, delta: float | np.ndarray, gamma: float) -> np.ndarray:
    """The closed form ``p e^{γΔ} / (p e^{γΔ} + 1 − p)``: the random share of a KL-reweighting
    of a state whose offline random share is ``p`` and whose random actions' next states are
    worth ``Δ`` more (soft mean, :func:`random_action_anchor`) than the expert action's."""
    p, delta = np.asarray(p, dtype=np.float64), np.asarray(delta, dtype=np.float64)
    x = np.log(p) + gamma * delta
    return np.exp(x - np.logaddexp(x, np.log1p(-p)))


def value_gap(anchor: RandomActionAnchor, value: np.ndarray) -> np.ndarray:
    """Δ ``[len(expert_like)]`` of :func:`random_action_anchor` in each expert-like state, from
    the values ``value`` ``[S+1]``:
    ``(1/γ) log E_{π_O(·|s, random)} e^{γ V(s')} − V(s'_expert)``."""
    gamma = anchor.aug.gamma
    out = []
    for s in anchor.expert_like:
        rand = anchor.labels[s] == RANDOM_ACTION
        w = anchor.d_o[s, rand]
        nxt = value[anchor.aug.next_state[s, rand]]
        soft = (np.log(w @ np.exp(gamma * (nxt - nxt.max()))) - np.log(w.sum())) / gamma
        out.append(soft + nxt.max() - value[anchor.aug.next_state[s, 0]])
    return np.asarray(out)


def random_action_masses(
    anchor: RandomActionAnchor, occupancy: np.ndarray, horizon: int | None = None
) -> dict:
    """Where an occupancy ``[S+1, A]`` on ``anchor.aug`` puts its mass, over the real states
    (s_abs left out, renormalised, as the per-transition outputs of the recipes are):
    ``"random"`` (pairs labelled :data:`RANDOM_ACTION`), ``"before_fall"`` (pairs at most
    ``horizon`` transitions before a fall, default
    :data:`~doi_torchrl.metrics.behavior.FALL_HORIZON`), ``"expert_like"`` (pairs of the
    expert-like states), ``"absorbing"`` (the share of s_abs before renormalising) and
    ``"random_share"`` ``[len(expert_like)]`` (random share of each expert-like state's mass)."""
    from doi_torchrl.metrics.behavior import FALL_HORIZON

    horizon = FALL_HORIZON if horizon is None else int(horizon)
    d = np.asarray(occupancy, dtype=np.float64)
    if d.shape != anchor.aug.next_state.shape:
        raise ValueError(f"occupancy must be {anchor.aug.next_state.shape}, got {d.shape}")
    real = d[:-1].sum()
    rand = (anchor.labels == RANDOM_ACTION)[:-1]
    steps = anchor.steps_to_fall[:-1]
    like = d[anchor.expert_like]
    return {
        "random": float(d[:-1][rand].sum() / real),
        "before_fall": float(d[:-1][(steps >= 1) & (steps <= horizon)].sum() / real),
        "expert_like": float(like.sum() / real),
        "absorbing": float(d[-1].sum() / d.sum()),
        "random_share": (like * rand[anchor.expert_like]).sum(1) / like.sum(1),
    }
