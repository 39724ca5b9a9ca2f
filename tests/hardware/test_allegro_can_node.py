"""The driver node in-process against its emulator: joint_states out, joint_cmd and lib_cmd in."""

from __future__ import annotations

import subprocess
import sys
import uuid

import numpy as np
import pytest

pytest.importorskip("rclpy")

from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from avo_core.config import ConfigError, load_config  # noqa: E402
from avo_rclpy import qos  # noqa: E402
from hardware_bridge.allegro_can import AllegroCanNode  # noqa: E402
from hardware_bridge.joints import JOINT_NAMES  # noqa: E402


def test_node_publishes_states_and_follows_commands(ros_graph):
    # lenient silent-bus threshold: scheduler jitter on a loaded machine must not trip it here
    # (the loop on a thread of the node, so that the test can look inside the driver)
    hw = {
        "emulator": {"channel": f"node-{uuid.uuid4().hex}"},
        "fault": {"silent_ms": 500},
        "driver": {"loop_process": False},
    }
    cfg = load_config(overrides={"hardware": hw})
    node = ros_graph.add(AllegroCanNode(cfg, context=ros_graph.context, emulate=True))
    probe = ros_graph.node("probe")
    topics = cfg["ros"]["topics"]
    got: list[JointState] = []
    probe.create_subscription(JointState, topics["joint_states"], got.append, qos(50, False))
    cmd = probe.create_publisher(JointState, topics["joint_cmd"], qos(10, True))
    lib = probe.create_publisher(String, cfg["hardware"]["driver"]["lib_cmd_topic"], qos(10, True))

    ros_graph.spin_until(lambda: len(got) >= 20, what="20 joint_states")
    # positions are published from the first set; the servos go on after driver.startup_settle_s
    ros_graph.spin_until(lambda: node.driver.mode == "enabled", what="servos on at start-up")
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


@pytest.mark.parametrize("loop_process", [True, False], ids=["loop process", "inline"])
def test_node_refuses_a_bad_config_and_a_missing_bus(ros_graph, loop_process):
    drv = {"loop_process": loop_process}
    with pytest.raises(ConfigError, match="'hardware.command.out_of_range' must be 'clip' or 'refuse'"):
        load_config(overrides={"hardware": {"command": {"out_of_range": "ignore"}, "driver": drv}})
    missing = load_config(
        overrides={"hardware": {"can": {"interface": "virtual_nonexistent"}, "driver": drv}}
    )
    with pytest.raises(OSError, match="cannot open CAN virtual_nonexistent:can0.*--emulate"):
        AllegroCanNode(missing, context=ros_graph.context)


def _avo_hand(ros_graph, word: str, params: str) -> tuple[int, str]:
    """`avo hand WORD` as a user runs it, while this test's graph (the driver node) spins."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", "hand", word, "--params", params, "--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        ros_graph.spin_until(lambda: proc.poll() is not None, timeout=60.0, what=f"avo hand {word}")
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, proc.stdout.read()


def test_a_faulted_hand_is_visible_and_avo_hand_rearms_it(ros_graph, tmp_path):
    from avo_msgs.msg import TaskState
    from geometry_msgs.msg import TransformStamped
    from std_srvs.srv import Trigger

    from avo_ros.sequencer import SequencerNode
    from avo_ros.state_estimator import StateEstimatorNode

    channel = f"node-{uuid.uuid4().hex}"
    params = tmp_path / "params.yaml"
    params.write_text(
        f"hardware:\n  emulator:\n    channel: {channel}\n  fault:\n    silent_ms: 500\n"
        "  driver:\n    info_poll_s: 0.05\n    loop_process: false\n"
    )
    cfg = load_config(params)
    node = ros_graph.add(AllegroCanNode(cfg, context=ros_graph.context, emulate=True))
    ros_graph.add(StateEstimatorNode(cfg, context=ros_graph.context))
    ros_graph.add(SequencerNode(cfg, context=ros_graph.context))
    probe = ros_graph.node("probe")
    topics = cfg["ros"]["topics"]
    mocap = probe.create_publisher(TransformStamped, topics["mocap"], qos(5, False))

    def upright() -> None:
        tf = TransformStamped()
        tf.transform.rotation.w = 1.0
        mocap.publish(tf)

    probe.create_timer(0.02, upright)
    states: list[TaskState] = []
    probe.create_subscription(TaskState, topics["state"], states.append, qos(1, True))
    start = probe.create_client(Trigger, cfg["ros"]["services"]["task_start"])

    def start_task() -> Trigger.Response:
        fut = start.call_async(Trigger.Request())
        ros_graph.spin_until(fut.done, what="task start answer")
        return fut.result()

    ros_graph.spin_until(lambda: states and states[-1].valid, timeout=10.0, what="a valid state")

    rc, out = _avo_hand(ros_graph, "off", str(params))
    assert rc == 0 and "off: ok: servos off" in out and "servos off" in out, out
    ros_graph.spin_until(lambda: not states[-1].valid, what="state invalid with the servos off")
    assert "hand servos off" in states[-1].invalid_reason
    resp = start_task()
    assert not resp.success and "hand servos off" in resp.message and "avo hand pdControl" in resp.message

    rc, out = _avo_hand(ros_graph, "pdControl", str(params))
    assert rc == 0 and "pdControl: ok: holding current position" in out and "servos on" in out, out
    ros_graph.spin_until(lambda: states[-1].valid, what="state valid again")

    node.emulator.set_status_bits(0x04 | 0x02)  # the hand reports a joint over-temperature fault
    ros_graph.spin_until(lambda: not states[-1].valid, what="state invalid on the fault")
    assert (
        "hand servos fault" in states[-1].invalid_reason
        and "joint over temperature" in states[-1].invalid_reason
    )
    node.emulator.set_status_bits(0x04)
    ros_graph.spin_for(0.3)
    assert not states[-1].valid  # latched: nothing re-arms by itself
    rc, out = _avo_hand(ros_graph, "home", str(params))
    assert rc == 0 and "home: ok: homing" in out, out
    ros_graph.spin_until(lambda: states[-1].valid, what="state valid after home")
