"""recipes/plot_sweep.py and doi_torchrl.analysis on fake run folders (no recipe run)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from doi_torchrl.analysis.report import aligned_history, group_runs
from doi_torchrl.analysis.runs import discover_runs, load_run
from doi_torchrl.io import ReadBackError
from support.runs import Z, run_history, run_metrics, write_run

REPO = Path(__file__).resolve().parents[2]
PNGS = ("fig2b_eta_l1", "fig3_online", "fig4_training", "skills_height_vs_return")


def _recipe():
    spec = importlib.util.spec_from_file_location("plot_sweep", REPO / "recipes" / "plot_sweep.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def sweep(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "multirun" / "doi_solo12" / "2025-01-01_00-00-00"
    runs = {}
    job = 0
    for eps in (0.5, 2.0):
        for seed in (0, 1):
            runs[(eps, seed)] = write_run(root / f"{job}-eps{eps}-z{Z}-s{seed}", eps, seed)
            job += 1
    return root, runs


def _table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] not in ("ε",) and not cells[0].startswith("---"):
            rows[cells[0]] = cells
    return rows


def test_cli_writes_figures_and_seed_means(sweep, capsys):
    root, runs = sweep
    summary = _recipe().main([str(root)])
    out = root / "plots"  # default --out
    for name in PNGS:
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left
    assert summary["num_runs"] == 4

    table = (out / "table.md").read_text()
    assert table in capsys.readouterr().out
    rows = _table_rows(table)
    assert set(rows) == {"0.5", "2"}
    saved = json.loads((out / "summary.json").read_text())
    for eps, key in ((0.5, "0.5"), (2.0, "2")):
        seeds = [runs[(eps, s)] for s in (0, 1)]
        cells = rows[key]
        assert cells[1] == "0, 1"
        for col, metric, factor, digits in (
            (2, "eta_l1_distance", 1, 3),
            (3, "sf_l2_distance", 1, 3),
            (4, "return_pct_expert", 1, 1),
            (5, "base_height_std", 100, 3),
        ):
            values = factor * np.array([m[metric] for m in seeds])
            expected = f"{values.mean():.{digits}f} ± {values.std(ddof=1):.{digits}f}"
            assert cells[col] == expected, (eps, metric)
        heights = np.array([sorted(s["base_height"] for s in m["per_skill"]) for m in seeds])
        assert cells[6] == " / ".join(f"{100 * h:.1f}" for h in heights.mean(0))
        group = next(g for g in saved["groups"] if g["epsilon"] == eps)
        assert group["seeds"] == [0, 1]
        np.testing.assert_allclose(
            group["eta_l1_distance"]["mean"], np.mean([m["eta_l1_distance"] for m in seeds])
        )
        np.testing.assert_allclose(group["skill_heights_sorted"]["mean"], heights.mean(0))
        assert all(r["has_history"] for r in group["runs"])


def test_discovers_multirun_default_tree_and_wandb_runs(tmp_path):
    multirun = tmp_path / "multirun" / "doi_solo12" / "2025-02-03_04-05-06"
    write_run(multirun / f"0-eps1.0-z{Z}-s0", 1.0, 0)
    tree = tmp_path / "outputs" / "doi_solo12" / "tiny"
    run_b = tree / f"eps2.0-z{Z}-a10.0-s1"
    write_run(run_b, 2.0, 1, history=False)
    # the recipe's W&B logger writes inside its out_dir: must not count twice
    nested = run_b / "wandb" / "run-20250101_000000-abc" / "files"
    nested.mkdir(parents=True)
    (nested / "wandb-summary.json").write_text("{}")
    (nested / "config.yaml").write_text("epsilon:\n  value: 2.0\nnum_skills:\n  value: 3\n")
    # a bare synced W&B run (no metrics.json): read from its summary and config
    m = run_metrics(4.0, 2)
    bare = tmp_path / "outputs" / "wandb" / "offline-run-20250101_000000-xyz" / "files"
    bare.mkdir(parents=True)
    summary = {f"eval/{k}": m[k] for k in ("eta_l1_distance", "sf_l2_distance")}
    summary |= {f"eval/{k}": m[k] for k in ("return_pct_expert", "base_height_std")}
    for s in m["per_skill"]:
        summary[f"eval/base_height/{s['skill']}"] = s["base_height"]
        summary[f"eval/return_pct_expert/{s['skill']}"] = s["return_pct_expert"]
        summary[f"train/multiplier/{s['skill']}"] = 0.5
    (bare / "wandb-summary.json").write_text(json.dumps(summary))
    (bare / "config.yaml").write_text(
        "_wandb:\n  value: {cli_version: 0.31.0}\n"
        "epsilon:\n  desc: null\n  value: 4.0\nnum_skills:\n  value: 3\nseed:\n  value: 2\n"
        "diversity_scale:\n  value: 10.0\npreset:\n  value: {name: tiny, batch_size: 64}\n"
    )
    # the SMODICE baseline's metrics.json and W&B run are not DOI runs: skipped
    smodice = tmp_path / "outputs" / "smodice_solo12" / "tiny" / "s0"
    smodice.mkdir(parents=True)
    baseline = {**run_metrics(0.0, 0), "method": "smodice"}
    (smodice / "metrics.json").write_text(json.dumps(baseline))
    synced = tmp_path / "outputs" / "wandb" / "offline-run-20250101_000000-smo" / "files"
    synced.mkdir(parents=True)
    (synced / "wandb-summary.json").write_text(json.dumps(summary))
    (synced / "config.yaml").write_text(
        "method:\n  value: smodice\nepsilon:\n  value: 1.0\nnum_skills:\n  value: 1\n"
        "seed:\n  value: 0\n"
    )

    # overlapping directories: every run once
    runs = discover_runs([tmp_path / "multirun", tmp_path / "outputs", tree])
    assert [(r.epsilon, r.seed, r.source) for r in runs] == [
        (1.0, 0, "metrics.json"),
        (2.0, 1, "metrics.json"),
        (4.0, 2, "wandb"),
    ]
    assert runs[0].history is not None and runs[1].history is None
    assert runs[0].preset == "tiny" and runs[2].preset == "tiny"
    assert runs[2].diversity_scale == 10.0
    np.testing.assert_allclose(runs[2].skill_heights, [s["base_height"] for s in m["per_skill"]])
    assert runs[2].metrics["eta_l1_distance"] == m["eta_l1_distance"]
    assert runs[2].multiplier == [0.5] * Z and runs[2].kl_estimate == []
    assert [g.epsilon for g in group_runs(runs)] == [1.0, 2.0, 4.0]


def test_runs_without_solo12_quantities_are_tabled_and_plotted(tmp_path, capsys):
    """A maze sweep: no ``sf_l2_distance``, ``base_height_std`` or per-skill ``base_height``
    (in metrics.json, nor in a W&B run's summary); the table shows "–" for them, the figures
    are drawn from what the runs report."""
    root = tmp_path / "multirun" / "doi_pointmaze" / "2025-01-01_00-00-00"
    for job, (eps, seed) in enumerate(((0.5, 0), (0.5, 1), (2.0, 0))):
        folder = root / f"{job}-eps{eps}-z{Z}-s{seed}"
        m = write_run(folder, eps, seed)
        for key in ("sf_l2_distance", "base_height_std"):
            del m[key]
        for s in m["per_skill"]:
            for key in ("forward_velocity", "world_velocity", "base_height", "falls"):
                del s[key]
            s["success_rate"] = 1.0
        (folder / "metrics.json").write_text(json.dumps(m))
    m = run_metrics(4.0, 2)
    bare = tmp_path / "wandb" / "offline-run-20250101_000000-xyz" / "files"
    bare.mkdir(parents=True)
    summary = {f"eval/{k}": m[k] for k in ("eta_l1_distance", "return_pct_expert")}
    summary |= {f"eval/return_pct_expert/{z}": 50.0 for z in range(Z)}
    (bare / "wandb-summary.json").write_text(json.dumps(summary))
    (bare / "config.yaml").write_text(
        "epsilon:\n  value: 4.0\nnum_skills:\n  value: 3\nseed:\n  value: 2\n"
        "diversity_scale:\n  value: 10.0\npreset:\n  value: {name: tiny}\n"
    )
    runs = discover_runs([root, tmp_path / "wandb"])
    assert [r.skill_heights for r in runs] == [[], [], [], []]
    assert all(np.isnan(r.metrics["sf_l2_distance"]) for r in runs)

    out = tmp_path / "plots"
    saved = _recipe().main([str(root), str(tmp_path / "wandb"), "--out", str(out)])
    for name in PNGS:
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    rows = _table_rows((out / "table.md").read_text())
    assert set(rows) == {"0.5", "2", "4"}
    for cells in rows.values():
        assert cells[3] == "–" and cells[5] == "–" and cells[6] == "–", cells  # not reported
        assert cells[2] != "–" and cells[4] != "–"
    group = next(g for g in saved["groups"] if g["epsilon"] == 0.5)
    assert group["sf_l2_distance"] == {"mean": None, "std": None}
    assert group["skill_heights_sorted"] == {"mean": [], "std": []}
    assert group["runs"][0]["skill_heights"] == []
    capsys.readouterr()


def test_errors_name_the_directory_file_and_key(sweep, tmp_path):
    main = _recipe().main
    empty = tmp_path / "empty_sweep"
    (empty / "job0").mkdir(parents=True)
    with pytest.raises(ReadBackError, match="no DOI runs.*empty_sweep"):
        main([str(empty)])
    with pytest.raises(ReadBackError, match="not a directory.*nowhere"):
        main([str(tmp_path / "nowhere")])

    root, _ = sweep
    bad = root / f"0-eps0.5-z{Z}-s0" / "metrics.json"
    m = json.loads(bad.read_text())
    del m["return_pct_expert"]
    bad.write_text(json.dumps(m))
    with pytest.raises(ReadBackError, match=r"0-eps0\.5-z3-s0/metrics\.json.*'return_pct_expert'"):
        main([str(root)])

    other = tmp_path / "other" / "run"
    write_run(other, 1.0, 0)
    m = run_metrics(1.0, 0)
    m["per_skill"][1]["base_height"] = "tall"
    (other / "metrics.json").write_text(json.dumps(m))
    with pytest.raises(ReadBackError, match=r"run/metrics\.json.*per_skill\[1\]\.base_height"):
        load_run(other)
    m = run_metrics(1.0, 0)
    (other / "metrics.json").write_text(json.dumps(m))
    h = run_history(1.0, 0)
    h["multiplier"] = [row[:2] for row in h["multiplier"]]
    (other / "history.json").write_text(json.dumps(h))
    with pytest.raises(ReadBackError, match=r"history\.json.*'multiplier'.*\[6, 2\]"):
        load_run(other)


def test_training_curves_align_runs_on_other_grids(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_run(a, 1.0, 0)
    write_run(b, 1.0, 1)
    hb = run_history(1.0, 1, iterations=12)
    hb["iteration"] = [0.5 * t for t in hb["iteration"]]  # logged twice as often
    (b / "history.json").write_text(json.dumps(hb))
    runs = [load_run(a), load_run(b)]
    grid, values = aligned_history(runs, "kl_estimate", offset=1.0)
    np.testing.assert_array_equal(grid, [1, 2, 3, 4, 5, 6])
    assert values.shape == (6, 2 * Z)  # [T, runs × skills]
    expected_a = np.array(run_history(1.0, 0)["kl_estimate"]) - 1.0
    np.testing.assert_allclose(values[:, :Z], expected_a)
    hb_phi = np.array(hb["kl_estimate"])
    np.testing.assert_allclose(values[:, Z:], hb_phi[1::2] - 1.0)  # t = 1..6 are samples 2, 4..


def test_wandb_logs_the_figures_offline(sweep, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    root, _ = sweep
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    out = tmp_path / "report"
    _recipe().main([str(root), "--out", str(out), "--wandb"])
    assert all((out / f"{name}.png").exists() for name in PNGS)
    (run_dir,) = (out / "wandb").glob("offline-run-*")
    (log,) = run_dir.glob("run-*.wandb")  # the offline run's log (flushed by the W&B service)
    # every figure and the table were handed to W&B (media are written by the client at log
    # time; the binary log's size depends on when W&B's own service flushes it)
    images = sorted(p.name.split("_0_")[0] for p in (run_dir / "files/media/images").glob("*.png"))
    assert images == sorted(PNGS)
    assert list((run_dir / "files/media/table").glob("sweep_table_*.table.json"))
    # the report's own W&B run holds no DOI results: a second pass still finds the 4 runs
    assert len(discover_runs([root, out])) == 4
