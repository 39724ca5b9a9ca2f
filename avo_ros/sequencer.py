"""Contact-mode sequencer node: walks the task's contact sequence and keeps the task safe.

- Publishes ``/avo/contact_mode`` (avo_msgs/ContactMode, reliable, transient local) when a
  task starts and whenever the sub-task or step changes, and ``/avo/events``
  (avo_msgs/TaskEvent, reliable, transient local, depth 20).
- Advances on the planner's reports on ``/avo/planner/events`` (protocol in
  :mod:`avo_core.task.sequence`, built from the task file's :class:`avo_core.task.TaskSpec`).
- Services ``/avo/task/start`` and ``/avo/task/abort`` (std_srvs/Trigger). Start is refused
  while a task runs, when the task file's sequence is malformed (the message says what is
  wrong), or unless the latest ``/avo/state`` is valid and arrived within
  ``start_requires_state_within_s``, or while the hand driver's status
  (``hardware.driver.diagnostics_topic``) says its servos are off (the reason names the fault
  and ``avo hand pdControl``).
- Safety, while a task runs: a screwdriver tilt above ``sim.drop.max_tilt`` (the task outcome's
  one drop setting, :mod:`avo_core.task.outcome`) is a drop and aborts (unless
  ``abort_on_drop`` is false: benches that execute every action); a state
  that stays invalid (or stops) for more than ``invalid_grace_s`` aborts; the hand's servos going
  off aborts at once (the ABORTED event's detail says so); no report from the planner for
  ``planner_stall_s`` (steady clock, since the start or its last report: a planner that died or
  hangs) aborts, naming the planner. On any abort the
  hand is commanded to hold: one JointState on ``/allegroHand_0/joint_cmd`` with the last
  valid measured positions of all 16 joints (the driver then keeps that target). A command of
  another node that arrives within ``rehold_window_s`` (wall-clock seconds) after the abort
  (the planner's action of a solve that ended as the task did) is answered with the same hold
  again. Delivery order across publishers is per reader: a late command that reached this
  node before the hold but the driver after it is not caught (one action, then the planner
  stops).

Run: ``python -m avo_ros.sequencer --params FILE``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from avo_msgs.msg import ContactMode, TaskEvent, TaskState
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avo_core.objects.rotations_np import tilt_from_vertical
from avo_core.robots.names import JOINT_NAMES
from avo_core.task.outcome import DropRule
from avo_core.task.sequence import Event, EventKind, TaskSequencer
from avo_core.task.spec import TaskSpecError, task_from_config
from avo_rclpy import GraphNode, exit_process, latched_qos, reliable_qos, run_node
from avo_ros.common import node_options, now_s
from avo_ros.state_estimator import HAND_STATUS, hand_servo_problem


class SequencerNode(GraphNode):
    def __init__(self, cfg: dict[str, Any], context: Context | None = None) -> None:
        super().__init__("avo_sequencer", context=context, **node_options(cfg))
        ros = cfg["ros"]
        scfg = ros["sequencer"]
        self.grace = float(scfg["invalid_grace_s"])
        self.drop = DropRule.from_config(cfg)
        self.abort_on_drop = bool(scfg["abort_on_drop"])
        self.start_window = float(scfg["start_requires_state_within_s"])
        self.rehold_window = float(scfg["rehold_window_s"])
        self.planner_stall = float(scfg["planner_stall_s"])  # > 0: checked at load (config schema)
        self.planner_heard: float | None = None  # time.monotonic() of the start or the last planner report
        self.sequence_error: str | None = None
        self.seq: TaskSequencer | None = None
        try:
            self.seq = TaskSequencer(task_from_config(cfg))
            self.get_logger().info(
                "contact sequence: " + ", ".join(f"{s.name} {s.mode.bits}" for s in self.seq.subtasks)
            )
        except TaskSpecError as exc:
            # Stay up and say why on every start request instead of crashing the graph.
            self.sequence_error = str(exc)
            self.get_logger().error(f"task file rejected, /avo/task/start will refuse: {exc}")
        topics, qos = ros["topics"], ros["qos"]
        self.mode_pub = self.create_publisher(
            ContactMode, topics["contact_mode"], latched_qos(qos["contact_mode_depth"])
        )
        self.event_pub = self.create_publisher(TaskEvent, topics["events"], latched_qos(qos["events_depth"]))
        self.cmd_pub = self.create_publisher(
            JointState, topics["joint_cmd"], reliable_qos(qos["command_depth"])
        )
        self.state_topic = topics["state"]
        self.planner_topic = topics["planner_events"]
        self.create_subscription(
            TaskState, self.state_topic, self._on_state, reliable_qos(qos["state_depth"])
        )
        self.create_subscription(
            JointState, topics["joint_cmd"], self._on_joint_cmd, reliable_qos(qos["command_depth"])
        )
        self.create_subscription(
            TaskEvent,
            topics["planner_events"],
            self._on_planner_event,
            reliable_qos(qos["planner_events_depth"]),
        )
        self.hand_problem: str | None = None  # the hand driver's servos are off: why
        self.create_subscription(
            DiagnosticArray,
            cfg["hardware"]["driver"]["diagnostics_topic"],
            self._on_hand_status,
            latched_qos(1),
        )
        self.create_service(Trigger, ros["services"]["task_start"], self._on_start)
        self.create_service(Trigger, ros["services"]["task_abort"], self._on_abort)
        self.create_timer(float(scfg["check_period_s"]), self._on_check)
        self.last_state: TaskState | None = None
        self.last_valid_time: float | None = None
        self.last_valid_position: np.ndarray | None = None
        self.holds_sent = 0
        self.malformed_states = 0
        self.held_position: np.ndarray | None = None  # the last hold's targets
        self.held_at: float | None = None  # its time (time.monotonic(): the window is about
        # message delays, and a sim clock can stop or restart from 0)

    # ------------------------------------------------------------------ inputs
    def _on_state(self, msg: TaskState) -> None:
        if msg.valid and not _holdable(msg.position):
            # A "valid" state that could not be held (not 16 finite joints) is no valid state here:
            # the hold after an abort would be a command the driver refuses.
            if not self.malformed_states:
                self.get_logger().error(
                    f"a valid {self.state_topic} with {len(msg.position)} joint positions, not 16 finite "
                    "numbers: treated as invalid"
                )
            self.malformed_states += 1
            return
        self.last_state = msg
        if not msg.valid:
            return
        self.last_valid_time = now_s(self)
        self.last_valid_position = np.asarray(msg.position, dtype=float).copy()
        if self.seq is not None and self.seq.running:
            q = msg.object_orientation
            tilt = float(tilt_from_vertical(np.array([q.x, q.y, q.z, q.w])))
            if self.abort_on_drop and self.drop.tilted(tilt):
                self._abort(
                    f"screwdriver dropped: tilt {tilt:.3f} rad > sim.drop.max_tilt "
                    f"{self.drop.max_tilt:.3f} rad",
                    dropped=True,
                )

    def _on_hand_status(self, msg: DiagnosticArray) -> None:
        if not any(st.name == HAND_STATUS for st in msg.status):
            return
        problem = hand_servo_problem(msg)
        if problem == self.hand_problem:
            return
        # Visible with or without a task: a HAND event on /avo/events (latched) whenever the
        # servos go off or come back on.
        seq = self.seq if self.seq is not None and self.seq.running else None
        where = (seq.current.name, seq.index, seq.step) if seq is not None else ("", 0, 0)
        self._emit([Event(EventKind.HAND, *where, problem if problem is not None else "hand servos on")])
        was_ok = self.hand_problem is None
        self.hand_problem = problem
        if problem is not None and was_ok and seq is not None:
            self._abort(problem)

    def _on_joint_cmd(self, msg: JointState) -> None:
        # The planner checks for the end of the task before it sends, but its node hears the
        # ABORTED event only after this node sent the hold: a solve that ended in between can
        # still send its action. Inside the window after an abort such a command gets the hold
        # again (this node's own holds come back here too; they match the held targets).
        if self.held_position is None or self.held_at is None or (self.seq is not None and self.seq.running):
            return
        if not 0.0 <= time.monotonic() - self.held_at <= self.rehold_window:
            return
        pos = np.asarray(msg.position, dtype=float)
        if pos.shape == self.held_position.shape and np.array_equal(pos, self.held_position):
            return
        self.get_logger().warning(
            "a joint command arrived after the abort (a planner action already on its way); "
            "sending the hold again"
        )
        self._send_hold(self.held_position)

    def _on_planner_event(self, msg: TaskEvent) -> None:
        if self.seq is None:
            self.get_logger().warning("planner event ignored: no valid contact sequence")
            return
        was_running = self.seq.running
        if was_running:
            self.planner_heard = time.monotonic()
        events, warning = self.seq.on_planner_event(msg.event, msg.subtask_index, msg.step, msg.detail)
        if warning:
            self.get_logger().warning(warning)
        self._emit(events)
        if was_running and self.seq.phase == "aborted":
            self._hold()
        elif self.seq.running and events:
            self._publish_mode()

    def _on_check(self) -> None:
        if self.seq is None or not self.seq.running:
            return
        now = now_s(self)
        age = now - self.last_valid_time if self.last_valid_time is not None else float("inf")
        if age > self.grace:
            if self.last_state is None:
                why = "no state received"
            elif not self.last_state.valid:
                why = self.last_state.invalid_reason or "the state estimator gave no reason"
            else:  # the last state was valid: the stream stopped (estimator, sim or a starved core)
                why = f"no new state on {self.state_topic} since the last valid one"
            self._abort(f"state invalid for {age:.2f} s > {self.grace:.2f} s: {why}")
            return
        silent = time.monotonic() - self.planner_heard if self.planner_heard is not None else 0.0
        if silent > self.planner_stall:
            self._abort(
                f"no report from the planner for {silent:.2f} s > planner_stall_s {self.planner_stall:.2f} s "
                f"(on {self.planner_topic}): the planner died or hangs"
            )

    # ------------------------------------------------------------------ services
    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = False
        if self.seq is None:
            response.message = f"cannot start: the task's contact sequence is invalid: {self.sequence_error}"
        elif self.seq.running:
            response.message = f"cannot start: a task is already running (sub-task '{self.seq.current.name}')"
        elif self.hand_problem is not None:
            response.message = f"cannot start: {self.hand_problem}"
        elif (
            self.last_state is None
            or not self.last_state.valid
            or self.last_valid_time is None
            or now_s(self) - self.last_valid_time > self.start_window
        ):
            reason = "no /avo/state received"
            if self.last_state is not None:
                reason = self.last_state.invalid_reason or "the latest state is too old"
            response.message = (
                f"cannot start: no valid state within {self.start_window:.1f} s ({reason}); "
                "check the hand driver and the mocap"
            )
        else:
            self.held_position = self.held_at = None  # a new task: no hold to defend
            self.planner_heard = time.monotonic()
            self._emit(self.seq.start())
            self._publish_mode()
            response.success = True
            response.message = f"started: {len(self.seq.subtasks)} sub-tasks, first '{self.seq.current.name}'"
        if response.success:  # (rclpy ties a severity to each logging call site)
            self.get_logger().info(response.message)
        else:
            self.get_logger().warning(response.message)
        return response

    def _on_abort(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.seq is None or not self.seq.running:
            response.success = False
            response.message = "no task is running"
        else:
            self._abort("aborted by the operator")
            response.success = True
            response.message = "aborted; the hand holds its last measured position"
        return response

    # ------------------------------------------------------------------ outputs
    def _abort(self, reason: str, dropped: bool = False) -> None:
        assert self.seq is not None
        self.get_logger().error(f"task aborted: {reason}")
        self._emit(self.seq.abort(reason, dropped=dropped))
        self._hold()

    def _hold(self) -> None:
        if self.last_valid_position is None or not np.all(np.isfinite(self.last_valid_position)):
            self.held_position = self.held_at = None
            self.get_logger().error("cannot command a hold: no valid joint measurement received")
            return
        self.held_position = self.last_valid_position.copy()
        self.held_at = time.monotonic()
        self._send_hold(self.held_position)
        self.get_logger().warning("hold commanded at the last measured joint positions")

    def _send_hold(self, position: np.ndarray) -> None:
        cmd = JointState()
        cmd.header.stamp = self.get_clock().now().to_msg()
        cmd.name = list(JOINT_NAMES)
        cmd.position = [float(v) for v in position]
        self.cmd_pub.publish(cmd)
        self.holds_sent += 1

    def _emit(self, events: Sequence[Event]) -> None:
        stamp = self.get_clock().now().to_msg()
        for ev in events:
            msg = TaskEvent()
            msg.header.stamp = stamp
            msg.event = int(ev.kind)
            msg.subtask = ev.subtask
            msg.subtask_index = ev.subtask_index
            msg.step = ev.step
            msg.detail = ev.detail
            self.event_pub.publish(msg)
            self.get_logger().info(
                f"event {ev.kind.name} {ev.subtask}[{ev.subtask_index}] step {ev.step} {ev.detail}"
            )

    def _publish_mode(self) -> None:
        assert self.seq is not None
        m = self.seq.mode()
        msg = ContactMode()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.finger_names = list(m.fingers)
        msg.in_contact = list(m.in_contact)
        msg.subtask = m.subtask
        msg.subtask_index = m.subtask_index
        msg.step = m.step
        msg.horizon = m.horizon
        self.mode_pub.publish(msg)


def _holdable(position: Sequence[float]) -> bool:
    q = np.asarray(position, dtype=float)
    return q.shape == (len(JOINT_NAMES),) and bool(np.all(np.isfinite(q)))


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(lambda cfg, args, ctx: SequencerNode(cfg, context=ctx), argv, "avo_ros.sequencer")


if __name__ == "__main__":
    exit_process(main())
