"""The state estimator node against real publishers in the same ROS context."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from avo_msgs.msg import TaskState
from geometry_msgs.msg import TransformStamped
from sensor_msgs.msg import JointState

from avo_core.config import ConfigError, load_config
from avo_core.objects.rotations_np import euler_xyz_to_quat
from avo_core.robots.names import JOINT_NAMES
from avo_rclpy import reliable_qos, sensor_qos
from avo_ros.state_estimator import StateEstimatorNode

pytestmark = pytest.mark.ros


@pytest.fixture
def setup(graph):
    cfg = load_config(overrides={"ros": {"estimator": {"max_mocap_age_s": 0.15, "max_joint_age_s": 0.15}}})
    est = graph.add(StateEstimatorNode(cfg, context=graph.context))
    io = graph.node("test_io")
    topics = cfg["ros"]["topics"]
    pubs = {
        "joints": io.create_publisher(JointState, topics["joint_states"], sensor_qos(5)),
        "mocap": io.create_publisher(TransformStamped, topics["mocap"], sensor_qos(5)),
    }
    got: list[TaskState] = []
    io.create_subscription(TaskState, topics["state"], got.append, reliable_qos(10))
    assert graph.spin_until(lambda: est.count_subscribers(topics["state"]) > 0 and bool(got))
    return graph, pubs, got


def send(pubs, names=JOINT_NAMES, pos=None, quat=None) -> None:
    if quat is not None:
        tf = TransformStamped()
        tf.header.frame_id = "vicon_world"
        tf.child_frame_id = "screwdriver"
        tf.transform.rotation.x, tf.transform.rotation.y, tf.transform.rotation.z, tf.transform.rotation.w = (
            float(v) for v in quat
        )
        pubs["mocap"].publish(tf)
    js = JointState()
    js.name = list(names)
    js.position = [float(v) for v in (pos if pos is not None else np.arange(len(names)) * 0.01)]
    pubs["joints"].publish(js)


def latest_after(graph, got, pubs, cond, **kw) -> TaskState:
    """Keep sending (at ~50 Hz) until a state satisfying cond arrives; return it."""
    for _ in range(100):
        send(pubs, **kw)
        n = len(got)
        graph.spin_until(lambda n=n: len(got) > n, timeout=0.05)
        graph.spin_for(0.01)
        if got and cond(got[-1]):
            return got[-1]
    raise AssertionError(f"no matching state; last: valid={got[-1].valid} reason={got[-1].invalid_reason!r}")


def test_fuses_joints_by_name_and_mocap_into_a_valid_state(setup) -> None:
    graph, pubs, got = setup
    perm = list(reversed(range(16)))
    names = [JOINT_NAMES[i] for i in perm]
    pos = [0.01 * i for i in perm]
    q = euler_xyz_to_quat([0.02, -0.01, 2.5])
    msg = latest_after(graph, got, pubs, lambda m: m.valid, names=names, pos=pos, quat=q)
    assert list(msg.joint_names) == list(JOINT_NAMES)
    assert np.allclose(msg.position, np.arange(16) * 0.01)
    assert np.allclose(msg.object_euler, [0.02, -0.01, 2.5])
    assert msg.header.frame_id == "world" and msg.invalid_reason == ""
    assert 0.0 <= msg.object_age < 0.15 and 0.0 <= msg.joint_age < 0.15
    # yaw unwrapping through the node: +2.5 -> +3.0 -> -3.0 (wrapped) reads as 3.283
    for yaw in (3.0, -3.0):
        msg = latest_after(
            graph,
            got,
            pubs,
            lambda m, y=yaw: abs(math.remainder(m.object_euler[2] - y, 2 * math.pi)) < 1e-6,
            quat=euler_xyz_to_quat([0.0, 0.0, yaw]),
        )
    assert msg.object_euler[2] == pytest.approx(2 * math.pi - 3.0, abs=1e-6)


def test_nan_joint_reading_marks_invalid_and_names_the_joint(setup) -> None:
    graph, pubs, got = setup
    q = euler_xyz_to_quat([0, 0, 0.1])
    latest_after(graph, got, pubs, lambda m: m.valid, quat=q)
    pos = np.zeros(16)
    pos[5] = np.nan
    msg = latest_after(graph, got, pubs, lambda m: not m.valid, pos=pos, quat=q)
    assert msg.invalid_reason == "joint_states not finite (NaN/inf) at joint_5.0"


def test_twelve_names_marks_missing_joints(setup) -> None:
    graph, pubs, got = setup
    q = euler_xyz_to_quat([0, 0, 0.1])
    latest_after(graph, got, pubs, lambda m: m.valid, quat=q)
    msg = latest_after(
        graph,
        got,
        pubs,
        lambda m: not m.valid and "missing" in m.invalid_reason,
        names=JOINT_NAMES[:12],
        quat=q,
    )
    assert msg.invalid_reason == "joint_states missing joint_12.0..joint_15.0"


def test_zero_quaternion_marks_invalid(setup) -> None:
    graph, pubs, got = setup
    latest_after(graph, got, pubs, lambda m: m.valid, quat=euler_xyz_to_quat([0, 0, 0.3]))
    msg = latest_after(graph, got, pubs, lambda m: not m.valid, quat=[0.0, 0.0, 0.0, 0.0])
    assert msg.invalid_reason == "mocap quaternion is zero"
    assert msg.object_euler[2] == pytest.approx(0.3)  # the last good orientation is kept


def test_mocap_stopping_mid_task_marks_stale(setup) -> None:
    graph, pubs, got = setup
    latest_after(graph, got, pubs, lambda m: m.valid, quat=euler_xyz_to_quat([0, 0, 0.3]))
    msg = latest_after(graph, got, pubs, lambda m: not m.valid)  # joints keep coming, mocap stopped
    assert msg.invalid_reason.startswith("mocap stale: ") and "> 0.15 s" in msg.invalid_reason


def test_joint_states_stopping_is_published_by_the_watchdog(setup) -> None:
    graph, pubs, got = setup
    latest_after(graph, got, pubs, lambda m: m.valid, quat=euler_xyz_to_quat([0, 0, 0.3]))
    assert graph.spin_until(lambda: "joint_states stale" in got[-1].invalid_reason, timeout=2.0)


def test_state_is_paced_to_the_publish_rate_and_a_bad_rate_is_refused(graph) -> None:
    cfg = load_config(overrides={"ros": {"estimator": {"publish_rate_hz": 1.0, "watchdog_period_s": 0.05}}})
    est = graph.add(StateEstimatorNode(cfg, context=graph.context))
    js = JointState(name=list(JOINT_NAMES), position=[0.0] * 16)
    start, t0 = est.published, time.monotonic()
    for _ in range(5):  # a burst inside one 1 s period: one state
        est._on_joints(js)
    assert est.published == start + 1
    # The watchdog (50 ms) does not fill in between paced states while joints keep arriving...
    time.sleep(0.06)
    est._on_joints(js)
    est._on_timer()
    assert est.published == start + 1
    # ...only once they stop for its period.
    time.sleep(0.06)
    est._on_timer()
    assert est.published == start + 2
    time.sleep(max(0.0, t0 + 1.01 - time.monotonic()))
    est._on_joints(js)  # a period after the first: the next paced one
    assert est.published == start + 3
    with pytest.raises(ConfigError, match=r"'ros\.estimator\.publish_rate_hz' must be a number > 0"):
        load_config(overrides={"ros": {"estimator": {"publish_rate_hz": 0.0}}})


def test_a_hand_whose_servos_are_off_makes_the_state_invalid(setup) -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from avo_rclpy import latched_qos

    graph, pubs, got = setup
    cfg = load_config()
    hand = graph.node("hand_driver").create_publisher(
        DiagnosticArray, cfg["hardware"]["driver"]["diagnostics_topic"], latched_qos(1)
    )

    def status(servos: str, fault: str = "") -> DiagnosticArray:
        st = DiagnosticStatus(name="allegro_can")
        st.values = [KeyValue(key="servos", value=servos), KeyValue(key="fault", value=fault)]
        return DiagnosticArray(status=[st])

    q = euler_xyz_to_quat(np.array([0.0, 0.0, 0.3]))
    assert latest_after(graph, got, pubs, lambda s: s.valid, quat=q).valid
    hand.publish(status("fault", "hand status 0x07: bit 1 (joint over temperature)"))
    s = latest_after(graph, got, pubs, lambda s: not s.valid, quat=q)
    assert "hand servos fault" in s.invalid_reason and "bit 1" in s.invalid_reason
    assert "avo hand pdControl" in s.invalid_reason
    hand.publish(status("on"))
    assert latest_after(graph, got, pubs, lambda s: s.valid, quat=q).valid


def test_a_starting_hand_is_not_told_to_re_arm() -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from avo_ros.state_estimator import hand_servo_problem

    def status(servos: str) -> DiagnosticArray:
        st = DiagnosticStatus(name="allegro_can", values=[KeyValue(key="servos", value=servos)])
        return DiagnosticArray(status=[st])

    starting = hand_servo_problem(status("starting"))
    assert starting is not None and "startup_settle_s" in starting and "re-arm" not in starting
    assert "re-arm with `avo hand pdControl`" in (hand_servo_problem(status("off")) or "")
    assert hand_servo_problem(status("on")) is None
