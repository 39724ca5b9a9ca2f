"""The bridge nodes as processes (`python -m ...`, as the launcher starts them): up, serving, clean exit."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from avo_core.config import ConfigError, load_config  # noqa: E402
from avo_rclpy import latched_qos, qos  # noqa: E402
from avo_ros.launcher import bridge_modules  # noqa: E402


def _stop_outputs(procs: list[subprocess.Popen], commands: list[list[str]], timeout: float = 10.0):
    """(outputs, failures) of processes told to stop. One still running after ``timeout`` is asked
    for its threads' stacks (``run_node`` prints them on SIGUSR1), killed, and named in a failure
    with everything it printed. Raises nothing, so an earlier failure in the test stays the one
    reported, and every process is reaped."""
    outs, failures = [], []
    for proc, cmd in zip(procs, commands, strict=True):
        try:
            outs.append(proc.communicate(timeout=timeout)[0])
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)
            time.sleep(2.0)
            proc.kill()
            outs.append(proc.communicate()[0])
            failures.append(f"{cmd[2]} did not stop within {timeout:g} s; its output:\n{outs[-1]}")
    return outs, failures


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
        servos: list[str] = []

        def on_diagnostics(msg: DiagnosticArray) -> None:
            servos.extend(kv.value for st in msg.status for kv in st.values if kv.key == "servos")

        probe.create_subscription(
            DiagnosticArray, cfg["hardware"]["driver"]["diagnostics_topic"], on_diagnostics, latched_qos(1)
        )
        ros_graph.spin_until(lambda: len(js) > 50 and len(mocap) > 5, timeout=30.0, what="both topics")
        assert len(js[-1].name) == 16 and mocap[-1].header.frame_id == "world"
        # the driver arms once the reports have been steady (driver.startup_settle_s): stop after that,
        # so the stop has servos to switch off (a fresh-clone CI run stopped it before the arm)
        ros_graph.spin_until(lambda: "on" in servos, timeout=30.0, what="the servos on")
    finally:
        for p, sig in zip(procs, (signal.SIGINT, signal.SIGTERM), strict=True):  # Ctrl-C; launcher stop
            p.send_signal(sig)
        outs, failures = _stop_outputs(procs, commands)
    assert not failures, "\n".join(failures)
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "servos off: driver stopped" in outs[0] and "ready" in outs[0] and "ready" in outs[1]


def test_launch_plan_per_lab_variant():
    for bridge, module in (
        ("can", "hardware_bridge.allegro_can"),
        ("wonik", "hardware_bridge.wonik_adapter"),
    ):
        cfg = load_config(overrides={"hardware": {"bridge": bridge}})
        assert bridge_modules(cfg) == [module, "hardware_bridge.vicon_adapter"]
        assert bridge_modules(cfg, emulate=True) == [
            "hardware_bridge.allegro_can",
            "hardware_bridge.vicon_adapter",
        ]
        dry = load_config(overrides={"hardware": {"bridge": bridge, "emulate": True}})
        assert bridge_modules(dry) == ["hardware_bridge.allegro_can", "hardware_bridge.vicon_adapter"]
    with pytest.raises(ConfigError, match="'hardware.bridge' is 'ethercat'; use one of can, wonik"):
        load_config(overrides={"hardware": {"bridge": "ethercat"}})


def test_sigusr1_prints_every_thread_of_a_node_and_leaves_it_running(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("hardware:\n  emulate: true\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hardware_bridge.vicon_adapter", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    seen: list[str] = []

    def read() -> None:  # in a thread: a node silent before "ready" cannot hang the test
        assert proc.stdout is not None
        for line in proc.stdout:
            seen.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while not any("ready" in ln for ln in list(seen)):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(seen)
            time.sleep(0.05)
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        assert proc.poll() is None  # still running
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
        reader.join(5)
        out = "".join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    # faulthandler heads the thread that took the signal "Current thread", the others "Thread";
    # under the EventsExecutor the main thread waits in C++ and may be either
    assert re.search(r"(Current thread|Thread) 0x[0-9a-f]+ \(most recent call first\)", out), out
    assert "in run_node" in out, out
