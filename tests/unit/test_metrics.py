"""doi_torchrl.metrics: closed-form checks of every metric."""

from __future__ import annotations

import json
import math

import pytest
import torch

from doi_torchrl import metrics as M


def test_eta_l1_identical_disjoint_and_single():
    n = 12
    same = torch.ones(n, 3)
    assert M.eta_l1_distance(same) == 0
    disjoint = torch.zeros(n, 3)
    for z in range(3):  # each skill on its own third of D_O, mean 1
        disjoint[z * 4 : (z + 1) * 4, z] = 3.0
    torch.testing.assert_close(M.eta_l1_distance(disjoint), torch.tensor(2.0))
    assert M.eta_l1_distance(torch.rand(n, 1)) == 0
    # pairwise E|η_i − η_j|: 1 (0, 1), 2 (0, 2), 1 (1, 2)
    eta = torch.tensor([[0.0, 1.0, 2.0], [2.0, 1.0, 0.0]])
    torch.testing.assert_close(M.eta_l1_distance(eta), torch.tensor(4.0 / 3))


def test_kl_estimate_matches_kl_of_distributions():
    d_o = torch.full((4,), 0.25)
    d_z = torch.tensor([0.4, 0.3, 0.2, 0.1])
    d_e = torch.tensor([0.1, 0.2, 0.3, 0.4])
    log_eta = (d_z / d_o).log().unsqueeze(-1) + 7.0  # unnormalised is fine
    log_eta_e = (d_e / d_o).log().unsqueeze(-1)
    kl = (d_z * (d_z / d_e).log()).sum()
    torch.testing.assert_close(M.kl_estimate(log_eta, log_eta_e), kl.reshape(1))


def test_effective_sample_size_and_max_weight():
    from doi_torchrl.metrics.weights import weight_diagnostics

    n = 10
    w = torch.stack([torch.ones(n), torch.nn.functional.one_hot(torch.tensor(3), n).float()], -1)
    torch.testing.assert_close(M.effective_sample_size(w), torch.tensor([1.0, 1.0 / n]))
    assert M.effective_sample_size(torch.zeros(n)) == 0
    diag = weight_diagnostics(w, prefix="eta/")
    assert diag["eta/max_weight/0"] == pytest.approx(1.0)
    assert diag["eta/ess/1"] == pytest.approx(0.1) and diag["eta/max_weight/1"] == pytest.approx(n)
    assert diag["eta/ess_min"] == pytest.approx(0.1) and "eta/eta_l1" in diag


def test_successor_features_closed_form_and_mask():
    gamma, t = 0.9, 5
    feats = torch.ones(2, 3, t, 2)  # [Z, R, T, F]
    feats[1] *= 2.0
    psi = M.successor_features(feats, gamma)
    expected = (1 - gamma) * sum(gamma**k for k in range(t))
    torch.testing.assert_close(psi, torch.tensor([[expected] * 2, [2 * expected] * 2]))
    valid = torch.ones(2, 3, t, dtype=torch.bool)
    valid[..., 2:] = False
    psi_short = M.successor_features(feats, gamma, valid)
    torch.testing.assert_close(psi_short[0, 0], torch.tensor((1 - gamma) * (1 + gamma)))
    dist = M.successor_feature_distance(psi)
    torch.testing.assert_close(dist, torch.tensor(expected * math.sqrt(2)))
    assert M.successor_feature_distance(psi[:1]) == 0
    with pytest.raises(ValueError):
        M.successor_features(feats, gamma, valid[..., :2])


def test_return_percent_of_expert():
    torch.testing.assert_close(
        M.return_percent_of_expert(torch.tensor(50.0), 200.0), torch.tensor(25.0)
    )
    with pytest.raises(ValueError):
        M.return_percent_of_expert(torch.tensor(1.0), 0.0)


# ------------------------------------------------------------------ metrics.json / history.json
def _doi_metrics(z: int = 2) -> dict:
    """A metrics.json as recipes/doi_solo12.py writes it (every key, in its order)."""
    per_skill = [
        {
            "skill": k,
            "return_pct_expert": 80.0 + k,
            "forward_velocity": 0.9,
            "world_velocity": 0.8,
            "base_height": 0.2 + 0.01 * k,
            "falls": 0,
            "episode_length": 250.0,
        }
        for k in range(z)
    ]
    return {
        "epsilon": 1,
        "num_skills": z,
        "diversity_scale": 10.0,
        "seed": 0,
        "preset": "tiny",
        "eta_l1_distance": 0.5,
        "sf_l2_distance": 0.3,
        "return_pct_expert": 80.5,
        "base_height_std": 0.005,
        "kl_estimate": [0.9] * z,
        "kl_estimate_batch": [1.1] * z,
        "multiplier": [0.4] * z,
        "expert_return": 200.0,
        "per_skill": per_skill,
        "eta_mass_by_source": {"expert": [0.6] * z, "random": [0.4] * z},
        "expert_eta_mass_by_source": {"expert": [0.7], "random": [0.3]},
        "expert_ratios": {"ess": 0.1},
        "weights": {"ess/0": 0.1, "eta_l1": 0.4},
        "features": {"expert_classifier": [], "skill_discriminator": []},
        "extraction": {"dropout": 0.3, "temperature": 1.0},
        "device": "cpu",
        "timings_s": {"doi": 1.5},
        "total_time_s": 3.0,
    }


def test_run_metrics_round_trips_the_recipes_file_exactly(tmp_path):
    from doi_torchrl.metrics import RunMetrics

    raw = _doi_metrics()
    path = tmp_path / "metrics.json"
    RunMetrics.from_dict(raw).write(path)
    assert path.read_text() == json.dumps(raw, indent=2) + "\n"  # same keys, order, values
    m = RunMetrics.read(path)
    assert m.to_dict() == raw and list(m.to_dict()) == list(raw)
    assert m.skill_heights == [s["base_height"] for s in raw["per_skill"]] and m.path == path
    # built the way a recipe builds it: per_skill as evaluate_skills' dicts
    built = RunMetrics(**{k: v for k, v in raw.items()})
    assert built.to_dict() == raw
    # the SMODICE baseline's file: one skill, its method named (DOI's leave it out)
    smodice = {**raw, "num_skills": 1, "method": "smodice", "per_skill": raw["per_skill"][:1]}
    for key in ("kl_estimate", "kl_estimate_batch", "multiplier"):
        smodice.pop(key, None)
    smodice["eta_mass_by_source"] = {k: v[:1] for k, v in raw["eta_mass_by_source"].items()}
    record = RunMetrics.from_dict(smodice)
    assert record.method == "smodice" and record.to_dict() == smodice
    assert "method" not in RunMetrics.from_dict(raw).to_dict()
    # keys from a newer writer survive a read and write
    assert RunMetrics.from_dict({**raw, "new_key": [1]}).to_dict()["new_key"] == [1]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m.pop("return_pct_expert"), r"missing required key 'return_pct_expert'"),
        (lambda m: m.update(sf_l2_distance="x"), r"key 'sf_l2_distance' must be a number"),
        (lambda m: m.update(seed="abc"), r"key 'seed' must be an integer, got str 'abc'"),
        (lambda m: m.update(epsilon=True), r"key 'epsilon' must be a number"),
        (lambda m: m.update(multiplier=[0.1]), r"key 'multiplier' must be a list of 2 numbers"),
        (lambda m: m["per_skill"].pop(), r"key 'per_skill' must list num_skills=2 skills, got 1"),
        (
            lambda m: m["per_skill"][1].pop("return_pct_expert"),
            r"missing required key 'per_skill\[1\]\.return_pct_expert'",
        ),
        (
            lambda m: m["per_skill"][1].update(base_height=[0.2]),
            r"key 'per_skill\[1\]\.base_height' must be a number",
        ),
        (
            lambda m: m["eta_mass_by_source"].update(random=[0.1, "x"]),
            r"key 'eta_mass_by_source\.random\[1\]' must be a number",
        ),
    ],
)
def test_run_metrics_names_the_file_and_the_key(tmp_path, change, message):
    from doi_torchrl.io import ReadBackError
    from doi_torchrl.metrics import RunMetrics

    raw = _doi_metrics()
    change(raw)
    path = tmp_path / "run" / "metrics.json"
    path.parent.mkdir()
    path.write_text(json.dumps(raw))
    with pytest.raises(ReadBackError, match=rf"run/metrics\.json: .*{message}"):
        RunMetrics.read(path)


def _task_metrics(z: int = 2) -> dict:
    """A metrics.json of a task without SOLO12's body quantities (a maze: success and routes
    per skill, no ``sf_l2_distance``, ``base_height_std`` or per-skill ``base_height``)."""
    raw = _doi_metrics(z)
    for key in ("sf_l2_distance", "base_height_std"):
        del raw[key]
    raw["per_skill"] = [
        {"skill": k, "return_pct_expert": 90.0, "success_rate": 1.0, "route_share": {"a": 1.0}}
        for k in range(z)
    ]
    raw["success_rate"] = 1.0  # a task's own key, after the schema's
    return raw


def test_run_metrics_of_a_task_without_solo12_quantities_leaves_them_out(tmp_path):
    from doi_torchrl.metrics import RunMetrics

    raw = _task_metrics()
    path = tmp_path / "metrics.json"
    own = {"success_rate": raw["success_rate"]}  # the recipe passes a task's keys as extra
    RunMetrics(**{k: v for k, v in raw.items() if k not in own}, extra=own).write(path)
    assert path.read_text() == json.dumps(raw, indent=2) + "\n"  # nothing added, same order
    m = RunMetrics.read(path)
    assert m.sf_l2_distance is None and m.base_height_std is None and m.skill_heights == []
    assert m.per_skill[1].extra == {"success_rate": 1.0, "route_share": {"a": 1.0}}
    assert m.extra == {"success_rate": 1.0} and m.to_dict() == raw


def test_unreadable_metrics_and_history_name_the_file(tmp_path):
    from doi_torchrl.io import ReadBackError
    from doi_torchrl.metrics import RunHistory, RunMetrics

    bad = tmp_path / "metrics.json"
    bad.write_bytes(b"\xff\xfe not json")
    with pytest.raises(ReadBackError, match=r"metrics\.json"):
        RunMetrics.read(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ReadBackError, match=r"metrics\.json: expected a JSON object"):
        RunMetrics.read(bad)
    h = tmp_path / "history.json"
    h.write_text(json.dumps({"iteration": [1, 2], "multiplier": [[0.5, 0.5]] * 2}))
    with pytest.raises(ReadBackError, match=r"history\.json: missing required key 'kl_estimate'"):
        RunHistory.read(h)
    curves = {"iteration": [1, 2], "multiplier": [[0.5, 0.5]] * 2, "kl_estimate": [[1.0]] * 2}
    h.write_text(json.dumps({**curves, "eta_l1": [0.1, 0.2]}))
    with pytest.raises(ReadBackError, match=r"'kl_estimate' must have shape .*\[2, 1\]"):
        RunHistory.read(h, num_skills=2)
    hist = RunHistory.read(h, num_skills=None)
    assert hist.columns == {"eta_l1": [0.1, 0.2]} and hist.to_dict()["eta_l1"] == [0.1, 0.2]
