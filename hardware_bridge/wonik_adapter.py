"""Adapter to Wonik's official ROS 2 (ros2_control) Allegro stack: our topics on top of theirs.

Wonik names the joints ``<prefix>joint<F><J>`` with F = 0 THUMB, 1 index, 2 middle, 3 ring
(ours: ``joint_0.0..joint_15.0`` = index, middle, ring, thumb); the prefix
(``hardware.wonik.joint_prefix``) is its xacro's: ``ah_`` for one hand, ``ahr_`` / ``ahl_`` in its
dual-hand bringup. Everything is mapped by name, never by position in a message:

- ``hardware.wonik.state_topic`` (``/joint_states``, any order, extra joints ignored) ->
  ``ros.topics.joint_states`` in our order; a message missing any hand joint is dropped with
  a logged reason.
- ``ros.topics.joint_cmd`` (our names, any subset, any order) -> checked like the CAN driver's
  commands (limits, max step from the measured position, NaN, unknown names) -> one
  std_msgs/Float64MultiArray on ``hardware.wonik.command_topic`` in the order of
  ``hardware.wonik.controller_joints`` (the position controller's ``joints`` parameter; null:
  Wonik's shipped order, ``<prefix>joint00 .. 33``).
  Joints a command does not name keep their last target (their measured position at first).

Run: ``python -m hardware_bridge.wonik_adapter --params FILE``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from rclpy.context import Context
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from avo_core.robots.command_policy import check_joint_command
from avo_rclpy import GraphNode, exit_process, qos, run_node
from hardware_bridge.joints import JOINT_INDEX, JOINT_NAMES, N_JOINTS, joint_limits

# Wonik finger digit -> our finger block (index 0, middle 1, ring 2, thumb 3)
_WONIK_FINGER_TO_OURS = {0: 3, 1: 0, 2: 1, 3: 2}


PREFIX = "ah_"  # Wonik's single-hand prefix


def wonik_name(our_name: str, prefix: str = PREFIX) -> str:
    """``joint_12.0`` -> ``ah_joint00`` (thumb first in Wonik's numbering)."""
    i = JOINT_INDEX[our_name]
    ours_finger, j = divmod(i, 4)
    wonik_finger = {v: k for k, v in _WONIK_FINGER_TO_OURS.items()}[ours_finger]
    return f"{prefix}joint{wonik_finger}{j}"


def our_name(wonik: str, prefix: str = PREFIX) -> str:
    """``ah_joint00`` -> ``joint_12.0``; raises ValueError for a name that is not a hand joint."""
    what = f"{wonik!r} is not a Wonik Allegro joint name ({prefix}joint<finger 0-3><joint 0-3>)"
    tail = wonik.removeprefix(f"{prefix}joint")
    if tail == wonik or len(tail) != 2 or not tail.isdigit():
        raise ValueError(what)
    f, j = int(tail[0]), int(tail[1])
    if f not in _WONIK_FINGER_TO_OURS or j > 3:
        raise ValueError(what)
    return JOINT_NAMES[4 * _WONIK_FINGER_TO_OURS[f] + j]


def wonik_names(prefix: str = PREFIX) -> tuple[str, ...]:
    """Wonik's names of our joints, in our joint order."""
    return tuple(wonik_name(n, prefix) for n in JOINT_NAMES)


def controller_order(prefix: str = PREFIX) -> list[str]:
    """Wonik's shipped position-controller order: <prefix>joint00, 01, ..., 33."""
    return [f"{prefix}joint{f}{j}" for f in range(4) for j in range(4)]


WONIK_NAMES: tuple[str, ...] = wonik_names()  # in our joint order, single-hand prefix


def wonik_to_ours(
    names: Sequence[str], values: Sequence[float], wonik: Sequence[str] = WONIK_NAMES
) -> np.ndarray:
    """Values of a Wonik-named message -> (16,) in our order; ValueError naming missing joints."""
    pos = {n: k for k, n in enumerate(names)}
    missing = [w for w in wonik if w not in pos]
    if missing:
        raise ValueError(f"Wonik joint_states lacks {missing} (has {list(names)})")
    if len(values) != len(names):
        raise ValueError(f"Wonik joint_states has {len(names)} names but {len(values)} values")
    return np.array([values[pos[w]] for w in wonik], dtype=np.float64)


class WonikAdapterNode(GraphNode):
    def __init__(self, cfg: dict[str, Any], context: Context | None = None) -> None:
        super().__init__("wonik_adapter", context=context)
        wk, cmd = cfg["hardware"]["wonik"], cfg["hardware"]["command"]
        topics, depth = cfg["ros"]["topics"], cfg["ros"]["qos"]
        prefix = str(wk["joint_prefix"])
        self.wonik_names = wonik_names(prefix)
        order = (
            list(wk["controller_joints"]) if wk["controller_joints"] is not None else controller_order(prefix)
        )
        if sorted(order) != sorted(self.wonik_names):
            raise ValueError(
                f"hardware.wonik.controller_joints must list the 16 names {sorted(self.wonik_names)} "
                f"(hardware.wonik.joint_prefix {prefix!r}) once each, in the position controller's order; "
                f"got {order}"
            )
        self.controller_index = np.array([JOINT_INDEX[our_name(w, prefix)] for w in order])  # (16,) ours
        self.lower, self.upper = joint_limits()
        self.max_step = float(cmd["max_step"])
        self.refuse = {"clip": False, "refuse": True}[cmd["out_of_range"]]
        self.q: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.dropped = 0
        self.refused = 0
        self.last_refusal = ""
        self.state_topic = wk["state_topic"]
        self.js_pub = self.create_publisher(
            JointState, topics["joint_states"], qos(depth["sensor_depth"], False)
        )
        self.cmd_pub = self.create_publisher(Float64MultiArray, wk["command_topic"], qos(10, True))
        self.create_subscription(
            JointState, wk["state_topic"], self._on_state, qos(depth["sensor_depth"], False)
        )
        self.create_subscription(
            JointState, topics["joint_cmd"], self._on_cmd, qos(depth["command_depth"], True)
        )

    def _on_state(self, msg: JointState) -> None:
        try:
            w = self.wonik_names
            q = wonik_to_ours(msg.name, msg.position, w)
            v = wonik_to_ours(msg.name, msg.velocity, w) if len(msg.velocity) else np.zeros(N_JOINTS)
            e = wonik_to_ours(msg.name, msg.effort, w) if len(msg.effort) else np.zeros(N_JOINTS)
        except ValueError as exc:
            self.dropped += 1
            if self.dropped <= 5 or self.dropped % 1000 == 0:
                self.get_logger().warning(f"dropped Wonik joint_states #{self.dropped}: {exc}")
            return
        self.q = q
        if self.target is None:
            self.target = q.copy()
        out = JointState()
        out.header = msg.header
        out.name = list(JOINT_NAMES)
        out.position, out.velocity, out.effort = q.tolist(), v.tolist(), e.tolist()
        self.js_pub.publish(out)

    def _on_cmd(self, msg: JointState) -> None:
        if self.q is None or self.target is None:
            self._refuse(f"joint_cmd refused: no joint_states from Wonik's stack yet on {self.state_topic}")
            return
        res = check_joint_command(
            msg.name, msg.position, msg.velocity, msg.effort, self.q, self.lower, self.upper,
            self.max_step, self.refuse,
        )  # fmt: skip
        if not res.accepted:
            self._refuse(res.message)
            return
        if res.clipped:
            self.get_logger().warning(res.message)
        self.target[res.index] = res.position
        self.cmd_pub.publish(Float64MultiArray(data=self.target[self.controller_index].tolist()))

    def _refuse(self, reason: str) -> None:
        self.refused += 1
        self.last_refusal = reason
        self.get_logger().warning(reason)


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(
        lambda cfg, args, ctx: WonikAdapterNode(cfg, context=ctx), argv, "hardware_bridge.wonik_adapter"
    )


if __name__ == "__main__":
    exit_process(main())
