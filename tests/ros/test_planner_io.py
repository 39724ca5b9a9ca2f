"""The planner node's pure pieces (avo_ros.planner_io): contact-mode checks and the command."""

from __future__ import annotations

import numpy as np
import pytest
from avo_msgs.msg import ContactMode
from builtin_interfaces.msg import Time

from avo_core.config import load_config
from avo_core.task import task_from_config
from avo_ros.planner_io import check_contact_mode, joint_command

pytestmark = pytest.mark.ros


def _mode(task, index: int, step: int = 0, **change) -> ContactMode:
    sub = task.sequence[index]
    m = ContactMode()
    m.subtask_index, m.subtask, m.step = index, sub.name, step
    m.in_contact = [bool(b) for b in sub.mode.bits]
    m.horizon = int(sub.horizon) - step
    for k, v in change.items():
        setattr(m, k, v)
    return m


def test_a_contact_mode_must_match_the_task_file() -> None:
    task = task_from_config(load_config())
    last = len(task.sequence) - 1
    assert check_contact_mode(task, _mode(task, last, step=2)).name == task.sequence[last].name
    bad = [
        (
            _mode(task, 0, subtask_index=len(task.sequence)),
            f"but the task has {len(task.sequence)} sub-tasks",
        ),
        (_mode(task, last, subtask="elsewhere"), "planner and sequencer read different task files"),
        (_mode(task, last, in_contact=[not b for b in _mode(task, last).in_contact]), "different task files"),
        (_mode(task, last, step=1, horizon=1), "the task file's horizon is"),
    ]
    for mode, message in bad:
        with pytest.raises(ValueError, match=message):
            check_contact_mode(task, mode)


def test_the_joint_command_names_every_joint_and_refuses_a_non_finite_target() -> None:
    msg = joint_command(np.linspace(0.0, 1.5, 16), Time(sec=3))
    assert (
        msg.name[0] == "joint_0.0" and len(msg.name) == len(msg.position) == 16 and msg.header.stamp.sec == 3
    )
    with pytest.raises(ValueError, match="not finite"):
        joint_command(np.r_[np.zeros(15), np.nan], Time())
