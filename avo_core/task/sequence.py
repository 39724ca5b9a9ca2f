"""The task's contact sequence as a state machine, built from the task file's :class:`TaskSpec`
(the one reader of the task file, :mod:`avo_core.task.spec`). No ROS, no torch: the sequencer
node (``avo_ros.sequencer``) drives it.

Protocol with the planner (``/avo/planner/events``, avo_msgs/TaskEvent, reliable):

- ``STEP_DONE``: one action of the current sub-task was executed; ``step`` = number of
  actions executed so far in it (1 after the first). When ``step`` reaches the horizon
  the sub-task is complete.
- ``FINISHED``: the current sub-task is complete before its horizon ran out (e.g. the
  pregrasp, whose final configuration only is executed).
- ``DROPPED``: the planner detected a drop (fingertip distance); the task aborts.
- ``ABORTED``: the planner cannot go on (``detail`` says why); the task aborts.

Every planner event carries the ``subtask_index`` it refers to; events for another
sub-task (late, duplicated) are ignored with a log line, as is a STEP_DONE whose step
does not advance. The sequencer republishes STEP_DONE on ``/avo/events`` and adds
STARTED, SUBTASK_SWITCHED, FINISHED (whole task), DROPPED and ABORTED.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from avo_core.task.spec import SubTask, TaskSpec


class EventKind(enum.IntEnum):
    """Same codes as the constants of avo_msgs/TaskEvent."""

    STARTED = 0
    SUBTASK_SWITCHED = 1
    STEP_DONE = 2
    DROPPED = 3
    FINISHED = 4
    ABORTED = 5
    HAND = 6


class SequenceError(ValueError):
    """A request does not fit the sequencer's phase (or the task has no sub-task)."""


@dataclass(frozen=True)
class Event:
    kind: EventKind
    subtask: str
    subtask_index: int
    step: int
    detail: str = ""


@dataclass(frozen=True)
class ModeInfo:
    """What /avo/contact_mode carries."""

    fingers: tuple[str, ...]
    in_contact: tuple[bool, ...]
    subtask: str
    subtask_index: int
    step: int
    horizon: int


def in_contact(sub: SubTask) -> tuple[bool, ...]:
    """The sub-task's contact bits as booleans, one per planned finger of the task."""
    return tuple(bool(b) for b in sub.mode.bits)


class TaskSequencer:
    """The contact sequence of ``task`` as a state machine.

    Phases: idle -> running -> finished | aborted (-> running again on the next start).
    """

    def __init__(self, task: TaskSpec) -> None:
        if not task.sequence:
            raise SequenceError(f"{task.source}: the contact sequence is empty")
        self.task = task
        self.fingers = tuple(task.fingers)
        self.subtasks: tuple[SubTask, ...] = tuple(task.sequence)
        self.phase = "idle"
        self.index = 0
        self.step = 0

    @property
    def running(self) -> bool:
        return self.phase == "running"

    @property
    def current(self) -> SubTask:
        return self.subtasks[self.index]

    def mode(self) -> ModeInfo:
        s = self.current
        return ModeInfo(
            self.fingers, in_contact(s), s.name, self.index, self.step, max(s.horizon - self.step, 0)
        )

    def _event(self, kind: EventKind, detail: str = "") -> Event:
        return Event(kind, self.current.name, self.index, self.step, detail)

    def start(self) -> list[Event]:
        if self.running:
            raise SequenceError(
                f"a task is already running (sub-task '{self.current.name}', step {self.step})"
            )
        self.phase, self.index, self.step = "running", 0, 0
        return [self._event(EventKind.STARTED)]

    def abort(self, reason: str, dropped: bool = False) -> list[Event]:
        if not self.running:
            raise SequenceError(f"no task is running (phase {self.phase})")
        events = [self._event(EventKind.DROPPED, reason)] if dropped else []
        events.append(self._event(EventKind.ABORTED, reason))
        self.phase = "aborted"
        return events

    def _complete_subtask(self, detail: str) -> list[Event]:
        if self.index + 1 >= len(self.subtasks):
            self.phase = "finished"
            return [self._event(EventKind.FINISHED, detail)]
        done = self.current.name
        self.index += 1
        self.step = 0
        return [self._event(EventKind.SUBTASK_SWITCHED, f"{done} -> {self.current.name}")]

    def on_planner_event(
        self, kind: int, subtask_index: int, step: int, detail: str = ""
    ) -> tuple[list[Event], str | None]:
        """Apply a planner report; returns (events to publish, a warning to log or None)."""
        try:
            kind = EventKind(kind)
        except ValueError:
            return [], f"planner event with unknown code {kind} ignored"
        if not self.running:
            return [], f"planner event {kind.name} ignored: no task running (phase {self.phase})"
        if subtask_index != self.index:
            return [], (
                f"planner event {kind.name} for sub-task {subtask_index} ignored: "
                f"the current sub-task is {self.index} ({self.current.name})"
            )
        if kind == EventKind.STEP_DONE:
            if step <= self.step:
                return [], f"planner STEP_DONE step {step} ignored: already at step {self.step}"
            if step > self.current.horizon:
                return [], f"planner STEP_DONE step {step} ignored: beyond the horizon {self.current.horizon}"
            self.step = step
            events = [self._event(EventKind.STEP_DONE, detail)]
            if self.step >= self.current.horizon:
                events += self._complete_subtask(detail)
            return events, None
        if kind == EventKind.FINISHED:
            return self._complete_subtask(detail), None
        if kind == EventKind.DROPPED:
            return self.abort(
                f"planner reported a drop: {detail}" if detail else "planner reported a drop", True
            ), None
        if kind == EventKind.ABORTED:
            return self.abort(f"planner aborted: {detail}" if detail else "planner aborted"), None
        return [], f"planner event {kind.name} is not one the planner sends; ignored"
