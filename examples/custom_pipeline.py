"""DOILoss inside your own TorchRL loop: your networks, replay buffer and optimisers.

Data: a tabular MDP with three equivalent expert modes (one-hot states); log η_Ẽ from the exact
SMODICE dual (on real data: ``doi_torchrl.trainers.precompute_expert_log_weights``). ≈10 s CPU.
"""

import sys
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor

from doi_torchrl.metrics import eta_l1_distance
from doi_torchrl.objectives import DOILoss

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # exact references
from support import tabular as tb  # noqa: E402

torch.manual_seed(0)
Z = 3
mdp = tb.multimodal_mdp(num_modes=3, length=3, gamma=0.9)
S, A = mdp.num_states, mdp.num_actions
data = tb.transitions_tensordict(mdp, counts=np.full((S, A), 20))  # 600 transitions
d_o = tb.empirical_distribution(np.ones((S, A)))
expert = tb.exact_dual(mdp, tb.smodice_reward(tb.multimodal_expert(mdp), d_o), d_o, "kl")
eta_e = torch.as_tensor(expert.eta, dtype=torch.float32)[data["state"], data["action_index"]]
data["expert_log_weight"] = eta_e.clamp_min(1e-30).log().unsqueeze(-1)

rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=256)
rb.extend(data)


class SkillPolicy(nn.Module):  # π(a | s, z): the skill is a one-hot input
    def __init__(self):
        super().__init__()
        self.net = MLP(in_features=S + Z, out_features=A, num_cells=[64, 64])

    def forward(self, observation, skill):
        return self.net(torch.cat([observation, skill], -1))


value = TensorDictModule(
    MLP(in_features=S, out_features=Z, num_cells=[64, 64]), ["observation"], ["state_value"]
)
disc = TensorDictModule(
    MLP(in_features=S, out_features=Z, num_cells=[64]), ["observation"], ["logits"]
)
actor = ProbabilisticActor(
    TensorDictModule(SkillPolicy(), ["observation", "skill"], ["logits"]),
    in_keys=["logits"],
    out_keys=["action"],
    distribution_class=OneHotCategorical,
)
loss = DOILoss(
    value,
    actor,
    disc,
    num_skills=Z,
    epsilon=2.0,
    gamma=mdp.gamma,
    diversity_scale=10.0,
    ensemble_size=2,
    info_gain_coef=0.1,
)
groups, lrs = loss.module_parameters(), {"multiplier": 1e-2}  # one optimiser per module
optimizers = [torch.optim.Adam(p, lr=lrs.get(k, 3e-3)) for k, p in groups.items()]
for step in range(1500):
    out = loss(rb.sample())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))  # terms are isolated
    for opt in optimizers:
        opt.zero_grad()
    total.backward()
    for opt in optimizers:
        opt.step()
    if step % 300 == 0:
        lam = " ".join(f"{x:.2f}" for x in out["multiplier"].tolist())
        print(f"step {step:4d}  φ {out['kl_estimate'].numpy().round(2)}  λ {lam}")

eta = loss.skill_weights(data)
print(f"η ℓ1 distance between skills: {eta_l1_distance(eta):.2f} (0 = identical, 2 = disjoint)")
for z in range(Z):
    d = tb.state_marginal(tb.aggregate_occupancy(mdp, data, eta[:, z]))
    shares = [d[mdp.mode == k].sum() / d[mdp.mode >= 0].sum() for k in range(3)]
    print(f"skill {z}: occupancy share per expert mode", np.round(shares, 2))
