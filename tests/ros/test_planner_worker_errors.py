"""The planner's worker thread survives a bad contact mode (found by bench/fuzz.py).

A contact mode naming a sub-task index the task does not have (here -5: a foreign or corrupt
message) is refused by the planner's check; reporting that abort must not raise in the worker
thread (it raised IndexError there, which ended the thread: the node stayed up but never planned
again). Now the abort goes out on /avo/planner/events with the reason, and the worker lives on.
"""

from __future__ import annotations

import threading
import time

import pytest
from avo_msgs.msg import ContactMode, TaskEvent

from avo_core.config import load_config
from avo_ros.planner_node import PlannerNode

pytestmark = pytest.mark.ros


def test_a_contact_mode_with_a_bad_sub_task_index_aborts_and_the_worker_lives_on(graph, monkeypatch) -> None:
    crashed: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", crashed.append)
    cfg = load_config(overrides={"ros": {"planner": {"stall_timeout_s": 5.0}}})
    planner = graph.add(PlannerNode(cfg, context=graph.context))
    reports: list[TaskEvent] = []
    planner.event_pub.publish = reports.append  # type: ignore[method-assign]
    stamp = planner.get_clock().now().to_msg()
    for index, serial in ((-5, 1), (2**31 - 1, 2)):
        mode = ContactMode()
        mode.header.stamp = stamp
        mode.subtask, mode.subtask_index, mode.step, mode.horizon = "regrasp", index, 0, 4
        mode.in_contact = [True, False, False]
        planner._on_mode(mode)
        started = TaskEvent()
        started.header.stamp = stamp
        started.event = TaskEvent.STARTED
        planner._on_event(started)
        end = time.monotonic() + 10.0
        while len(reports) < serial and time.monotonic() < end and not crashed:
            time.sleep(0.01)
        assert not crashed, f"the worker thread raised {crashed[0].exc_type.__name__}: {crashed[0].exc_value}"
        assert len(reports) == serial, "no ABORTED report"
        report = reports[-1]
        assert report.event == TaskEvent.ABORTED and f"sub-task {index}" in report.detail, report.detail
        assert report.subtask_index == 0  # a sub-task of the task (the message's index is none)
        ended = TaskEvent()
        ended.header.stamp = stamp
        ended.event = TaskEvent.ABORTED
        planner._on_event(ended)  # the sequencer's answer: the task is over
    assert planner._worker.is_alive()
