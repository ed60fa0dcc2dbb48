"""doi_torchrl.metrics: closed-form checks of every metric."""

from __future__ import annotations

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
    d = M.pairwise_eta_l1(torch.tensor([[0.0, 1.0, 2.0], [2.0, 1.0, 0.0]]))
    torch.testing.assert_close(d, torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]]))
    torch.testing.assert_close(
        M.eta_l1_distance(torch.tensor([[0.0, 1.0, 2.0]] * 2)), d.mean() * 9 / 6
    )


def test_kl_estimate_matches_kl_of_distributions():
    d_o = torch.full((4,), 0.25)
    d_z = torch.tensor([0.4, 0.3, 0.2, 0.1])
    d_e = torch.tensor([0.1, 0.2, 0.3, 0.4])
    log_eta = (d_z / d_o).log().unsqueeze(-1) + 7.0  # unnormalised is fine
    log_eta_e = (d_e / d_o).log().unsqueeze(-1)
    kl = (d_z * (d_z / d_e).log()).sum()
    torch.testing.assert_close(M.kl_estimate(log_eta, log_eta_e), kl.reshape(1))


def test_effective_sample_size_and_max_weight():
    n = 10
    w = torch.stack([torch.ones(n), torch.nn.functional.one_hot(torch.tensor(3), n).float()], -1)
    torch.testing.assert_close(M.effective_sample_size(w), torch.tensor([1.0, 1.0 / n]))
    torch.testing.assert_close(M.max_weight(w), torch.tensor([1.0, float(n)]))
    assert M.effective_sample_size(torch.zeros(n)) == 0
    diag = M.weight_diagnostics(w, prefix="eta/")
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


def test_task_metrics():
    returns = torch.tensor([[100.0, 120.0], [50.0, 50.0]])
    out = M.task_metrics(returns, 200.0, prefix="eval/")
    assert out["eval/return_pct/0"] == pytest.approx(55.0)
    assert out["eval/return_pct/1"] == pytest.approx(25.0)
    assert out["eval/return_pct_mean"] == pytest.approx(40.0)
    assert out["eval/return_pct_min"] == pytest.approx(25.0)
    torch.testing.assert_close(
        M.return_percent_of_expert(torch.tensor(50.0), 200.0), torch.tensor(25.0)
    )
    with pytest.raises(ValueError):
        M.return_percent_of_expert(torch.tensor(1.0), 0.0)
    heights = torch.tensor([[0.2, 0.2], [0.3, 0.3]])
    torch.testing.assert_close(M.skill_spread(heights), torch.tensor(0.05))
