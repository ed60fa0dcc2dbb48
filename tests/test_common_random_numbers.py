"""Common random numbers in policy extraction: skills with the same weights get the same policy,
and each skill's rows still follow its own η_z."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from data_fixtures import bc_task
from doi_torchrl.config import ExtractionConfig
from doi_torchrl.models import make_actor
from doi_torchrl.pipeline.config import train_policy
from doi_torchrl.trainers import SkillWeightedSampler


def _data(n: int = 64, obs_dim: int = 3, action_dim: int = 2, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=gen)
    action = torch.tanh(obs[:, :action_dim] + 0.1 * torch.randn(n, action_dim, generator=gen))
    return TensorDict({"observation": obs, "action": 0.9 * action}, [n])


def _rows(sampler: SkillWeightedSampler, draws: int) -> torch.Tensor:
    """``[Z, draws · B/Z]`` row indices, skill by skill."""
    z = sampler.num_skills
    out = []
    for _ in range(draws):
        batch = sampler.sample()
        skill = batch["skill"].argmax(-1)
        rows = (batch["observation"][:, None, :] == sampler.data["observation"][None]).all(-1)
        out.append(torch.stack([rows[skill == k].float().argmax(-1) for k in range(z)]))
    return torch.cat(out, dim=1)


def test_identical_weights_draw_identical_rows_only_with_common_random_numbers():
    td = _data()
    log_w = torch.randn(64, 1).expand(64, 3).contiguous()
    crn = SkillWeightedSampler(
        td, log_w, 48, keys=["observation", "action"], seed=1, common_random_numbers=True
    )
    rows = _rows(crn, 4)
    assert torch.equal(rows[0], rows[1]) and torch.equal(rows[0], rows[2])
    independent = SkillWeightedSampler(td, log_w, 48, keys=["observation", "action"], seed=1)
    rows = _rows(independent, 4)
    assert not torch.equal(rows[0], rows[1])


def test_each_skill_keeps_its_own_law_and_differs_only_where_its_weights_do():
    td = _data(n=8)
    w = torch.tensor([1.0, 2.0, 0.0, 3.0, 1.0, 0.5, 0.5, 2.0])
    other = w.clone()
    other[5], other[6] = 1.0, 0.0  # the second skill moves row 6's mass to row 5
    log_w = torch.stack([w, other], dim=1).log()  # log 0 = -inf: never drawn
    sampler = SkillWeightedSampler(
        td, log_w, 2000, keys=["observation", "action"], seed=0, common_random_numbers=True
    )
    rows = _rows(sampler, 10)  # 10 000 draws per skill
    from scipy.stats import chisquare

    for z, weights in enumerate((w, other)):
        counts = torch.bincount(rows[z], minlength=8).double()
        assert counts[weights == 0].sum() == 0
        p = weights[weights > 0].double() / weights.sum()
        # with a fixed seed this p-value is fixed; a wrong law gives p ~ 0
        assert chisquare(counts[weights > 0].numpy(), (p * counts.sum()).numpy()).pvalue > 1e-3
    differ = rows[0] != rows[1]
    # the CDFs agree everywhere but on row 5: only uniforms in (0.75, 0.8) land elsewhere
    assert 0.03 < differ.float().mean() < 0.07
    assert set(rows[0][differ].tolist()) == {6} and set(rows[1][differ].tolist()) == {5}


def test_broadcast_member_gives_every_skill_one_initialisation():
    torch.manual_seed(0)
    body = make_actor(3, 2, 3, hidden=(8,), per_skill=True).module[0].module.body
    obs = torch.randn(5, 3)
    before = body(obs, torch.eye(3)[1].expand(5, 3))
    body.broadcast_member(1)
    for z in range(3):
        torch.testing.assert_close(body(obs, torch.eye(3)[z].expand(5, 3)), before)


def _fit(log_w: torch.Tensor, crn: bool, select: int = 3):
    td = _data()
    cfg, data = bc_task(td)
    # each skill keeps one candidate's network (combine=best), whose parameters the tests read
    extraction = ExtractionConfig(select=select, common_random_numbers=crn, combine="best")
    return train_policy(cfg, data, log_w, torch.device("cpu"), extraction, seed=0), td


@pytest.mark.parametrize("select", [1, 3])
def test_skills_with_the_same_weights_get_the_same_policy(select):
    log_w = torch.randn(64, 1, generator=torch.Generator().manual_seed(3)).expand(64, 3)
    actor, td = _fit(log_w.contiguous(), crn=True, select=select)
    net = actor.module[0].module
    obs = td["observation"]
    locs = [net(obs, torch.eye(3)[z].expand(64, 3))[0] for z in range(3)]
    torch.testing.assert_close(locs[1], locs[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(locs[2], locs[0], rtol=0, atol=1e-6)
    # without common random numbers the same weights give three different policies
    actor, _ = _fit(log_w.contiguous(), crn=False, select=select)
    net = actor.module[0].module
    locs = [net(obs, torch.eye(3)[z].expand(64, 3))[0] for z in range(3)]
    assert float((locs[1] - locs[0]).detach().abs().max()) > 1e-2


def test_skills_with_different_weights_still_get_different_policies():
    gen = torch.Generator().manual_seed(4)
    td = _data()
    # skill z prefers rows whose first observation feature is large, small, or neither
    x = td["observation"][:, 0]
    log_w = torch.stack([3 * x, -3 * x, torch.zeros(64)], dim=1) + 0.01 * torch.randn(
        64, 3, generator=gen
    )
    actor, _ = _fit(log_w, crn=True, select=1)
    net = actor.module[0].module
    obs = td["observation"]
    locs = np.array([net(obs, torch.eye(3)[z].expand(64, 3))[0].detach().numpy() for z in range(3)])
    assert np.abs(locs[0] - locs[1]).max() > 1e-2
