"""The training loops' shared pieces: one update (``optimize``), the loop (``train_loop``: history,
logging, per-skill scalars) and exact resume (``Checkpoint``), driven the way the recipe drives
them (``support.tabular.alternate``, the recipe's DOI phases; a plain loop for c(s) and SMODICE)."""

from __future__ import annotations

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

from doi_torchrl.io import ReadBackError
from doi_torchrl.objectives.doi import DOILoss
from doi_torchrl.objectives.smodice import SMODICELoss
from doi_torchrl.objectives.state_discriminator import StateDiscriminatorLoss
from doi_torchrl.trainers import Checkpoint, optimize, precompute_expert_log_weights, train_loop
from doi_torchrl.trainers.loop import logged_scalars
from support import tabular as tb
from support.tabular import alternate, multimodal_doi_problem, tabular_doi_loss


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


LRS = {"value": 0.05, "discriminator": 0.05, "multiplier": 0.05, "actor": 0.05}


def _run(problem, seed, iterations, checkpoint=None, **kw):
    """``(loss, history)`` of alternating DOI with an actor on minibatches of 16."""
    loss = _loss_with_actor(problem, seed)
    sampler = MinibatchSampler(problem.td, 16, seed)
    history = alternate(
        loss, sampler, iterations, steps=(2, 1, 1, 1), lrs=LRS, checkpoint=checkpoint, **kw
    )
    return loss, history


def test_resume_repeats_an_uninterrupted_run_exactly(problem, tmp_path):
    full_loss, full = _run(problem, 0, 8)

    path = tmp_path / "run" / "checkpoint.pt"
    _run(problem, 0, 4, checkpoint=path)  # saves at the end
    assert sorted(p.name for p in path.parent.iterdir()) == ["checkpoint.pt"]
    # disturb every global RNG and start from another init and sampler seed: the checkpoint
    # restores all of them
    torch.manual_seed(1234), np.random.seed(1234), random.seed(1234)  # noqa: NPY002
    resumed_loss, resumed = _run(problem, 7, 8, checkpoint=path)

    assert resumed["iteration"] == full["iteration"] == list(range(1, 9))
    for key in ("loss_value", "loss_discriminator", "loss_actor", "loss_multiplier", "eta_l1"):
        assert resumed[key] == full[key], key
    assert resumed["multiplier"] == full["multiplier"]
    for a, b in zip(resumed_loss.parameters(), full_loss.parameters(), strict=True):
        assert torch.equal(a, b)


def test_checkpoint_restores_the_global_rngs_it_saved(tmp_path):
    net = nn.Linear(2, 1)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    gen = torch.Generator().manual_seed(5)
    state = Checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={"net": opt})
    state.generators["sampler"] = gen
    state.history["step"] = [0, 1]
    state.save(2)
    after_save = (random.random(), np.random.rand(), torch.rand(2), torch.rand(2, generator=gen))  # noqa: NPY002
    torch.manual_seed(1), np.random.seed(1), random.seed(1)  # noqa: NPY002
    torch.rand(3, generator=gen)
    again = Checkpoint(
        tmp_path / "c.pt",
        modules={"net": net},
        optimizers={"net": opt},
        generators={"sampler": gen},
    )
    assert again.load() and again.step == 2 and again.history == {"step": [0, 1]}
    after_load = (random.random(), np.random.rand(), torch.rand(2), torch.rand(2, generator=gen))  # noqa: NPY002
    assert after_load[:2] == after_save[:2]
    assert torch.equal(after_load[2], after_save[2]) and torch.equal(after_load[3], after_save[3])


def test_checkpoint_keeps_a_learning_rate_schedule_and_refuses_one_it_lacks(tmp_path):
    """A cosine schedule resumed from a checkpoint continues at the saved step's rate; a file
    saved without the schedule is refused, naming what it lacks."""

    def cosine():
        net = nn.Linear(2, 1)
        opt = torch.optim.Adam(net.parameters(), lr=0.1)
        return net, opt, torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=10)

    net, opt, schedule = cosine()
    for _ in range(4):
        opt.step()
        schedule.step()
    parts = {"modules": {"net": net}, "optimizers": {"net": opt}}
    Checkpoint(tmp_path / "c.pt", **parts, schedulers={"net": schedule}).save(4)
    rates = []
    for _ in range(3):
        opt.step()
        schedule.step()
        rates.append(opt.param_groups[0]["lr"])

    net, opt, schedule = cosine()  # a fresh process's objects
    again = Checkpoint(
        tmp_path / "c.pt",
        modules={"net": net},
        optimizers={"net": opt},
        schedulers={"net": schedule},
    )
    assert again.load() and again.step == 4
    resumed = []
    for _ in range(3):
        opt.step()
        schedule.step()
        resumed.append(opt.param_groups[0]["lr"])
    assert resumed == rates

    Checkpoint(tmp_path / "plain.pt", **parts).save(1)
    lacking = Checkpoint(tmp_path / "plain.pt", **parts, schedulers={"net": schedule})
    with pytest.raises(
        ReadBackError, match=r"lacks \[\"schedulers \['net'\] \(it holds \[\]\)\"\]"
    ):
        lacking.load()


def test_history_logger_and_per_skill_scalars(problem, tmp_path):
    logger = CSVLogger("doi", log_dir=str(tmp_path))
    _, history = _run(problem, 0, 3, logger=logger)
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
        sampler = MinibatchSampler(problem.td, 16, 0)
        runs[name] = alternate(
            loss, sampler, 5, steps=(1, 1, 1, 1), lrs=LRS, logger=logger, log_every=2
        )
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
    path = tmp_path / "run" / "checkpoint.pt"
    loss = _loss_with_actor(problem, 0)
    opt = {"value": torch.optim.Adam(loss.module_parameters()["value"])}
    state = Checkpoint(path, modules={"loss": loss}, optimizers=opt)
    assert not state.load()  # nothing saved yet: a fresh start
    state.save(1)
    path.write_bytes(path.read_bytes()[:100])  # truncated, as by a full disk
    with pytest.raises(ReadBackError, match=re.escape(f"checkpoint {str(path)!r} cannot be")):
        state.load()
    torch.save({"modules": {}, "step": 3}, path)
    with pytest.raises(ReadBackError, match=r"lacks \['optimizers', 'history', 'rng'"):
        state.load()
    state.save(1)  # another loop's optimisers: named, not loaded
    other = Checkpoint(path, modules={"loss": loss}, optimizers={"actor": opt["value"]})
    with pytest.raises(ReadBackError, match=r"optimizers \['actor'\] \(it holds \['value'\]\)"):
        other.load()
    assert path.is_file()  # refused, not deleted


def test_replay_buffer_sampler_and_fixed_multiplier(problem):
    """Any ``sample()`` source drives the phases (a TorchRL replay buffer here); a fixed
    multiplier has no phase of its own and stays at its value."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(problem.td.shape[0]), batch_size=16)
    rb.extend(problem.td)
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0, fixed_multiplier=0.5)
    assert {k for k, p in loss.module_parameters().items() if p} == {"value", "discriminator"}
    before = [p.detach().clone() for p in loss.parameters()]
    history = alternate(loss, rb, 2, steps=(2, 1, 1, 0))
    assert all(not torch.equal(a, b) for a, b in zip(before, loss.parameters(), strict=True))
    assert history["multiplier"][-1] == [0.5, 0.5, 0.5]
    assert "loss_multiplier" not in history


def test_non_finite_loss_is_reported(problem):
    td = problem.td.clone()
    td["expert_log_weight"][0] = float("nan")
    # the loss refuses the batch itself, naming the key ...
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0)
    with pytest.raises(ValueError, match=r"'expert_log_weight' has \d+ non-finite rows of 30"):
        alternate(loss, MinibatchSampler(td, 30, 0), 1)
    # ... and with that check off, the update still stops at the non-finite loss, naming it
    loss = tabular_doi_loss(problem, 3, 0, epsilon=1.0, check_finite=False)
    with pytest.raises(FloatingPointError, match="DOI: loss_value is nan at iteration 1"):
        alternate(loss, MinibatchSampler(td, 30, 0), 1)


def _fit(loss, sampler, steps: int, lr: float) -> dict:
    """A plain loop, as the recipe fits c(s) and SMODICE's V_E."""
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)

    def update(step):
        return optimize(loss(sampler.sample()), [optimizer], who="fit", where=f"step {step}")

    return train_loop(update, steps, progress=False)


def test_smodice_pretraining_and_expert_log_weights(problem):
    """SMODICE's V_E fitted on its full batch recovers the exact expert ratios; they get
    stored."""
    mdp = problem.mdp
    reward = tb.smodice_reward(tb.multimodal_expert(mdp), problem.d_o)
    td = tb.transitions_tensordict(mdp, reward=reward)
    v = nn.Linear(mdp.num_states, 1, bias=False)
    nn.init.zeros_(v.weight)
    loss = SMODICELoss(TensorDictModule(v, ["observation"], ["state_value"]), gamma=mdp.gamma)

    class Full:
        def sample(self):
            return td

    hist = _fit(loss, Full(), 800, lr=0.05)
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
    hist = _fit(loss, Pairs(), 300, lr=0.05)
    assert hist["step"] == [0, 100, 200, 299]  # every log_every steps from 0, and the last
    assert hist["accuracy"][-1] > 0.8
    assert float(disc.module.weight.detach()) > 0.5  # the logit grows toward the expert mean


def test_an_update_refuses_a_non_finite_loss_naming_entry_and_step():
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

    with pytest.raises(FloatingPointError, match="fit: loss_value is inf at step 2"):
        _fit(Diverges(), Empty(), 5, lr=0.1)
