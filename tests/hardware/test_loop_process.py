"""The CAN loop in a process of its own keeps driving the hand while the node's process is
stalled with the GIL held (as rclpy's publish holds it while Fast DDS matches a new endpoint);
the same stall on a thread of the node trips the silent-bus fault."""

from __future__ import annotations

import sys
import threading
import time
import uuid

import pytest

from avo_core.config import load_config
from hardware_bridge.driver import AllegroDriver
from hardware_bridge.emulator import HandEmulator
from hardware_bridge.loop_process import LoopProcess, open_bus
from tests.hardware.conftest import wait_for

STALL_S = 0.5  # the GIL held this long: 3x the shipped fault.silent_ms (150 ms)


def _cfg():
    return load_config(overrides={"hardware": {"emulator": {"channel": f"loop-{uuid.uuid4().hex}"}}})


def _hold_the_gil(seconds: float) -> None:
    """Hold the GIL on this thread for ``seconds``: no other thread of the process runs."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(10.0)
    try:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass
    finally:
        sys.setswitchinterval(old)


def test_the_loop_process_keeps_the_servos_on_through_a_stall_of_the_node() -> None:
    cfg = _cfg()
    states: list = []
    logs: list[str] = []
    exits: list = []
    loop = LoopProcess(cfg, True, states.append, lambda lvl, msg: logs.append(msg), exits.append)
    try:
        wait_for(lambda: loop.status()["servos"] == "on", timeout=20.0, what="servos on")
        before = loop.status()["cycles"]
        _hold_the_gil(STALL_S)
        during = loop.status()["cycles"] - before  # asked at once: what the loop did meanwhile
        time.sleep(0.2)
        st = loop.status()
        assert st["servos"] == "on" and not st["fault"], (st["fault"], logs[-5:])
        # the loop went on during the stall (333 cycles a second when the machine is idle; a loop on
        # a thread of the stalled process does none): a tenth of that even on a loaded machine
        assert during >= 0.1 * 333 * STALL_S, during
        assert states and states[-1].mode == "enabled"
        res = loop.command(["joint_0.0"], [float(states[-1].q[0]) + 0.01])
        assert res.accepted, res.message
    finally:
        loop.stop()
    assert not exits and any("servos off: driver stopped" in m for m in logs), logs[-5:]


def test_the_same_stall_on_a_thread_of_the_node_trips_the_silent_bus_fault() -> None:
    cfg = _cfg()
    emulator = HandEmulator(cfg, interface="virtual").start()
    driver = AllegroDriver(cfg, bus=open_bus(cfg, True), owns_bus=True).start()
    try:
        wait_for(lambda: driver.mode == "enabled", timeout=20.0, what="servos on")
        _hold_the_gil(STALL_S)
        wait_for(lambda: driver.mode == "fault", timeout=2.0, what="the silent-bus fault")
        assert "silent bus" in driver.fault
    finally:
        driver.stop()
        emulator.stop()


def test_a_loop_process_that_dies_is_reported() -> None:
    exits: list = []
    done = threading.Event()
    loop = LoopProcess(
        _cfg(), True, lambda s: None, lambda lvl, msg: None, lambda c: (exits.append(c), done.set())
    )
    try:
        loop._proc.kill()  # as the OOM killer would
        assert done.wait(10.0) and exits == [-9]
        with pytest.raises(ConnectionError, match=r"the CAN loop process is gone \(exit code -9\)"):
            loop.status()
    finally:
        loop.stop()


def test_the_loop_process_runs_at_the_configured_real_time_priority_or_says_why_not() -> None:
    import os

    cfg = load_config(
        overrides={
            "hardware": {
                "emulator": {"channel": f"loop-{uuid.uuid4().hex}"},
                "driver": {"rt_priority": 7},
            }
        }
    )
    logs: list[str] = []
    loop = LoopProcess(cfg, True, lambda s: None, lambda lvl, msg: logs.append(msg), lambda c: None)
    try:
        wait_for(lambda: any("real-time priority" in m for m in logs), timeout=10.0, what="its log line")
        line = next(m for m in logs if "real-time priority" in m)
        try:
            policy = os.sched_getscheduler(loop.pid)
            priority = os.sched_getparam(loop.pid).sched_priority
        except OSError:
            pytest.skip("the loop process's scheduling cannot be read here")
        if "cannot run" in line:  # no CAP_SYS_NICE / rtprio: normal scheduling, and the fix named
            assert policy == os.SCHED_OTHER and "rt_priority: 0" in line and "rtprio" in line, line
        else:
            assert (policy, priority) == (os.SCHED_FIFO, 7), (policy, priority, line)
    finally:
        loop.stop()


@pytest.mark.parametrize("bad", [100, -1, 2.5, True])
def test_a_bad_real_time_priority_is_refused_naming_the_key(bad) -> None:
    from hardware_bridge.loop_process import real_time_priority

    with pytest.raises(ValueError, match=r"hardware\.driver\.rt_priority must be an integer 0\.\.99"):
        real_time_priority(bad)


def test_a_state_callback_that_raises_does_not_end_the_log_or_the_replies() -> None:
    # the node's publish raises once its context is shut down (a race with the context check):
    # the reader thread must go on delivering the driver's log (the servo-off at stop) and replies
    cfg = _cfg()
    logs: list[str] = []
    calls = [0]

    def publish(state) -> None:
        calls[0] += 1
        raise RuntimeError("Failed to publish: publisher's context is invalid")

    loop = LoopProcess(cfg, True, publish, lambda lvl, msg: logs.append(msg), lambda c: None)
    try:
        wait_for(lambda: loop.status()["servos"] == "on", timeout=20.0, what="servos on")
        wait_for(lambda: calls[0] >= 10, timeout=10.0, what="ten states")
        assert loop.status()["cycles"] > 0  # replies still arrive
    finally:
        loop.stop()
    failed = [m for m in logs if m.startswith("[loop] a driver state was not published")]
    assert len(failed) == 1 and "publisher's context is invalid" in failed[0], logs[-5:]
    assert any("servos off: driver stopped" in m for m in logs), logs[-5:]
