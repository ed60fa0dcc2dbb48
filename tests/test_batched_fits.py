"""Several BC fits trained at once: the sampler's fit-major batches keep each fit's law, and a
stack of F·Z networks trained on them gets, fit by fit, the updates each fit would get alone."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from data_fixtures import bc_task
from doi_torchrl.config import ExtractionConfig
from doi_torchrl.models import ActorAverage, make_actor
from doi_torchrl.pipeline.config import _skill_networks, train_policy
from doi_torchrl.trainers import SkillWeightedSampler, extract_policy


def _data(n: int = 40, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=gen)
    action = 0.9 * torch.tanh(obs[:, :2] + 0.1 * torch.randn(n, 2, generator=gen))
    # row i's observation starts with i: a batch's rows can be read back from it
    obs[:, 0] = torch.arange(n, dtype=obs.dtype)
    return TensorDict({"observation": obs, "action": action}, [n])


def test_fit_major_batches_keep_each_fits_law_and_draw_independently():
    td = _data()
    log_w = torch.full((40, 2), float("-inf"))
    log_w[:10, 0] = 0.0  # skill 0 lives on rows 0-9, skill 1 on rows 30-39
    log_w[30:, 1] = torch.linspace(0.0, 2.0, 10)
    sampler = SkillWeightedSampler(td, log_w, 8, keys=["observation", "action"], seed=0, fits=3)
    batch = sampler.sample()
    assert batch.shape == (24,) and batch["skill"].shape == (24, 6)
    member = batch["skill"].argmax(-1)
    torch.testing.assert_close(member, torch.arange(6).repeat_interleave(4))  # fit f, skill z
    counts = torch.zeros(3, 2, 40)
    for _ in range(400):
        batch = sampler.sample()
        rows = batch["observation"][:, 0].long().reshape(3, 2, 4)
        for f in range(3):
            for z in range(2):
                counts[f, z].index_add_(0, rows[f, z], torch.ones(4))
    assert counts[:, 0, 10:].sum() == 0 and counts[:, 1, :30].sum() == 0  # weight 0: never
    law = torch.softmax(log_w, 0).T  # [Z, N]
    for f in range(3):  # every fit draws each skill's rows ∝ η_z
        freq = counts[f] / counts[f].sum(-1, keepdim=True)
        assert float((freq - law).abs().sum(-1).max()) < 0.12
    # the fits draw different rows (independent uniforms)
    batch = sampler.sample()
    rows = batch["observation"][:, 0].long().reshape(3, 8)
    assert not torch.equal(rows[0], rows[1]) and not torch.equal(rows[1], rows[2])
    for fits in (0, 2.5, True):
        with pytest.raises(ValueError, match="fits"):
            SkillWeightedSampler(td, log_w, 8, keys=["observation", "action"], fits=fits)
    with pytest.raises(ValueError, match="fits"):
        SkillWeightedSampler(td, log_w, 8, keys=["observation", "action"], mode="weighted", fits=2)


class _Replay:
    """A sampler that serves recorded batches (for training another actor on them)."""

    def __init__(self, batches, fits: int) -> None:
        self.batches, self.fits, self.device = iter(batches), fits, torch.device("cpu")

    def sample(self):
        return next(self.batches)


def test_a_stack_of_fits_trains_each_fit_as_it_would_train_alone():
    td = _data()
    log_w = torch.randn(40, 2, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    alone = [make_actor(3, 2, 2, hidden=(8, 8), per_skill=True) for _ in range(2)]
    stack = make_actor(3, 2, 4, hidden=(8, 8), per_skill=True)
    for f, actor in enumerate(alone):
        _skill_networks(stack).copy_members(_skill_networks(actor), 2 * f, 0, 2)
    sampler = SkillWeightedSampler(td, log_w, 6, keys=["observation", "action"], seed=0, fits=2)
    batches = [sampler.sample() for _ in range(5)]
    history = extract_policy(
        stack, _Replay(copy.deepcopy(batches), 2), 5, lr=1e-2, progress=False, log_every=1
    )
    losses = []
    for f, actor in enumerate(alone):  # fit f alone on its block of every batch
        own = []
        for batch in batches:
            block = batch[6 * f : 6 * (f + 1)].clone()
            block.set("skill", block["skill"][:, 2 * f : 2 * f + 2])
            own.append(block)
        losses.append(
            extract_policy(actor, _Replay(own, 1), 5, lr=1e-2, progress=False, log_every=1)[
                "loss_actor"
            ]
        )
        mine, theirs = _skill_networks(actor), _skill_networks(stack)
        pairs = zip([*mine.weights, *mine.biases], [*theirs.weights, *theirs.biases], strict=True)
        for a, b in pairs:  # the same parameters, and the last step's gradient at full scale
            torch.testing.assert_close(a, b[2 * f : 2 * f + 2], rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(a.grad, b.grad[2 * f : 2 * f + 2], rtol=1e-4, atol=1e-6)
    # the logged loss is the mean of the fits' losses
    expected = [(a + b) / 2 for a, b in zip(*losses, strict=True)]
    torch.testing.assert_close(torch.tensor(history["loss_actor"]), torch.tensor(expected))


def test_train_policy_fits_its_candidates_together_from_their_own_initialisations():
    """Candidate k starts where a fit seeded ``seed + 1000 k`` would start, ends elsewhere, and
    the candidates end apart (independent fits, not copies of one)."""
    cfg, data = bc_task(_data(64), bc_steps=30)
    log_w = torch.randn(64, 3, generator=torch.Generator().manual_seed(2))
    extraction = ExtractionConfig(select=3)
    actor = train_policy(cfg, data, log_w, torch.device("cpu"), extraction, seed=5)
    assert isinstance(actor, ActorAverage) and len(actor.members) == 3
    obs = torch.randn(16, 3)
    skill = torch.eye(3).repeat_interleave(16, 0)
    outs = []
    for k, member in enumerate(actor.members):
        body = _skill_networks(member)
        torch.manual_seed(5 + 1000 * k)
        start = make_actor(3, 2, 3, hidden=(16, 16), per_skill=True)
        start_body = _skill_networks(start)
        moved = [
            float((a - b).detach().abs().max())
            for a, b in zip(body.weights, start_body.weights, strict=True)
        ]
        assert 0 < max(moved) < 0.2  # trained, from this seed's initialisation
        outs.append(body(obs.repeat(3, 1), skill))
    assert float((outs[0] - outs[1]).detach().abs().max()) > 1e-2
    assert len(actor.selection_scores) == 3 and all(len(s) == 3 for s in actor.selection_scores)
