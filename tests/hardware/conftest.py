"""Driver <-> emulator fixtures: both on one python-can ``virtual`` channel of their own."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from avo_core.config import load_config
from hardware_bridge.driver import AllegroDriver
from hardware_bridge.emulator import HandEmulator


def wait_for(pred: Callable[[], bool], timeout: float = 2.0, what: str = "condition") -> float:
    """Poll ``pred`` until true; returns the seconds it took, fails the test on timeout."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.0005)
    return time.monotonic() - t0


class Rig:
    """A firmware emulator and a driver sharing a private virtual CAN bus."""

    def __init__(self, overrides: dict | None = None, start_driver: bool = True) -> None:
        # Tests of other behaviours use a lenient silent-bus threshold so that scheduler jitter on
        # a loaded CI machine cannot trip it; the fault tests set the shipped value explicitly.
        hw = {"fault": {"silent_ms": 500}}
        for section, values in (overrides or {}).items():
            hw.setdefault(section, {}).update(values)
        self.cfg = load_config(overrides={"hardware": hw})
        self.channel = f"test-{uuid.uuid4().hex}"
        self.emulator = HandEmulator(self.cfg, interface="virtual", channel=self.channel).start()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.states = []
        self.driver = AllegroDriver(self.cfg, bus=self.bus, on_cycle=self.states.append)
        if start_driver:
            self.driver.start()
            wait_for(lambda: self.driver.mode == "enabled", what="driver armed at start-up")

    def kinds(self, kind: str) -> list[str]:
        return [m for _, k, m in self.driver.events if k == kind]

    def close(self) -> None:
        self.driver.stop()
        self.emulator.stop()
        self.bus.shutdown()


@pytest.fixture
def rig_factory() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(overrides: dict | None = None, start_driver: bool = True) -> Rig:
        rigs.append(Rig(overrides, start_driver))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


@pytest.fixture
def rig(rig_factory) -> Rig:
    return rig_factory()


class RosGraph:
    """Nodes of one test in their own rclpy context, spun by one executor."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str):
        from rclpy.node import Node

        return self.add(Node(name, context=self.context))

    def spin_until(self, cond: Callable[[], bool], timeout: float = 5.0, what: str = "condition") -> None:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                pytest.fail(f"timed out after {timeout} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.005)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown(timeout_sec=1.0)
        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros_graph() -> Iterator[RosGraph]:
    pytest.importorskip("rclpy")
    g = RosGraph()
    try:
        yield g
    finally:
        g.close()
