"""The main recipe ``recipes/doi_solo12.py`` end to end on the ``tiny`` preset, and its run
folder as a user hits it: one run per out_dir (real subprocesses for locks and kills), refusals
before anything is written, recovery from failed, killed and damaged runs.

The tiny datasets are collected once per session (:func:`tiny_data_dir`) and passed as
``data_dir`` to every run, so the expert-ratio cache beside them is also shared: only the first
run trains c(s) and the SMODICE value. Runs are in-process (the config composed with Hydra's
compose API, the recipe's ``run(cfg)`` called directly) except the real Hydra multirun and the
runs that are killed, paused or refused on the command line, which are subprocesses. W&B never
touches the network: WANDB_MODE=offline throughout.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import doi_torchrl.config  # noqa: F401  (registers the recipes' structured configs with Hydra)
from doi_torchrl.config import ConfigError
from doi_torchrl.io import LockedError, ReadBackError
from doi_torchrl.trainers import train_loop
from support.recipes import (
    DOI_RECIPE,
    FAST,
    NUM_SKILLS,
    RECIPE,
    TINY_CHECKPOINT_EVERY,
    TINY_ITERATIONS,
    assert_finite,
    check_seed_sweep,
    compose_cfg,
    recipe_env,
    run_seed_sweep,
    tiny_overrides,
    without_times,
)


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module", autouse=True)
def _offline_env(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MUJOCO_GL", "egl")
        mp.setenv("WANDB_MODE", "offline")
        mp.setenv("WANDB_SILENT", "true")
        mp.setenv("WANDB_DIR", str(tmp_path_factory.mktemp("wandb-dir")))
        yield


@pytest.fixture(scope="module")
def tiny_run(recipe, data_dir, tmp_path_factory):
    """One complete tiny run (CSV logger): ``(out_dir, returned metrics)``."""
    out_dir = tmp_path_factory.mktemp("recipe") / "tiny"
    metrics = recipe.run(compose_cfg(tiny_overrides(data_dir, out_dir, "logger=csv")))
    return out_dir, metrics


class _Interrupted(Exception):
    """Stands for the process being killed."""


# --------------------------------------------------------------------------------- tests
def test_tiny_end_to_end_outputs(tiny_run):
    out_dir, returned = tiny_run
    for rel in (
        "config.json",
        "metrics.json",
        "history.json",
        "plots/training.png",
        "plots/eta_by_source.png",
        "plots/skills.png",
        "checkpoints/checkpoint.pt",
        "checkpoints/policy_fit.pt",
        "checkpoints/policy.pt",
        "policies/policies.json",
        *(f"videos/skill_{z}.mp4" for z in range(NUM_SKILLS)),
        *(f"policies/skill_{z}.pt2" for z in range(NUM_SKILLS)),
    ):
        path = out_dir / rel
        assert path.is_file() and path.stat().st_size > 0, f"missing or empty: {path}"
    for png in (out_dir / "plots").glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert not list(out_dir.rglob("*.tmp-*")), "a temporary file of an atomic write was left"
    # the CSV logger's scalars: DOI training, SMODICE, extraction and evaluation
    logged = {p.relative_to(out_dir / "logs").as_posix() for p in (out_dir / "logs").rglob("*.csv")}
    for name in ("train/eta_l1.csv", "extraction/loss_actor.csv", "eval/sf_l2_distance.csv"):
        assert any(s.endswith(name) for s in logged), f"{name} not logged; got {sorted(logged)}"

    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(returned)), "run() returned other metrics than it wrote"
    assert metrics["epsilon"] == 1.0 and metrics["num_skills"] == NUM_SKILLS
    assert metrics["preset"] == "tiny" and metrics["seed"] == 0
    for key in ("eta_l1_distance", "sf_l2_distance", "return_pct_expert", "base_height_std"):
        assert isinstance(metrics[key], float), key
    assert metrics["eta_l1_distance"] >= 0 and metrics["sf_l2_distance"] >= 0
    assert metrics["base_height_std"] >= 0
    for key in ("kl_estimate", "multiplier"):
        assert len(metrics[key]) == NUM_SKILLS, key
    assert all(0.0 <= lam <= 1.0 for lam in metrics["multiplier"]), "σ(μ_z) outside [0, 1]"
    per_skill = metrics["per_skill"]
    assert [s["skill"] for s in per_skill] == list(range(NUM_SKILLS))
    for s in per_skill:
        for key in ("return_pct_expert", "forward_velocity", "world_velocity", "base_height"):
            assert isinstance(s[key], float), key
        assert isinstance(s["falls"], int) and s["falls"] >= 0
        assert 0.05 < s["base_height"] < 0.5, f"skill {s['skill']}: base height {s['base_height']}"
    assert_finite(metrics)
    # the tiny data's random episodes fall: SMODICE and DOI ran on absorbing states
    (absorbing,) = metrics["expert_eta_mass_absorbing"]
    assert 0.0 <= absorbing < 1.0
    assert all(0.0 <= s["eta_mass_absorbing"] < 1.0 for s in per_skill)

    config = json.loads((out_dir / "config.json").read_text())
    assert config["absorbing_states"] is True
    assert config["epsilon"] == 1.0 and config["preset"]["name"] == "tiny"
    for key in ("logger", "progress", "out_dir", "overwrite", "device"):
        assert key not in config, f"{key} does not change the results but is in config.json"
    history = json.loads((out_dir / "history.json").read_text())
    assert history["iteration"] == list(range(1, TINY_ITERATIONS + 1))
    assert len(history["multiplier"]) == TINY_ITERATIONS
    assert all(len(row) == NUM_SKILLS for row in history["kl_estimate"])
    assert_finite(history, "history")

    info = json.loads((out_dir / "policies" / "policies.json").read_text())
    assert info["num_skills"] == NUM_SKILLS
    obs_dim = info["obs_dim"]
    observation = torch.randn(1, obs_dim, generator=torch.Generator().manual_seed(0))
    actions = []
    for z in range(NUM_SKILLS):
        policy = torch.export.load(str(out_dir / "policies" / f"skill_{z}.pt2")).module()
        action = policy(observation)
        assert action.shape == (1, 12) and action.dtype == torch.float32
        assert torch.isfinite(action).all() and action.abs().max() <= 1.0
        assert torch.equal(policy(observation), action), "the exported policy is not deterministic"
        actions.append(action)
    # one program per skill: the skill index is baked in, so the skills' programs differ
    assert not all(torch.equal(actions[0], a) for a in actions[1:])


def test_absorbing_states_off_leaves_terminations_at_value_zero(recipe, data_dir, tmp_path):
    """absorbing_states=false: no absorbing rows, so no mass on them in metrics.json."""
    copy = tmp_path / "data"  # its own expert-ratio cache entry stays out of the shared one
    shutil.copytree(data_dir, copy, ignore=shutil.ignore_patterns("cache"))
    out_dir = tmp_path / "off"
    overrides = tiny_overrides(copy, out_dir, "absorbing_states=false", *FAST)
    metrics = recipe.run(compose_cfg(overrides))
    assert "expert_eta_mass_absorbing" not in metrics
    assert all("eta_mass_absorbing" not in s for s in metrics["per_skill"])
    assert json.loads((out_dir / "config.json").read_text())["absorbing_states"] is False


def watched_loops(recipe, trained: dict[str, list[int]], *, stage: str, kill_at: int):
    """``watched(die)``: a stand-in for the recipe's ``train_loop`` that records each loop's
    steps (0-based) in ``trained[desc]`` and, with ``die``, raises :class:`_Interrupted` (a
    kill) at step ``kill_at`` of the loop named ``stage``."""
    loop = train_loop

    def watched(die: bool):
        def watched_loop(update, steps, **kwargs):
            desc = kwargs.get("desc")

            def one_step(step):
                if die and desc == stage and step == kill_at:
                    raise _Interrupted
                trained.setdefault(desc, []).append(step)
                return update(step)

            return loop(one_step, steps, **kwargs)

        return watched_loop

    return watched


def test_resume_after_interruption(recipe, data_dir, tiny_run, tmp_path, monkeypatch, capsys):
    """Kill a run mid-DOI (after the iteration-4 checkpoint, two iterations later); the rerun of
    the same config continues from iteration 4, trains only the 4 missing iterations, and ends
    with exactly the metrics of the uninterrupted run (out_dir is not part of the config)."""
    out_dir = tmp_path / "run"
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none"))
    kill_at = TINY_CHECKPOINT_EVERY + 2  # the 0-based step of the iteration that dies
    trained: dict[str, list[int]] = {}
    watched = watched_loops(recipe, trained, stage="DOI", kill_at=kill_at)
    monkeypatch.setattr(recipe, "train_loop", watched(die=True))
    with pytest.raises(_Interrupted):
        recipe.run(cfg)
    state = torch.load(out_dir / "checkpoints" / "checkpoint.pt", weights_only=False)
    assert state["step"] == TINY_CHECKPOINT_EVERY
    assert not (out_dir / "metrics.json").exists()
    assert not (out_dir / "checkpoints" / "policy.pt").exists()

    trained.clear()
    monkeypatch.setattr(recipe, "train_loop", watched(die=False))
    capsys.readouterr()
    metrics = recipe.run(cfg)
    printed = capsys.readouterr().out
    assert f"resuming the run in {out_dir}" in printed
    assert f"DOI resumed at iteration {TINY_CHECKPOINT_EVERY}/{TINY_ITERATIONS}" in printed
    assert trained["DOI"] == list(range(TINY_CHECKPOINT_EVERY, TINY_ITERATIONS))  # 0-based
    history = json.loads((out_dir / "history.json").read_text())
    assert history["iteration"] == list(range(1, TINY_ITERATIONS + 1))

    reference_dir, reference = tiny_run
    assert without_times(metrics) == without_times(reference)
    assert history == json.loads((reference_dir / "history.json").read_text())

    # a finished run rerun: no DOI iteration, the saved policy reused, the same metrics again
    trained.clear()
    (out_dir / "metrics.json").unlink()
    shutil.rmtree(out_dir / "plots")
    assert without_times(recipe.run(cfg)) == without_times(reference)
    assert trained == {}


def test_a_run_killed_in_each_stage_resumes_that_stage_where_it_stopped(
    recipe, data_dir, tiny_run, tmp_path, monkeypatch, capsys
):
    """One run killed in c(s), then on rerun in SMODICE, then in weighted BC (the expert ratios
    computed, not read from the cache): each rerun continues the stage it died in from that
    stage's last checkpoint and repeats no step of it or of a stage before, and the last ends
    with exactly the uninterrupted run's metrics and history."""

    class Uncached(recipe.ExpertRatioCache):  # the ratios are computed by the run itself
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.path = None  # (what a cache without a folder does: nothing read or written)

    monkeypatch.setattr(recipe, "ExpertRatioCache", Uncached)
    out_dir = tmp_path / "run"
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none"))
    P = cfg.preset
    steps = {
        "state discriminator": P.state_disc_steps,
        "SMODICE": P.smodice_steps,
        "DOI": P.doi_iterations,
        "policy extraction": P.bc_steps,
    }
    # (stage killed, its step, the step its last checkpoint holds): the tiny preset's 100 c(s),
    # 150 SMODICE and 150 BC steps save every 10 / 15 / 15 steps
    kills = [("state discriminator", 35, 30), ("SMODICE", 50, 45), ("policy extraction", 100, 90)]
    resumed_from = None
    for stage, kill_at, saved in [*kills, (None, None, None)]:
        trained: dict[str, list[int]] = {}
        watched = watched_loops(recipe, trained, stage=stage, kill_at=kill_at)
        monkeypatch.setattr(recipe, "train_loop", watched(die=stage is not None))
        capsys.readouterr()
        if stage is not None:
            with pytest.raises(_Interrupted):
                recipe.run(cfg)
            assert not (out_dir / "metrics.json").exists()
        else:
            metrics = recipe.run(cfg)
        printed = capsys.readouterr().out
        if resumed_from is not None:  # the stage the previous attempt died in
            died, step = resumed_from
            assert f"{died} resumed at step {step}/{steps[died]}" in printed
            assert trained[died][0] == step
            order = list(steps)
            for before in order[: order.index(died)]:  # finished: loaded, not retrained
                assert trained.get(before, []) == [], (died, before)
        resumed_from = (stage, saved)
    assert trained["policy extraction"] == list(range(90, P.bc_steps))
    reference_dir, reference = tiny_run
    assert without_times(metrics) == without_times(reference)
    history = json.loads((out_dir / "history.json").read_text())
    assert history == json.loads((reference_dir / "history.json").read_text())


class _Stop(Exception):
    """Raised by the first stage after the recipe prepared its out_dir: nothing else happens."""


def stop_after_run_dir(recipe, monkeypatch) -> None:
    def stop(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr(recipe, "ExpertRatioCache", stop)


def test_different_config_in_the_same_out_dir_is_refused(
    recipe, data_dir, tiny_run, tmp_path, monkeypatch
):
    """A finished run's folder refuses every other config (naming the differing key), resumes
    under keys that do not change results, and is replaced with overwrite=true."""
    out_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], out_dir)
    stop_after_run_dir(recipe, monkeypatch)
    signature = json.loads((out_dir / "config.json").read_text())
    assert signature["epsilon"] == 1.0 and signature["preset"]["name"] == "tiny"
    metrics = (out_dir / "metrics.json").read_bytes()
    for override, key in (
        ("epsilon=2", "epsilon"),
        ("num_skills=2", "num_skills"),
        ("preset.doi_iterations=4", "preset"),
        ("seed=1", "seed"),
    ):
        cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", override))
        with pytest.raises(FileExistsError, match=rf"differs in \['{key}'\].*overwrite=true"):
            recipe.run(cfg)
        assert (out_dir / "metrics.json").read_bytes() == metrics, "a refused run touched it"
        assert json.loads((out_dir / "config.json").read_text()) == signature

    # keys that do not change the results (logger, progress, device) do not count: it is the
    # same run, finished, returned and kept as it is
    same = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=csv", "device=cpu"))
    same.progress = True
    assert without_times(recipe.run(same)) == without_times(json.loads(metrics))
    assert (out_dir / "metrics.json").read_bytes() == metrics

    # overwrite=true replaces the old run
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", "epsilon=2"))
    cfg.overwrite = True
    with pytest.raises(_Stop):
        recipe.run(cfg)
    assert not (out_dir / "metrics.json").exists() and not (out_dir / "checkpoints").exists()
    assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 2

    # a non-empty directory that holds no run is never written into silently
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("not a run")
    with pytest.raises(FileExistsError, match="holds no run"):
        recipe.run(compose_cfg(tiny_overrides(data_dir, other, "logger=none")))
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("epsilon=-1", "epsilon"),
        ("epsilon=nan", "epsilon"),
        ("num_skills=0", "num_skills"),
        ("diversity_scale=-1", "diversity_scale"),
        ("ensemble_size=0", "ensemble_size"),
        ("fixed_multiplier=2", "fixed_multiplier"),
        ("gamma=1", "gamma"),
        ("gamma=0", "gamma"),  # SMODICELoss needs γ in (0, 1)
        ("extraction.temperature=0", "extraction.temperature"),
        ("extraction.dropout=1", "extraction.dropout"),
        ("preset.lr=0", "preset.lr"),
        ("logger=tensorboard", "logger"),
        ("preset.doi_iterations=0", "preset.doi_iterations"),
    ],
)
def test_config_validation_names_the_key(recipe, data_dir, tmp_path, override, key):
    out_dir = tmp_path / "run"
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", override))
    with pytest.raises(ValueError, match=rf"invalid configuration:\s+{key} "):
        recipe.run(cfg)
    assert not out_dir.exists(), "an invalid config must fail before writing anything"


@pytest.mark.parametrize(
    ("override", "key"),
    [("gamma=abc", "gamma"), ("seed=abc", "seed"), ("num_skills=true", "num_skills")],
)
def test_config_of_the_wrong_type_names_the_key(override, key):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException) as info:
        compose_cfg(["preset=tiny", override])
    assert f"full_key: {key}" in str(info.value.__cause__), str(info.value.__cause__)


def test_joblib_sweep_runs_its_jobs_side_by_side_and_resumes_in_the_same_folders(tmp_path):
    """``-m hydra/launcher=joblib hydra.launcher.n_jobs=2 seed=0,1``: the two jobs run at the
    same time in two worker processes, each with at most its share of the cores (cores ÷ 2), and
    on an empty data cache only one of them collects while the other waits for its lock
    (:func:`conftest.check_seed_sweep`). Each job folder is a complete run of its seed in a sweep
    folder named after the task overrides alone, so the sweep run again, even by another
    launcher (here Hydra's basic one, a job at a time), skips the finished job and resumes the
    unfinished one (an interrupted sweep), in the same folders."""
    from doi_torchrl.threads import available_cores

    launcher = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    pid, returncode, output = run_seed_sweep(tmp_path, DOI_RECIPE, launcher)
    assert returncode == 0, output[-4000:]
    assert "Joblib.Parallel(n_jobs=2,backend=loky" in output, output[-4000:]
    # the thread policy saw the launcher's two jobs in each worker
    jobs = check_seed_sweep(
        tmp_path, output, pid, jobs=2, max_threads=max(1, available_cores() // 2)
    )
    sweep_dir = jobs[0].parent
    assert sweep_dir.name.startswith("data_dir=")  # the overrides, cut to a length with a hash
    for job in jobs:
        metrics = json.loads((job / "metrics.json").read_text())
        assert len(metrics["per_skill"]) == NUM_SKILLS
        assert_finite(metrics)
        assert (job / "policies" / "policies.json").is_file()
    # the jobs ran from tmp_path writing nothing there (hydra.run.dir and job.chdir) but the
    # sweep, the data they were given and the expert ratios' cache beside a user's data_dir
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "data",
        "multirun",
        "outputs",
        "wandb-dir",
    ]
    assert [p.name for p in (tmp_path / "outputs").iterdir()] == ["cache"]

    # interrupted before the second job finished: the sweep again resumes it
    kept = [(jobs[0] / f).stat().st_mtime_ns for f in ("metrics.json", "policies/skill_0.pt2")]
    (jobs[1] / "metrics.json").unlink()
    pid, returncode, again = run_seed_sweep(tmp_path, DOI_RECIPE, [])
    assert returncode == 0, again[-4000:]
    assert list((tmp_path / "multirun" / "doi_solo12").iterdir()) == [sweep_dir]
    assert again.count("is finished: its metrics.json and exports are kept") == 1, again[-4000:]
    assert f"resuming the run in {jobs[1].relative_to(tmp_path)}" in again, again[-4000:]
    assert [
        (jobs[0] / f).stat().st_mtime_ns for f in ("metrics.json", "policies/skill_0.pt2")
    ] == kept
    assert json.loads((jobs[1] / "metrics.json").read_text())["seed"] == 1


# ------------------------------------------------------------------------- run folders
def start_recipe(tmp_path: Path, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, str(RECIPE), "preset=tiny", "logger=none", "progress=false", *args]
    return subprocess.Popen(
        cmd,
        cwd=tmp_path,
        env=recipe_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Until ``path`` exists (the run holds its folder), failing if ``proc`` ends first."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"the run ended early (rc {proc.returncode}):\n{proc.stdout.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"{path} did not appear within {timeout} s")
        time.sleep(0.1)


# ------------------------------------------------------------------------- two processes
def test_second_run_into_a_held_out_dir_is_refused_and_the_first_finishes(
    recipe, data_dir, tmp_path
):
    """While a run works in out_dir, a second run there (the same config, or overwrite=true with
    another) fails at once naming the folder and the holder; the first finishes untouched. The
    first is paused (SIGSTOP) while the second tries, so it cannot finish in between: a paused
    process keeps its lock."""
    out_dir = tmp_path / "run"
    first = start_recipe(tmp_path, f"data_dir={data_dir}", f"out_dir={out_dir}", *FAST)
    try:
        wait_for(out_dir / "config.json", first)
        first.send_signal(signal.SIGSTOP)
        second = tiny_overrides(data_dir, out_dir, "logger=none", *FAST)
        message = f"run folder '{out_dir}' is in use by another running process (pid {first.pid})"
        for extra in ([], ["overwrite=true", "epsilon=2"]):  # the same config, then overwrite
            with pytest.raises(LockedError, match=re.escape(message)):  # this process tries
                recipe.run(compose_cfg([*second, *extra]))
            assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 1.0
        first.send_signal(signal.SIGCONT)
        output, _ = first.communicate(timeout=600)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, output[-3000:]
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["epsilon"] == 1.0
    history = json.loads((out_dir / "history.json").read_text())
    assert history["iteration"] == [1, 2], "the second run wrote into the first one's history"


def test_a_killed_run_does_not_block_the_next(recipe, data_dir, tmp_path):
    out_dir = tmp_path / "run"
    overrides = [f"data_dir={data_dir}", f"out_dir={out_dir}", *FAST]
    killed = start_recipe(tmp_path, *overrides)
    wait_for(out_dir / "config.json", killed)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    assert (out_dir / ".lock").read_text().strip() == str(killed.pid), "no stale lock to test"

    metrics = recipe.run(compose_cfg(["preset=tiny", "logger=none", "progress=false", *overrides]))
    assert json.loads((out_dir / "metrics.json").read_text())["epsilon"] == metrics["epsilon"]
    assert (out_dir / ".lock").read_text().strip() == str(os.getpid())


# ------------------------------------------------------------------------ bad configs
def test_a_wrong_type_on_the_command_line_names_the_key_and_writes_nothing(tmp_path):
    out_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(RECIPE), "preset=tiny", "gamma=abc", f"out_dir={out_dir}"],
        cwd=tmp_path,
        env=recipe_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "full_key: gamma" in proc.stderr + proc.stdout, proc.stderr[-2000:]
    assert not out_dir.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wandb-dir"]


def test_a_failed_run_does_not_block_its_corrected_rerun(recipe, data_dir, tmp_path, monkeypatch):
    """The first attempt fails after it wrote config.json, before any checkpoint: a rerun with
    a corrected config replaces it without overwrite=true (a user's file in out_dir stays)."""
    out_dir = tmp_path / "run"

    def fails(*args, **kwargs):
        raise RuntimeError("the data stage failed")

    monkeypatch.setattr(recipe, "ExpertRatioCache", fails)
    with pytest.raises(RuntimeError, match="the data stage failed"):
        recipe.run(compose_cfg(tiny_overrides(data_dir, out_dir, "logger=csv", "epsilon=3")))
    assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 3
    (out_dir / "NOTES.txt").write_text("mine")

    stop_after_run_dir(recipe, monkeypatch)
    with pytest.raises(_Stop):
        recipe.run(compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", "epsilon=2")))
    assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 2
    assert not (out_dir / "logs").exists()
    assert (out_dir / "NOTES.txt").read_text() == "mine"


def test_garbage_config_json_is_refused_by_path_and_overwrite_replaces_it(
    recipe, data_dir, tmp_path, monkeypatch
):
    out_dir = tmp_path / "run"
    out_dir.mkdir()
    (out_dir / "config.json").write_bytes(os.urandom(256) + b"\xff\xfe")
    stop_after_run_dir(recipe, monkeypatch)
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none"))
    with pytest.raises(ReadBackError, match=rf"run config '{out_dir / 'config.json'}'.*overwrite"):
        recipe.run(cfg)
    cfg.overwrite = True
    with pytest.raises(_Stop):
        recipe.run(cfg)
    assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 1.0


# ---------------------------------------------------------------------- damaged runs
def test_corrupt_policy_checkpoint_names_its_path(recipe, data_dir, tiny_run, tmp_path):
    out_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], out_dir)
    (out_dir / "metrics.json").unlink()  # a run stopped after its policy was saved
    policy = out_dir / "checkpoints" / "policy.pt"
    policy.write_bytes(policy.read_bytes()[:100])
    with pytest.raises(ReadBackError, match=rf"skill policy '{policy}' cannot be loaded"):
        recipe.run(compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none")))


def test_overwrite_removes_only_what_the_run_wrote(
    recipe, data_dir, tiny_run, tmp_path, monkeypatch
):
    out_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], out_dir)
    (out_dir / "NOTES.txt").write_text("my notes")
    (out_dir / "analysis").mkdir()
    (out_dir / "analysis" / "fit.csv").write_text("1,2\n")
    stop_after_run_dir(recipe, monkeypatch)
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", "epsilon=2"))
    cfg.overwrite = True
    with pytest.raises(_Stop):
        recipe.run(cfg)
    assert sorted(p.name for p in out_dir.iterdir()) == [
        ".lock",
        "NOTES.txt",
        "analysis",
        "config.json",
        "datasets.json",  # the new run's record of its data, written before its first stage
    ]
    assert (out_dir / "NOTES.txt").read_text() == "my notes"
    assert (out_dir / "analysis" / "fit.csv").read_text() == "1,2\n"


def test_corrupt_expert_ratio_cache_names_its_path(recipe, data_dir, tiny_run, tmp_path):
    copy = tmp_path / "data"
    shutil.copytree(data_dir, copy)  # the tiny run filled its expert-ratio cache
    (cache,) = (copy / "cache").glob("expert_ratios-*.pt")
    cache.write_bytes(cache.read_bytes()[:64])
    out_dir = tmp_path / "run"
    with pytest.raises(ReadBackError, match=rf"expert-ratio cache '{cache}' cannot be loaded"):
        recipe.run(compose_cfg(tiny_overrides(copy, out_dir, "logger=none")))
    assert cache.stat().st_size == 64  # reported, not silently replaced


def test_smodice_baseline_is_the_recipe_with_one_policy_and_resumes_it(
    recipe, data_dir, tmp_path, capsys
):
    """``method=smodice``: the same recipe with one policy on η_Ẽ and no DOI stage (no DOI
    checkpoint, no history); run twice into one out_dir, the second run loads the saved policy
    (the network the extraction config trains) and reports the same metrics."""
    out_dir = tmp_path / "smodice"
    overrides = tiny_overrides(data_dir, out_dir, "method=smodice", "logger=none", *FAST)
    first = recipe.run(compose_cfg(overrides))
    assert first["method"] == "smodice" and first["num_skills"] == 1
    assert first["epsilon"] == 0.0 and "multiplier" not in first
    assert first["eta_l1_distance"] == 0.0 and first["kl_estimate"] == [0.0]
    saved = {p.name for p in (out_dir / "checkpoints").iterdir()}
    assert "checkpoint.pt" not in saved and {"policy_fit.pt", "policy.pt"} <= saved  # no DOI
    assert not (out_dir / "history.json").exists()
    assert "SMODICE on SOLO12: one policy on η_Ẽ" in capsys.readouterr().out
    policy = out_dir / "checkpoints" / "policy.pt"
    stamp = policy.stat().st_mtime_ns
    (out_dir / "metrics.json").unlink()  # unfinished: the policy is reused, not refitted
    second = recipe.run(compose_cfg(overrides))
    assert policy.stat().st_mtime_ns == stamp
    assert without_times(second) == without_times(first)
    with pytest.raises(ConfigError, match="method=smodice fits one policy: num_skills must be 1"):
        recipe.run(compose_cfg([*overrides, "num_skills=3"]))


def test_extraction_study_refits_a_finished_runs_weights(tiny_run, tmp_path, monkeypatch):
    """``recipes/extraction_study.py`` on a finished run: one row per dropout rate, each policy's
    rank among its weights' data heights, and the table written where ``--out`` says; with and
    without dropout the fits differ."""
    spec = importlib.util.spec_from_file_location(
        "extraction_study", DOI_RECIPE.with_name("extraction_study.py")
    )
    study = importlib.util.module_from_spec(spec)
    monkeypatch.syspath_prepend(str(DOI_RECIPE.parent))  # as `python recipes/...` has it
    spec.loader.exec_module(study)
    monkeypatch.chdir(tmp_path)  # the expert-ratio cache of a user's data_dir is cwd-relative
    out_dir, _ = tiny_run
    out = tmp_path / "study" / "table.md"
    text = study.main([str(out_dir), "--dropout", "0", "0.3", "--out", str(out)])
    rows = json.loads(out.with_suffix(".json").read_text())
    assert [r["dropout"] for r in rows] == [0.0, 0.3]
    for row in rows:
        assert len(row["skill_heights"]) == NUM_SKILLS
        assert all(0.0 <= r <= 1.0 for r in row["policy_height_ranks"])
        assert row["height_span_cm"] >= 0.0 and row["falls"] >= 0
    assert rows[0]["skill_heights"] != rows[1]["skill_heights"]
    assert out.read_text() == text + "\n" and "| 0.3 | 1 |" in text


def test_changed_data_dir_is_refused_on_resume(recipe, data_dir, tmp_path, monkeypatch):
    """A run on a ``data_dir`` of the user's, then one file of D_O rewritten in place (same
    size, other values): the same config refuses, naming D_O, the file and what changed."""
    from doi_torchrl.collect import CACHE_MARKER
    from doi_torchrl.data import DatasetError

    mine = tmp_path / "my-data"  # a folder of the user's: no cache marker, no cache inside
    shutil.copytree(data_dir, mine, ignore=shutil.ignore_patterns(CACHE_MARKER, "cache"))
    monkeypatch.chdir(tmp_path)  # the user folder's expert-ratio cache goes under outputs/
    out_dir = tmp_path / "run"
    overrides = tiny_overrides(mine, out_dir, "logger=none", *FAST)
    recipe.run(compose_cfg(overrides))
    metrics = (out_dir / "metrics.json").read_bytes()
    reward = mine / "offline" / "next" / "reward.memmap"
    values = reward.read_bytes()  # float32 rewards in reverse order
    reward.write_bytes(b"".join(values[i : i + 4] for i in range(len(values) - 4, -1, -4)))
    with pytest.raises(DatasetError) as info:
        recipe.run(compose_cfg(overrides))
    message = str(info.value)
    assert "D_O changed since the run" in message and str(mine / "offline") in message
    assert "next/reward.memmap: content differs (same size)" in message
    assert (out_dir / "metrics.json").read_bytes() == metrics
