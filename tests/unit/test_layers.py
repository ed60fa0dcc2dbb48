"""The package's layers run one way (README, "Layout"): the import-linter contract in
``pyproject.toml`` holds for the package as it is, and breaks, naming the import, when a task
imports a stage."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter")

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "src" / "doi_torchrl"


def lint_imports(root: Path, cwd: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` with the project's contract, on the package found under ``root``."""
    return subprocess.run(
        [
            str(Path(sys.executable).parent / "lint-imports"),
            "--config",
            str(REPO / "pyproject.toml"),
        ],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )


def test_the_package_keeps_its_layers(tmp_path):
    proc = lint_imports(REPO / "src", tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Layers run one way KEPT" in proc.stdout


def test_a_task_importing_a_stage_breaks_the_contract(tmp_path):
    copy = tmp_path / "src" / "doi_torchrl"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    task = copy / "tasks" / "pointmaze.py"
    task.write_text(
        task.read_text() + "\nfrom doi_torchrl.pipeline.skills import make_skill_actor\n"
    )
    proc = lint_imports(tmp_path / "src", tmp_path)
    assert proc.returncode != 0
    assert "Layers run one way BROKEN" in proc.stdout
    assert "doi_torchrl.tasks is not allowed to import doi_torchrl.pipeline" in proc.stdout
    assert "doi_torchrl.tasks.pointmaze -> doi_torchrl.pipeline.skills" in proc.stdout


#: third-party modules a function may import where it uses them: optional, or heavy to load
#: for what imports the module (renderers, plotting, loggers, Hydra's internals)
LAZY_IMPORTS = {
    "gymnasium",
    "gymnasium_robotics",
    "hydra",
    "imageio",
    "matplotlib",
    "minari",
    "mujoco",
    "wandb",
    "yaml",
}


def test_imports_sit_at_the_top_of_a_module():
    """No import inside a function, except of :data:`LAZY_IMPORTS` (a cycle between two of the
    package's modules is a layering bug to fix, not to hide in a function)."""
    import ast

    inside = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for imp in ast.walk(node):
                if isinstance(imp, ast.ImportFrom):
                    names = [imp.module or ""] if not imp.level else ["doi_torchrl"]
                elif isinstance(imp, ast.Import):
                    names = [alias.name for alias in imp.names]
                else:
                    continue
                for name in names:
                    if name.split(".")[0] not in LAZY_IMPORTS:
                        inside.append(f"{path.relative_to(PACKAGE)}:{imp.lineno} {name}")
    assert not inside, inside
