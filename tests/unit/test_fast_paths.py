"""The per-step fast paths give bit-identical results to the ways they replace: the samplers'
batches (TorchRL's ``TensorDictReplayBuffer``, advanced indexing, per-batch one-hot) and the
per-skill networks' dropout (``nn.functional.dropout``), the multi-tensor Adam (the default
loop), compared with ``torch.equal``; the losses' finite check accepts and refuses the batches it
did."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase

from doi_torchrl.data.sampling import SkillWeightedSampler, TransitionSampler, take_rows
from doi_torchrl.models import SkillEnsembleMLP, dropout
from doi_torchrl.objectives.checks import check_finite_batch
from support.replay_reference import replay_buffer_sampler

N, B = 997, 64


def _data(n: int = N) -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    is_init = torch.zeros(n, 1, dtype=torch.bool)
    is_init[::17] = True
    return TensorDict(
        {
            "observation": torch.randn(n, 5, generator=gen),
            "action": torch.rand(n, 2, generator=gen),
            "source": torch.randint(0, 3, (n,), generator=gen),
            "absorbing": torch.zeros(n, 1),
            "next": {
                "observation": torch.randn(n, 5, generator=gen),
                "terminated": torch.rand(n, 1, generator=gen) < 0.1,
            },
            "is_init": is_init,
        },
        [n],
    )


def _replay_buffer_batches(td, steps, *, seed, keys=None, initial=None, initial_keys=()):
    """The batches ``TransitionSampler`` drew through TorchRL's replay buffers."""
    sample = replay_buffer_sampler(
        td, B, seed=seed, keys=keys, initial=initial, initial_keys=initial_keys
    )
    return [sample() for _ in range(steps)]


def _assert_same(a: TensorDictBase, b: TensorDictBase) -> None:
    assert a.batch_size == b.batch_size
    assert list(a.keys(True, True)) == list(b.keys(True, True))  # same keys, same order
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key


@pytest.mark.parametrize("memmap", [False, True])
@pytest.mark.parametrize("with_initial", [False, True])
def test_transition_sampler_draws_the_replay_buffers_batches(tmp_path, memmap, with_initial):
    td = _data()
    if memmap:
        td = td.memmap(tmp_path / "data")
    keys = ["observation", ("next", "observation"), ("next", "terminated"), "absorbing"]
    starts = td["is_init"].reshape(-1).nonzero().squeeze(-1)
    initial_keys = ["observation", "absorbing"]
    sampler = TransitionSampler(
        td,
        B,
        keys=keys,
        seed=3,
        initial_indices=starts,
        initial_keys=initial_keys,
        with_initial=with_initial,
    )
    reference = _replay_buffer_batches(
        td,
        5,
        seed=3,
        keys=keys,
        initial=starts if with_initial else None,
        initial_keys=initial_keys,
    )
    for expected in reference:
        _assert_same(sampler.sample(), expected)
    # the generator is left where the replay buffers left theirs
    follow = torch.Generator().manual_seed(3)
    for _ in range(5 * (2 if with_initial else 1)):
        torch.randint(0, 2, (B,), generator=follow)
    assert torch.equal(sampler.generator.get_state(), follow.get_state())


def test_transition_sampler_all_keys():
    td = _data()
    sampler = TransitionSampler(td, B, seed=11, with_initial=False)
    for expected in _replay_buffer_batches(td, 3, seed=11):
        _assert_same(sampler.sample(), expected)


def test_take_rows_is_indexing():
    td = _data()
    index = torch.randint(0, N, (300,), generator=torch.Generator().manual_seed(1))
    _assert_same(take_rows(td, index), td[index])
    view = td[: N // 2]  # a slice view of the working copy (transitions_td)
    _assert_same(take_rows(view, index % (N // 2)), view[index % (N // 2)])


def test_skill_weighted_sampler_draws_the_same_batches():
    td = _data()
    z = 3
    log_w = torch.randn(N, z, generator=torch.Generator().manual_seed(2))
    sampler = SkillWeightedSampler(td, log_w, 100, keys=["observation", "action"], seed=4)
    gen = torch.Generator().manual_seed(4)  # the draws and the batch, built as they were
    data = td.select("observation", "action")
    per = 100 // z
    for _ in range(4):
        u = torch.rand(z, per, generator=gen, dtype=torch.float64)
        rows = torch.searchsorted(sampler.cdf, u, right=True).clamp_max(N - 1).reshape(-1)
        expected = data[rows].clone()
        skills = torch.arange(z).repeat_interleave(per)
        expected.set("skill", torch.nn.functional.one_hot(skills, z).float())
        expected.set("weight", torch.ones(rows.shape[0], 1))
        batch = sampler.sample()
        _assert_same(batch, expected)
    batch["skill"].zero_()  # a batch's tensors are its own
    _assert_same(sampler.sample().select("skill"), expected.select("skill"))


@pytest.mark.parametrize("shape", [(3, 170, 256), (7,), (2, 33, 5)])
@pytest.mark.parametrize("p", [0.3, 0.5])
def test_dropout_is_functional_dropout(shape, p):
    x = torch.randn(*shape, requires_grad=True)
    grad = torch.randn(*shape)
    results = []
    for fn in (lambda: torch.nn.functional.dropout(x, p, training=True), lambda: dropout(x, p)):
        torch.manual_seed(5)
        first, second = fn(), fn()
        after = torch.rand(4)  # the global generator is left in the same state
        (g,) = torch.autograd.grad(first, x, grad)
        results.append((first, second, after, g))
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_skill_ensemble_training_step_unchanged(monkeypatch):
    """A dropout step of the per-skill body: the same loss and gradients as with
    ``nn.functional.dropout``."""

    def run() -> list[torch.Tensor]:
        torch.manual_seed(0)
        body = SkillEnsembleMLP(6, 4, (32, 32), 3, dropout=0.3).train()
        x = torch.randn(60, 6)
        skill = torch.eye(3).repeat_interleave(20, dim=0)
        out = body(x, skill)
        out.square().mean().backward()
        return [out.detach(), *(p.grad for p in body.parameters())]

    fast = run()
    monkeypatch.setattr(
        "doi_torchrl.models.dropout",
        lambda x, p: torch.nn.functional.dropout(x, p, training=True),
    )
    for a, b in zip(fast, run(), strict=True):
        assert torch.equal(a, b)


def _old_clean(td: TensorDictBase, keys, log_keys) -> bool:
    """The replaced clean-batch test: one ``isfinite(x).all()`` (``x < inf`` for log keys)."""
    flags = [
        (td.get(k) < math.inf).all() if k in log_keys else torch.isfinite(td.get(k)).all()
        for k in keys
    ]
    return bool(torch.stack(flags).all())


@pytest.mark.parametrize(
    ("key", "value"),
    [
        (None, None),
        ("x", math.nan),
        ("x", math.inf),
        ("x", -math.inf),
        ("log_w", math.nan),
        ("log_w", math.inf),
        ("log_w", -math.inf),  # allowed in a log-weight
        ("x", 3e38),  # finite, but the sum overflows: still accepted
        (("next", "y"), math.nan),
    ],
)
def test_finite_check_accepts_and_refuses_as_before(key, value):
    td = TensorDict(
        {
            "x": torch.randn(8, 3),
            "log_w": torch.randn(8, 1),
            "next": {"y": torch.randn(8, 2, dtype=torch.float64)},
        },
        [8],
    )
    if value == 3e38:
        td.get(key).fill_(value)
    elif key is not None:
        td.get(key)[2, 0] = value
    keys, log_keys = ["x", "log_w", ("next", "y")], ["log_w"]
    if _old_clean(td, keys, log_keys):
        check_finite_batch("who", td, keys, log_keys=log_keys)
    else:
        with pytest.raises(ValueError, match=r"who: batch key .* has 1 non-finite rows of 8"):
            check_finite_batch("who", td, keys, log_keys=log_keys)


@pytest.mark.parametrize("weight_decay", [0.0, 1e-4])
def test_foreach_adam_takes_the_default_steps(weight_decay):
    """The recipe's Adam (``foreach=True``) moves the parameters exactly as the CPU default."""
    nets = []
    for foreach in (None, True):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(7, 32), torch.nn.ReLU(), torch.nn.Linear(32, 3))
        opt = torch.optim.Adam(
            net.parameters(), lr=1e-2, weight_decay=weight_decay, foreach=foreach
        )
        gen = torch.Generator().manual_seed(1)
        for _ in range(25):
            x = torch.randn(64, 7, generator=gen)
            loss = net(x).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        nets.append(net)
    for a, b in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert torch.equal(a, b)
