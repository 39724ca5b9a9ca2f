"""The bridge nodes as processes (`python -m ...`, as the launcher starts them): up, serving, clean exit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from avo_core.config import load_config  # noqa: E402
from avo_rclpy import qos  # noqa: E402
from hardware_bridge.launch_plan import bridge_modules, node_commands  # noqa: E402


def _stopped_output(proc: subprocess.Popen, cmd: list[str], timeout: float = 10.0) -> str:
    """The output of a process told to stop; if it has not exited within ``timeout``, its threads'
    stacks (``run_node`` dumps them on SIGUSR1) and everything it printed, in the failure."""
    try:
        return proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        proc.kill()
        out = proc.communicate()[0]
        raise AssertionError(f"{cmd[2]} did not stop within {timeout:g} s; its output:\n{out}") from None


def test_emulated_hand_and_vicon_processes_serve_and_stop_cleanly(ros_graph, tmp_path):
    params = tmp_path / "params.yaml"
    # lenient silent-bus threshold: two Python processes on a loaded CI machine; the dry run is
    # asked for the way a launcher does it, in the parameter file
    params.write_text("hardware:\n  emulate: true\n  fault:\n    silent_ms: 500\n")
    cfg = load_config(params)
    modules = bridge_modules(cfg)
    assert modules == ["hardware_bridge.allegro_can", "hardware_bridge.vicon_adapter"]
    commands = [[sys.executable, "-m", m, "--params", str(params)] for m in modules]
    procs = [
        subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=os.environ,
        )
        for cmd in commands
    ]
    try:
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
        outs = [_stopped_output(p, cmd) for p, cmd in zip(procs, commands, strict=True)]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "servos off: driver stopped" in outs[0] and "ready" in outs[0] and "ready" in outs[1]


def test_launch_plan_per_lab_variant():
    for bridge, module in (
        ("can", "hardware_bridge.allegro_can"),
        ("wonik", "hardware_bridge.wonik_adapter"),
    ):
        cfg = load_config(overrides={"hardware": {"bridge": bridge}})
        cmds = node_commands(cfg, "lab.yaml", emulate=False)
        assert [c[2:] for c in cmds] == [
            [module, "--params", "lab.yaml"],
            ["hardware_bridge.vicon_adapter", "--params", "lab.yaml"],
        ]
        assert node_commands(cfg, None, emulate=True)[0][2:] == ["hardware_bridge.allegro_can", "--emulate"]
        assert bridge_modules(cfg)[0] == module
        dry = load_config(overrides={"hardware": {"bridge": bridge, "emulate": True}})
        assert bridge_modules(dry) == ["hardware_bridge.allegro_can", "hardware_bridge.vicon_adapter"]
    with pytest.raises(ValueError, match="hardware.bridge is 'ethercat'"):
        node_commands(load_config(overrides={"hardware": {"bridge": "ethercat"}}), None, False)


def test_sigusr1_prints_every_thread_of_a_node_and_leaves_it_running(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("hardware:\n  emulate: true\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hardware_bridge.vicon_adapter", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        seen: list[str] = []
        deadline = time.monotonic() + 60
        while not any("ready" in ln for ln in seen):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(seen)
            seen.append(proc.stdout.readline())
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        assert proc.poll() is None  # still running
        proc.send_signal(signal.SIGINT)
        out = "".join(seen) + proc.communicate(timeout=20)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert "Current thread" in out and "in run_node" in out, out
