"""The sim bridge node over real ROS topics: rates, joint commands, reset, clean exit."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("avo_msgs")

from avo_msgs.srv import ResetSim  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from avo_core.config import load_config  # noqa: E402
from sim_bridge.env import JOINT_NAMES, ScrewdriverEnv  # noqa: E402
from sim_bridge.node import SimBridgeNode  # noqa: E402

pytestmark = pytest.mark.ros

BEST_EFFORT = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)


def stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


@pytest.fixture
def graph():
    cfg = load_config(
        overrides={"sim": {"node": {"real_time_factor": 2.0, "seed": 1, "vicon": {"latency": 0.01}}}}
    )
    context = Context()
    rclpy.init(context=context)
    bridge = SimBridgeNode(cfg, context=context)
    probe = rclpy.create_node("sim_bridge_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(bridge)
    executor.add_node(probe)
    got: dict[str, list] = {"js": [], "mocap": [], "clock": []}
    probe.create_subscription(JointState, "/allegroHand_0/joint_states", got["js"].append, BEST_EFFORT)
    probe.create_subscription(
        TransformStamped, "/vicon/screwdriver/screwdriver", got["mocap"].append, BEST_EFFORT
    )
    probe.create_subscription(Clock, "/clock", got["clock"].append, BEST_EFFORT)
    cmd = probe.create_publisher(JointState, "/allegroHand_0/joint_cmd", 10)
    reset = probe.create_client(ResetSim, "/sim/reset")

    def spin_until(cond, timeout=10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            executor.spin_once(timeout_sec=0.02)
        return cond()

    yield cfg, bridge, got, cmd, reset, spin_until
    executor.shutdown(timeout_sec=0.5)
    probe.destroy_node()
    bridge.destroy_node()
    rclpy.try_shutdown(context=context)


def test_topics_rates_and_commands(graph):
    cfg, bridge, got, cmd, _, spin_until = graph
    assert spin_until(lambda: len(got["js"]) >= 120 and len(got["mocap"]) >= 20 and got["clock"])
    js = got["js"][-100:]
    assert list(js[0].name) == list(JOINT_NAMES)
    assert len(js[0].position) == len(js[0].velocity) == len(js[0].effort) == 16
    dts = np.diff([stamp(m) for m in js])
    assert np.median(dts) == pytest.approx(1 / 333.0, rel=1e-3)  # 333 Hz of sim time (best effort may drop)
    mocap = got["mocap"][-1]
    assert mocap.header.frame_id == "world" and mocap.child_frame_id == "vicon/screwdriver/screwdriver"
    r = mocap.transform.rotation
    assert np.linalg.norm([r.x, r.y, r.z, r.w]) == pytest.approx(1.0)
    assert mocap.transform.translation.z == pytest.approx(cfg["scene"]["screwdriver"]["pivot_pos"][2])
    assert np.median(np.diff([stamp(m) for m in got["mocap"][-10:]])) == pytest.approx(0.01, rel=1e-3)
    # /clock at sim.node.clock_rate (100 Hz), not once per 1/240 s physics step: the first step
    # at or after each 1/100 s instant.
    assert spin_until(lambda: len(got["clock"]) >= 12)
    ticks = [m.clock.sec + 1e-9 * m.clock.nanosec for m in got["clock"][-10:]]
    dt = cfg["sim"]["dt"]
    assert np.median(np.diff(ticks)) == pytest.approx(0.01, abs=dt)
    assert all(t - math.floor(t * 100 + 1e-6) / 100 < dt for t in ticks)

    held = bridge.env.q_target.copy()
    bad = JointState(name=list(JOINT_NAMES[:12]) + ["ah_joint00"], position=[0.1] * 13)
    cmd.publish(bad)
    assert spin_until(lambda: bridge.rejected == 1)
    assert "unknown joint names ['ah_joint00']" in bridge.last_rejection
    cmd.publish(JointState(name=list(JOINT_NAMES), position=[float("nan")] * 16))
    assert spin_until(lambda: bridge.rejected == 2)
    assert np.array_equal(bridge.env.q_target, held)

    target = held.copy()
    target[1] += 0.05
    order = list(reversed(range(16)))  # by name, not by index
    cmd.publish(JointState(name=[JOINT_NAMES[i] for i in order], position=[float(target[i]) for i in order]))
    assert spin_until(lambda: np.allclose(bridge.env.q_target, target))
    assert bridge.rejected == 2


def test_reset_service_matches_the_env(graph):
    cfg, bridge, got, _, reset, spin_until = graph
    assert reset.wait_for_service(timeout_sec=5.0)
    t_before = bridge.sim_time
    future = reset.call_async(ResetSim.Request(seed=5))
    assert spin_until(future.done)
    res = future.result()
    assert res.success, res.message
    with ScrewdriverEnv(cfg) as env:
        expected = env.reset(seed=5)
    assert np.allclose(res.joint_positions, expected.q)
    assert np.allclose(res.object_euler, expected.object_euler)
    assert bridge.sim_time >= t_before  # sim time never jumps back
    bad = reset.call_async(ResetSim.Request(seed=-3))
    assert spin_until(bad.done)
    assert not bad.result().success and "seed must be >= 0" in bad.result().message


def wait_for_line(proc: subprocess.Popen, text: bytes, timeout: float) -> None:
    """Read the process's stderr until a line contains ``text`` (the node logs it when ready)."""
    end = time.monotonic() + timeout
    seen = b""
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stderr], [], [], 0.1)
        if ready:
            line = proc.stderr.readline()
            seen += line
            if text in line:
                return
            if not line and proc.poll() is not None:
                break
    raise AssertionError(f"node did not log {text!r} in {timeout} s; stderr: {seen.decode()}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_node_process_exits_cleanly_on_signals(tmp_path, sig):
    params = tmp_path / "p.yaml"
    params.write_text("sim:\n  node: {real_time_factor: 1.0}\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.node", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ),
    )
    try:
        wait_for_line(proc, b"up: seed", timeout=30.0)
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_bad_params_exit_2(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("sim:\n  node: {real_time_factr: 1.0}\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.node", "--params", str(params)], capture_output=True, timeout=60
    )
    assert proc.returncode == 2
    assert b"real_time_factr" in proc.stderr
