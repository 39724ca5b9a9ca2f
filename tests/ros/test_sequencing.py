"""The sequence state machine and the task-file reader (pure Python, no ROS needed)."""

from __future__ import annotations

import pytest

from avo_core.config import load_config
from avo_ros.sequencing import EventKind, SequenceError, SubTaskSpec, TaskSequencer, read_sequence


def test_reads_the_shipped_task_sequence() -> None:
    fingers, subtasks = read_sequence(load_config()["task"])
    assert fingers == ("index", "middle", "thumb")
    assert [(s.name, s.in_contact) for s in subtasks] == [
        ("pregrasp", (False, False, False)),
        ("regrasp", (True, False, False)),
        ("turn", (True, True, True)),
    ]
    assert all(s.horizon >= 1 for s in subtasks)


@pytest.mark.parametrize(
    ("task", "match"),
    [
        ({"sequence": [{"name": "turn", "mode": [1, 1], "horizon": 12}]}, r"unknown contact mode \[1, 1\]"),
        (
            {"sequence": [{"name": "turn", "mode": "sideways", "horizon": 12}]},
            "unknown contact mode 'sideways'",
        ),
        (
            {"sequence": [{"name": "turn", "mode": {"pinky": 1}, "horizon": 12}]},
            r"unknown fingers \['pinky'\]",
        ),
        ({"sequence": [{"name": "turn", "mode": [1, 2, 1], "horizon": 12}]}, "bits must be 0/1"),
        (
            {"sequence": [{"name": "turn", "mode": [1, 1, 1], "horizon": 0}]},
            r"sequence\[0\] \(turn\).horizon",
        ),
        ({"sequence": []}, "non-empty list"),
        (None, "no task section"),
    ],
)
def test_malformed_sequences_are_rejected_with_the_key(task, match) -> None:
    with pytest.raises(SequenceError, match=match):
        read_sequence(task)


def test_mode_as_mapping() -> None:
    _, subs = read_sequence({"sequence": [{"name": "regrasp", "mode": {"index": 1}, "horizon": 3}]})
    assert subs[0].in_contact == (True, False, False)


def make() -> TaskSequencer:
    return TaskSequencer(
        ("index", "middle", "thumb"),
        [
            SubTaskSpec("pregrasp", (False,) * 3, 4),
            SubTaskSpec("regrasp", (True, False, False), 2),
            SubTaskSpec("turn", (True,) * 3, 2),
        ],
    )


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
