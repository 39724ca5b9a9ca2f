"""Fixtures for the ROS tests: one rclpy context per test, an executor, a spin-until helper, and a
live publisher of /avo/state and /avo/events for the command-line tools."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("avo_msgs.msg")

from avo_msgs.msg import TaskEvent, TaskState  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from avo_rclpy import latched_qos, reliable_qos  # noqa: E402
from avo_ros.launcher import stop_launch  # noqa: E402


class Graph:
    """Nodes of one test in one context, spun by one executor."""

    def __init__(self, context: Context) -> None:
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes: list[Node] = []

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str) -> Node:
        return self.add(Node(name, context=self.context))

    def spin_until(self, cond: Callable[[], bool], timeout: float = 5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)


@pytest.fixture
def graph() -> Iterator[Graph]:
    context = Context()
    rclpy.init(context=context)
    g = Graph(context)
    try:
        yield g
    finally:
        g.executor.shutdown(timeout_sec=1.0)
        for n in g.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


class Publisher:
    """A node publishing /avo/state at ~50 Hz and one latched /avo/events message, on its own thread."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("test_publisher", context=self.context)
        self.pub = self.node.create_publisher(TaskState, "/avo/state", reliable_qos(1))
        ev_pub = self.node.create_publisher(TaskEvent, "/avo/events", latched_qos(20))
        ev = TaskEvent()
        ev.event, ev.subtask, ev.detail = TaskEvent.STARTED, "pregrasp", "from the test"
        ev_pub.publish(ev)
        self.count = 0
        self.node.create_timer(0.02, self.tick)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def tick(self) -> None:
        m = TaskState()
        m.header.frame_id = "world"
        m.joint_names = [f"joint_{i}.0" for i in range(16)]
        m.position = np.arange(16) * 0.1
        m.object_orientation.w = 1.0
        m.object_euler = np.array([0.0, 0.0, 1.25])
        m.valid = True
        m.joint_age = float(self.count)
        self.count += 1
        self.pub.publish(m)

    def _spin(self) -> None:
        while not self.stop:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.stop = True
        self.thread.join(2)
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def publisher() -> Iterator[Publisher]:
    p = Publisher()
    yield p
    p.close()


@contextmanager
def launched_sim(params: Path) -> Iterator[tuple[subprocess.Popen, list[str]]]:
    """``avo launch sim --params FILE`` as a process; yields it and its output lines so far
    (stdout and stderr, kept by a reader thread). SIGINT on exit, then a kill after 10 s."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", "launch", "sim", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(ln.rstrip()) for ln in proc.stdout], daemon=True)
    reader.start()
    try:
        yield proc, lines
    finally:
        stop_launch(proc)
