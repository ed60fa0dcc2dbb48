"""SOLO12 envs: specs, seeding, partial resets, refusals, done semantics, gaits, rendering,
gymnasium and dm_control entry points."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from doi_torchrl.envs import (
    GYM_ID,
    OBSERVATION_KEYS,
    Solo12Config,
    Solo12Env,
    TrotGait,
    solo12,
    write_video,
)


@pytest.fixture(scope="module")
def env4() -> Solo12Env:
    return Solo12Env(num_envs=4, device="cpu", seed=0)


def test_check_env_specs_and_keys(env4: Solo12Env) -> None:
    check_env_specs(env4)
    td = env4.reset()
    assert env4.observation_keys == OBSERVATION_KEYS
    sizes = [td[k].shape[-1] for k in OBSERVATION_KEYS]
    assert td["observation"].shape == (4, sum(sizes)) == (4, 48)
    # "observation" is the concatenation of the named keys, in order
    torch.testing.assert_close(td["observation"], torch.cat([td[k] for k in OBSERVATION_KEYS], -1))
    assert td["step_count"].dtype == torch.int64 and td["step_count"].shape == (4, 1)
    assert td["base_pos"].shape == (4, 3)
    nxt = env4.rand_step(td)["next"]
    for key in ("done", "terminated", "truncated"):
        assert nxt[key].shape == (4, 1) and nxt[key].dtype == torch.bool
    assert nxt["reward"].shape == (4, 1)
    # a level robot at rest: gravity ~ (0, 0, -1), heading ~ (1, 0), height ~ 0.23
    assert torch.allclose(td["gravity"][:, 2], torch.full((4,), -1.0), atol=0.05)
    assert (td["base_height"] - 0.23).abs().max() < 0.03


def test_phase_clock_option() -> None:
    env = Solo12Env(num_envs=2, device="cpu", seed=0, phase_clock=True, phase_frequency=2.0)
    check_env_specs(env)
    assert env.observation_keys[-1] == "phase"
    td = env.reset()
    assert td["observation"].shape == (2, 50)
    torch.testing.assert_close(td["phase"], torch.tensor([[0.0, 1.0]] * 2))
    ro = env.rollout(5, break_when_any_done=False)
    t = 5 * 0.02
    expected = torch.tensor([np.sin(2 * np.pi * 2.0 * t), np.cos(2 * np.pi * 2.0 * t)])
    torch.testing.assert_close(ro["next", "phase"][:, -1], expected.float().expand(2, 2))


def test_seeding_reproducible() -> None:
    def run(seed: int) -> torch.Tensor:
        env = Solo12Env(num_envs=3, device="cpu", seed=seed)
        torch.manual_seed(0)
        ro = env.rollout(20, break_when_any_done=False)
        return ro["next", "observation"]

    a, b, c = run(1), run(1), run(2)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    # randomised initial states: envs differ from each other
    env = Solo12Env(num_envs=3, device="cpu", seed=1)
    obs = env.reset()["joint_pos"]
    assert (obs[0] - obs[1]).abs().max() > 1e-3


def test_partial_reset(env4: Solo12Env) -> None:
    gait = TrotGait()
    td = env4.reset()
    for _ in range(10):
        td = env4.step(gait(td))["next"]
    before = td.clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    td.set("_reset", mask)
    out = env4.reset(td)
    assert out["step_count"].flatten().tolist() == [0, 10, 0, 10]
    torch.testing.assert_close(out["base_pos"][1], before["base_pos"][1])
    torch.testing.assert_close(out["joint_pos"][3], before["joint_pos"][3])
    assert (out["base_pos"][0] - before["base_pos"][0]).abs().max() > 0.05
    # the gait's phase restarts with the step count: same targets as at t = 0
    a = gait(out.clone())["action"]
    a0 = gait(env4.reset())["action"]
    # envs 0 and 2 restarted; their actions equal a fresh start up to the heading correction
    assert (a[[0, 2]] - a0[[0, 2]]).abs().max() < 0.2
    assert (a[[1, 3]] - a0[[1, 3]]).abs().max() > 0.2


def test_refusals(env4: Solo12Env) -> None:
    td = env4.reset()
    td["action"] = torch.zeros(4, 11)
    with pytest.raises(ValueError, match=r"'action'.*\(4, 12\).*\(4, 11\)"):
        env4.step(td)
    td["action"] = torch.zeros(4, 12)
    td["action"][2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"'action'.*non-finite.*\[2\]"):
        env4.step(td)
    with pytest.raises(TypeError, match="unknown SOLO12 option"):
        Solo12Env(num_envs=1, kpp=3.0)
    with pytest.raises(ValueError, match="actuator_lag"):
        Solo12Config(actuator_lag=0.05)


def test_terminated_vs_truncated() -> None:
    # time limit: truncated, never terminated
    env = Solo12Env(num_envs=2, device="cpu", seed=0, episode_length=12)
    ro = env.rollout(12, TrotGait(), break_when_any_done=False)
    nxt = ro["next"]
    assert not nxt["terminated"].any()
    assert nxt["truncated"][:, -1].all() and not nxt["truncated"][:, :-1].any()
    assert torch.equal(nxt["done"], nxt["terminated"] | nxt["truncated"])
    # a fall: limp actuators make the robot collapse -> terminated (not truncated)
    env = Solo12Env(num_envs=2, device="cpu", seed=0, kp=0.05, kd=0.01, fall_height=0.12)
    ro = env.rollout(100, break_when_any_done=True, policy=_zeros_policy(2))
    nxt = ro["next"]
    assert nxt["terminated"][:, -1].any()
    assert not nxt["truncated"].any()


def _zeros_policy(n: int):
    def policy(td):
        td.set("action", torch.zeros(n, 12))
        return td

    return policy


def test_trot_gait_tracks_command() -> None:
    env = Solo12Env(num_envs=4, device="cpu", seed=3)
    ro = env.rollout(120, TrotGait(), break_when_any_done=False)
    nxt = ro["next"]
    assert not nxt["terminated"].any()
    vx = nxt["base_linvel"][:, 20:, 0].mean()
    assert vx >= 0.8, f"reference trot too slow: {vx:.3f} m/s"
    assert (nxt["base_pos"][:, -1, 0] > 1.5).all()  # world-frame progress


def test_gait_per_env_parameters_and_noise() -> None:
    heights = torch.tensor([0.17, 0.29])
    env = Solo12Env(num_envs=2, device="cpu", seed=0)
    ro = env.rollout(60, TrotGait(base_height=heights), break_when_any_done=False)
    h = ro["next", "base_height"][:, 20:].mean(dim=(1, 2))
    assert h[0] < 0.19 and h[1] > 0.27
    td = env.reset()
    g1, g2 = TrotGait(action_noise=0.3, seed=5), TrotGait(action_noise=0.3, seed=5)
    a1, a2 = g1(td.clone())["action"], g2(td.clone())["action"]
    torch.testing.assert_close(a1, a2)
    clean = TrotGait()(td.clone())["action"]
    assert (a1 - clean).abs().mean() > 0.05
    assert a1.abs().max() <= 1.0


def test_render_frame_and_video(tmp_path) -> None:
    env = Solo12Env(num_envs=2, device="cpu", seed=0)
    env.reset()
    frame = env.render(index=0, camera="track", width=64, height=48)
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not blank
    path = write_video(np.stack([frame, frame[::-1]]), tmp_path / "clip.mp4", fps=10)
    assert path.exists() and path.stat().st_size > 0


def test_gymnasium_make() -> None:
    import gymnasium

    env = gymnasium.make(GYM_ID)
    obs, info = env.reset(seed=0)
    assert set(OBSERVATION_KEYS) <= set(obs)
    assert obs["joint_pos"].shape == (12,)
    obs, reward, terminated, truncated, info = env.step(np.zeros(12, dtype=np.float32))
    assert 0 < reward <= 1 and not terminated and not truncated
    assert env.observation_space.contains(obs)
    flat = gymnasium.make(GYM_ID, flat_observation=True)
    obs, _ = flat.reset(seed=0)
    assert obs.shape == (48,)


def test_dm_control_env_step() -> None:
    env = solo12.load("walk", random=0, episode_length=5)
    ts = env.reset()
    assert set(OBSERVATION_KEYS) <= set(ts.observation)
    physics = env.physics
    assert physics.named.data.qpos["FL_HFE"].shape == (1,)
    assert abs(physics.data.qpos[2] - 0.23) < 0.03  # the base height
    n = 0
    while not ts.last():
        ts = env.step(np.zeros(12))
        n += 1
        assert 0 < ts.reward <= 1
    assert n == 5 and ts.discount == 1.0  # time limit: truncation, not termination
    assert ts.observation["step_count"][0] == 5


def test_render_rollout_frames(tmp_path) -> None:
    from doi_torchrl.envs import render_rollout

    env = Solo12Env(num_envs=2, device="cpu", seed=0)
    paths = [tmp_path / "walk0.mp4", tmp_path / "walk1.mp4"]
    frames = render_rollout(
        env, TrotGait(), paths, max_steps=6, indices=(0, 1), width=64, height=48, every=2
    )
    assert [f.shape for f in frames] == [(4, 48, 64, 3)] * 2  # the reset's frame, then 3
    assert not np.array_equal(frames[0][0], frames[1][0])  # two envs, two initial states
    for path in paths:
        assert path.exists() or path.with_suffix(".gif").exists()
    # env 0's episode ends at step 3 (a fall): its video stops there, env 1's goes on
    env = Solo12Env(num_envs=2, device="cpu", seed=0)
    step = env.step

    def falls_at_3(td):
        td = step(td)
        if int(td["next", "step_count"][0]) == 3:
            td["next", "done"][0] = True
        return td

    env.step = falls_at_3
    frames = render_rollout(env, TrotGait(), max_steps=6, indices=(0, 1), width=64, height=48)
    assert [len(f) for f in frames] == [4, 7]


@pytest.mark.slow
def test_reference_gait_and_family_over_20_seeds() -> None:
    from doi_torchrl.envs import GAIT_FAMILY

    for params in GAIT_FAMILY:  # 20 envs, one episode each: no falls, about 1 m/s
        env = Solo12Env(num_envs=20, device="cpu", seed=0)
        with torch.no_grad():
            ro = env.rollout(250, TrotGait.for_env(env, **params), break_when_any_done=False)
        assert not ro["next", "terminated"].any(), params
        vx = float(ro["next", "base_linvel"][..., 0].mean())
        assert vx >= 0.8 and (params != {"base_height": 0.24} or abs(vx - 1.0) <= 0.1), params


def test_domain_randomisation_options() -> None:
    from doi_torchrl.envs import SUPP_C_RANDOMIZATION

    env = Solo12Env(num_envs=3, device="cpu", seed=0, **SUPP_C_RANDOMIZATION)
    check_env_specs(env)
    sim = env.sim
    base = sim.model.body("base_link").id
    masses = sim.batch.expanded("body_mass")[:, base]
    assert np.all(np.abs(masses - sim.model.body_mass[base]) <= 0.5) and np.ptp(masses) > 0
    frictions = sim.batch.expanded("geom_friction")[:, 0, 0]
    assert np.all((frictions >= 0.5) & (frictions <= 1.5)) and np.ptp(frictions) > 0
    assert sim.config.lag_substeps == 3
    ro = env.rollout(60, TrotGait(), break_when_any_done=False)
    assert not ro["next", "terminated"].any()
    # dm_control takes the same options
    dm = solo12.load("walk", random=0, **SUPP_C_RANDOMIZATION)
    ts = dm.reset()
    for _ in range(3):
        ts = dm.step(np.zeros(12))
    assert np.isfinite(ts.observation["joint_pos"]).all()
