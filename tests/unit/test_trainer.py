"""DOITrainer (exact resume, logging, samplers) and the pre-computation loops."""

from __future__ import annotations

import math
import random
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import OneHotCategorical, ProbabilisticActor
from torchrl.record.loggers.csv import CSVLogger

from doi_torchrl.data.sampling import SkillWeightedSampler
from doi_torchrl.io import ReadBackError
from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.smodice import SMODICELoss
from doi_torchrl.objectives.state_discriminator import StateDiscriminatorLoss
from doi_torchrl.trainers import (
    DOITrainer,
    extract_policy,
    precompute_expert_log_weights,
    train_loss,
)
from doi_torchrl.trainers.loop import logged_scalars
from support import tabular as tb
from support.tabular import multimodal_doi_problem, tabular_doi_loss


@pytest.fixture(scope="module")
def problem():
    return multimodal_doi_problem()


class MinibatchSampler:
    """Random minibatches with its own generator (like the data package's sampler)."""

    def __init__(self, td: TensorDict, batch_size: int, seed: int) -> None:
        self.td, self.batch_size = td, batch_size
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self) -> TensorDict:
        idx = torch.randint(self.td.shape[0], (self.batch_size,), generator=self.generator)
        return self.td[idx]


class TableActor(nn.Module):
    def __init__(self, s: int, z: int, a: int) -> None:
        super().__init__()
        self.obs = nn.Linear(s, a, bias=False)
        self.skill = nn.Linear(z, a, bias=False)

    def forward(self, obs, skill):
        return self.obs(obs) + self.skill(skill)


def _loss_with_actor(problem, seed: int, **kwargs) -> DOILoss:
    base = tabular_doi_loss(problem, 3, seed, epsilon=1.0, diversity_scale=10.0, **kwargs)
    s, a = problem.mdp.num_states, problem.mdp.num_actions
    actor = ProbabilisticActor(
        TensorDictModule(TableActor(s, 3, a), ["observation", "skill"], ["logits"]),
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=OneHotCategorical,
    )
    value = base.get_stateful_net("value_network")
    disc = base.discriminator_loss.get_stateful_net("discriminator")
    return DOILoss(
        value,
        actor,
        disc,
        num_skills=3,
        epsilon=1.0,
        diversity_scale=10.0,
        gamma=problem.mdp.gamma,
        **kwargs,
    )


def _trainer(problem, seed, tmp_path=None, **kw):
    loss = _loss_with_actor(problem, seed)
    return DOITrainer(
        loss,
        MinibatchSampler(problem.td, 16, seed),
        steps_per_phase=(2, 1, 1, 1),
        lrs={"value": 0.05, "discriminator": 0.05, "multiplier": 0.05, "actor": 0.05},
        checkpoint_dir=tmp_path,
        device="cpu",
        **kw,
    )


def test_resume_repeats_an_uninterrupted_run_exactly(problem, tmp_path):
    full = _trainer(problem, seed=0)
    full.train(8, progress=False)

    first = _trainer(problem, seed=0, tmp_path=tmp_path / "run")
    first.train(4, progress=False)  # saves at the end of train()
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["checkpoint.pt"]
    after_save = (random.random(), np.random.rand(), torch.rand(2))  # noqa: NPY002
    # disturb every global RNG: the checkpoint must restore them
    torch.manual_seed(1234), np.random.seed(1234), random.seed(1234)  # noqa: NPY002
    resumed = _trainer(problem, seed=7, tmp_path=tmp_path / "run")  # other init and sampler seed
    assert resumed.load_checkpoint()
    after_load = (random.random(), np.random.rand(), torch.rand(2))  # noqa: NPY002
    assert after_load[:2] == after_save[:2] and torch.equal(after_load[2], after_save[2])
    resumed.load_checkpoint()  # the draws above must not shift the resumed run
    assert resumed.iteration == 4
    resumed.train(8, progress=False)

    for key in ("loss_value", "loss_discriminator", "loss_actor", "loss_multiplier", "eta_l1"):
        assert resumed.history[key] == full.history[key], key
    assert resumed.history["multiplier"] == full.history["multiplier"]
    for a, b in zip(resumed.loss.parameters(), full.loss.parameters(), strict=True):
        assert torch.equal(a, b)


def test_history_logger_and_per_skill_scalars(problem, tmp_path):
    logger = CSVLogger("doi", log_dir=str(tmp_path))
    trainer = _trainer(problem, seed=0, logger=logger)
    history = trainer.train(3, progress=False)
    assert history["iteration"] == [1, 2, 3]
    assert np.array(history["multiplier"]).shape == (3, 3)
    assert np.array(history["kl_estimate"]).shape == (3, 3)
    scalars = tmp_path / "doi" / "scalars" / "train"
    for name in ("multiplier/0", "multiplier/2", "kl_estimate/1", "loss_value", "eta_l1"):
        assert (scalars / f"{name}.csv").is_file(), name


class WithoutSplitScalars(DOILoss):
    """A DOILoss whose output holds the per-skill metadata only as ``[Z]`` tensors."""

    def compute(self, tensordict, terms=("value", "discriminator", "multiplier", "actor")):
        out = super().compute(tensordict, terms)
        return out.exclude(*[k for k in out.keys() if "/" in k])


def test_per_skill_scalars_come_from_the_z_tensors(problem, tmp_path):
    """History and logged per-skill scalars are the same whether or not the loss also writes
    ``multiplier/<z>``-style scalars."""
    runs = {}
    for name, split in (("split", True), ("tensors", False)):
        loss = _loss_with_actor(problem, 0)
        if not split:
            loss.__class__ = WithoutSplitScalars
            probe = loss.compute(problem.td[:4], ("value",))
            assert "multiplier" in probe.keys() and "multiplier/0" not in probe.keys()
        logger = CSVLogger(name, log_dir=str(tmp_path))
        trainer = DOITrainer(
            loss,
            MinibatchSampler(problem.td, 16, 0),
            lrs={"value": 0.05, "discriminator": 0.05, "multiplier": 0.05, "actor": 0.05},
            logger=logger,
            log_every=2,
            device="cpu",
        )
        runs[name] = trainer.train(5, progress=False)
        assert not [k for k in runs[name] if "/" in k]  # no split keys in the history
    assert runs["tensors"] == runs["split"]
    assert runs["tensors"]["iteration"] == [2, 4, 5]
    for name in ("multiplier/0", "multiplier/2", "kl_estimate/0", "kl_estimate/2"):
        split, tensors = (tmp_path / run / "scalars" / "train" / f"{name}.csv" for run in runs)
        assert tensors.read_text() == split.read_text() != "", name
        rows = [line.split(",") for line in tensors.read_text().splitlines()]
        z = int(name[-1])
        assert [int(r[0]) for r in rows] == [2, 4, 5]
        key = name.split("/")[0]
        assert [float(r[1]) for r in rows] == [row[z] for row in runs["tensors"][key]]


def test_logged_scalars_split_z_tensors_and_keep_scalars():
    metrics = {
        "loss_value": torch.tensor(1.5),
        "multiplier": torch.tensor([0.25, 0.5, 0.75]),
        "batch_map": torch.zeros(2, 3),  # neither a scalar nor per skill: not logged
    }
    assert logged_scalars(metrics) == {
        "loss_value": 1.5,
        "multiplier/0": 0.25,
        "multiplier/1": 0.5,
        "multiplier/2": 0.75,
    }


def test_corrupt_or_foreign_checkpoint_is_refused_with_its_path(problem, tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(problem, seed=0, tmp_path=run)
    assert not trainer.load_checkpoint()  # nothing saved yet: a fresh start
    trainer.train(1, progress=False)
    path = run / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:100])  # truncated, as by a full disk
    with pytest.raises(ReadBackError, match=re.escape(f"DOI checkpoint {str(path)!r} cannot be")):
        _trainer(problem, seed=0, tmp_path=run).load_checkpoint()
    torch.save({"loss": {}, "iteration": 3}, path)
    with pytest.raises(ReadBackError, match=r"lacks \['optimizers', 'history', 'rng'"):
        _trainer(problem, seed=0, tmp_path=run).load_checkpoint()
    assert path.is_file()  # refused, not deleted


def test_replay_buffer_sampler_simultaneous_mode_and_fixed_multiplier(problem):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(problem.td.shape[0]), batch_size=16)
    rb.extend(problem.td)
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0, fixed_multiplier=0.5)
    trainer = DOITrainer(loss, rb, mode="simultaneous", steps_per_phase=(2, 0, 0, 0), device="cpu")
    assert set(trainer.optimizers) == {"value", "discriminator"}
    before = [p.detach().clone() for p in loss.parameters()]
    trainer.train(2, progress=False)
    assert all(not torch.equal(a, b) for a, b in zip(before, loss.parameters(), strict=True))
    assert trainer.history["multiplier"][-1] == [0.5, 0.5, 0.5]
    trainer.load_state_dict(trainer.state_dict())  # buffers are not put in the state


def test_non_finite_loss_is_reported(problem):
    td = problem.td.clone()
    td["expert_log_weight"][0] = float("nan")
    # the loss refuses the batch itself, naming the key ...
    trainer = DOITrainer(
        tabular_doi_loss(problem, 3, 0, epsilon=1.0), MinibatchSampler(td, 30, 0), device="cpu"
    )
    with pytest.raises(ValueError, match=r"'expert_log_weight' has \d+ non-finite rows of 30"):
        trainer.train(1, progress=False)
    # ... and with that check off, the trainer still stops at the non-finite loss
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0, check_finite=False)
    trainer = DOITrainer(loss, MinibatchSampler(td, 30, 0), device="cpu")
    with pytest.raises(FloatingPointError, match="loss_value"):
        trainer.train(1, progress=False)


def test_bad_arguments(problem):
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0)
    with pytest.raises(TypeError, match="sample"):
        DOITrainer(loss, object())
    with pytest.raises(ValueError, match="steps_per_phase"):
        DOITrainer(loss, MinibatchSampler(problem.td, 4, 0), steps_per_phase=(1, 1))
    with pytest.raises(ValueError, match="lr groups"):
        DOITrainer(loss, MinibatchSampler(problem.td, 4, 0), lrs={"critic": 1.0})


def test_smodice_pretraining_and_expert_log_weights(problem):
    """train_loss on SMODICE's full batch recovers the exact expert ratios; they get stored."""
    mdp = problem.mdp
    reward = tb.smodice_reward(tb.multimodal_expert(mdp), problem.d_o)
    td = tb.transitions_tensordict(mdp, reward=reward)
    v = nn.Linear(mdp.num_states, 1, bias=False)
    nn.init.zeros_(v.weight)
    loss = SMODICELoss(TensorDictModule(v, ["observation"], ["state_value"]), gamma=mdp.gamma)

    class Full:
        def sample(self):
            return td

    hist = train_loss(loss, Full(), 800, lr=0.05, progress=False, device="cpu")
    assert hist["loss_value"][-1] < hist["loss_value"][0]
    log_w = precompute_expert_log_weights(loss, td, chunk_size=7, device="cpu")
    assert log_w.shape == (td.shape[0], 1) and "expert_log_weight" in td.keys()
    torch.testing.assert_close(log_w.exp().mean(), torch.tensor(1.0))
    got = tb.aggregate_occupancy(mdp, td, log_w.exp())
    assert tb.total_variation(got, problem.expert.occupancy) < 0.02


def test_state_discriminator_pretraining_learns_the_log_ratio():
    torch.manual_seed(0)
    n = 64
    expert = torch.randn(n, 1) + 2.0
    offline = torch.randn(n, 1)

    class Pairs:
        def sample(self):
            return TensorDict({"expert": {"x": expert}, "offline": {"x": offline}}, [n])

    disc = TensorDictModule(nn.Linear(1, 1), ["x"], ["logit"])
    loss = StateDiscriminatorLoss(disc, gradient_penalty=0.0)
    hist = train_loss(loss, Pairs(), 300, lr=0.05, progress=False, device="cpu")
    assert hist["step"] == [0, 100, 200, 299]  # every log_every steps from 0, and the last
    assert hist["accuracy"][-1] > 0.8
    assert float(disc.module.weight.detach()) > 0.5  # the logit grows toward the expert mean


def test_train_loss_refuses_a_non_finite_loss_naming_entry_and_step():
    class Diverges(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.ones(()))
            self.calls = 0

        def forward(self, td):
            self.calls += 1
            scale = float("inf") if self.calls == 3 else 1.0
            return TensorDict({"loss_value": self.w * scale, "extra": self.w.detach()}, [])

    class Empty:
        def sample(self):
            return TensorDict({}, [])

    with pytest.raises(FloatingPointError, match="train_loss: loss_value is inf at step 2"):
        train_loss(Diverges(), Empty(), 5, progress=False, device="cpu")


def test_extract_policy_logs_and_fits_the_weighted_skills(problem, tmp_path):
    """Weight-proportional BC puts each skill's policy on the actions its weights favour."""
    s, a = problem.mdp.num_states, problem.mdp.num_actions
    torch.manual_seed(0)
    actor = ProbabilisticActor(
        TensorDictModule(TableActor(s, 2, a), ["observation", "skill"], ["logits"]),
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=OneHotCategorical,
    )
    td = problem.td
    action = td["action_index"]
    # skill 0 only on action 0, skill 1 only on the other actions
    log_w = torch.stack([(action == 0).float(), (action != 0).float()], -1).log()
    sampler = SkillWeightedSampler(td, log_w, 32, keys=["observation", "action"], seed=0)
    logger = CSVLogger("bc", log_dir=str(tmp_path))
    hist = extract_policy(actor, sampler, 120, lr=0.1, progress=False, logger=logger, log_every=50)
    assert hist["step"] == [0, 50, 100, 119] and list(hist) == ["step", "loss_actor", "lr"]
    # the rate anneals from lr to 0 over the steps (cosine)
    cosine = [0.05 * (1 + math.cos(math.pi * k / 120)) for k in (0, 50, 100, 119)]
    assert hist["lr"] == pytest.approx(cosine)
    assert hist["loss_actor"][-1] < hist["loss_actor"][0]
    logged = tmp_path / "bc" / "scalars" / "extraction"
    assert sorted(p.name for p in logged.iterdir()) == ["loss_actor.csv", "lr.csv"]
    with torch.no_grad():
        obs = td["observation"][:1].expand(2, -1)
        logits = actor.module[0](TensorDict({"observation": obs, "skill": torch.eye(2)}, [2]))
        best = logits["logits"].argmax(-1)
    assert best[0] == 0 and best[1] != 0
