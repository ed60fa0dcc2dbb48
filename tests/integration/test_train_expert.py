"""``recipes/train_expert.py``: a SAC expert for a Gymnasium locomotion env, on the tiny preset
(600 env steps of Hopper-v5, in this process), its files, its resume and its refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from doi_torchrl.config import ConfigError
from doi_torchrl.envs.locomotion import LOCOMOTION_ENVS, make_locomotion_env
from doi_torchrl.io import ReadBackError
from doi_torchrl.models import load_expert
from doi_torchrl.trainers import Checkpoint
from doi_torchrl.trainers.sac import evaluate_returns
from support.recipes import REPO, load_recipe

pytest.importorskip("gymnasium.envs.mujoco")

CONFIG_DIR = REPO / "recipes" / "config" / "train_expert"
TINY_FRAMES = 600  # recipes/config/train_expert/preset/tiny.yaml: total_frames
TINY_CHECKPOINT = 200  # ... checkpoint_every


@pytest.fixture(scope="module")
def recipe():
    return load_recipe(REPO / "recipes" / "train_expert.py")


def tiny(out_dir: Path, *extra: str):
    overrides = ["preset=tiny", f"out_dir={out_dir}", "logger=none", "progress=false", *extra]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="train_expert", overrides=overrides)


@pytest.fixture(scope="module")
def trained(recipe, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("expert") / "hopper"
    return out_dir, recipe.run(tiny(out_dir))


def test_a_tiny_run_writes_the_expert_its_curve_and_its_score(trained):
    out_dir, metrics = trained
    assert metrics == json.loads((out_dir / "metrics.json").read_text())
    assert (metrics["env"], metrics["frames"], metrics["preset"]) == (
        "Hopper-v5",
        TINY_FRAMES,
        "tiny",
    )
    reference = LOCOMOTION_ENVS["Hopper-v5"]
    assert metrics["reference_returns"] == {"random": reference.random, "expert": reference.expert}
    assert metrics["normalised_score"] == pytest.approx(
        reference.normalised(metrics["eval_return"])
    )
    history = json.loads((out_dir / "history.json").read_text())
    assert history["eval_frames"] == [300, 600]  # every eval_every steps and at the end
    # expert.pt: the evaluated actor of the highest return
    assert metrics["eval_return"] == max(history["eval_return"])
    assert metrics["final_eval_return"] == history["eval_return"][-1]
    index = history["eval_frames"].index(metrics["expert_frames"])
    assert history["eval_return"][index] == metrics["eval_return"]
    assert history["frames"] == sorted(history["frames"]) and len(history["train_return"]) > 0
    assert (out_dir / "plots" / "training.png").read_bytes()[:4] == b"\x89PNG"
    # the expert file holds that actor: it acts within the env's bounds and, in its mode, plays
    # its evaluation's episode again (one episode an evaluation: the evaluation env's
    # (index + 1)-th from its seed)
    actor, info = load_expert(out_dir / "expert.pt")
    assert info == {
        "env": "Hopper-v5",
        "frames": metrics["expert_frames"],
        "eval_return": metrics["eval_return"],
    }
    td = actor(TensorDict({"observation": torch.randn(5, 11)}, [5]))
    assert td["action"].shape == (5, 3) and td["action"].abs().max() <= 1.0
    env = make_locomotion_env("Hopper-v5", seed=10_000)  # recipes/train_expert.py's eval seed
    replayed = evaluate_returns(env, actor, index + 1)[index]
    assert replayed == pytest.approx(metrics["eval_return"], rel=1e-5)
    # medium.pt: the evaluated actor nearest half the expert's return
    half = [abs(r - metrics["eval_return"] / 2) for r in history["eval_return"]]
    nearest = history["eval_frames"][half.index(min(half))]
    assert metrics["medium"]["frames"] == nearest
    _, medium = load_expert(out_dir / "medium.pt")
    assert medium == {"env": "Hopper-v5", **metrics["medium"]}


def test_the_same_config_again_keeps_a_finished_run(recipe, trained, capsys):
    out_dir, metrics = trained
    expert = (out_dir / "expert.pt").read_bytes()
    assert recipe.run(tiny(out_dir)) == metrics
    assert "is finished: its expert and metrics.json are kept" in capsys.readouterr().out
    assert (out_dir / "expert.pt").read_bytes() == expert
    with pytest.raises(FileExistsError, match="seed"):  # another config in the same folder
        recipe.run(tiny(out_dir, "seed=1"))


def test_a_killed_run_resumes_from_its_checkpoint_with_its_replay_buffer(
    recipe, tmp_path, monkeypatch, capsys
):
    """Killed after its first checkpoint (200 env steps): the rerun says where it resumes, does
    not collect those steps again and keeps the replay buffer it saved (600 transitions at the
    end, not the 400 collected after the restart)."""
    out_dir = tmp_path / "run"
    save = Checkpoint.save

    def dies_after_the_first(self, step):
        path = save(self, step)
        if step >= TINY_CHECKPOINT:
            raise KeyboardInterrupt  # the process stops here
        return path

    monkeypatch.setattr(Checkpoint, "save", dies_after_the_first)
    with pytest.raises(KeyboardInterrupt):
        recipe.run(tiny(out_dir))
    monkeypatch.setattr(Checkpoint, "save", save)
    assert not (out_dir / "metrics.json").exists()
    capsys.readouterr()
    metrics = recipe.run(tiny(out_dir))
    assert f"SAC resumed at {TINY_CHECKPOINT}/{TINY_FRAMES} env steps" in capsys.readouterr().out
    assert metrics["frames"] == TINY_FRAMES
    state = torch.load(out_dir / "checkpoints" / "sac.pt", weights_only=False)
    assert state["step"] == TINY_FRAMES
    assert state["modules"]["replay_buffer"]["_storage"]["_len"] == TINY_FRAMES
    assert json.loads((out_dir / "history.json").read_text())["eval_frames"] == [300, 600]


def test_a_run_is_repeatable_for_its_seed(recipe, trained, tmp_path):
    _, metrics = trained
    again = recipe.run(tiny(tmp_path / "again"))
    assert {k: v for k, v in again.items() if k != "time_s"} == {
        k: v for k, v in metrics.items() if k != "time_s"
    }


def test_an_unknown_env_or_a_bad_size_is_refused_naming_the_key(recipe, tmp_path):
    with pytest.raises(ConfigError, match="env must be one of"):
        recipe.run(tiny(tmp_path / "a", "env=CartPole-v1"))
    with pytest.raises(ConfigError, match="sac.total_frames"):
        recipe.run(tiny(tmp_path / "b", "sac.total_frames=650"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_load_expert_refuses_another_file_naming_it(tmp_path):
    path = tmp_path / "not_an_expert.pt"
    torch.save({"weights": {}}, path)
    with pytest.raises(ReadBackError, match="not_an_expert.pt"):
        load_expert(path)


def test_normalised_score_is_zero_at_random_and_hundred_at_expert():
    for reference in LOCOMOTION_ENVS.values():
        assert reference.normalised(reference.random) == pytest.approx(0.0)
        assert reference.normalised(reference.expert) == pytest.approx(100.0)
