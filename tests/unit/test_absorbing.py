"""Absorbing states: the data transform, and the duals on it against the exact augmented MDP."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from doi_torchrl.data import add_absorbing_states
from doi_torchrl.data.sampling import SkillWeightedSampler
from doi_torchrl.objectives import SMODICELoss
from doi_torchrl.pipeline import ExpertRatioCache
from support import tabular as tb
from support.recipes import load_recipe


@pytest.fixture(scope="module")
def recipe_module():
    return load_recipe()


def _episodes(lengths=(3, 2, 4), terminated=(True, False, True)):
    """Contiguous episodes with the collector's keys; the flagged ones end in a termination."""
    n = sum(lengths)
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    is_init = torch.zeros(n, 1, dtype=torch.bool)
    term = torch.zeros(n, 1, dtype=torch.bool)
    trunc = torch.zeros(n, 1, dtype=torch.bool)
    start = 0
    for length, t in zip(lengths, terminated, strict=True):
        is_init[start] = True
        (term if t else trunc)[start + length - 1] = True
        start += length
    obs = torch.arange(n * 3, dtype=torch.float32).reshape(n, 3) + 1.0
    height = torch.rand(n, 1) + 0.1
    return TensorDict(
        {
            "observation": obs,
            "base_height": height,
            "action": torch.rand(n, 2) + 0.5,
            "is_init": is_init,
            "episode": episode,
            "source": episode % 2,
            "behavior": torch.arange(n) % 5,
            "next": {
                "observation": obs + 100.0,
                "base_height": height + 1.0,
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
                "reward": torch.ones(n, 1),
            },
        },
        [n],
    )


def test_rows_order_flags_and_labels():
    td = _episodes()
    n, term = td.shape[0], td["next", "terminated"].squeeze(-1)
    out = add_absorbing_states(td)
    k = int(term.sum())
    assert out.shape == (n + k,) and k == 2
    head, tail = out[:n], out[n:]
    # the original rows, in their order; only the terminated rows' next state is rewritten
    for key in ("observation", "base_height", "action", "is_init", "episode", "source"):
        torch.testing.assert_close(head[key], td[key])
    keep = ~term
    torch.testing.assert_close(head["next", "observation"][keep], td["next", "observation"][keep])
    assert (head["next", "observation"][term] == 0).all()
    assert (head["next", "base_height"][term] == 0).all()
    torch.testing.assert_close(head["next", "absorbing"].squeeze(-1), term.float())
    assert (head["absorbing"] == 0).all()
    torch.testing.assert_close(head["next", "reward"], td["next", "reward"])
    # nothing terminates any more; done is the time limit alone
    assert not out["next", "terminated"].any()
    torch.testing.assert_close(out["next", "done"], out["next", "truncated"])
    torch.testing.assert_close(head["next", "truncated"], td["next", "truncated"])
    # the self-loops: one per terminated episode, in their order, labels of the episode
    assert (tail["absorbing"] == 1).all() and (tail["next", "absorbing"] == 1).all()
    for key in (
        "observation",
        "base_height",
        "action",
        ("next", "observation"),
        ("next", "reward"),
    ):
        assert (tail[key] == 0).all(), key
    assert not tail["is_init"].any() and not tail["next", "done"].any()
    torch.testing.assert_close(tail["episode"], td["episode"][term])
    torch.testing.assert_close(tail["source"], td["source"][term])
    torch.testing.assert_close(tail["behavior"], td["behavior"][term])
    assert out["absorbing"].dtype == torch.float32 and out["absorbing"].shape == (n + k, 1)
    assert td["next", "terminated"].sum() == k  # the input is not written to


def test_state_keys_at_the_root_only_are_zeroed_on_s_abs():
    td = _episodes().exclude(("next", "base_height"))
    out = add_absorbing_states(td, state_keys=["base_height"])
    assert (out[td.shape[0] :]["base_height"] == 0).all()
    kept = add_absorbing_states(td)  # not named: a label, copied like the episode id
    assert (kept[td.shape[0] :]["base_height"] > 0).all()


def test_no_termination_adds_nothing_but_the_flags():
    td = _episodes(terminated=(False, False, False))
    out = add_absorbing_states(td)
    assert out.shape == td.shape
    assert (out["absorbing"] == 0).all() and (out["next", "absorbing"] == 0).all()
    torch.testing.assert_close(out["next", "observation"], td["next", "observation"])


def test_refusals_name_the_key_and_shape():
    td = _episodes()
    bad = td.clone()
    bad["next", "terminated"] = bad["next", "terminated"].float()
    with pytest.raises(ValueError, match=r"\('next', 'terminated'\).*\[9, 1\] bool.*float32"):
        add_absorbing_states(bad)
    with pytest.raises(KeyError, match=r"terminated.*missing; present: action, base_height"):
        add_absorbing_states(td.exclude(("next", "terminated")))
    with pytest.raises(ValueError, match="'absorbing' is already present"):
        add_absorbing_states(add_absorbing_states(td))
    with pytest.raises(ValueError, match="batch size"):
        add_absorbing_states(td.reshape(3, 3))
    with pytest.raises(ValueError, match="'initial'"):
        add_absorbing_states(tb.transitions_tensordict(tb.falling_chain_mdp()))
    with pytest.raises(KeyError, match="state key 'height'"):
        add_absorbing_states(td, state_keys=["height"])


# ------------------------------------------------------------------ the exact anchor
def _falling_expert(mdp, fall: float):
    """State occupancy ``[S+1]`` on the augmented MDP of an expert walking right that, in the
    last state, falls with probability ``fall`` (``fall=0``: it never falls, as on SOLO12)."""
    aug = tb.absorbing_mdp(mdp)
    s = mdp.num_states
    pol = np.zeros(aug.next_state.shape)
    pol[:s, 1] = 1.0
    pol[s - 1] = [0.0, 0.0, 1.0 - fall, fall]
    pol[s, 0] = 1.0
    return tb.state_marginal(tb.policy_occupancy(aug, pol))


def test_augmented_mdp_has_an_exact_kl_dual():
    mdp = tb.falling_chain_mdp(4, 0.9)
    counts = np.ones(mdp.next_state.shape, dtype=np.int64)
    d_o = tb.empirical_distribution(counts)
    with pytest.raises(ValueError, match="terminal"):  # the terminal form has no minimiser
        tb.exact_dual(mdp, np.zeros(mdp.next_state.shape), d_o, "kl")
    aug = tb.absorbing_mdp(mdp)
    d_o_aug = tb.empirical_distribution(tb.absorbing_counts(mdp, counts))
    sol = tb.exact_dual(aug, tb.smodice_reward(_falling_expert(mdp, 0.3), d_o_aug), d_o_aug)
    assert tb.bellman_flow_violation(aug, sol.occupancy) < 1e-8
    assert sol.occupancy.sum() == pytest.approx(1.0, abs=1e-8)
    # s_abs keeps γ/(1-γ) times the mass that enters it
    into = tb.transitions_into_absorbing(mdp, sol.occupancy)
    assert sol.occupancy[-1].sum() == pytest.approx(0.9 / 0.1 * into, rel=1e-6)
    td = tb.absorbing_transitions_tensordict(mdp, counts)
    assert td.shape[0] == counts.sum() + mdp.num_states  # one fall per state
    np.testing.assert_allclose(tb.aggregate_occupancy(aug, td, torch.ones(td.shape[0])), d_o_aug)


@pytest.mark.parametrize("fall", [0.3, 0.0])
def test_smodice_on_augmented_data_reaches_the_exact_dual(fall):
    """SMODICELoss on add_absorbing_states of the tabular data reaches the exact dual of the
    augmented MDP: TV < 0.02, flow < 0.01, weight into s_abs within 0.002 of the exact."""
    mdp = tb.falling_chain_mdp(4, 0.9)
    aug = tb.absorbing_mdp(mdp)
    d_o = tb.empirical_distribution(tb.absorbing_counts(mdp))
    reward = tb.smodice_reward(_falling_expert(mdp, fall), d_o)
    exact = tb.exact_dual(aug, reward, d_o, "kl")
    td = tb.absorbing_transitions_tensordict(mdp, reward=reward)
    loss = SMODICELoss(tb.tabular_value_network(td), gamma=mdp.gamma)
    tb.fit_values(loss, td)
    got = tb.aggregate_occupancy(aug, td, loss.importance_weights(td))
    assert tb.total_variation(got, exact.occupancy) < 0.02
    assert tb.bellman_flow_violation(aug, got) < 0.01
    into, exact_into = (tb.transitions_into_absorbing(mdp, d) for d in (got, exact.occupancy))
    assert abs(into - exact_into) < 2e-3
    if fall == 0.0:  # an expert that never falls: c(s_abs) at the floor, no weight on falling
        assert exact_into < 1e-3
    else:
        assert exact_into > 0.03


def test_doi_value_phase_on_augmented_data_reaches_the_exact_dual():
    """DOILoss (q and λ fixed, V_z trained) on the augmented data: per skill the exact dual of
    the augmented MDP with that skill's reward (TV < 0.02, flow < 0.01, weight into s_abs
    within 0.002)."""
    mdp = tb.falling_chain_mdp(4, 0.9)
    aug = tb.absorbing_mdp(mdp)
    td = tb.absorbing_transitions_tensordict(mdp)
    problem = tb.doi_problem(aug, td, _falling_expert(mdp, 0.3))
    z = 2
    loss = tb.tabular_doi_loss(
        problem, z, seed=0, epsilon=1.0, diversity_scale=10.0, fixed_multiplier=[0.3, 0.7]
    )
    with torch.no_grad():
        loss.discriminator_loss.discriminator_params["module", "net", "weight"].mul_(4.0)
        reward = loss._residual(td)[3]  # [B, Z], constant in V
    assert reward[:, 0].std() > 0.1  # the diversity reward differs between rows
    tb.fit_values(loss, td)
    eta = loss.skill_weights(td)
    for k in range(z):
        exact = tb.exact_dual(aug, tb.pair_table(aug, td, reward[:, k]), problem.d_o, "kl")
        got = tb.aggregate_occupancy(aug, td, eta[:, k])
        assert tb.total_variation(got, exact.occupancy) < 0.02, k
        assert tb.bellman_flow_violation(aug, got) < 0.01, k
        into = tb.transitions_into_absorbing(mdp, got)
        assert abs(into - tb.transitions_into_absorbing(mdp, exact.occupancy)) < 2e-3, k


# ------------------------------------------------------------------ the pipeline's working copy
def _pair(expert_terminates: bool = True):
    from support.data import make_dataset

    expert = make_dataset(4, 8, expert=True, seed=1)
    if not expert_terminates:
        expert.td.set(("next", "terminated"), torch.zeros_like(expert.td["next", "terminated"]))
    return expert, make_dataset(6, 10, seed=0)


def _task_data(absorbing: bool, expert_terminates: bool = True):
    from doi_torchrl.data.task_data import build_task_data

    expert, offline = _pair(expert_terminates)
    return build_task_data(
        expert, offline, [("pos", None)], [("vel", [0, 2])], absorbing_states=absorbing
    )


def test_working_copy_with_absorbing_states():
    off, on = _task_data(False), _task_data(True)
    n = off.offline_td.shape[0]
    k = int(off.offline_td["next", "terminated"].sum())  # 3 of 6 episodes end in a fall
    assert k == 3 and on.num_transitions == n and on.offline_td.shape == (n + k,)
    assert on.absorbing and not off.absorbing and off.absorbing_key is None
    assert on.transitions_td.shape == (n,) and off.transitions_td is off.offline_td
    torch.testing.assert_close(on.offline_td["observation"][:n], off.offline_td["observation"])
    # statistics of the real rows: the networks standardise exactly as without absorbing states
    for a, b in zip(on.observation_stats, off.observation_stats, strict=True):
        torch.testing.assert_close(a, b)
    for a, b in zip(on.expert_feature_stats, off.expert_feature_stats, strict=True):
        torch.testing.assert_close(a, b)
    # both projections gain the flag as their last feature; s_abs is the flag alone
    flag = on.offline_td["absorbing"]
    for key in ("expert_features", "skill_features"):
        feats = on.offline_td[key]
        assert feats.shape[-1] == off.offline_td[key].shape[-1] + 1, key
        torch.testing.assert_close(feats[:, -1:], flag)
        torch.testing.assert_close(feats[:n, :-1], off.offline_td[key])
        assert (feats[n:, :-1] == 0).all(), key
    # the terminating expert gets its own s_abs rows (2 of its 4 episodes end terminated)
    n_e = off.expert_td.shape[0]
    assert on.expert_td.shape == (n_e + 2,)
    assert on.expert_td["expert_features"][n_e:, -1].eq(1).all()
    assert on.expert_td["expert_features"][:n_e, -1].eq(0).all()
    # the value pass and the initial states read the flag; s0 is never s_abs
    assert "absorbing" in on.value_keys and ("next", "absorbing") in on.doi_keys
    assert on.initial_keys == ["observation", "absorbing"] and off.initial_keys == ["observation"]
    assert int(on.initial_indices.max()) < n
    assert not on.offline_td["next", "terminated"].any()


def test_an_expert_that_never_terminates_gets_no_absorbing_rows():
    data = _task_data(True, expert_terminates=False)
    assert data.expert_td.shape[0] == data.expert.td.shape[0]
    assert data.expert_td["expert_features"][:, -1].eq(0).all()  # c(s) learns s_abs is not expert


_PRESET = SimpleNamespace(
    batch_size=16, state_disc_steps=3, smodice_steps=3, hidden=(8,), disc_hidden=(8,), lr=3e-4
)


def _cache(data, cache_dir):
    return ExpertRatioCache(
        data, _PRESET, gamma=0.9, seed=0, gradient_penalty=10.0, device="cpu", cache_dir=cache_dir
    )


def test_expert_ratios_on_absorbing_states_and_their_cache(tmp_path, recipe_module):
    def ratios(data):  # as recipes/doi.py reads or computes them
        cache = _cache(data, tmp_path)
        fit = recipe_module.fit_expert_ratios
        return cache.load() or cache.save(fit(data, _PRESET, gamma=0.9, seed=0, progress=False))

    on, off = _task_data(True), _task_data(False)
    r_on, r_off = ratios(on), ratios(off)
    assert len(list(tmp_path.glob("expert_ratios-*.pt"))) == 2  # one cache entry per setting
    threads = torch.get_num_threads()
    try:  # another thread count sums in another order: its own cache entry
        torch.set_num_threads(threads + 1)
        ratios(off)
    finally:
        torch.set_num_threads(threads)
    assert len(list(tmp_path.glob("expert_ratios-*.pt"))) == 3
    ratios(off)  # this thread count's entry is read back, not written again
    assert len(list(tmp_path.glob("expert_ratios-*.pt"))) == 3
    n = on.num_transitions
    assert r_on.log_weights.shape == (n + 3, 1) and r_off.log_weights.shape == (n, 1)
    share = r_on.info["expert_eta_mass_absorbing"]
    eta = r_on.log_weights.exp()
    assert share == pytest.approx([float(eta[n:].sum() / eta.sum())])
    assert "expert_eta_mass_absorbing" not in r_off.info
    masses = r_on.info["eta_mass_by_source"]  # over D_O's N transitions, renormalised
    assert sum(v[0] for v in masses.values()) == pytest.approx(1.0)
    cached = ratios(_task_data(True))  # read back from its own cache entry
    torch.testing.assert_close(cached.log_weights, r_on.log_weights)


def test_compiled_ratios_have_their_own_cache_entry(tmp_path):
    """Compiled SMODICE rounds otherwise than eager: its ratios are cached apart."""
    data = _task_data(False)
    eager = _cache(data, tmp_path).path
    compiled = ExpertRatioCache(
        data,
        _PRESET,
        gamma=0.9,
        seed=0,
        gradient_penalty=10.0,
        device="cpu",
        cache_dir=tmp_path,
        compile=True,
    ).path
    assert compiled != eager and compiled.parent == eager.parent


def test_the_cache_key_holds_the_datasets_content(tmp_path):
    """Two datasets with the same card but other file contents get their own cache entries."""
    folders = []
    for i in range(2):
        folder = tmp_path / f"d{i}"
        folder.mkdir()
        (folder / "data.bin").write_bytes(bytes([i]) * 8)
        folders.append(folder)
    data = _task_data(False)
    paths = []
    for folder in folders:
        data.offline_path = folder
        paths.append(_cache(data, tmp_path).path)
    assert paths[0] != paths[1]
    data.offline_path = folders[0]
    assert _cache(data, tmp_path).path == paths[0]


def test_policy_extraction_never_reads_absorbing_rows(monkeypatch, recipe_module):
    from doi_torchrl.config import ExtractionConfig

    data = _task_data(True)
    n, total = data.num_transitions, data.offline_td.shape[0]
    seen = []

    class Seen(SkillWeightedSampler):
        def __init__(self, td, log_weights, *args, **kwargs):
            super().__init__(td, log_weights, *args, **kwargs)
            seen.append(self)

    monkeypatch.setattr(recipe_module, "SkillWeightedSampler", Seen)
    preset = SimpleNamespace(hidden=[8], batch_size=8, bc_steps=1, lr=1e-3)
    log_w = torch.zeros(total, 2)
    log_w[n:] = 30.0  # all the mass on s_abs: extraction must still ignore it
    recipe_module.fit_policy(data, log_w, preset, ExtractionConfig(), seed=0, progress=False)
    (sampler,) = seen
    assert sampler.data.shape == (n,) and sampler.weights.shape == (n, 2)
    torch.testing.assert_close(sampler.weights.mean(0), torch.ones(2))


def test_metrics_schema_reads_and_checks_the_absorbing_mass():
    from doi_torchrl.io import ReadBackError
    from doi_torchrl.metrics import RunMetrics

    skill = {"return_pct_expert": 90.0, "base_height": 0.25, "eta_mass_absorbing": 0.01}
    d = {
        "epsilon": 1.0,
        "num_skills": 1,
        "seed": 0,
        "eta_l1_distance": 0.0,
        "sf_l2_distance": 0.0,
        "return_pct_expert": 90.0,
        "base_height_std": 0.0,
        "per_skill": [skill],
        "expert_eta_mass_absorbing": [0.002],
    }
    record = RunMetrics.from_dict(d)
    assert record.expert_eta_mass_absorbing == [0.002]
    assert record.per_skill[0].eta_mass_absorbing == 0.01
    assert record.to_dict()["per_skill"][0]["eta_mass_absorbing"] == 0.01
    assert list(record.to_dict())[-1] == "expert_eta_mass_absorbing"
    with pytest.raises(ReadBackError, match=r"per_skill\[0\]\.eta_mass_absorbing"):
        RunMetrics.from_dict({**d, "per_skill": [{**skill, "eta_mass_absorbing": "x"}]})
    smodice = RunMetrics.from_dict({**d, "method": "smodice", "expert_eta_mass_absorbing": [0.0]})
    assert smodice.to_dict()["expert_eta_mass_absorbing"] == [0.0]
    assert smodice.to_dict()["method"] == "smodice" and "method" not in record.to_dict()
    old = RunMetrics.from_dict({k: v for k, v in d.items() if k != "expert_eta_mass_absorbing"})
    assert "expert_eta_mass_absorbing" not in old.to_dict()
