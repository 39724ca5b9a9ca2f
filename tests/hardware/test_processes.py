"""The bridge nodes as processes (`python -m ...`, as the launcher starts them): up, serving, clean exit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

pytest.importorskip("rclpy")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from avo_core.config import load_config  # noqa: E402
from hardware_bridge.rosnode import qos  # noqa: E402


def test_emulated_hand_and_vicon_processes_serve_and_stop_cleanly(ros_graph, tmp_path):
    params = tmp_path / "params.yaml"
    # lenient silent-bus threshold: two Python processes on a loaded CI machine
    params.write_text("hardware:\n  fault:\n    silent_ms: 80\n")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", mod, "--params", str(params), "--emulate"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=os.environ,
        )
        for mod in ("hardware_bridge.allegro_can", "hardware_bridge.vicon_adapter")
    ]
    try:
        cfg = load_config(params)
        probe = ros_graph.node("probe")
        js: list[JointState] = []
        mocap: list[TransformStamped] = []
        probe.create_subscription(JointState, cfg["ros"]["topics"]["joint_states"], js.append, qos(50, False))
        probe.create_subscription(
            TransformStamped, cfg["ros"]["topics"]["mocap"], mocap.append, qos(50, False)
        )
        ros_graph.spin_until(lambda: len(js) > 50 and len(mocap) > 5, timeout=30.0, what="both topics")
        assert len(js[-1].name) == 16 and mocap[-1].header.frame_id == "world"
    finally:
        for p, sig in zip(procs, (signal.SIGINT, signal.SIGTERM), strict=True):  # Ctrl-C; launcher stop
            p.send_signal(sig)
        outs = [p.communicate(timeout=10)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "servos off: driver stopped" in outs[0]
