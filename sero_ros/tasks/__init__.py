"""ROS-free robot task definitions, one module per robot (numpy only)."""
from __future__ import annotations

from sero_ros.tasks.ant import Ant
from sero_ros.tasks.base import EPISODE_STEPS, VARIANTS, OodEpisode, Task, TaskSpec
from sero_ros.tasks.half_cheetah import HalfCheetah
from sero_ros.tasks.hopper import Hopper
from sero_ros.tasks.walker2d import Walker2d

_TASKS: dict[str, type[Task]] = {cls.spec.name: cls for cls in (HalfCheetah, Hopper, Walker2d, Ant)}

TASK_NAMES: tuple[str, ...] = tuple(_TASKS)
"""Valid task names: ``half_cheetah``, ``hopper``, ``walker2d``, ``ant``."""


def get_task(name: str) -> Task:
    """The task called ``name``; ValueError naming the valid names otherwise."""
    try:
        return _TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid names: {', '.join(TASK_NAMES)}") from None


__all__ = ["EPISODE_STEPS", "TASK_NAMES", "Ant", "HalfCheetah", "Hopper", "OodEpisode", "Task", "TaskSpec",
           "VARIANTS", "Walker2d", "get_task"]
