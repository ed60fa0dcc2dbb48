"""Policy extraction: the weight-proportional sampler and the recipe's fit it drives
(``recipes/doi.py``, ``fit_policy``)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.record.loggers.csv import CSVLogger

from doi_torchrl.config import ExtractionConfig
from doi_torchrl.data.sampling import SkillWeightedSampler
from support.data import bc_task
from support.recipes import load_recipe


@pytest.fixture(scope="module")
def fit_policy():
    return load_recipe().fit_policy


def _data(n: int) -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 3, generator=gen)
    return TensorDict({"observation": obs, "action": torch.rand(n, 2, generator=gen) - 0.5}, [n])


def _rows(td: TensorDict, batch: TensorDict) -> torch.Tensor:
    """The dataset row of every batch row (actions are unique here)."""
    match = (batch["action"][:, None, :] == td["action"][None, :, :]).all(-1)
    return match.float().argmax(1)


def test_batches_are_skill_major_and_draw_each_skill_in_proportion_to_its_weights():
    """B/Z rows per skill, skill 0 first; skill z's rows follow η_z (rows of weight 0 never)."""
    td = _data(600)
    log_w = torch.zeros(600, 2)
    log_w[:300, 1] = float("-inf")  # skill 1 only on rows 300…599
    log_w[:100, 0] = 2.0  # skill 0: rows 0…99 weigh e² times the others
    sampler = SkillWeightedSampler(td, log_w, 20_000, keys=["observation", "action"], seed=0)
    batch = sampler.sample()
    skills = batch["skill"].argmax(-1).reshape(2, 10_000)
    assert (skills == torch.tensor([[0], [1]])).all() and (batch["weight"] == 1).all()
    rows = _rows(td, batch).reshape(2, 10_000)
    assert (rows[1] >= 300).all()
    share = float((rows[0] < 100).float().mean())  # 100 e² / (100 e² + 500)
    expected = 100 * torch.e**2 / (100 * torch.e**2 + 500)
    assert abs(share - expected) < 0.02


def test_a_restored_sampler_draws_the_same_batches():
    td = _data(500)
    log_w = torch.randn(500, 3, generator=torch.Generator().manual_seed(1))
    keys = ["observation", "action"]
    sampler = SkillWeightedSampler(td, log_w, 30, keys=keys, seed=0)
    sampler.sample()
    state = sampler.state_dict()
    first = sampler.sample()
    again = SkillWeightedSampler(td, log_w, 30, keys=keys, seed=9)
    again.load_state_dict(state)
    torch.testing.assert_close(again.sample(), first)


def test_fit_policy_fits_with_dropout_and_returns_an_acting_policy(fit_policy, tmp_path):
    """``fit_policy`` fits one network per skill with the extraction's dropout and returns it
    in ``eval()`` mode: its actions are deterministic and follow each skill's weighted actions."""
    n = 400
    obs = torch.randn(n, 3, generator=torch.Generator().manual_seed(0))
    action = torch.where(torch.arange(n)[:, None] % 2 == 0, 0.6, -0.6).expand(n, 2)
    td = TensorDict({"observation": obs, "action": action.clone()}, [n])
    log_w = torch.stack([(action[:, 0] > 0).float(), (action[:, 0] < 0).float()], -1).log()
    preset, data = bc_task(td, bc_steps=300)
    logger = CSVLogger("bc", log_dir=str(tmp_path))
    actor = fit_policy(
        data, log_w, preset, ExtractionConfig(), seed=0, logger=logger, progress=False
    )
    net = actor.module[0].module
    assert not actor.training and net.body.dropout == 0.3
    probe = torch.randn(8, 3)
    with torch.no_grad():
        a0 = net.deterministic_action(probe, torch.eye(2)[[0] * 8])
        a1 = net.deterministic_action(probe, torch.eye(2)[[1] * 8])
        assert torch.equal(a0, net.deterministic_action(probe, torch.eye(2)[[0] * 8]))
    assert (a0 > 0.2).all() and (a1 < -0.2).all()  # each skill on its own actions (±0.6)
    # logged every 100 steps and at the last: the loss falls, the rate anneals from lr to 0
    logged = tmp_path / "bc" / "scalars" / "extraction"
    assert sorted(p.name for p in logged.iterdir()) == ["loss_actor.csv", "lr.csv"]
    rows = [line.split(",") for line in (logged / "lr.csv").read_text().splitlines()]
    assert [int(r[0]) for r in rows] == [0, 100, 200, 299]
    cosine = [0.5e-3 * (1 + math.cos(math.pi * k / 300)) for k in (0, 100, 200, 299)]
    assert [float(r[1]) for r in rows] == pytest.approx(cosine)
    loss = [float(line.split(",")[1]) for line in (logged / "loss_actor.csv").read_text().split()]
    assert loss[-1] < loss[0]
