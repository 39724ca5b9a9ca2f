"""The task: contact modes and sequence (task YAML) and the per-mode trajectory problem.

task = load_task(path)                      # or task_from_config(load_config())
problem = make_problem(task, "turn", start_state, cfg)   # a solver TrajectoryProblem
"""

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
from avo_core.task.spec import SubTask, TaskSpec, TaskSpecError, load_task, task_from_config, task_from_dict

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
