"""Test-session settings shared by every test module.

* One torch thread: the tests use tiny tensors, for which a second thread on this 2-core machine
  only adds synchronisation cost (and results stay bit-reproducible).
* Headless rendering (EGL) and W&B offline: nothing may reach the network.
* Two tiers: ``tests/unit`` (no recipe runs, no subprocesses beyond a linter) and
  ``tests/integration`` (recipes, subprocesses, locks), marked ``unit`` / ``integration`` by
  folder (``pytest -m unit`` or ``pytest tests/unit`` runs the fast tier alone); what they
  share besides fixtures is in ``tests/support``.
"""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")

# The recipes' thread policy caps at OMP_NUM_THREADS: runs in tests (in-process and in
# subprocesses) use one thread, so results compared across runs share one thread count.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def minari_pair(tmp_path_factory):
    """``(store, expert_id, offline_id)``: a local Minari store of the test module's own holding
    the tiny PointMaze D_E / D_O pair (:func:`doi_torchrl.collect.pointmaze.collect_pointmaze`).
    Tests that change it copy the store first."""
    pytest.importorskip("minari")
    from doi_torchrl.collect.pointmaze import collect_pointmaze

    root = tmp_path_factory.mktemp("minari-store")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        c = collect_pointmaze("tiny", 0)
    return root, c.expert_id, c.offline_id


def pytest_collection_modifyitems(config, items):
    """Mark every test with its tier, from the folder it lives in, and queue the integration
    tier first: its long tests then start early and the two xdist workers end together."""
    for item in items:
        tier = Path(item.path).parent.name
        if tier in ("unit", "integration"):
            item.add_marker(getattr(pytest.mark, tier))
    items.sort(key=lambda item: Path(item.path).parent.name != "integration")
