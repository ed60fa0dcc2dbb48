"""Tasks DOI runs on: a :class:`Task` holds the datasets, the projections Π, the policy's
observation, the evaluation env and the task's own metrics and pictures.

* :class:`~doi_torchrl.tasks.solo12.Solo12Task`: the SOLO12 quadruped (``task=solo12``);
* :class:`~doi_torchrl.tasks.minari.MinariTask`: any pair of local Minari datasets, evaluated in
  the env Minari recovers from the offline dataset (``task=minari``);
* :class:`~doi_torchrl.tasks.pointmaze.PointMazeTask`: the PointMaze with several routes, its
  datasets collected into the local Minari store (``task=pointmaze``).

:func:`make_task` builds a recipe config's task by ``cfg.task.name``; a new task is a
:class:`Task` subclass decorated with :func:`~doi_torchrl.tasks.base.register` in a module
imported here.
"""

from __future__ import annotations

from typing import Any

from doi_torchrl.config import ConfigError
from doi_torchrl.tasks import minari, pointmaze, solo12  # noqa: F401  (they register themselves)
from doi_torchrl.tasks.base import TASKS, Task, TaskEvaluation

__all__ = ["TASKS", "Task", "TaskEvaluation", "make_task", "task_class"]


def task_class(name: str) -> type[Task]:
    """The task registered as ``name``; refuses an unknown one (:class:`ConfigError`), naming
    those there are."""
    if name not in TASKS:
        raise ConfigError(f"task.name must be one of {' | '.join(sorted(TASKS))}, got {name!r}")
    return TASKS[name]


def make_task(cfg: Any, device: Any) -> Task:
    """The :class:`Task` of a recipe config (``cfg.task.name``, default ``solo12``)."""
    task = getattr(cfg, "task", None)
    return task_class("solo12" if task is None else task.name)(cfg, device)
