"""SMODICE on a small tabular MDP: the neural loss trained full batch vs the exact dual.

A start state branches into three equivalent loops; the expert mixes them uniformly, the offline
data over-represents one loop. ``SMODICELoss`` with a tabular value function (a bias-free linear
layer on one-hot states) is trained with Adam on every transition at once; its occupancy
``η · d_O`` is compared with the exact solution of the same dual (``tests/support/tabular.py``).

    python examples/tabular_smodice.py [--divergence kl|chi2] [--mdp multimodal|grid] [--out PATH]

Prints the total variation between learned and exact occupancies and the learned occupancy's
Bellman flow violation, and saves a comparison plot (default
``outputs/tabular_smodice/occupancy.png``). Runs in a few seconds on a CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from tqdm.auto import trange

from doi_torchrl.device import resolve_device
from doi_torchrl.objectives import SMODICELoss
from doi_torchrl.plotting import pyplot, save_figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # exact references

from support.tabular import (  # noqa: E402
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


def make_problem(name: str, seed: int):
    """(mdp, offline counts, expert state occupancy d_E)."""
    rng = np.random.default_rng(seed)
    if name == "multimodal":
        mdp = multimodal_mdp(num_modes=3, length=3, gamma=0.9)
        counts = rng.integers(1, 5, size=mdp.next_state.shape)
        counts[mdp.mode == 0] *= 4  # the offline data favours the first loop
        return mdp, counts, multimodal_expert(mdp)
    if name == "grid":
        mdp = grid_mdp(3, 3, gamma=0.9)
        path = np.array([4, 4, 1, 4, 4, 1, 4, 4, 0])  # right, right, up ... to the far corner
        d_e = state_marginal(policy_occupancy(mdp, deterministic_policy(mdp, path)))
        return mdp, rng.integers(1, 5, size=mdp.next_state.shape), d_e
    raise ValueError(f"unknown MDP {name!r} (multimodal | grid)")


def save_plot(path: Path, d_o, d_e, exact, learned, title: str) -> None:
    """Occupancies by state (offline, expert, exact, learned) and learned vs exact per pair."""
    fig, (ax0, ax1) = pyplot().subplots(1, 2, figsize=(11, 4))
    s = np.arange(d_o.shape[0])
    width = 0.2
    for i, (label, d) in enumerate(
        [
            ("offline d_O(s)", state_marginal(d_o)),
            ("expert d_E(s)", d_e),
            ("exact SMODICE", state_marginal(exact)),
            ("learned SMODICELoss", state_marginal(learned)),
        ]
    ):
        ax0.bar(s + (i - 1.5) * width, d, width, label=label)
    ax0.set_xlabel("state")
    ax0.set_ylabel("state occupancy")
    ax0.set_xticks(s)
    ax0.legend(fontsize=8)
    ax1.scatter(exact.reshape(-1), learned.reshape(-1), s=14)
    hi = max(exact.max(), learned.max()) * 1.05
    ax1.plot([0, hi], [0, hi], "k--", lw=0.8)
    ax1.set_xlabel("exact d(s, a)")
    ax1.set_ylabel("learned η·d_O(s, a)")
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mdp", default="multimodal", choices=["multimodal", "grid"])
    parser.add_argument("--divergence", default="kl", choices=["kl", "chi2"])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/tabular_smodice/occupancy.png"))
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    device = resolve_device("auto")
    if device.type == "cpu":
        torch.set_num_threads(1)  # a 10-state problem: extra threads only add overhead
    mdp, counts, d_e = make_problem(args.mdp, args.seed)
    d_o = empirical_distribution(counts)
    reward = smodice_reward(d_e, d_o)  # R_E(s) = log d_E(s)/d_O(s), floored where d_E = 0
    td = transitions_tensordict(mdp, counts, reward=reward, device=device)
    exact = exact_dual(mdp, reward, d_o, args.divergence)

    linear = torch.nn.Linear(mdp.num_states, 1, bias=False)
    torch.nn.init.zeros_(linear.weight)
    value = TensorDictModule(linear, in_keys=["observation"], out_keys=["state_value"])
    loss = SMODICELoss(value, divergence=args.divergence, gamma=mdp.gamma).to(device)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    bar = trange(args.steps, desc=f"SMODICE ({args.divergence}, {args.mdp})")
    for step in bar:
        out = loss(td)
        optim.zero_grad()
        out["loss_value"].backward()
        optim.step()
        if step % 100 == 0 or step == args.steps - 1:
            bar.set_postfix(loss=f"{out['loss_value'].item():.5f}", exact=f"{exact.objective:.5f}")

    learned = aggregate_occupancy(mdp, td, loss.importance_weights(td))
    tv = total_variation(learned, exact.occupancy)
    flow = bellman_flow_violation(mdp, learned)
    result = {
        "mdp": args.mdp,
        "divergence": args.divergence,
        "tv_learned_vs_exact": tv,
        "tv_offline_vs_exact": total_variation(d_o, exact.occupancy),
        "bellman_flow_violation": flow,
        "dual_learned": out["loss_value"].item(),
        "dual_exact": exact.objective,
        "plot": str(args.out),
    }
    print(f"total variation learned vs exact occupancy: {tv:.2e}")
    print(f"Bellman flow violation of the learned occupancy: {flow:.2e}")
    title = f"SMODICE {args.divergence} on the {args.mdp} MDP: TV(learned, exact) = {tv:.1e}"
    save_plot(args.out, d_o, d_e, exact.occupancy, learned, title)
    print(f"plot saved to {args.out}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
