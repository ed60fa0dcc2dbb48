"""The W&B sweep ``recipes/sweep_epsilon.yaml``: its grid, and its command run as an agent would.

``wandb sweep`` / ``wandb agent`` need the W&B server, so the agent's side is reproduced here: the
per-run arguments are built by wandb's own ``create_sweep_command_args`` and the macros
substituted as ``wandb.wandb_agent.Agent._command_run`` does, with the environment an agent gives
its runs (WANDB_RUN_ID, WANDB_SWEEP_ID, WANDB_SWEEP_PARAM_PATH), and W&B offline.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from support.recipes import FAST, RECIPE, REPO, compose_cfg, recipe_env, tiny_data_dir

SWEEP_FILE = REPO / "recipes" / "sweep_epsilon.yaml"
MACROS = ("${env}", "${interpreter}", "${program}", "${args_no_hyphens}")


@pytest.fixture(scope="module")
def sweep() -> dict:
    return yaml.safe_load(SWEEP_FILE.read_text())


def fixed_overrides(sweep: dict) -> list[str]:
    """The Hydra overrides the sweep's command fixes for every run."""
    return [c for c in sweep["command"] if c not in MACROS]


def agent_command(sweep: dict, params: dict, interpreter: str) -> list[str]:
    """The command a W&B agent runs for one configuration ``params`` of the sweep."""
    from wandb.sdk.launch.sweeps.utils import create_sweep_command_args

    sweep_vars = create_sweep_command_args({"args": {k: {"value": v} for k, v in params.items()}})
    sweep_vars["interpreter"] = [interpreter]  # the agent puts "python" (the one on PATH)
    sweep_vars["program"] = [sweep["program"]]
    sweep_vars["env"] = ["/usr/bin/env"]
    command = []
    for c in map(str, sweep["command"]):
        if c.startswith("${") and c.endswith("}"):
            command += sweep_vars.get(c[2:-1]) or []
        else:
            command.append(c)
    return command


def wandb_records(path: Path) -> list:
    """The protobuf records of an offline W&B run file (``run-<id>.wandb``).

    The file is wandb's LevelDB-style log: a 7-byte header (``:W&B``, magic, version), then
    32 KiB blocks of chunks, each ``crc32 | length (u16) | type (u8)`` + payload, a record
    split over blocks as FIRST, MIDDLE..., LAST chunks; a block tail under 7 bytes is padding.
    """
    from wandb.proto import wandb_internal_pb2

    block, data = 32 * 1024, path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a W&B run file"
    pos, chunks, records = 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        payload, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        if kind == 0 and length == 0:  # zero padding up to the next block
            pos += -pos % block
        elif kind == 1:  # FULL
            records.append(payload)
        elif kind == 2:  # FIRST
            chunks = payload
        elif kind == 3:  # MIDDLE
            chunks += payload
        elif kind == 4:  # LAST
            records.append(chunks + payload)
        else:
            raise ValueError(f"{path}: unknown chunk type {kind} at byte {pos}")
    return [wandb_internal_pb2.Record.FromString(r) for r in records]


def test_sweep_file_is_the_epsilon_seed_grid(sweep):
    assert sweep["method"] == "grid"
    assert sweep["program"] == "recipes/doi_solo12.py" and (REPO / sweep["program"]).is_file()
    params = sweep["parameters"]
    assert set(params) == {"epsilon", "seed"}
    assert params["epsilon"]["values"] == [0, 1, 2, 4]
    assert params["seed"]["values"] == [0, 1, 2]
    command = sweep["command"]
    assert command[:3] == ["${env}", "${interpreter}", "${program}"]
    assert command[-1] == "${args_no_hyphens}"
    assert "logger=wandb" in command
    assert sweep["metric"] == {"name": "eval/return_pct_expert", "goal": "maximize"}

    # every one of the 12 runs composes into a valid config of the recipe, with W&B logging
    spec = importlib.util.spec_from_file_location("doi_solo12_recipe_sweep", RECIPE)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    grid = list(itertools.product(params["epsilon"]["values"], params["seed"]["values"]))
    assert len(grid) == 12
    out_dirs = set()
    for epsilon, seed in grid:
        args = agent_command(sweep, {"epsilon": epsilon, "seed": seed}, sys.executable)[3:]
        assert args[-2:] == [f"epsilon={epsilon}", f"seed={seed}"]
        cfg = compose_cfg(args)
        recipe.validate_config(cfg)
        assert (cfg.epsilon, cfg.seed, cfg.logger) == (epsilon, seed, "wandb")
        assert cfg.out_dir is None
        out_dirs.add(recipe.default_out_dir(cfg))
    assert len(out_dirs) == 12, "two grid points would share (and refuse) one out_dir"


def test_agent_command_runs_offline(sweep, tmp_path_factory, tmp_path):
    """The sweep's command for ε = 1, seed 0, as an agent builds it, plus tiny-preset overrides
    (which a user could also fix in the sweep's command): a complete run, logged to an offline
    W&B run inside out_dir."""
    data_dir = tiny_data_dir(tmp_path_factory)
    out_dir = tmp_path / "run"
    command = agent_command(sweep, {"epsilon": 1, "seed": 0}, sys.executable)
    assert command[:3] == ["/usr/bin/env", sys.executable, "recipes/doi_solo12.py"]
    assert command[-2:] == ["epsilon=1", "seed=0"]
    command += ["preset=tiny", f"data_dir={data_dir}", f"out_dir={out_dir}", *FAST]

    # what an agent sets for each run (wandb_agent.Agent._command_run)
    run_id = "sweeprun01"
    param_path = tmp_path / "wandb" / "sweep-testsweep" / f"config-{run_id}.yaml"
    param_path.parent.mkdir(parents=True)
    param_path.write_text(
        yaml.safe_dump({"wandb_version": 1, "epsilon": {"value": 1}, "seed": {"value": 0}})
    )
    env = {
        **recipe_env(tmp_path),
        "WANDB_RUN_ID": run_id,
        "WANDB_SWEEP_ID": "testsweep",
        "WANDB_SWEEP_PARAM_PATH": str(param_path),
        "WANDB_PROJECT": sweep["project"],  # `wandb agent` sets it from the sweep
    }
    proc = subprocess.run(
        command, cwd=REPO, env=env, capture_output=True, text=True, timeout=600
    )  # cwd: agents run from the repository root (program is a relative path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert (metrics["epsilon"], metrics["seed"], metrics["preset"]) == (1, 0, "tiny")
    runs = list((out_dir / "wandb").glob("offline-run-*"))
    assert [r.name.rsplit("-", 1)[-1] for r in runs] == [run_id], runs
    records = wandb_records(runs[0] / f"run-{run_id}.wandb")
    kinds = [r.WhichOneof("record_type") for r in records]
    assert kinds.count("run") == 1 and kinds[-1] == "exit", "the W&B run did not finish"
    run = next(r.run for r in records if r.HasField("run"))
    assert (run.run_id, run.sweep_id, run.project) == (run_id, "testsweep", sweep["project"])
    config = {
        u.key: json.loads(u.value_json)
        for r in records
        for u in (r.run.config.update if r.HasField("run") else r.config.update)
        if r.HasField("run") or r.HasField("config")
    }
    assert (config["epsilon"], config["seed"], config["preset"]["name"]) == (1, 0, "tiny")
    assert "logger" not in config and "out_dir" not in config  # the run's signature
    logged = {
        u.key or "/".join(u.nested_key)
        for r in records
        if r.HasField("history")
        for u in r.history.item
    }
    # the sweep's metric, and the DOI training curves, reach the W&B run
    for key in (sweep["metric"]["name"], "eval/sf_l2_distance", "train/eta_l1"):
        assert key in logged, f"{key} not logged to W&B; got {sorted(logged)}"
