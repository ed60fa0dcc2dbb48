"""Hydra sweeps of ``recipes/doi_solo12.py`` beyond one machine's joblib workers: the submitit
launcher (SLURM's, with its local executor) and the Ray launcher on a Ray cluster of one node.

Each runs the sweep of the joblib test (``tests/integration/test_recipe_doi.py``): the two jobs
``seed=0,1`` of the tiny preset side by side on one empty data cache, checked the same way
(:func:`conftest.check_seed_sweep`). Recipes are real subprocesses; the Ray cluster is started
by the test (``ray start --head``, loopback addresses only, token authentication) and every
process of it is ended after the test, however the test ends.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from doi_torchrl.threads import available_cores
from support.recipes import check_seed_sweep, recipe_env, run_seed_sweep

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "doi_solo12.py"


@pytest.mark.slow  # 35 s of a worker: `pytest -m slow` (the joblib test runs by default)
def test_submitit_local_launcher_runs_the_jobs_side_by_side(tmp_path):
    """``hydra/launcher=submitit_local``: every job a process of its own, all started at once,
    as ``submitit_slurm`` submits them to SLURM. A job counts itself alone (the launcher has no
    ``n_jobs``) and sees the machine's cores: submitit's local executor gives it no CPU set of
    its own, so the thread policy leaves the cores the other job keeps busy."""
    pytest.importorskip("submitit")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    pid, returncode, output = run_seed_sweep(
        tmp_path, RECIPE, ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"]
    )
    assert returncode == 0, output[-4000:]
    assert "Submitit 'local' sweep output dir" in output, output[-4000:]
    # the jobs' output: one log per job in the sweep folder's .submitit/<job id>/
    logs = sorted((tmp_path / "multirun").rglob(".submitit/*/*_log.*"))
    assert len([p for p in logs if p.name.endswith("_log.out")]) == 2, logs
    jobs_output = "".join(p.read_text() for p in logs)
    check_seed_sweep(tmp_path, jobs_output, pid, jobs=1, max_threads=available_cores())


# ------------------------------------------------------------------------------------ Ray
@dataclass
class RayCluster:
    address: str  # the head's GCS, host:port
    env: dict[str, str]  # the environment the head runs with, for a driver to connect with
    logs: Path  # the session's logs (worker-*.out: what the jobs print)


def _free_ports(n: int) -> list[int]:
    sockets = [socket.socket() for _ in range(n)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _session_members(sid: int) -> list[int]:
    """The processes of session ``sid`` (all that ``ray start`` started: its workers change
    their process group, not their session)."""
    members = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:  # ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # state ppid pgrp session ...
        if int(fields[3]) == sid and fields[0] != "Z":
            members.append(int(entry))
    return members


@pytest.fixture
def ray_cluster(tmp_path):
    """A Ray cluster of one node and 2 CPUs on 127.0.0.1, started in a session of its own
    (``ray start --head --block``) and ended after the test: SIGTERM to the head, then SIGKILL
    to every process left in its session; the test fails if one survives."""
    pytest.importorskip("ray")
    pytest.importorskip("hydra_plugins.hydra_ray_launcher")
    ray = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    assert ray, "no ray command beside this Python"
    temp_dir = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # Ray's socket paths stay short
    port, client_port, dashboard_port, agent_port = _free_ports(4)
    env = recipe_env(tmp_path)
    del env["OMP_NUM_THREADS"]  # Ray sets it in each job: the CPUs the job asked for
    for key in ("RAY_ADDRESS", "RAY_RUNTIME_ENV_HOOK"):
        env.pop(key, None)
    env.update(
        # Ray swaps 127.0.0.1 for the host's address unless it runs as a one-machine cluster
        RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
        RAY_AUTH_TOKEN=secrets.token_hex(32),  # this test's cluster only
        RAY_USAGE_STATS_ENABLED="0",
        RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0",  # stop at once, nothing to drain
    )
    head_log = temp_dir / "head.log"
    cmd = [
        ray,
        "start",
        "--head",
        "--block",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        f"--ray-client-server-port={client_port}",
        f"--dashboard-port={dashboard_port}",
        f"--dashboard-agent-listen-port={agent_port}",
        "--include-dashboard=false",
        "--num-cpus=2",
        "--disable-usage-stats",
        f"--temp-dir={temp_dir}",
    ]
    with open(head_log, "w") as log:  # Ray's workers start in the folder ray start ran in
        head = subprocess.Popen(
            cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in head_log.read_text():
            assert head.poll() is None, head_log.read_text()[-4000:]
            assert time.monotonic() < deadline, head_log.read_text()[-4000:]
            time.sleep(0.2)
        yield RayCluster(f"127.0.0.1:{port}", env, temp_dir / "session_latest" / "logs")
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()
        deadline = time.monotonic() + 10
        while (left := _session_members(head.pid)) and time.monotonic() < deadline:
            for pid in left:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert not left, f"Ray processes left running: {left}"


@pytest.mark.slow  # 40 s of a worker with the cluster: `pytest -m slow`
def test_ray_launcher_runs_the_jobs_side_by_side(tmp_path, ray_cluster):
    """``hydra/launcher=ray`` on a running Ray cluster: the two jobs of one CPU each run side by
    side in Ray workers. Ray's workers do not inherit the launcher's environment: the sweep's
    folder names reach them through the runtime environment
    (:func:`doi_torchrl.config.ray_runtime_env`). A job counts itself alone and takes at most
    the CPUs it asked for (Ray sets ``OMP_NUM_THREADS`` to them)."""
    launcher = [
        "hydra/launcher=ray",
        f"hydra.launcher.ray.init.address={ray_cluster.address}",
        # the launcher sets object_store_memory for a cluster of its own, which ray.init
        # refuses when it connects to a running one
        "+hydra.launcher.ray.init.object_store_memory=null",
        "+hydra.launcher.ray.remote.num_cpus=1",
    ]
    pid, returncode, output = run_seed_sweep(tmp_path, RECIPE, launcher, env=ray_cluster.env)
    assert returncode == 0, output[-4000:]
    assert "Ray Launcher is launching 2 jobs" in output, output[-4000:]
    assert "Connected to Ray cluster" in output, output[-4000:]
    # the jobs' output, as the workers wrote it (the launcher's copy may drop repeated lines)
    jobs_output = "".join(p.read_text() for p in sorted(ray_cluster.logs.glob("worker-*.out")))
    check_seed_sweep(tmp_path, jobs_output, pid, jobs=1, max_threads=1)
