"""Tasks DOI runs on: a :class:`Task` holds the datasets, the projections Π, the policy's
observation, the evaluation env and the task's own metrics and pictures.

* :mod:`doi_torchrl.tasks.solo12`: the SOLO12 quadruped (``recipes/doi.py task=solo12``);
* :mod:`doi_torchrl.tasks.minari`: any pair of local Minari datasets, evaluated in the env Minari
  recovers from the offline dataset (``task=minari``);
* :mod:`doi_torchrl.tasks.pointmaze`: the PointMaze with several routes, its datasets collected
  into the local Minari store (``task=pointmaze``).

:func:`make_task` builds a recipe config's task by ``cfg.task.name``; a new task is one module
with a ``make_task(cfg, device) -> Task`` function, named in :data:`TASKS`.
"""

from __future__ import annotations

import importlib
from typing import Any

from doi_torchrl.tasks.base import FeatureSpec, Task, TaskEvaluation, feature_spec

__all__ = ["TASKS", "FeatureSpec", "Task", "TaskEvaluation", "feature_spec", "make_task"]

#: ``cfg.task.name`` -> ``"module:function"`` building the task from a recipe config.
TASKS = {
    "solo12": "doi_torchrl.tasks.solo12:solo12_task",
    "minari": "doi_torchrl.tasks.minari:minari_task",
    "pointmaze": "doi_torchrl.tasks.pointmaze:pointmaze_task",
}


def make_task(cfg: Any, device: Any) -> Task:
    """The :class:`Task` of a recipe config (``cfg.task.name`` in :data:`TASKS`)."""
    name = cfg.task.name
    if name not in TASKS:
        raise ValueError(f"task.name must be one of {sorted(TASKS)}, got {name!r}")
    module, function = TASKS[name].split(":")
    return getattr(importlib.import_module(module), function)(cfg, device)
