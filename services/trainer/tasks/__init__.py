"""Trainer tasks by name (names shared with the prior's task templates, ``protos.tasks``)."""

from __future__ import annotations

from protos.errors import InvalidInput
from services.trainer.tasks.base import TaskConfig
from services.trainer.tasks.manipulation import (
    BimanualPickTask,
    DeepSquatTask,
    DrawerOpenTask,
    PickTask,
    PourTask,
    VerticalWipeTask,
)
from services.trainer.tasks.punch import PunchTask, StepPunchTask

__all__ = ["TASKS", "make_task"]

TASKS: dict[str, type[TaskConfig]] = {
    "none": TaskConfig,
    "punch": PunchTask,
    "step_punch": StepPunchTask,
    "pick": PickTask,
    "pour": PourTask,
    "bimanual_pick": BimanualPickTask,
    "drawer_open": DrawerOpenTask,
    "vertical_wipe": VerticalWipeTask,
    "deep_squat": DeepSquatTask,
}
"""Task config classes by name."""


def make_task(name: str) -> TaskConfig:
    """The default config of task ``name``.

    Raises:
        InvalidInput: ``task`` is not a known task.
    """
    if name not in TASKS:
        raise InvalidInput("task", f"unknown task {name!r} (known: {', '.join(sorted(TASKS))})")
    return TASKS[name]()
