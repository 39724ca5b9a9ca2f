"""The task: contact modes and sequence (task YAML) and the per-mode trajectory problem.

task = load_task(path)                      # or task_from_config(load_config())
problem = make_problem(task, "turn", start_state, cfg)   # a solver TrajectoryProblem

The names below load their module on first use (PEP 562): the task file's reader
(``spec``), the contact sequence (``sequence``), the outcome (``outcome``) and the modes
need no torch, so the ROS nodes that only walk the sequence start without it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from avo_core.task.constraints import KnotLayout
    from avo_core.task.modes import FINGERS, ContactMode
    from avo_core.task.problem import (
        ContactTrajectoryProblem,
        full_joints,
        make_problem,
        planned_joints,
        planner_state,
        split_state,
    )
    from avo_core.task.spec import (
        SubTask,
        TaskSpec,
        TaskSpecError,
        load_task,
        task_from_config,
        task_from_dict,
    )

_HOMES = {
    "KnotLayout": "constraints",
    "FINGERS": "modes",
    "ContactMode": "modes",
    "ContactTrajectoryProblem": "problem",
    "full_joints": "problem",
    "make_problem": "problem",
    "planned_joints": "problem",
    "planner_state": "problem",
    "split_state": "problem",
    "SubTask": "spec",
    "TaskSpec": "spec",
    "TaskSpecError": "spec",
    "load_task": "spec",
    "task_from_config": "spec",
    "task_from_dict": "spec",
}

__all__ = [
    "FINGERS",
    "ContactMode",
    "ContactTrajectoryProblem",
    "KnotLayout",
    "SubTask",
    "TaskSpec",
    "TaskSpecError",
    "full_joints",
    "load_task",
    "make_problem",
    "planned_joints",
    "planner_state",
    "split_state",
    "task_from_config",
    "task_from_dict",
]


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'avo_core.task' has no attribute '{name}'")
    value = getattr(importlib.import_module(f"avo_core.task.{home}"), name)
    globals()[name] = value
    return value
