"""Tasks DOI runs on (``task.name``): :class:`~doi_torchrl.tasks.solo12.Solo12Task` (``solo12``),
:class:`~doi_torchrl.tasks.minari.MinariTask` (``minari``, any pair of local Minari datasets),
:class:`~doi_torchrl.tasks.pointmaze.PointMazeTask` (``pointmaze``) and
:class:`~doi_torchrl.tasks.locomotion.LocomotionTask` (``locomotion``); a new task is a
:class:`Task` subclass decorated with :func:`~doi_torchrl.tasks.base.register` in a module
imported here.
"""

from __future__ import annotations

from doi_torchrl.config import ConfigError
from doi_torchrl.tasks import locomotion, minari, pointmaze, solo12  # noqa: F401  (registered)
from doi_torchrl.tasks.base import TASKS, Task, TaskEvaluation

__all__ = ["Task", "TaskEvaluation", "task_class"]


def task_class(name: str) -> type[Task]:
    """The task registered as ``name``; an unknown one raises :class:`ConfigError`."""
    if name not in TASKS:
        raise ConfigError(f"task.name must be one of {' | '.join(sorted(TASKS))}, got {name!r}")
    return TASKS[name]
