"""The contact sequence's state machine, built from the task file's TaskSpec (no ROS, no torch)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from avo_core.config import load_config
from avo_core.task.sequence import EventKind, SequenceError, TaskSequencer, in_contact
from avo_core.task.spec import task_from_config, task_from_dict


def test_walks_the_shipped_task_sequence() -> None:
    s = TaskSequencer(task_from_config(load_config()))
    assert s.fingers == ("index", "middle", "thumb")
    assert [(sub.name, in_contact(sub)) for sub in s.subtasks] == [
        ("pregrasp", (False, False, False)),
        ("regrasp", (True, False, False)),
        ("turn", (True, True, True)),
    ]
    assert all(sub.horizon >= 1 for sub in s.subtasks)


def test_the_sequencer_reads_the_task_file_without_torch() -> None:
    # The sequencer node walks the sequence only: the task reader and the state machine load no torch.
    code = (
        "import sys; from avo_core.config import load_config; "
        "from avo_core.task.spec import task_from_config; from avo_core.task.sequence import TaskSequencer; "
        "TaskSequencer(task_from_config(load_config())); "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def make() -> TaskSequencer:
    task = dict(load_config()["task"])
    task["sequence"] = [
        {"name": "pregrasp", "mode": [0, 0, 0], "horizon": 4, "goal": {}},
        {"name": "regrasp", "mode": [1, 0, 0], "horizon": 2, "goal": {}},
        {"name": "turn", "mode": [1, 1, 1], "horizon": 2, "goal": {"yaw_offset": -1.5}},
    ]
    return TaskSequencer(task_from_dict(task, "test task"))


def test_walks_the_sequence_on_planner_reports() -> None:
    s = make()
    assert [e.kind for e in s.start()] == [EventKind.STARTED]
    assert s.mode().horizon == 4 and s.mode().subtask == "pregrasp"
    ev, warn = s.on_planner_event(EventKind.FINISHED, 0, 1)
    assert warn is None and [e.kind for e in ev] == [EventKind.SUBTASK_SWITCHED]
    assert ev[0].detail == "pregrasp -> regrasp"
    ev, _ = s.on_planner_event(EventKind.STEP_DONE, 1, 1)
    assert [e.kind for e in ev] == [EventKind.STEP_DONE] and s.mode().horizon == 1 and s.mode().step == 1
    ev, warn = s.on_planner_event(EventKind.STEP_DONE, 1, 1)  # duplicate
    assert ev == [] and "already at step 1" in warn
    ev, warn = s.on_planner_event(EventKind.STEP_DONE, 0, 5)  # stale sub-task
    assert ev == [] and "the current sub-task is 1 (regrasp)" in warn
    ev, _ = s.on_planner_event(EventKind.STEP_DONE, 1, 2)
    assert [e.kind for e in ev] == [EventKind.STEP_DONE, EventKind.SUBTASK_SWITCHED]
    assert s.mode().subtask == "turn" and s.mode().step == 0 and s.mode().horizon == 2
    s.on_planner_event(EventKind.STEP_DONE, 2, 1)
    ev, _ = s.on_planner_event(EventKind.STEP_DONE, 2, 2, "angle 0.05 rad")
    assert [e.kind for e in ev] == [EventKind.STEP_DONE, EventKind.FINISHED]
    assert s.phase == "finished" and ev[-1].detail == "angle 0.05 rad"
    ev, warn = s.on_planner_event(EventKind.STEP_DONE, 2, 3)
    assert ev == [] and "no task running" in warn
    s.start()  # a new task after the end
    assert s.running and s.index == 0


def test_abort_and_drop() -> None:
    s = make()
    with pytest.raises(SequenceError, match="no task is running"):
        s.abort("x")
    s.start()
    with pytest.raises(SequenceError, match="already running"):
        s.start()
    ev, _ = s.on_planner_event(EventKind.DROPPED, 0, 0, "thumb 7 mm off")
    assert [e.kind for e in ev] == [EventKind.DROPPED, EventKind.ABORTED]
    assert ev[1].detail == "planner reported a drop: thumb 7 mm off" and s.phase == "aborted"
    ev, warn = s.on_planner_event(99, 0, 0)
    assert ev == [] and "unknown code 99" in warn
