"""`avo launch hardware --emulate`: the whole hardware graph against the emulators, up and down.

The CAN driver runs against the firmware emulator on a python-can virtual bus, the Vicon
adapter publishes an emulated pose, and the graph's own nodes come up beside them; the
fused /avo/state becomes valid, and Ctrl-C brings every process down cleanly within 5 s.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
from avo_msgs.msg import TaskState
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

pytestmark = [pytest.mark.ros, pytest.mark.slow]

GRAPH = [
    "hardware_bridge.allegro_can",
    "hardware_bridge.vicon_adapter",
    "avo_ros.state_estimator",
    "avo_ros.sequencer",
    "avo_ros.value_server",
    "avo_ros.planner_node",
]


def _wait(lines: list[str], proc: subprocess.Popen, text: str, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if any(text in ln for ln in list(lines)):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no line containing {text!r}; output:\n" + "\n".join(lines))


def test_launch_hardware_emulate_brings_the_graph_up_and_down(tmp_path: Path) -> None:
    # On this shared 2-core machine a Python process can stall for >12 ms (the shipped silent-bus
    # threshold, which then switches the emulated servos off) and a stop can take >2 s; the test
    # checks the graph, so it widens both (the stop still has to finish within 5 s).
    params = tmp_path / "params.yaml"
    params.write_text(
        "hardware:\n  fault:\n    silent_ms: 500\n"
        "ros:\n  launcher:\n    sigint_timeout_s: 3.5\n    sigterm_timeout_s: 1.0\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", "launch", "hardware", "--emulate", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("emulate_probe", context=ctx)
    states: list[TaskState] = []
    node.create_subscription(
        TaskState, "/avo/state", states.append, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    )
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        for module in GRAPH:
            _wait(lines, proc, f"[{module}] [INFO]", timeout=90.0)
        end = time.monotonic() + 30.0
        while time.monotonic() < end and not (states and states[-1].valid):
            executor.spin_once(timeout_sec=0.1)
        assert states, "no /avo/state from the emulated hardware graph"
        assert states[-1].valid, states[-1].invalid_reason
        assert list(states[-1].joint_names) == [f"joint_{i}.0" for i in range(16)]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=15)
        assert rc == 0 and time.monotonic() - t0 < 5.0, (rc, lines[-8:])
        reader.join(2)
        stopped = [ln for ln in lines if ln.startswith("[launcher] stopped: ")]
        assert stopped, lines[-8:]
        for module in GRAPH:
            own = [ln for ln in lines if ln.startswith(f"[{module}]")]
            assert f"{module} (0)" in stopped[0], stopped[0] + "\n" + "\n".join(own[-15:])
    finally:
        if proc.poll() is None:
            proc.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_emulate_is_refused_for_the_sim_target() -> None:
    from avo_ros.launcher import launch

    assert launch("sim", None, emulate=True) == 2
