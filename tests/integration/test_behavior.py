"""Behaviour-level diagnostics (doi_torchrl.metrics.behavior) and how the recipes report them:
mass by behaviour, mass shortly before falls, weighted data height; data without behaviour
labels (collected before the labels existed) still runs, the label-based entries left out."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from doi_torchrl.collect.pipeline import COLLECTION_FILE, _config_hash
from doi_torchrl.data import OfflineDataset
from doi_torchrl.data.layout import BEHAVIORS
from doi_torchrl.metrics import RunMetrics, SkillMetrics
from doi_torchrl.metrics.behavior import (
    FALL_HORIZON,
    before_fall_mask,
    behavior_diagnostics,
    column_diagnostics,
    mass_before_fall,
    mass_by_behavior,
    weighted_mean,
    weighted_rank,
)
from support.recipes import FAST, compose_cfg, tiny_data_dir, tiny_overrides  # noqa: F401


# ------------------------------------------------------------------------ pure functions
def test_mass_by_behavior_normalises_each_column():
    behavior = torch.tensor([0, 1, 1, 3, 4])
    weights = torch.tensor([[1.0, 0.0], [1.0, 2.0], [1.0, 2.0], [1.0, 0.0], [0.0, 4.0]])
    mass = mass_by_behavior(weights, behavior)
    assert list(mass) == list(BEHAVIORS)
    assert mass["warmup"] == pytest.approx([0.25, 0.0])
    assert mass["random"] == pytest.approx([0.5, 0.5])
    assert mass["noisy"] == [0.0, 0.0]
    assert mass["gait"] == pytest.approx([0.25, 0.0])
    assert mass["expert"] == pytest.approx([0.0, 0.5])
    # a 1-D weight vector is one column
    assert mass_by_behavior(weights[:, 1], behavior)["random"] == pytest.approx([0.5])
    with pytest.raises(ValueError, match=r"'behavior' values must index"):
        mass_by_behavior(weights, torch.tensor([0, 1, 1, 3, 5]))
    with pytest.raises(ValueError, match=r"'behavior' must have 5 entries"):
        mass_by_behavior(weights, behavior[:4])
    with pytest.raises(ValueError, match="finite and non-negative"):
        mass_by_behavior(-weights, behavior)
    with pytest.raises(ValueError, match="positive sum"):
        mass_by_behavior(torch.zeros(5, 1), behavior)


def test_the_before_fall_window():
    # episode 0 falls after 3 steps, episode 1 is cut (truncated), episode 2 falls after 4
    episode = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    terminated = torch.tensor([0, 0, 1, 0, 0, 0, 0, 0, 1], dtype=torch.bool).unsqueeze(-1)
    assert before_fall_mask(episode, terminated, horizon=4).tolist() == [
        True, True, True, False, False, True, True, True, True,
    ]  # fmt: skip
    assert before_fall_mask(episode, terminated, horizon=2).tolist() == [
        False, True, True, False, False, False, False, True, True,
    ]  # fmt: skip
    weights = torch.ones(9, 1)
    assert mass_before_fall(weights, episode, terminated, horizon=2) == pytest.approx([4 / 9])


def test_before_fall_counts_the_last_fall_horizon_transitions():
    n = 3 * FALL_HORIZON
    episode = torch.cat([torch.zeros(n, dtype=torch.int64), torch.ones(n, dtype=torch.int64)])
    terminated = torch.zeros(2 * n, dtype=torch.bool)
    terminated[n - 1] = True  # episode 0 falls on its last transition; episode 1 does not
    mask = before_fall_mask(episode, terminated)
    assert int(mask.sum()) == FALL_HORIZON
    assert mask[n - FALL_HORIZON : n].all() and not mask[: n - FALL_HORIZON].any()
    # all of one column's weight on the fall window, none of the other's
    weights = torch.stack([mask.double(), (~mask).double()], -1)
    assert mass_before_fall(weights, episode, terminated) == pytest.approx([1.0, 0.0])


def test_weighted_mean_per_column():
    height = torch.tensor([[0.2], [0.3], [0.1]])
    weights = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 5.0]])
    assert weighted_mean(weights, height) == pytest.approx([0.25, 0.1])
    with pytest.raises(ValueError, match="values must be finite"):
        weighted_mean(weights, torch.tensor([0.2, float("nan"), 0.1]))


def _toy_td(with_behavior: bool) -> TensorDict:
    td = TensorDict(
        {
            "episode": torch.tensor([0, 0, 1, 1]),
            "base_height": torch.tensor([[0.2], [0.2], [0.3], [0.3]]),
            ("next", "terminated"): torch.tensor([[False], [True], [False], [False]]),
        },
        batch_size=[4],
    )
    if with_behavior:
        td.set("behavior", torch.tensor([0, 1, 3, 3]))
    return td


def test_behavior_diagnostics_leave_out_what_the_data_lacks():
    weights = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 2.0]])
    full = behavior_diagnostics(weights, _toy_td(True))
    assert list(full) == ["eta_mass_by_behavior", "eta_mass_before_fall", "weighted_data_height"]
    assert full["eta_mass_by_behavior"]["random"] == pytest.approx([0.5, 0.25])
    assert full["eta_mass_before_fall"] == pytest.approx([1.0, 0.25])
    assert full["weighted_data_height"] == pytest.approx([0.2, 0.275])
    skill1 = column_diagnostics(full, 1)
    assert skill1["eta_mass_by_behavior"]["gait"] == pytest.approx(0.75)
    assert skill1["eta_mass_before_fall"] == pytest.approx(0.25)
    assert skill1["weighted_data_height"] == pytest.approx(0.275)
    # unlabelled data: no mass by behaviour (never guessed), the rest as before
    bare = behavior_diagnostics(weights, _toy_td(False))
    assert "eta_mass_by_behavior" not in bare
    assert bare["eta_mass_before_fall"] == full["eta_mass_before_fall"]
    assert "eta_mass_by_behavior" not in column_diagnostics(bare, 0)
    with pytest.raises(ValueError, match=r"weights must have shape \[4, K\]"):
        behavior_diagnostics(weights[:3], _toy_td(True))


def test_weighted_rank_is_the_mass_at_or_below_each_columns_value():
    weights = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 2.0]])
    heights = torch.tensor([[0.15], [0.19], [0.23], [0.30]])
    # column 0 lies on 15 and 19 cm: a policy at 17 cm has half its mass below, one at 30 all
    assert weighted_rank(weights, heights, [0.17, 0.19]) == pytest.approx([0.5, 0.25])
    assert weighted_rank(weights, heights, [0.30, 0.10]) == pytest.approx([1.0, 0.0])
    with pytest.raises(ValueError, match="one value per column"):
        weighted_rank(weights, heights, [0.2])


def test_metrics_records_read_the_new_fields_and_older_files_without_them():
    skill = {
        "skill": 0,
        "return_pct_expert": 90.0,
        "base_height": 0.25,
        "eta_mass_by_behavior": {name: 0.2 for name in BEHAVIORS},
        "eta_mass_before_fall": 0.05,
        "weighted_data_height": 0.24,
    }
    record = SkillMetrics.from_dict(skill)
    assert record.weighted_data_height == 0.24 and record.eta_mass_by_behavior["random"] == 0.2
    assert list(record.to_dict())[-3:] == [
        "eta_mass_by_behavior",
        "eta_mass_before_fall",
        "weighted_data_height",
    ]
    old = SkillMetrics.from_dict({"return_pct_expert": 90.0, "base_height": 0.25})
    assert old.eta_mass_by_behavior is None and "weighted_data_height" not in old.to_dict()
    with pytest.raises(ValueError, match=r"per_skill\[0\]\.eta_mass_before_fall' must be"):
        SkillMetrics.from_dict({**skill, "eta_mass_before_fall": "x"}, key="per_skill[0]")
    run = RunMetrics.from_dict(
        {
            "epsilon": 0.0,
            "num_skills": 1,
            "seed": 0,
            "method": "smodice",
            "eta_l1_distance": 0.0,
            "return_pct_expert": 95.0,
            "per_skill": [{"return_pct_expert": 95.0}],
            "expert_eta_mass_by_behavior": {name: [0.2] for name in BEHAVIORS},
            "expert_eta_mass_before_fall": [0.01],
        }
    )
    assert run.expert_eta_mass_before_fall == [0.01]
    assert list(run.to_dict())[-2:] == [
        "expert_eta_mass_by_behavior",
        "expert_eta_mass_before_fall",
    ]


# --------------------------------------------------------------------- the recipe's output
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tiny_data_dir(tmp_path_factory)


def _unlabelled_copy(src: Path, dst: Path) -> Path:
    """``src``'s collection as it was written before the behaviour labels existed."""
    for name, expert in (("expert", True), ("offline", False)):
        ds = OfflineDataset.load(src / name, expert=expert)
        extra = copy.deepcopy(ds.card.extra)
        extra.pop("behaviors")
        record = extra["collection"]
        record["config"].pop("behaviors")
        record["config_hash"] = _config_hash(record["config"])
        OfflineDataset.from_tensordict(
            ds.td.exclude("behavior").to_tensordict(),
            expert=expert,
            observation_keys=ds.card.observation_keys,
            sources=[{"name": s.name, "params": s.params} for s in ds.card.sources],
            episode_length=ds.card.episode_length,
            seed=ds.card.seed,
            extra=extra,
        ).save(dst / name)
    shutil.copy(src / COLLECTION_FILE, dst / COLLECTION_FILE)
    return dst


def _check_skill_entries(metrics: dict, labelled: bool) -> None:
    for skill in metrics["per_skill"]:
        assert 0.0 <= skill["eta_mass_before_fall"] <= 1.0
        assert 0.1 < skill["weighted_data_height"] < 0.4  # metres: the family's heights
        assert 0.0 <= skill["policy_height_rank"] <= 1.0
        if labelled:
            mass = skill["eta_mass_by_behavior"]
            assert list(mass) == list(BEHAVIORS) and sum(mass.values()) == pytest.approx(1.0)
        else:
            assert "eta_mass_by_behavior" not in skill


def test_recipe_reports_behaviour_mass_and_runs_on_unlabelled_data(
    recipe,  # noqa: F811
    data_dir,
    tmp_path,
    monkeypatch,
):
    monkeypatch.chdir(tmp_path)  # the expert-ratio cache of a user's data_dir is cwd-relative
    out = tmp_path / "labelled"
    recipe.run(compose_cfg(tiny_overrides(data_dir, out, "logger=none", *FAST)))
    metrics = json.loads((out / "metrics.json").read_text())
    keys = list(metrics)
    assert keys[-3:] == [
        "expert_eta_mass_by_behavior",
        "expert_eta_mass_before_fall",
        "expert_eta_mass_absorbing",  # the tiny data's falls enter an absorbing state
    ]
    expert_mass = metrics["expert_eta_mass_by_behavior"]
    assert list(expert_mass) == list(BEHAVIORS)
    assert sum(v[0] for v in expert_mass.values()) == pytest.approx(1.0)
    assert 0.0 <= metrics["expert_eta_mass_before_fall"][0] <= 1.0
    assert "expert_eta_mass_by_behavior" not in metrics["expert_ratios"]
    _check_skill_entries(metrics, labelled=True)
    assert (out / "plots" / "eta_by_behavior.png").read_bytes()[:4] == b"\x89PNG"
    assert RunMetrics.read(out / "metrics.json").per_skill[0].weighted_data_height is not None

    old_data = _unlabelled_copy(data_dir, tmp_path / "old-data")
    out_old = tmp_path / "unlabelled"
    recipe.run(compose_cfg(tiny_overrides(old_data, out_old, "logger=none", *FAST)))
    old = json.loads((out_old / "metrics.json").read_text())
    assert "expert_eta_mass_by_behavior" not in old
    assert old["expert_eta_mass_before_fall"] == metrics["expert_eta_mass_before_fall"]
    _check_skill_entries(old, labelled=False)
    assert not (out_old / "plots" / "eta_by_behavior.png").exists()
    assert (out_old / "plots" / "eta_by_source.png").is_file()
