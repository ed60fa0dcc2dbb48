"""``compile=true``: SMODICE's and the DOI phases' losses through ``torch.compile`` (inductor's
CPU kernels, built with the machine's C++ compiler) take the eager updates up to float rounding
(relative 1e-4 after a few Adam steps); where compiling fails, the stage says so in one line and
runs eagerly."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from doi_torchrl.config import DOIConfig, ExtractionConfig
from doi_torchrl.data.layout import EXPERT_LOG_WEIGHT
from doi_torchrl.data.task_data import build_task_data
from doi_torchrl.objectives.checks import check_finite_batch
from doi_torchrl.pipeline import dataset_skill_log_weights
from doi_torchrl.trainers import compiled
from support.data import make_dataset
from support.recipes import REPO

#: a compiled update against the eager one: float rounding, not another update
TOLERANCE = {"rtol": 1e-4, "atol": 1e-5}

PRESET = SimpleNamespace(
    batch_size=32,
    hidden=(16, 16),
    disc_hidden=(16, 16),
    lr=1e-3,
    state_disc_steps=4,
    smodice_steps=4,
    doi_iterations=2,
    steps_per_phase=SimpleNamespace(value=2, discriminator=2, multiplier=2),
    skill_disc_lr=1e-3,
    multiplier_lr=1e-2,
    checkpoint_every=100,
    bc_steps=4,
)


def test_compiled_is_the_function_itself_when_off():
    def f(x):
        return x

    assert compiled(f, enabled=False, what="f") is f


def _task_data():
    expert, offline = make_dataset(4, 8, expert=True, seed=1), make_dataset(6, 10, seed=0)
    return build_task_data(expert, offline, [("pos", None)], [("vel", [0, 2])])


def _fit_doi(recipe, data, preset, tmp_path, *, compile: bool):
    """The recipe's DOI stage (|Z| = 2, seed 0) on ``data``: the loss and whole-dataset log η_z."""
    loss, _ = recipe.fit_doi(
        data,
        DOIConfig(num_skills=2),
        preset,
        gamma=0.9,
        seed=0,
        progress=False,
        checkpoint=tmp_path / f"doi-{compile}.pt",
        compile=compile,
    )
    return loss, dataset_skill_log_weights(loss, data.offline_td)


def test_a_compiled_doi_phase_takes_the_eager_steps(recipe, tmp_path):
    """The value phase (V_z on eq. 11 with the reward of eq. 14), compiled and eager from the
    same seed on the same expert log-weights: the same V_z and log η_z up to rounding."""
    results = {}
    for compile in (False, True):
        data = _task_data()
        gen = torch.Generator().manual_seed(0)
        log_w = torch.randn(data.offline_td.shape[0], 1, generator=gen)
        data.offline_td.set(EXPERT_LOG_WEIGHT, log_w)
        value_only = SimpleNamespace(
            **{
                **vars(PRESET),
                "steps_per_phase": SimpleNamespace(value=3, discriminator=0, multiplier=0),
            }
        )
        loss, log_eta = _fit_doi(recipe, data, value_only, tmp_path, compile=compile)
        results[compile] = (loss.state_dict(), log_eta)
    (state0, eta0), (state1, eta1) = results[False], results[True]
    for key in state0:
        torch.testing.assert_close(state1[key], state0[key], **TOLERANCE)
    torch.testing.assert_close(eta1, eta0, **TOLERANCE)
    assert not torch.equal(eta0, torch.zeros_like(eta0))  # V_z moved: the weights are not flat


@pytest.mark.slow
def test_every_compiled_stage_takes_the_eager_updates(recipe, tmp_path):
    """SMODICE and the three DOI phases compiled (c(s) and BC eager in both) from the same
    seeds: the same expert ratios, DOI weights and policy up to rounding."""
    results = {}
    for compile in (False, True):
        data = _task_data()
        ratios = recipe.fit_expert_ratios(
            data, PRESET, gamma=0.9, seed=0, progress=False, compile=compile
        )
        data.offline_td.set(EXPERT_LOG_WEIGHT, ratios.log_weights)
        _, log_eta = _fit_doi(recipe, data, PRESET, tmp_path, compile=compile)
        actor = recipe.fit_policy(data, log_eta, PRESET, ExtractionConfig(), seed=0, progress=False)
        results[compile] = (ratios.log_weights, ratios.reward, log_eta, actor.state_dict())
    (w0, r0, eta0, pi0), (w1, r1, eta1, pi1) = results[False], results[True]
    assert torch.equal(r1, r0)  # c(s) is eager in both
    torch.testing.assert_close(w1, w0, **TOLERANCE)
    torch.testing.assert_close(eta1, eta0, **TOLERANCE)
    for key in pi0:
        torch.testing.assert_close(pi1[key], pi0[key], **TOLERANCE)


def test_without_a_cpp_compiler_a_compiled_loss_runs_eagerly(tmp_path):
    """Inductor pointed at a C++ compiler that does not exist (and no kernel cache): the first
    call says why in one line, then this and every later call give the eager loss."""
    script = textwrap.dedent(
        """
        import torch, torch._inductor.config as inductor
        from doi_torchrl.trainers import compiled
        inductor.cpp.cxx = ("/nonexistent/c++",)
        inductor.fx_graph_cache = False
        def loss(x):
            return (x.sin() * 2).sum()
        f = compiled(loss, enabled=True, what="test loss")
        x = torch.arange(4.0)
        assert torch.equal(f(x), loss(x)) and torch.equal(f(x), loss(x))
        print("ok")
        """
    )
    env = {"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor"), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[-1] == "ok"
    (said,) = [line for line in lines if line.startswith("test loss:")]
    assert said.endswith("; running it eagerly") and "torch.compile failed" in said


def test_a_compiled_loss_refuses_a_non_finite_batch_naming_the_key():
    """Inside a compiled graph the finite check is an assertion per key: a NaN still stops the
    step, with the key named."""

    def loss(td):
        check_finite_batch("TestLoss", td, ["observation", "action"])
        return td["observation"].sum() + td["action"].sum()

    f = compiled(loss, enabled=True, what="test loss")
    clean = TensorDict({"observation": torch.ones(4, 2), "action": torch.zeros(4, 1)}, [4])
    assert float(f(clean)) == 8.0
    bad = clean.clone()
    bad["action"][1] = float("nan")
    with pytest.raises(RuntimeError, match="TestLoss: batch key 'action' has non-finite rows"):
        f(bad)
