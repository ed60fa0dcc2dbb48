"""The recipes' test helpers: paths, the tiny preset's shortened runs, the session's tiny
datasets, the environment of a recipe subprocess, and the main recipe's two-job multirun run and
checked the same way whatever Hydra launcher runs it (:func:`run_seed_sweep`,
:func:`check_seed_sweep`)."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import doi_torchrl.config  # noqa: F401  (registers the recipes' structured configs with Hydra)

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "doi_solo12.py"  # a link to recipes/doi.py (task=solo12, its default)
CONFIG_DIR = REPO / "recipes" / "config" / "doi"
#: the file recipes/doi_solo12.py links to, imported (and patched) in-process by some tests
DOI_RECIPE = REPO / "recipes" / "doi.py"
NUM_SKILLS = 3  # the config's default |Z|
TINY_ITERATIONS = 8  # recipes/config/doi/preset/tiny.yaml: doi_iterations
TINY_CHECKPOINT_EVERY = 4  # ... checkpoint_every
VOLATILE = ("timings_s", "total_time_s")  # metrics.json keys that are wall-clock times


# ------------------------------------------------------------------------------- helpers
def tiny_data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's tiny datasets (seed 0), collected on first use into the session basetemp.

    A fixed path under the basetemp, so every test module that calls this shares one collection
    and one expert-ratio cache (``ensure_datasets`` returns cached datasets when they validate).
    """
    from doi_torchrl.collect import ensure_datasets

    data_dir = tmp_path_factory.getbasetemp() / "solo12-tiny-s0"
    ensure_datasets(data_dir, "tiny", 0, progress=False, cache=True)
    return data_dir


def compose_cfg(overrides: list[str]):
    """The recipe's config with ``overrides``, composed as ``@hydra.main`` would."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="doi", overrides=overrides)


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


def load_recipe(path: Path = None):
    """A recipe script (default ``recipes/doi.py``, which ``recipes/doi_solo12.py`` links to)
    imported as a module (it is a script, not a package)."""
    path = DOI_RECIPE if path is None else path
    spec = importlib.util.spec_from_file_location(f"recipe_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# overrides that shorten a tiny run without touching the cached expert ratios (their cache key
# holds batch_size, the c(s)/SMODICE steps, the widths, lr and gamma, not these)
FAST = ["preset.doi_iterations=2", "preset.bc_steps=20", "preset.video_steps=0"]
THREAD_POLICY = re.compile(
    r"thread policy: (\d+) torch thread\(s\) \((\d+) core\(s\), (\d+) parallel job\(s\)\)"
)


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


def seed_sweep_overrides(data_dir: Path) -> list[str]:
    """The task overrides of the two-job sweep ``seed=0,1`` (tiny preset, fewest steps) whose
    jobs share the data cache ``data_dir``."""
    return [
        "seed=0,1",
        "preset=tiny",
        f"data_dir={data_dir}",
        "logger=none",
        "progress=false",
        *FAST,
    ]


def run_seed_sweep(
    cwd: Path, recipe: Path, launcher: list[str], env: dict[str, str] | None = None
) -> tuple[int, int, str]:
    """``recipe -m <launcher> seed=0,1 ...`` from ``cwd`` on the data cache ``cwd/data`` (empty
    on a sweep's first run), the thread policy left to decide (no ``OMP_NUM_THREADS``):
    ``(launcher pid, return code, output)``. The launcher runs in a session of its own, which
    is killed after it ends (a launcher's job left running, e.g. a submitit job whose
    launcher timed out, goes with it)."""
    if env is None:
        env = recipe_env(cwd)
        del env["OMP_NUM_THREADS"]  # the thread policy decides, not a cap set by the test
    cmd = [sys.executable, str(recipe), "-m", *launcher, *seed_sweep_overrides(cwd / "data")]
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = proc.communicate(timeout=300)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # nothing of it left
            pass
        proc.wait()
    return proc.pid, proc.returncode, output


def check_seed_sweep(
    cwd: Path, output: str, launcher_pid: int, *, jobs: int, max_threads: int
) -> list[Path]:
    """The checks of :func:`run_seed_sweep`'s sweep, whatever launcher ran it; returns the job
    folders.

    * One sweep folder, named as the sweep's overrides name it, holding the job folders
      ``seed=0`` and ``seed=1`` (the launcher's own folders, e.g. ``.submitit``, aside): the
      folder names reached the jobs (:func:`doi_torchrl.config.note_multirun`).
    * Each a finished run of its seed, run by a process of its own, not the launcher.
    * Side by side: each run opened its folder (``config.json``) before the other one finished
      (``metrics.json``, written last).
    * The thread policy of each job (``output`` holds the jobs' output) saw ``jobs`` parallel
      jobs and this machine's cores, and gave torch 1 to ``max_threads`` threads.
    * One job collected the empty data cache, the other waited for its lock and read it: both
      trained on the same datasets, file by file (``datasets.json``).
    """
    from doi_torchrl.config import SWEEP_KEYS_ENV, SWEEP_NAME_ENV, sweep_name
    from doi_torchrl.metrics import RunMetrics
    from doi_torchrl.threads import available_cores

    with pytest.MonkeyPatch.context() as mp:  # sweep_name sets both; put them back after
        mp.setenv(SWEEP_NAME_ENV, "")
        mp.setenv(SWEEP_KEYS_ENV, "")
        name = sweep_name(seed_sweep_overrides(cwd / "data"))
    sweeps = cwd / "multirun" / "doi_solo12"
    assert [p.name for p in sweeps.iterdir()] == [name], output[-4000:]
    jobs_dirs = sorted(p for p in (sweeps / name).iterdir() if p.is_dir() and p.name[0] != ".")
    assert [p.name for p in jobs_dirs] == ["seed=0", "seed=1"], output[-4000:]
    records = [RunMetrics.read(job / "metrics.json") for job in jobs_dirs]
    assert [r.seed for r in records] == [0, 1]
    # two processes, neither of them the launcher: the pid each run's folder lock holds
    pids = {int((job / ".lock").read_text()) for job in jobs_dirs}
    assert len(pids) == 2 and launcher_pid not in pids, pids
    opened = [(job / "config.json").stat().st_mtime_ns for job in jobs_dirs]
    finished = [(job / "metrics.json").stat().st_mtime_ns for job in jobs_dirs]
    assert opened[0] < finished[1] and opened[1] < finished[0], (opened, finished)
    policy = THREAD_POLICY.findall(output)
    assert len(policy) == 2, output[-4000:]
    cores = available_cores()
    for threads, job_cores, n_jobs in policy:
        assert int(n_jobs) == jobs and int(job_cores) == cores, policy
        assert 1 <= int(threads) <= max_threads, policy
    assert output.count("collecting the datasets in") == 1, output[-4000:]
    assert output.count("using cached datasets in") == 1, output[-4000:]
    stamps = [json.loads((job / "datasets.json").read_text()) for job in jobs_dirs]
    assert stamps[0] == stamps[1] and set(stamps[0]) == {"D_E", "D_O"}, stamps
    return jobs_dirs
