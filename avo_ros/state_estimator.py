"""State estimator node: joint_states + mocap pose -> /avo/state (avo_msgs/TaskState).

Subscribes (sensor-data QoS) to the hand's ``sensor_msgs/JointState`` and the mocap
``geometry_msgs/TransformStamped`` of the screwdriver, fuses them with
:class:`avo_core.estimation.StateFuser` and publishes a TaskState on the joint_states
messages, ``ros.estimator.publish_rate_hz`` a second at most on average (reliable, depth 1); every
sample is fused, so a publication carries the newest of each. If joint_states stop, a
watchdog timer keeps publishing, then invalid, so consumers see the fault. Ages are
measured on this node's clock from the receive time of each sample. Every change of the
invalid reason is logged once.

The hand driver's status (``hardware.driver.diagnostics_topic``, diagnostic_msgs/DiagnosticArray,
status ``allegro_can``): while it says the servos are not on (off, or a latched fault) the state
is invalid, its reason naming the fault and the re-arm command (fingers that went limp hold
nothing). Without such a status (the simulator, Wonik's stack) nothing changes.

Run: ``python -m avo_ros.state_estimator --params FILE``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from avo_msgs.msg import TaskState
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.context import Context
from sensor_msgs.msg import JointState

from avo_core.estimation import JOINT_NAMES, EstimatorConfig, FusedState, Pacer, StateFuser
from avo_rclpy import GraphNode, exit_process, latched_qos, reliable_qos, run_node, sensor_qos
from avo_ros.common import node_options, now_s

HAND_STATUS = "allegro_can"  # the CAN driver's DiagnosticStatus name


def hand_servo_problem(msg: DiagnosticArray) -> str | None:
    """Why the hand driver's servos are not on (its status in ``msg``), or None when they are or
    ``msg`` carries no hand status."""
    for st in msg.status:
        if st.name != HAND_STATUS:
            continue
        values = {kv.key: kv.value for kv in st.values}
        servos = values.get("servos", "")
        if servos == "on":
            return None
        if servos == "starting":  # the driver's start-up arm: nothing to do but wait
            return "hand starting: servos on once its reports are steady (hardware.driver.startup_settle_s)"
        fault = values.get("fault", "")
        why = f"hand servos {servos or 'unknown'}" + (f" (fault: {fault})" if fault else "")
        return f"{why}; re-arm with `avo hand pdControl` (or `avo hand home`)"
    return None


def to_message(est: FusedState, stamp: Any) -> TaskState:
    """A FusedState as a TaskState with header stamp ``stamp`` (builtin_interfaces/Time)."""
    msg = TaskState()
    msg.header.stamp = stamp
    msg.header.frame_id = "world"
    msg.joint_names = list(JOINT_NAMES)
    msg.position = est.position.astype(float)
    msg.velocity = est.velocity.astype(float)
    q = est.quaternion
    msg.object_orientation.x, msg.object_orientation.y = float(q[0]), float(q[1])
    msg.object_orientation.z, msg.object_orientation.w = float(q[2]), float(q[3])
    msg.object_euler = est.euler.astype(float)
    msg.valid = bool(est.valid)
    msg.invalid_reason = est.invalid_reason
    msg.joint_age = float(est.joint_age)
    msg.object_age = float(est.object_age)
    return msg


class StateEstimatorNode(GraphNode):
    def __init__(self, cfg: dict[str, Any], context: Context | None = None) -> None:
        super().__init__("avo_state_estimator", context=context, **node_options(cfg))
        ros = cfg["ros"]
        self.fuser = StateFuser(EstimatorConfig.from_config(ros["estimator"]))
        self._watchdog = float(ros["estimator"]["watchdog_period_s"])
        self._pacer = Pacer(float(ros["estimator"]["publish_rate_hz"]), what="ros.estimator.publish_rate_hz")
        topics, qos = ros["topics"], ros["qos"]
        self.pub = self.create_publisher(TaskState, topics["state"], reliable_qos(qos["state_depth"]))
        self.create_subscription(
            JointState, topics["joint_states"], self._on_joints, sensor_qos(qos["sensor_depth"])
        )
        self.create_subscription(
            TransformStamped, topics["mocap"], self._on_mocap, sensor_qos(qos["sensor_depth"])
        )
        self.create_subscription(
            DiagnosticArray,
            cfg["hardware"]["driver"]["diagnostics_topic"],
            self._on_hand_status,
            latched_qos(1),
        )
        self.hand_problem: str | None = None
        self.create_timer(self._watchdog, self._on_timer)
        self._last_publish = -math.inf
        self._last_joints = -math.inf
        self._last_reason: str | None = None
        self.published = 0

    def _on_joints(self, msg: JointState) -> None:
        now = now_s(self)
        self._last_joints = now
        self.fuser.update_joints(msg.name, msg.position, msg.velocity, now)
        if self._pacer.due(now):
            self.publish()

    def _on_mocap(self, msg: TransformStamped) -> None:
        r = msg.transform.rotation
        self.fuser.update_mocap((r.x, r.y, r.z, r.w), now_s(self))

    def _on_hand_status(self, msg: DiagnosticArray) -> None:
        if any(st.name == HAND_STATUS for st in msg.status):
            self.hand_problem = hand_servo_problem(msg)

    def _on_timer(self) -> None:
        # Only while joint_states are missing: a paced stream slower than the watchdog is left alone.
        now = now_s(self)
        if now - self._last_joints >= self._watchdog and now - self._last_publish >= self._watchdog:
            self.publish()

    def publish(self) -> TaskState:
        clock_now = self.get_clock().now()
        t = clock_now.nanoseconds * 1e-9
        est = self.fuser.estimate(t)
        if self.hand_problem is not None:
            reason = "; ".join(r for r in (self.hand_problem, est.invalid_reason) if r)
            est = dataclasses.replace(est, valid=False, invalid_reason=reason)
        if est.invalid_reason != self._last_reason:
            if est.valid:
                self.get_logger().info("state valid")
            else:
                self.get_logger().warning(f"state invalid: {est.invalid_reason}")
            self._last_reason = est.invalid_reason
        msg = to_message(est, clock_now.to_msg())
        self.pub.publish(msg)
        self._last_publish = t
        self.published += 1
        return msg


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(
        lambda cfg, args, ctx: StateEstimatorNode(cfg, context=ctx), argv, "avo_ros.state_estimator"
    )


if __name__ == "__main__":
    exit_process(main())
