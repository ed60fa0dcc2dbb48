"""Cost of one full DOI update versus the number of skills |Z|.

One update = forward of DOILoss (value dual for all skills in one pass, a vmapped ensemble of
skill discriminators, the multiplier loss and the sampled-skill actor loss), backward of the sum
of every ``loss_*`` and one Adam step, at batch 512 with 256-256 MLPs. The same update written
as a naive Python loop over skills (one value network and one actor pass per skill, one
discriminator call per member) is timed in the same run.

    python benchmarks/doi_step.py [--quick] [--device cuda] [--threads N]

The last line is JSON: ``step_ms`` per |Z| for both, ``cost_ratio_Z16_vs_Z1`` (target ≤ 3) and
``naive_vs_batched_Z16``.
"""

from __future__ import annotations

import json
import math
from functools import partial

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from timing import median_ms, parse_benchmark_args
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.functional import bellman_residual, dual_loss, log_mean_exp

OBS, ACT, PROJ, BATCH, CELLS, ENSEMBLE = 48, 12, 3, 512, [256, 256], 3


class SkillActorNet(nn.Module):
    def __init__(self, z: int) -> None:
        super().__init__()
        self.net = MLP(in_features=OBS + z, out_features=2 * ACT, num_cells=CELLS)
        self.split = NormalParamExtractor()

    def forward(self, obs: torch.Tensor, skill: torch.Tensor):
        return self.split(self.net(torch.cat([obs, skill], -1)))


def make_actor(z: int) -> ProbabilisticActor:
    module = TensorDictModule(SkillActorNet(z), ["observation", "skill"], ["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal
    )


def make_batch(device: torch.device) -> TensorDict:
    def obs():
        return torch.randn(BATCH, OBS, device=device)

    o = obs()
    return TensorDict(
        {
            "observation": o,
            "proj": o[:, :PROJ].clone(),
            "action": torch.rand(BATCH, ACT, device=device) * 1.8 - 0.9,
            "expert_log_weight": torch.randn(BATCH, 1, device=device),
            "next": {
                "observation": obs(),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool, device=device),
            },
            "initial": {"observation": obs()},
        },
        [BATCH],
        device=device,
    )


def batched_update(z: int, device: torch.device):
    value = TensorDictModule(
        MLP(in_features=OBS, out_features=z, num_cells=CELLS), ["observation"], ["state_value"]
    )
    disc = TensorDictModule(
        MLP(in_features=PROJ, out_features=z, num_cells=CELLS), ["proj"], ["logits"]
    )
    loss = DOILoss(
        value,
        make_actor(z),
        disc,
        num_skills=z,
        epsilon=1.0,
        diversity_scale=10.0,
        ensemble_size=ENSEMBLE,
        info_gain_coef=1.0,
    ).to(device)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)

    def step(td: TensorDict) -> None:
        out = loss(td)
        total = out["loss_value"] + out["loss_discriminator"]
        total = total + out["loss_multiplier"] + out["loss_actor"]
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    return step


def naive_update(z: int, device: torch.device):
    """The same objective with Python loops over skills and ensemble members."""
    values = nn.ModuleList(MLP(in_features=OBS, out_features=1, num_cells=CELLS) for _ in range(z))
    discs = nn.ModuleList(
        MLP(in_features=PROJ, out_features=z, num_cells=CELLS) for _ in range(ENSEMBLE)
    )
    actor = make_actor(z)
    mu = nn.Parameter(torch.zeros(z))
    modules = nn.ModuleList([values, discs, actor]).to(device)
    mu.data = mu.data.to(device)
    opt = torch.optim.Adam([*modules.parameters(), mu], lr=3e-4)
    gamma, eps, alpha = 0.99, 1.0, 10.0

    def step(td: TensorDict) -> None:
        lps = [torch.log_softmax(d(td["proj"]), -1) for d in discs]
        lp = torch.stack(lps)
        log_q = (torch.logsumexp(lp.detach(), 0) - math.log(ENSEMBLE)).clamp_min(math.log(1e-3))
        mean_p = log_q.exp()
        ig = -(mean_p * log_q).sum(-1, keepdim=True) + (lp.detach().exp() * lp.detach()).sum(
            -1, keepdim=True
        ).mean(0)
        lam = torch.sigmoid(mu).detach()
        log_e = td["expert_log_weight"].clamp_min(-20)
        total = 0.0
        phis = []
        for k in range(z):
            r = (1 - lam[k]) * alpha * (math.log(z) + log_q[:, k : k + 1] + ig) / z
            r = r + lam[k] * log_e
            v = values[k](td["observation"])
            vn = values[k](td["next", "observation"])
            v0 = values[k](td["initial", "observation"])
            e = bellman_residual(r, v, vn, td["next", "terminated"], gamma)
            total = total + dual_loss(e, v0, gamma).sum()
            log_eta = e.detach() - log_mean_exp(e.detach(), 0, keepdim=True)
            eta = log_eta.exp()
            phis.append((eta * (log_eta - log_e)).mean())
            total = total - (eta * lp[:, :, k : k + 1]).mean(1).sum()
            a_td = td.select("observation", "action")
            a_td["skill"] = nn.functional.one_hot(
                torch.full((BATCH,), k, device=td.device), z
            ).float()
            logp = actor.get_dist(a_td).log_prob(td["action"])
            total = total - (eta.squeeze(-1) * logp).mean() / z
        phi = torch.stack(phis)
        total = total + (torch.sigmoid(mu) * (eps - phi)).sum()
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    return step


def main() -> None:
    args, device = parse_benchmark_args(__doc__.splitlines()[0])
    reps, warmup = (5, 2) if args.quick else (20, 5)
    torch.manual_seed(0)
    td = make_batch(device)
    batched, naive = {}, {}
    for z in (1, 4, 16):
        batched[z] = median_ms(partial(batched_update(z, device), td), reps, warmup, device)
        naive[z] = median_ms(partial(naive_update(z, device), td), reps, warmup, device)
        print(f"|Z|={z:2d}  batched {batched[z]:8.2f} ms   naive loop {naive[z]:8.2f} ms")
    result = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch": BATCH,
        "ensemble_size": ENSEMBLE,
        "reps": reps,
        "step_ms": {str(k): round(v, 3) for k, v in batched.items()},
        "naive_step_ms": {str(k): round(v, 3) for k, v in naive.items()},
        "cost_ratio_Z16_vs_Z1": round(batched[16] / batched[1], 3),
        "naive_vs_batched_Z16": round(naive[16] / batched[16], 3),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
