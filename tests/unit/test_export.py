"""Exported skill policies (pipeline.export_policies): what a user feeding them gets."""

from __future__ import annotations

import json

import pytest
import torch

from doi_torchrl.models import DeployablePolicy, load_policy, make_actor
from doi_torchrl.pipeline import export_policies

OBS, ACT, Z = 6, 3, 2


@pytest.fixture(scope="module", params=["per_skill", "shared"])
def exported(request, tmp_path_factory):
    """Both actor kinds: one network per skill (the recipes' skill policies, with dropout in
    training) and one network reading [s, one-hot z]."""
    torch.manual_seed(0)
    stats = (torch.randn(OBS), torch.rand(OBS) + 0.5)
    if request.param == "per_skill":
        actor = make_actor(OBS, ACT, Z, stats=stats, hidden=(16, 8), per_skill=True, dropout=0.3)
    else:
        actor = make_actor(OBS, ACT, Z, stats=stats, hidden=(16,))
    out = tmp_path_factory.mktemp("policies")
    paths = export_policies(actor, Z, OBS, out, {"observation_keys": ["observation"]})
    return actor, paths, out


def test_exported_program_acts_as_the_actor_acts_deterministically(exported):
    """Each skill's program gives the actor's own deterministic action tanh(loc) for that skill
    (the actor in training mode still: dropout is never part of acting)."""
    actor, paths, _ = exported
    net = actor.module[0].module
    obs = torch.randn(5, OBS)
    for z, path in enumerate(paths):
        skill = torch.nn.functional.one_hot(torch.full((5,), z), Z).float()
        with torch.no_grad():
            net.eval()
            expected = net.deterministic_action(obs, skill)
            net.train()
        program = torch.export.load(str(path)).module()
        torch.testing.assert_close(program(obs), expected, rtol=1e-6, atol=1e-6)


def test_a_per_skill_program_holds_its_skills_network_alone(tmp_path):
    """With one network per skill, a skill's program stores 1/Z of the actor's parameters."""
    actor = make_actor(OBS, ACT, 3, hidden=(16, 8), per_skill=True)
    (path, *_) = export_policies(actor, 3, OBS, tmp_path, {})
    program = torch.export.load(str(path))
    stored = sum(program.state_dict[n].numel() for n in program.graph_signature.parameters)
    body = actor.module[0].module.body
    assert stored == sum(p.numel() for p in body.parameters()) // 3


def test_exported_program_matches_the_actor_and_casts_float64(exported):
    actor, paths, out = exported
    obs = torch.randn(5, OBS)
    for z, path in enumerate(paths):
        program = torch.export.load(str(path)).module()
        expected = DeployablePolicy(actor, z, Z)(obs)
        torch.testing.assert_close(program(obs), expected, rtol=0, atol=0)
        got64 = program(obs.double())  # cast inside the program
        assert got64.dtype == torch.float32
        torch.testing.assert_close(got64, expected, rtol=0, atol=0)
        assert program(torch.randn(1, OBS)).shape == (1, ACT)  # any batch size
    info = json.loads((out / "policies.json").read_text())
    assert info["input"]["shape"] == ["B", OBS] and "float64" in info["input"]["dtype"]
    assert "NaN" in info["input"]["non_finite"]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_exported_program_refuses_non_finite_observations(exported, bad):
    _, paths, _ = exported
    program = torch.export.load(str(paths[1])).module()
    obs = torch.randn(4, OBS)
    obs[2, 3] = bad
    with pytest.raises(RuntimeError, match=r"skill 1: the observation holds NaN or inf"):
        program(obs)
    with pytest.raises(RuntimeError, match=r"NaN or inf"):
        program(obs.double())


@pytest.mark.parametrize("shape", [(OBS,), (3, OBS + 1), (3, OBS - 1), (2, 3, OBS)])
def test_wrongly_shaped_observations_are_refused(exported, shape):
    actor, paths, _ = exported
    obs = torch.zeros(shape)
    # the raw program refuses through torch's guards (no silent garbage)
    with pytest.raises((RuntimeError, AssertionError, IndexError, ValueError)):
        torch.export.load(str(paths[0])).module()(obs)
    # load_policy and the eager module name what was expected and what came
    got = ", ".join(map(str, shape))
    expected = rf"expected observation \[B, {OBS}\] float32, got shape \[{got}\] float32"
    with pytest.raises(ValueError, match=expected):
        load_policy(paths[0])(obs)
    with pytest.raises(ValueError, match=expected):
        DeployablePolicy(actor, 0, Z)(obs)


def test_load_policy_runs_the_program_and_names_a_corrupt_file(exported, tmp_path):
    _, paths, _ = exported
    obs = torch.randn(3, OBS)
    policy = load_policy(paths[0])
    assert policy.obs_dim == OBS
    torch.testing.assert_close(policy(obs), torch.export.load(str(paths[0])).module()(obs))
    bad = tmp_path / "skill_0.pt2"
    bad.write_bytes(paths[0].read_bytes()[:200])
    with pytest.raises(ValueError, match=r"exported policy .*skill_0\.pt2.* cannot be read"):
        load_policy(bad)
