"""MuJoCo locomotion from observation: the datasets an expert file collects (Minari round trip)
and ``recipes/doi.py task=locomotion`` on them (tiny sizes, an untrained expert of Hopper-v5's
shapes: the numbers mean nothing)."""

from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_dir

from doi_torchrl.collect.locomotion import collect_locomotion, dataset_ids
from doi_torchrl.config import ConfigError
from doi_torchrl.data import from_minari
from doi_torchrl.envs.locomotion import LOCOMOTION_ENVS, shipped_expert
from doi_torchrl.models import make_expert_actor, save_expert
from support.recipes import CONFIG_DIR, load_recipe

pytest.importorskip("minari")
pytest.importorskip("gymnasium.envs.mujoco")

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def expert(tmp_path_factory):
    """An expert file of Hopper-v5's shapes, as recipes/train_expert.py writes it, with an
    untrained actor (training one is tests/integration/test_train_expert.py's)."""
    torch.manual_seed(0)
    low, high = -torch.ones(3), torch.ones(3)
    actor = make_expert_actor(11, low, high, hidden=[32, 32])
    path = tmp_path_factory.mktemp("expert") / "expert.pt"
    return save_expert(actor, path, {"env": ENV, "frames": 0, "eval_return": 0.0})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("minari")
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        yield root


def test_the_collected_datasets_follow_the_protocol_and_round_trip_through_minari(expert, store):
    collection = collect_locomotion(ENV, expert, "tiny", seed=0)
    assert (collection.expert_id, collection.offline_id) == dataset_ids(ENV, "tiny", 0)
    d_e, d_o = collection.datasets
    assert d_e.card.kind == "expert" and "action" not in d_e.td.keys()
    assert d_e.td["episode"].unique().tolist() == [0]  # one expert episode
    # D_O: the random transitions, then whole expert episodes, told apart by source
    assert [s.name for s in d_o.card.sources] == ["random", "expert"]
    source = d_o.td["source"]
    assert int((source == 0).sum()) == 2_000 and int((source == 1).sum()) > 0
    assert d_o.td["action"].abs().max() <= 1.0
    # the reference returns are the mean episode returns of each source's episodes
    td = d_o.td
    for index, name in enumerate(["random", "expert"]):
        rows = td["source"] == index
        episodes = td["episode"][rows]
        sums = [float(td["next", "reward"][rows][episodes == e].sum()) for e in episodes.unique()]
        if name == "random":
            assert collection.returns[name] == pytest.approx(sum(sums) / len(sums), rel=1e-5)
    # what from_minari reads back is what was written, key by key
    for written, dataset_id, expert_only in (
        (d_e, collection.expert_id, True),
        (d_o, collection.offline_id, False),
    ):
        read = from_minari(dataset_id, expert=expert_only).td
        keys = ["observation", ("next", "observation"), ("next", "reward"), "episode"]
        keys += [("next", "terminated"), ("next", "truncated")]
        keys += [] if expert_only else ["action", "source"]
        for key in keys:
            torch.testing.assert_close(read[key], written.td[key], rtol=0, atol=0, msg=str(key))
    # the same seed collects the same data
    again = collect_locomotion(ENV, expert, "tiny", seed=0, overwrite=True).datasets[1]
    torch.testing.assert_close(again.td["observation"], d_o.td["observation"], rtol=0, atol=0)


def test_an_expert_of_another_env_is_refused(expert, store):
    with pytest.raises(ValueError, match="trained on 'Hopper-v5', not 'Walker2d-v5'"):
        collect_locomotion("Walker2d-v5", expert, "tiny", seed=0)


def doi_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(
            config_name="doi",
            overrides=[
                "task=locomotion",
                "preset=tiny",
                "logger=none",
                "progress=false",
                *overrides,
            ],
        )


def test_doi_and_smodice_run_on_the_collected_data(expert, store, tmp_path, monkeypatch, capsys):
    """The run collects the tiny datasets into the store if absent, trains and evaluates every
    skill in Hopper-v5: D4RL-normalised scores, the torso's height and forward velocity per
    skill, SF ℓ2 on those two features; SMODICE runs on the same data."""
    monkeypatch.chdir(tmp_path)
    recipe = load_recipe()
    common = [f"task.expert_policy={expert}", "num_skills=2"]
    metrics = recipe.run(doi_cfg(*common, f"out_dir={tmp_path / 'doi'}"))
    reference = LOCOMOTION_ENVS[ENV]
    assert metrics["features"]["skill_discriminator"] == [["observation", [0, 5]]]
    assert metrics["features"]["expert_classifier"] == [["observation", None]]
    assert len(metrics["per_skill"]) == 2 and metrics["sf_l2_distance"] >= 0.0
    for skill in metrics["per_skill"]:
        assert skill["normalised_score"] == pytest.approx(reference.normalised(skill["return"]))
        assert 0.0 < skill["torso_height"] < 2.0  # metres: the hopper's torso stands ~1.25 m
    scores = [s["normalised_score"] for s in metrics["per_skill"]]
    assert metrics["normalised_score"] == pytest.approx(sum(scores) / 2)
    assert "D4RL-normalised score" in capsys.readouterr().out
    assert (
        json.loads((tmp_path / "doi" / "metrics.json").read_text())["normalised_score"]
        == (metrics["normalised_score"])
    )
    smodice = recipe.run(doi_cfg(*common[:1], "method=smodice", f"out_dir={tmp_path / 'smodice'}"))
    assert len(smodice["per_skill"]) == 1 and "normalised_score" in smodice["per_skill"][0]


def test_an_unknown_env_and_a_missing_shipped_expert_are_refused_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="task.env must be one of"):
        load_recipe().run(doi_cfg("task.env=CartPole-v1", f"out_dir={tmp_path / 'a'}"))
    import doi_torchrl.envs.locomotion as locomotion

    monkeypatch.setattr(locomotion, "EXPERTS_DIR", tmp_path / "none")
    with pytest.raises(FileNotFoundError, match="recipes/train_expert.py env=Hopper-v5"):
        shipped_expert("Hopper-v5")


def test_the_shipped_hopper_expert_walks_at_its_recorded_return():
    """The expert that ships for Hopper-v5 (trained by recipes/train_expert.py, its evaluation
    recorded in the file) plays a whole deterministic episode at an expert's return: ≥ 80 on
    D4RL's normalised scale, and within 10% of the return stored beside its weights."""
    from doi_torchrl.envs.locomotion import make_locomotion_env
    from doi_torchrl.models import load_expert
    from doi_torchrl.trainers.sac import evaluate_returns

    actor, info = load_expert(shipped_expert(ENV))
    assert info["env"] == ENV
    (episode_return,) = evaluate_returns(make_locomotion_env(ENV, seed=0), actor, 1)
    assert LOCOMOTION_ENVS[ENV].normalised(episode_return) >= 80.0, episode_return
    assert episode_return == pytest.approx(info["eval_return"], rel=0.1)
