"""The main recipe ``recipes/doi_solo12.py`` end to end on the ``tiny`` preset.

The tiny datasets are collected once per session (:func:`tiny_data_dir`) and passed as
``data_dir`` to every run, so the expert-ratio cache beside them is also shared: only the first
run trains c(s) and the SMODICE value. Runs are in-process (the config composed with Hydra's
compose API, the recipe's ``run(cfg)`` called directly) except the real Hydra multirun, which is
a subprocess. W&B never touches the network: WANDB_MODE=offline throughout.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "recipes" / "doi_solo12.py"
CONFIG_DIR = REPO / "recipes" / "config" / "solo12"
NUM_SKILLS = 3  # the config's default |Z|
TINY_ITERATIONS = 8  # recipes/config/solo12/preset/tiny.yaml: doi_iterations
TINY_CHECKPOINT_EVERY = 4  # ... checkpoint_every
# overrides that shorten a tiny run without touching the cached expert ratios (their cache key
# holds batch_size, the c(s)/SMODICE steps, the widths, lr and gamma, not these)
FAST = ["preset.doi_iterations=2", "preset.bc_steps=20", "preset.video_steps=0"]
VOLATILE = ("timings_s", "total_time_s")  # metrics.json keys that are wall-clock times


# ------------------------------------------------------------------------------- helpers
def tiny_data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's tiny datasets (seed 0), collected on first use into the session basetemp.

    A fixed path under the basetemp, so every test module that calls this shares one collection
    and one expert-ratio cache (``ensure_datasets`` returns cached datasets when they validate).
    """
    from doi_torchrl.collect import ensure_datasets

    data_dir = tmp_path_factory.getbasetemp() / "solo12-tiny-s0"
    ensure_datasets(data_dir, "tiny", 0, progress=False)
    return data_dir


def recipe_env(tmp: Path) -> dict[str, str]:
    """Environment of a recipe subprocess: headless rendering, W&B offline and silent."""
    wandb_dir = tmp / "wandb-dir"
    wandb_dir.mkdir(parents=True, exist_ok=True)
    return {
        **os.environ,
        "MUJOCO_GL": "egl",
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "WANDB_DIR": str(wandb_dir),
        "PYTHONUNBUFFERED": "1",
        # one torch thread, as in-process (tests/conftest.py): on 2 shared cores a second
        # thread makes these tiny runs several times slower
        "OMP_NUM_THREADS": "1",
    }


def compose_cfg(overrides: list[str]):
    """The recipe's config with ``overrides``, composed as ``@hydra.main`` would."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="doi_solo12", overrides=overrides)


def tiny_overrides(data_dir: Path, out_dir: Path, *extra: str) -> list[str]:
    return [
        "preset=tiny",
        f"data_dir={data_dir}",
        f"out_dir={out_dir}",
        "progress=false",
        *extra,
    ]


def without_times(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


def assert_finite(obj, where: str = "metrics") -> None:
    """Every number in a nested JSON-like object is finite."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert_finite(v, f"{where}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            assert_finite(v, f"{where}[{i}]")
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        assert math.isfinite(obj), f"{where} = {obj}"


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    return tiny_data_dir(tmp_path_factory)


@pytest.fixture(scope="module", autouse=True)
def _offline_env(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MUJOCO_GL", "egl")
        mp.setenv("WANDB_MODE", "offline")
        mp.setenv("WANDB_SILENT", "true")
        mp.setenv("WANDB_DIR", str(tmp_path_factory.mktemp("wandb-dir")))
        yield


@pytest.fixture(scope="module")
def recipe():
    """``recipes/doi_solo12.py`` imported as a module (it is a script, not a package)."""
    spec = importlib.util.spec_from_file_location("doi_solo12_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
        "checkpoints/checkpoint.pt",
        "checkpoints/policy.pt",
        "policies/policies.json",
        *(f"videos/skill_{z}.mp4" for z in range(NUM_SKILLS)),
        *(f"policies/skill_{z}.pt2" for z in range(NUM_SKILLS)),
    ):
        path = out_dir / rel
        assert path.is_file() and path.stat().st_size > 0, f"missing or empty: {path}"
    for png in (out_dir / "plots").glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert not list(out_dir.rglob(".tmp*")), "a temporary file of an atomic write was left"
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

    config = json.loads((out_dir / "config.json").read_text())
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


def test_resume_after_interruption(recipe, data_dir, tiny_run, tmp_path, monkeypatch, capsys):
    """Kill a run mid-DOI (after the iteration-4 checkpoint, two iterations later); the rerun of
    the same config continues from iteration 4, trains only the 4 missing iterations, and ends
    with exactly the metrics of the uninterrupted run (out_dir is not part of the config)."""
    out_dir = tmp_path / "run"
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none"))
    trainer_cls = recipe.DOITrainer
    original = trainer_cls.train_iteration
    kill_at = TINY_CHECKPOINT_EVERY + 2

    def dies(self):
        if self.iteration == kill_at:
            raise _Interrupted
        return original(self)

    monkeypatch.setattr(trainer_cls, "train_iteration", dies)
    with pytest.raises(_Interrupted):
        recipe.run(cfg)
    state = torch.load(out_dir / "checkpoints" / "checkpoint.pt", weights_only=False)
    assert state["iteration"] == TINY_CHECKPOINT_EVERY
    assert not (out_dir / "metrics.json").exists()
    assert not (out_dir / "checkpoints" / "policy.pt").exists()

    trained: list[int] = []

    def counts(self):
        trained.append(self.iteration + 1)
        return original(self)

    monkeypatch.setattr(trainer_cls, "train_iteration", counts)
    capsys.readouterr()
    metrics = recipe.run(cfg)
    printed = capsys.readouterr().out
    assert f"resuming the run in {out_dir}" in printed
    assert f"DOI resumed at iteration {TINY_CHECKPOINT_EVERY}/{TINY_ITERATIONS}" in printed
    assert trained == list(range(TINY_CHECKPOINT_EVERY + 1, TINY_ITERATIONS + 1))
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
    assert trained == []


class _Stop(Exception):
    """Raised right after the recipe prepared its out_dir: nothing else of the run happens."""


def test_different_config_in_the_same_out_dir_is_refused(recipe, data_dir, tmp_path, monkeypatch):
    prepare = recipe.prepare_out_dir

    def prepare_then_stop(*args, **kwargs):
        prepare(*args, **kwargs)
        raise _Stop

    monkeypatch.setattr(recipe, "prepare_out_dir", prepare_then_stop)
    out_dir = tmp_path / "run"
    with pytest.raises(_Stop):
        recipe.run(compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none")))
    signature = json.loads((out_dir / "config.json").read_text())
    assert signature["epsilon"] == 1.0 and signature["preset"]["name"] == "tiny"
    (out_dir / "marker").write_text("from the previous run")
    for override, key in (
        ("epsilon=2", "epsilon"),
        ("num_skills=2", "num_skills"),
        ("preset.doi_iterations=4", "preset"),
        ("seed=1", "seed"),
    ):
        cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", override))
        with pytest.raises(FileExistsError, match=rf"differs in \['{key}'\].*overwrite=true"):
            recipe.run(cfg)
        assert (out_dir / "marker").exists(), "a refused run touched the out_dir"
        assert json.loads((out_dir / "config.json").read_text()) == signature

    # keys that do not change the results (logger, progress, device) do not count: it resumes
    same = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=csv", "device=cpu"))
    same.progress = True
    with pytest.raises(_Stop):
        recipe.run(same)
    assert (out_dir / "marker").exists()

    # overwrite=true replaces the old run
    cfg = compose_cfg(tiny_overrides(data_dir, out_dir, "logger=none", "epsilon=2"))
    cfg.overwrite = True
    with pytest.raises(_Stop):
        recipe.run(cfg)
    assert not (out_dir / "marker").exists()
    assert json.loads((out_dir / "config.json").read_text())["epsilon"] == 2

    # a non-empty directory that holds no run is never replaced silently
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("not a run")
    with pytest.raises(FileExistsError, match="holds no run"):
        recipe.run(compose_cfg(tiny_overrides(data_dir, other, "logger=none")))
    assert (other / "notes.txt").exists()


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


def test_hydra_multirun(data_dir, tmp_path):
    """``-m epsilon=0,2``: one job directory per value, each a complete run of its own ε."""
    sweep_dir = tmp_path / "multirun"
    cmd = [
        sys.executable,
        str(RECIPE),
        "-m",
        "epsilon=0,2",
        "preset=tiny",
        f"data_dir={data_dir}",
        "logger=none",
        "progress=false",
        f"hydra.sweep.dir={sweep_dir}",
        *FAST,
    ]
    proc = subprocess.run(
        cmd, cwd=tmp_path, env=recipe_env(tmp_path), capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    jobs = sorted(p for p in sweep_dir.iterdir() if p.is_dir())
    assert [p.name for p in jobs] == ["0-eps0-z3-s0", "1-eps2-z3-s0"]
    for job, epsilon in zip(jobs, (0, 2), strict=True):
        metrics = json.loads((job / "metrics.json").read_text())
        assert metrics["epsilon"] == epsilon
        assert json.loads((job / "config.json").read_text())["epsilon"] == epsilon
        assert len(metrics["per_skill"]) == NUM_SKILLS
        assert_finite(metrics)
        assert (job / "policies" / "policies.json").is_file()
    # the jobs ran from tmp_path without writing there (hydra.run.dir and job.chdir)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["multirun", "wandb-dir"]
