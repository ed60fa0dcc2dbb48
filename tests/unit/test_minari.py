"""from_minari / to_minari on small Minari datasets built in a temporary local store."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("minari")

import minari  # noqa: E402
from minari.data_collector import EpisodeBuffer  # noqa: E402

from doi_torchrl.data import DatasetError, OfflineDataset, from_minari, to_minari  # noqa: E402


@pytest.fixture(autouse=True)
def store(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _flat_buffers(lengths=(5, 7, 4), obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for e, steps in enumerate(lengths):
        obs = rng.normal(size=(steps + 1, obs_dim)).astype(np.float32)
        term = [False] * steps
        trunc = [False] * steps
        if e % 2 == 0:
            term[-1] = True
        else:
            trunc[-1] = True
        out.append(
            EpisodeBuffer(
                id=e,
                observations=obs,
                actions=rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
                rewards=list(rng.normal(size=steps)),
                terminations=term,
                truncations=trunc,
            )
        )
    return out


def _spaces(obs_dim=3, act_dim=2):
    return {
        "observation_space": gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        "action_space": gym.spaces.Box(-1, 1, (act_dim,), np.float32),
    }


def _create(dataset_id, buffers, **kwargs):
    kwargs = {**_spaces(), **kwargs}
    with pytest.warns(UserWarning):  # minari warns about missing author/description
        minari.create_dataset_from_buffers(dataset_id, buffers, algorithm_name="test", **kwargs)


def test_flat_dataset_layout():
    buffers = _flat_buffers()
    _create("test/flat-v0", buffers)
    ds = from_minari("test/flat-v0")
    td = ds.td
    assert len(ds) == 16 and ds.card.num_episodes == 3 and ds.card.observation_keys == []
    assert td["episode"].tolist() == [0] * 5 + [1] * 7 + [2] * 4
    assert td["is_init"].reshape(-1).nonzero().reshape(-1).tolist() == [0, 5, 12]
    first = buffers[1]
    torch.testing.assert_close(td["observation"][5:12], torch.from_numpy(first.observations[:-1]))
    torch.testing.assert_close(
        td["next", "observation"][5:12], torch.from_numpy(first.observations[1:])
    )
    torch.testing.assert_close(td["action"][5:12], torch.from_numpy(first.actions))
    # terminations and truncations are kept apart
    assert td["next", "terminated"].reshape(-1).nonzero().reshape(-1).tolist() == [4, 15]
    assert td["next", "truncated"].reshape(-1).nonzero().reshape(-1).tolist() == [11]
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])
    assert ds.card.extra["minari"]["dataset_id"] == "test/flat-v0"


def test_dict_observation_from_pointmaze():
    from doi_torchrl.envs.pointmaze import make_pointmaze_env, run_episode

    env = make_pointmaze_env(max_episode_steps=20)
    rng = np.random.default_rng(0)
    buffers = []
    for e in range(3):
        ep = run_episode(env, lambda o, t: rng.uniform(-1, 1, 2), seed=e)
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations=ep["observations"],
                actions=ep["actions"],
                rewards=list(ep["rewards"]),
                terminations=list(ep["terminations"]),
                truncations=list(ep["truncations"]),
            )
        )
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("test/maze-v0", buffers, env=env, algorithm_name="r")
    ds = from_minari("test/maze-v0")
    # the dict's entries become keys; PointMaze's "observation" entry is renamed
    assert ds.card.observation_keys == ["achieved_goal", "desired_goal", "obs_observation"]
    td = ds.td
    assert td["observation"].shape == (60, 8)
    torch.testing.assert_close(
        td["observation"],
        torch.cat([td["achieved_goal"], td["desired_goal"], td["obs_observation"]], -1),
    )
    obs = buffers[0].observations["observation"]
    torch.testing.assert_close(td["obs_observation"][:20], torch.from_numpy(obs[:-1]).float())
    assert ds.card.episode_length == 20
    # a chosen subset and order of the entries
    sub = from_minari("test/maze-v0", observation_keys=["obs_observation", "achieved_goal"])
    assert sub.card.observation_keys == ["obs_observation", "achieved_goal"]
    torch.testing.assert_close(sub.td["observation"][:, :4], td["obs_observation"])
    with pytest.raises(DatasetError, match="'velocity'.*minari:test/maze-v0"):
        from_minari("test/maze-v0", observation_keys=["velocity"])
    env.close()


def test_states_only_expert_read():
    _create("test/flat-v0", _flat_buffers())
    ds = from_minari("test/flat-v0", expert=True)
    assert ds.expert and "action" not in ds.td.keys()
    assert ("next", "reward") in ds.td.keys(True)


def test_not_local_is_refused_without_download(store):
    with pytest.raises(DatasetError) as err:
        from_minari("D4RL/pointmaze/umaze-v2")
    msg = str(err.value)
    assert "'D4RL/pointmaze/umaze-v2' is not in the local Minari store" in msg
    assert "never downloads" in msg and str(store) in msg
    assert not (store / "D4RL").exists()


@pytest.mark.parametrize(
    ("corrupt", "match"),
    [
        ("nan_obs", r"episode 1: non-finite value \(NaN or inf\) at step 2.*'observations'"),
        ("short_obs", r"episode 2: observations need T\+1 = 5 rows.*found shape \[4, 3\]"),
        ("obs_shape", r"episode 1: feature shape differs.*'observation'"),
        ("act_len", r"episode 0: actions need T = 5 rows.*found shape \[4, 2\]"),
        ("nan_reward", r"episode 2: non-finite.*'rewards'"),
    ],
)
def test_bad_input_names_key_episode_and_dataset(corrupt, match):
    buffers = _flat_buffers()
    b = buffers
    if corrupt == "nan_obs":
        b[1].observations[2, 0] = np.nan
    elif corrupt == "short_obs":
        b[2] = EpisodeBuffer(**{**b[2].__dict__, "observations": b[2].observations[:-1]})
    elif corrupt == "obs_shape":
        b[1] = EpisodeBuffer(**{**b[1].__dict__, "observations": np.zeros((8, 4), np.float32)})
    elif corrupt == "act_len":
        b[0] = EpisodeBuffer(**{**b[0].__dict__, "actions": b[0].actions[:-1]})
    elif corrupt == "nan_reward":
        b[2].rewards[1] = float("inf")
    try:
        _create("test/bad-v0", b)
    except Exception as err:  # minari itself may refuse some shapes at write time
        pytest.skip(f"minari refuses to write this corruption: {err}")
    with pytest.raises(DatasetError, match=match) as err:
        from_minari("test/bad-v0")
    assert "minari:test/bad-v0" in str(err.value)


def test_action_space_mismatch_refused():
    _create("test/act-v0", _flat_buffers(act_dim=3), action_space=gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(DatasetError, match="episode 0: actions shaped differently.*test/act-v0"):
        from_minari("test/act-v0")


def _ours(expert=False, n_eps=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    lengths = [6, 3, 5, 4][:n_eps]
    n = sum(lengths)
    episode = torch.repeat_interleave(torch.arange(n_eps), torch.tensor(lengths))
    term = torch.zeros(n, 1, dtype=torch.bool)
    trunc = torch.zeros(n, 1, dtype=torch.bool)
    ends = torch.cumsum(torch.tensor(lengths), 0) - 1
    term[ends[0]] = True
    trunc[ends[1:]] = True
    pos, vel = torch.randn(n, 2, generator=g), torch.randn(n, 3, generator=g)
    data = {
        "pos": pos,
        "vel": vel,
        "next": {
            "pos": torch.randn(n, 2, generator=g),
            "vel": torch.randn(n, 3, generator=g),
            "reward": torch.randn(n, 1, generator=g),
            "terminated": term,
            "truncated": trunc,
        },
        "episode": episode,
        "source": (episode % 2).long(),
    }
    if not expert:
        data["action"] = torch.rand(n, 2, generator=g) * 2 - 1
    from tensordict import TensorDict

    td = TensorDict(data, batch_size=[n])
    # consistent next states within an episode: s'_t = s_{t+1}
    for k in ("pos", "vel"):
        nxt = td["next", k].clone()
        same = episode[1:] == episode[:-1]
        nxt[:-1][same] = td[k][1:][same]
        td["next", k] = nxt
    return OfflineDataset.from_tensordict(
        td,
        expert=expert,
        observation_keys=["vel", "pos"],
        sources=[{"name": "a"}, {"name": "b"}],
        episode_length=10,
        seed=3,
        extra={"note": "test"},
    )


@pytest.mark.parametrize("expert", [False, True])
def test_round_trip_every_key(expert):
    ds = _ours(expert=expert)
    path = to_minari(ds, "ours/rt-v0")
    assert (path / "data" / "metadata.json").is_file()
    back = from_minari("ours/rt-v0")
    assert back.expert == expert
    keys = set(ds.td.keys(True, True))
    assert keys == set(back.td.keys(True, True))
    for key in keys:
        a, b = ds.td.get(key), back.td.get(key)
        assert a.dtype == b.dtype and torch.equal(a, b), key
    for field in ("observation_keys", "episode_length", "seed", "num_episodes", "kind"):
        assert getattr(back.card, field) == getattr(ds.card, field), field
    assert [s.name for s in back.card.sources] == ["a", "b"]
    assert [s.transitions for s in back.card.sources] == [s.transitions for s in ds.card.sources]
    assert back.card.extra["note"] == "test"
    # other tools see a plain Minari dataset
    mds = minari.load_dataset("ours/rt-v0")
    assert mds.total_episodes == 4 and mds.total_steps == len(ds)
    assert set(next(mds.iterate_episodes()).observations) == {"vel", "pos"}
    if expert:
        with pytest.raises(DatasetError, match="no recorded actions.*expert=True"):
            from_minari("ours/rt-v0", expert=False)


def test_to_minari_refuses_existing_and_keeps_it(store):
    ds = _ours()
    to_minari(ds, "ours/keep-v0")
    before = (store / "ours/keep-v0/data/main_data.hdf5").read_bytes()
    with pytest.raises(FileExistsError, match="ours/keep-v0.*overwrite=True"):
        to_minari(_ours(seed=1), "ours/keep-v0")
    assert (store / "ours/keep-v0/data/main_data.hdf5").read_bytes() == before
    # a foreign dataset is never replaced, even with overwrite
    _create("ours/foreign-v0", _flat_buffers())
    with pytest.raises(FileExistsError, match="not a Minari dataset written by to_minari"):
        to_minari(ds, "ours/foreign-v0", overwrite=True)
    to_minari(_ours(seed=1), "ours/keep-v0", overwrite=True)
    assert torch.equal(from_minari("ours/keep-v0").td["pos"], _ours(seed=1).td["pos"])
    # no staging folders are left beside the datasets
    assert sorted(p.name for p in (store / "ours").iterdir()) == [
        "foreign-v0",
        "keep-v0",
        "namespace_metadata.json",
    ]
