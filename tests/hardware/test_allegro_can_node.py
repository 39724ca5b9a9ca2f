"""The driver node in-process against its emulator: joint_states out, joint_cmd and lib_cmd in."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

pytest.importorskip("rclpy")

from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from avo_core.config import load_config  # noqa: E402
from avo_rclpy import qos  # noqa: E402
from hardware_bridge.allegro_can import AllegroCanNode  # noqa: E402
from hardware_bridge.joints import JOINT_NAMES  # noqa: E402


def test_node_publishes_states_and_follows_commands(ros_graph):
    # lenient silent-bus threshold: scheduler jitter on a loaded machine must not trip it here
    hw = {"emulator": {"channel": f"node-{uuid.uuid4().hex}"}, "fault": {"silent_ms": 500}}
    cfg = load_config(overrides={"hardware": hw})
    node = ros_graph.add(AllegroCanNode(cfg, context=ros_graph.context, emulate=True))
    probe = ros_graph.node("probe")
    topics = cfg["ros"]["topics"]
    got: list[JointState] = []
    probe.create_subscription(JointState, topics["joint_states"], got.append, qos(50, False))
    cmd = probe.create_publisher(JointState, topics["joint_cmd"], qos(10, True))
    lib = probe.create_publisher(String, cfg["hardware"]["driver"]["lib_cmd_topic"], qos(10, True))

    ros_graph.spin_until(lambda: len(got) >= 20, what="20 joint_states")
    js = got[-1]
    assert list(js.name) == list(JOINT_NAMES) and len(js.position) == len(js.velocity) == len(js.effort) == 16
    q0 = np.array(js.position)

    # a shuffled, partial command by name
    target = {"joint_13.0": q0[13] + 0.1, "joint_2.0": q0[2] - 0.1}
    ros_graph.spin_until(lambda: cmd.get_subscription_count() > 0, what="joint_cmd subscriber")
    cmd.publish(JointState(name=list(target), position=list(target.values())))
    em = node.emulator
    ros_graph.spin_until(
        lambda: (
            abs(em.positions()[13] - target["joint_13.0"]) < 0.01
            and abs(em.positions()[2] - target["joint_2.0"]) < 0.01
        ),
        what="emulated joints at the commanded targets",
    )
    want = np.array([target["joint_2.0"], target["joint_13.0"]])
    ros_graph.spin_until(
        lambda: np.max(np.abs(np.array(got[-1].position)[[2, 13]] - want)) < 0.01,
        what="joint_states at target",
    )

    cmd.publish(JointState(name=["joint_99.0"], position=[0.0]))
    ros_graph.spin_until(
        lambda: any("unknown joint names" in m for _, k, m in node.driver.events), what="refusal"
    )

    lib.publish(String(data="off"))
    ros_graph.spin_until(lambda: not em.servo_on, what="servos off by lib_cmd")
    lib.publish(String(data="pdControl"))
    ros_graph.spin_until(lambda: em.servo_on and node.driver.mode == "enabled", what="servos on by lib_cmd")


def test_node_refuses_a_bad_config_and_a_missing_bus(ros_graph):
    bad = load_config(overrides={"hardware": {"command": {"out_of_range": "ignore"}}})
    with pytest.raises(ValueError, match="out_of_range is 'ignore'; use one of clip, refuse"):
        AllegroCanNode(bad, context=ros_graph.context, emulate=True)
    missing = load_config(overrides={"hardware": {"can": {"interface": "virtual_nonexistent"}}})
    with pytest.raises(OSError, match="cannot open CAN virtual_nonexistent:can0.*--emulate"):
        AllegroCanNode(missing, context=ros_graph.context)
