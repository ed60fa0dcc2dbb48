"""Averaged extraction (``extraction.combine="average"``) and the cosine BC schedule
(``extraction.lr_schedule="cosine"``): what the ensemble does, how it is saved, exported and
rebuilt, and what the schedule does to the learning rate."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from data_fixtures import bc_task
from doi_torchrl.config import ExtractionConfig
from doi_torchrl.models import ActorAverage, DeployablePolicy, make_actor
from doi_torchrl.pipeline import export_policies
from doi_torchrl.pipeline.config import actor_from_config, train_policy
from doi_torchrl.trainers import SkillWeightedSampler
from doi_torchrl.trainers.extraction import extract_policy

OBS, ACT, Z = 3, 2, 3


def _batch(n: int = 7, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    skill = torch.eye(Z)[torch.randint(Z, (n,), generator=gen)]
    return TensorDict({"observation": torch.randn(n, OBS, generator=gen), "skill": skill}, [n])


def _members(k: int = 3) -> list:
    torch.manual_seed(0)
    return [make_actor(OBS, ACT, Z, hidden=(8,), per_skill=True) for _ in range(k)]


def test_deterministic_action_is_the_mean_of_the_members_actions():
    members = _members()
    average = ActorAverage(members)
    td = _batch()
    with torch.no_grad():
        expected = torch.stack([m(td.copy())["action"] for m in members]).mean(0)
        for mode in (None, ExplorationType.DETERMINISTIC):
            if mode is None:
                got = average(td.copy())["action"]
            else:
                with set_exploration_type(mode):
                    got = average(td.copy())["action"]
            torch.testing.assert_close(got, expected, rtol=0, atol=1e-7)
    # the members really differ, so the mean is not any one of them
    with torch.no_grad():
        single = members[0](td.copy())["action"]
    assert float((single - expected).abs().max()) > 1e-3


def test_random_exploration_samples_one_member_per_row():
    # members that always write one constant action each: a row must carry one of them
    constants = [torch.full((ACT,), float(c)) for c in (-0.5, 0.1, 0.7)]
    members = [
        TensorDictModule(
            lambda obs, skill, c=c: c.expand(*obs.shape[:-1], ACT),
            in_keys=["observation", "skill"],
            out_keys=["action"],
        )
        for c in constants
    ]
    average = ActorAverage(members)
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.RANDOM):
        action = average(_batch(n=300))["action"]
    first = action[:, 0]
    assert torch.equal(action[:, 0], action[:, 1])  # one member for the whole row
    counts = [int((first == c[0]).sum()) for c in constants]
    assert sum(counts) == 300 and min(counts) > 60  # each member drawn about a third of the time


def test_members_reading_different_keys_are_refused():
    other = make_actor(OBS, ACT, Z, hidden=(8,), obs_key="state")
    with pytest.raises(ValueError, match="different keys"):
        ActorAverage([_members(1)[0], other])
    with pytest.raises(ValueError, match="at least one"):
        ActorAverage([])


def test_exported_average_matches_the_ensemble(tmp_path):
    members = _members()
    average = ActorAverage(members)
    paths = export_policies(average, Z, OBS, tmp_path, {"observation_keys": ["observation"]})
    obs = torch.randn(5, OBS)
    for z, path in enumerate(paths):
        td = TensorDict({"observation": obs, "skill": torch.eye(Z)[z].expand(5, Z)}, [5])
        with torch.no_grad():
            expected = average(td)["action"]
        program = torch.export.load(str(path)).module()
        torch.testing.assert_close(program(obs), expected, rtol=0, atol=1e-6)
        torch.testing.assert_close(DeployablePolicy(average, z, Z)(obs), expected)
    with pytest.raises(TypeError, match="built by make_actor"):
        DeployablePolicy(torch.nn.Linear(2, 2), 0, Z)


def _task(n: int = 64):
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(n, OBS, generator=gen)
    action = 0.9 * torch.tanh(obs[:, :ACT] + 0.1 * torch.randn(n, ACT, generator=gen))
    td = TensorDict({"observation": obs, "action": action}, [n])
    cfg, data = bc_task(td)
    return cfg, data, td


def test_train_policy_averages_every_candidate_and_the_config_rebuilds_it():
    cfg, data, td = _task()
    log_w = torch.randn(64, Z, generator=torch.Generator().manual_seed(2))
    extraction = ExtractionConfig(select=3, combine="average")
    actor = train_policy(cfg, data, log_w, torch.device("cpu"), extraction, seed=0)
    assert isinstance(actor, ActorAverage) and len(actor.members) == 3
    assert len(actor.selection_scores) == 3 and len(actor.selection_scores[0]) == Z
    # the candidates are the fits "best" chooses from: same seeds, same held-out rows
    best_of = ExtractionConfig(select=3, combine="best")
    best = train_policy(cfg, data, log_w, torch.device("cpu"), best_of, seed=0)
    assert not isinstance(best, ActorAverage)
    assert best.selection_scores == actor.selection_scores
    # a saved ensemble loads into the network its config builds (strict: same members)
    rebuilt = actor_from_config(cfg, data, Z, extraction=extraction)
    rebuilt.load_state_dict(actor.state_dict())
    batch = td.select("observation").set("skill", torch.eye(Z)[torch.arange(64) % Z])
    with torch.no_grad():
        torch.testing.assert_close(rebuilt(batch.copy())["action"], actor(batch.copy())["action"])
    # one candidate, or combine="best": a plain actor
    one = ExtractionConfig(select=1, combine="average")
    single = actor_from_config(cfg, data, Z, extraction=one)
    assert not isinstance(single, ActorAverage)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("combine", "median", "extraction.combine must be best | average"),
        ("lr_schedule", "linear", "extraction.lr_schedule must be constant | cosine"),
    ],
)
def test_bad_extraction_options_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        ExtractionConfig(**{field: value})


def test_cosine_schedule_anneals_the_rate_to_zero_and_constant_keeps_it():
    _, _, td = _task()
    log_w = torch.zeros(64, Z)
    rates = {}
    for schedule in ("constant", "cosine"):
        torch.manual_seed(0)
        actor = make_actor(OBS, ACT, Z, hidden=(8,), per_skill=True)
        sampler = SkillWeightedSampler(td, log_w, 24, keys=["observation", "action"], seed=0)
        history = extract_policy(
            actor, sampler, 50, lr=1e-3, lr_schedule=schedule, progress=False, log_every=10
        )
        rates[schedule] = history["lr"]
    assert rates["constant"] == pytest.approx([1e-3] * len(rates["constant"]))
    cosine = rates["cosine"]
    assert cosine[0] == pytest.approx(1e-3)
    assert all(a > b for a, b in zip(cosine, cosine[1:], strict=False))  # decreasing
    assert cosine[-1] < 1e-5  # the last step's rate: (1 + cos(π·49/50)) / 2 · 1e-3
    with pytest.raises(ValueError, match="lr_schedule must be constant | cosine"):
        extract_policy(actor, sampler, 1, lr_schedule="step", progress=False)
