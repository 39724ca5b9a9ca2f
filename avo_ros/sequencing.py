"""The contact-mode sequence as a state machine, without ROS (the sequencer node drives it).

The task YAML (``cfg["task"]``) supplies, and this module relies on, only:

- ``fingers``: list of planned finger names, the bit order (default index, middle, thumb);
- ``sequence``: non-empty list of sub-tasks, each a mapping with ``name`` (str),
  ``mode`` (one 0/1 per finger, or a mapping finger -> 0/1) and ``horizon`` (int >= 1).
  Other keys of an entry (goal, costs, ...) are the planner's and ignored here.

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

DEFAULT_FINGERS = ("index", "middle", "thumb")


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
    """The task's contact sequence is malformed, or a request does not fit the sequencer's phase."""


@dataclass(frozen=True)
class SubTaskSpec:
    name: str
    in_contact: tuple[bool, ...]
    horizon: int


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


def _bit(value: Any, where: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise SequenceError(f"{where}: contact bits must be 0/1 (or true/false), got {value!r}")


def read_sequence(
    task: Mapping[str, Any] | None, source: str = "task"
) -> tuple[tuple[str, ...], list[SubTaskSpec]]:
    """(finger names, sub-tasks) from the task section; raises SequenceError naming the key."""
    if not isinstance(task, Mapping):
        raise SequenceError(f"{source}: no task section (expected a mapping with 'fingers' and 'sequence')")
    fingers = task.get("fingers", list(DEFAULT_FINGERS))
    if not isinstance(fingers, Sequence) or isinstance(fingers, str) or not fingers:
        raise SequenceError(f"{source}.fingers: expected a non-empty list of finger names, got {fingers!r}")
    if not all(isinstance(f, str) for f in fingers) or len(set(fingers)) != len(fingers):
        raise SequenceError(f"{source}.fingers: names must be distinct strings, got {list(fingers)!r}")
    fingers = tuple(fingers)
    seq = task.get("sequence")
    if not isinstance(seq, Sequence) or isinstance(seq, str) or not seq:
        raise SequenceError(f"{source}.sequence: expected a non-empty list of sub-tasks, got {seq!r}")
    out: list[SubTaskSpec] = []
    for i, entry in enumerate(seq):
        where = f"{source}.sequence[{i}]"
        if not isinstance(entry, Mapping):
            raise SequenceError(f"{where}: expected a mapping with name, mode, horizon; got {entry!r}")
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise SequenceError(f"{where}.name: expected a sub-task name, got {name!r}")
        where = f"{source}.sequence[{i}] ({name})"
        mode = entry.get("mode")
        if isinstance(mode, Mapping):
            unknown = sorted(set(map(str, mode)) - set(fingers))
            if unknown:
                raise SequenceError(
                    f"{where}.mode: unknown fingers {unknown}; the fingers are {list(fingers)}"
                )
            bits = tuple(_bit(mode.get(f, 0), f"{where}.mode.{f}") for f in fingers)
        elif isinstance(mode, Sequence) and not isinstance(mode, str):
            if len(mode) != len(fingers):
                raise SequenceError(
                    f"{where}.mode: unknown contact mode {list(mode)!r}: needs one bit per finger "
                    f"{list(fingers)} ({len(fingers)} bits)"
                )
            bits = tuple(_bit(b, f"{where}.mode") for b in mode)
        else:
            raise SequenceError(
                f"{where}.mode: unknown contact mode {mode!r}; give one 0/1 bit per finger {list(fingers)}"
            )
        horizon = entry.get("horizon")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise SequenceError(f"{where}.horizon: expected an integer >= 1, got {horizon!r}")
        out.append(SubTaskSpec(name, bits, horizon))
    names = [s.name for s in out]
    if len(set(names)) != len(names):
        raise SequenceError(f"{source}.sequence: sub-task names repeat: {names}")
    return fingers, out


class TaskSequencer:
    """Phases: idle -> running -> finished | aborted (-> running again on the next start)."""

    def __init__(self, fingers: Sequence[str], subtasks: Sequence[SubTaskSpec]) -> None:
        if not subtasks:
            raise SequenceError("the contact sequence is empty")
        self.fingers = tuple(fingers)
        self.subtasks = list(subtasks)
        self.phase = "idle"
        self.index = 0
        self.step = 0

    @property
    def running(self) -> bool:
        return self.phase == "running"

    @property
    def current(self) -> SubTaskSpec:
        return self.subtasks[self.index]

    def mode(self) -> ModeInfo:
        s = self.current
        return ModeInfo(
            self.fingers, s.in_contact, s.name, self.index, self.step, max(s.horizon - self.step, 0)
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
