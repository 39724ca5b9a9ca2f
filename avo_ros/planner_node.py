"""Planner node: receding-horizon CSVTO of the current sub-task, one action per step.

The algorithm is :class:`avo_core.planner.SubtaskPlanner` (the offline runner's, built by
the same :func:`avo_core.planner.subtask_planner`: sub-task k of a task planned with the seeds
of :func:`avo_core.planner.subtask_seeds` for ``ros.planner.seed``); this node feeds it
measured states and executes the commands it returns. It plans only while a task runs
(between STARTED and FINISHED/ABORTED on ``/avo/events``), for the sub-task of the latest
``/avo/contact_mode`` of that task (transient local). One step:

1. take the latest valid ``/avo/state`` (at the start of a sub-task: begin the planner,
   warm-up budget; later steps warm-start from the previous particles);
2. solve; the action is :meth:`avo_core.planner.SubtaskPlanner.command`: the first knot's
   target (``q + dq``, ring held, clamped), or for the pregrasp (every finger regrasping) the
   plan's final configuration pressed onto the screwdriver (as the offline runner executes it);
3. send it on ``/allegroHand_0/joint_cmd`` and publish the best plan on ``/avo/plan`` and
   ``/avo/planner/diagnostics`` (solve time, iterations, cost, constraint violation, J_V,
   value-service status);
4. wait the action duration in ROS time (sim time under ``/clock``; ``ros.planner.
   action_duration_s``, null = ``sim.action_duration``) and take the first valid state
   measured after it;
5. report on ``/avo/planner/events``: STEP_DONE with the actions executed so far in the
   sub-task, or FINISHED after the pregrasp's single action; then wait for the sequencer
   to acknowledge (a contact mode at the next step or sub-task, or the end of the task).

Pipelined (``runner.planner.pipeline``, :class:`avo_core.planner.Pipeline`): after the send in
3., the worker solves the next step (at a sub-task's end: the next sub-task's first) from the
state the plan predicts at the end of the action, during the action's wait in 4., stopped at
the action's end under the ``anytime`` deadline policy; step 2. then takes that prepared action
when the measured state is within the tolerances of the prediction, else re-solves it with the
correction budget. The diagnostics say which (``action_source``) and count them per task.

Failures abort the task with an ABORTED event naming the reason (the sequencer then
commands a hold): no fresh valid state, the ROS clock not advancing, no acknowledgement
within ``ros.planner.stall_timeout_s``, a contact mode that does not match the task file,
or a sub-task joined in its middle (a restarted planner has no warm start). A task that
ends while a solve runs (operator abort, drop) discards the solve once this node has heard
the ABORTED event: nothing is sent. The sequencer sends its hold before this node hears it,
so a solve that ends in between still sends its action; the sequencer answers such a late
command with the hold again (``ros.sequencer.rehold_window_s``).

Solving runs on a worker thread; the executor thread only stores incoming messages, so
subscriptions, services and the value-service client stay responsive during a solve.

Value function (:func:`avo_ros.planner_io.resolve_method`): a value-guided method (AVO,
Single VF, Hybrid) with ``ros.planner.value_source: service`` evaluates its value terms on
``/avo/value/evaluate`` (:class:`avo_ros.remote_value.ServiceEvaluator` under the one
:class:`avo_core.value.ValueCost`; a missing or slow service turns the term off for that
solve, logged once per reason and reported in the diagnostics, never a hang); with ``local``
the method loads the checkpoints into this process.

Run: ``python -m avo_ros.planner_node --params FILE``.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from avo_msgs.msg import ContactMode, Plan, TaskEvent, TaskState
from avo_msgs.srv import EvaluateValue
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from sensor_msgs.msg import JointState

from avo_core.planner import Pipeline, PipelineSettings, PipelineStats, Prepared, SubtaskPlanner
from avo_core.planner import subtask_planner as make_subtask_planner
from avo_core.task import TaskSpec, task_from_config
from avo_core.task.spec import SubTask
from avo_core.value import LogOnce
from avo_rclpy import GraphNode, exit_process, latched_qos, reliable_qos, run_node
from avo_ros.common import logged_publisher, node_options, now_s
from avo_ros.planner_io import (
    EVENT_NAMES,
    Settings,
    check_contact_mode,
    diagnostics_message,
    joint_command,
    pipeline_values,
    plan_message,
    resolve_method,
    stamp_s,
    task_event,
    tensor_state,
    uses_value_service,
)

__all__ = ["PlannerNode", "Settings", "main", "resolve_method"]


class TaskEnded(Exception):
    """The task finished or was aborted by someone else while the planner worked on it."""


class PlannerAbort(Exception):
    """The planner cannot go on; the message is the ABORTED event's detail."""


class PlannerNode(GraphNode):
    """The node shell (subscriptions store messages) and the worker protocol (one task at a time,
    waits that abort on a stall); each step executes what avo_core.planner returns."""

    def __init__(self, cfg: dict[str, Any], context: Context | None = None) -> None:
        super().__init__("avo_planner", context=context, **node_options(cfg))
        self.cfg = cfg
        self.settings = Settings.from_config(cfg)
        if self.settings.torch_threads:
            torch.set_num_threads(self.settings.torch_threads)
        self.task: TaskSpec = task_from_config(cfg)
        ros = cfg["ros"]
        service = ros["services"]["evaluate_value"] if uses_value_service(cfg) else None
        client = self.create_client(EvaluateValue, service) if service else None
        self.method = resolve_method(cfg, self.task, client, LogOnce(self.get_logger().warning))
        self.pipeline = Pipeline(PipelineSettings.from_config(cfg))
        topics, qos = ros["topics"], ros["qos"]
        self.cmd_pub = logged_publisher(
            self, JointState, topics["joint_cmd"], reliable_qos(qos["command_depth"])
        )
        self.plan_pub = self.create_publisher(Plan, topics["plan"], latched_qos(qos["plan_depth"]))
        self.diag_pub = self.create_publisher(
            DiagnosticArray, topics["diagnostics"], latched_qos(qos["plan_depth"])
        )
        self.event_pub = self.create_publisher(
            TaskEvent, topics["planner_events"], reliable_qos(qos["planner_events_depth"])
        )
        self.create_subscription(TaskState, topics["state"], self._on_state, reliable_qos(qos["state_depth"]))
        self.create_subscription(
            ContactMode, topics["contact_mode"], self._on_mode, latched_qos(qos["contact_mode_depth"])
        )
        self.create_subscription(
            TaskEvent, topics["events"], self._on_event, latched_qos(qos["events_depth"])
        )
        self._cond = threading.Condition()
        self._state: TaskState | None = None  # latest valid state
        self._mode: ContactMode | None = None
        self._running = False
        self._task_serial = 0
        self._started_stamp = 0.0
        self._stop = threading.Event()
        self.steps_done = 0
        self._worker = threading.Thread(target=self._work, name="avo_planner_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"method '{self.settings.method}', budget '{self.settings.budget}', torch threads "
            f"{torch.get_num_threads()}, action {self.settings.action_duration:g} s, value term "
            + (f"over {service}" if service else "local" if self.method.extra_costs else "none")
        )

    # ------------------------------------------------------------- executor side
    def _on_state(self, msg: TaskState) -> None:
        if msg.valid:
            with self._cond:
                self._state = msg
                self._cond.notify_all()

    def _on_mode(self, msg: ContactMode) -> None:
        with self._cond:
            self._mode = msg
            self._cond.notify_all()

    def _on_event(self, msg: TaskEvent) -> None:
        with self._cond:
            if msg.event == TaskEvent.STARTED:
                self._running = True
                self._task_serial += 1
                self._started_stamp = stamp_s(msg.header)
            elif msg.event in (TaskEvent.FINISHED, TaskEvent.ABORTED):
                self._running = False
            self._cond.notify_all()

    def destroy_node(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._worker.join(timeout=1.0)
        super().destroy_node()

    # --------------------------------------------------------------- worker side
    def _wait(self, serial: int, ready: Callable[[], Any], timeout: float, what: str) -> Any:
        """Wait (wall clock) until ``ready()`` returns something truthy; the task must stay running."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._ended(serial):
                    raise TaskEnded
                value = ready()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise PlannerAbort(f"{what} within {timeout:g} s")
                self._cond.wait(min(left, 0.05))

    def _work(self) -> None:
        served = 0
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(
                    lambda s=served: self._stop.is_set() or (self._running and self._task_serial != s), 0.2
                )
                if self._stop.is_set():
                    return
                if not self._running or self._task_serial == served:
                    continue
                served = serial = self._task_serial
            try:
                self._run_task(serial)
            except TaskEnded:
                pass
            except PlannerAbort as exc:
                self._abort(str(exc))
            except Exception as exc:  # a bug or a solver failure: abort the task, keep the node up
                if self._stop.is_set():
                    return
                self.get_logger().error(f"planning failed: {type(exc).__name__}: {exc}")
                self._abort(f"planning failed: {exc}")

    def _abort(self, detail: str) -> None:
        """Report ABORTED (the sequencer then holds the hand). Never raises: the worker must survive
        to plan the next task. A contact mode that names no sub-task of the task (a foreign or
        corrupt message, which the abort's reason names) is reported at sub-task 0."""
        index, step = self._position()
        if not 0 <= index < len(self.task.sequence):
            index, step = 0, 0
        try:
            self._report(TaskEvent.ABORTED, index, step, detail, level="error")
        except Exception as exc:
            if self._stop.is_set():
                return
            self.get_logger().error(
                f"the abort ({detail}) could not be reported: {type(exc).__name__}: {exc}; the sequencer's "
                "planner_stall_s watchdog aborts the task and holds the hand"
            )

    def _position(self) -> tuple[int, int]:
        with self._cond:
            m = self._mode
            return (int(m.subtask_index), int(m.step)) if m is not None else (0, 0)

    def _run_task(self, serial: int) -> None:
        stall = self.settings.stall_timeout
        self.get_logger().info("task started" + (" (pipelined)" if self.pipeline.enabled else ""))
        self.pipeline.stats = PipelineStats()
        expected: tuple[int, int] | None = None  # (sub-task index, step) the sequencer should show next
        planner: SubtaskPlanner | None = None
        planner_index = -1
        state: TaskState | None = None
        ready: Prepared | None = None  # the next step, solved during the last action (pipelined)
        while True:
            mode = self._wait(
                serial,
                functools.partial(self._mode_ready, expected),
                stall,
                "the sequencer did not publish the next contact mode",
            )
            index, step = int(mode.subtask_index), int(mode.step)
            sub = self._check_mode(mode)
            if ready is not None and (ready.subtask_index, ready.step.step) != (index, step):
                ready = None  # prepared for another step than the sequencer's: plan from the measurement
            if step == 0:
                state = state or self._fresh_state(serial, since=None)
                if ready is not None:
                    planner = ready.planner  # begun from the predicted end of the previous sub-task
                else:
                    planner = self._subtask_planner(index)
                    planner.begin(tensor_state(state))
                planner_index = index
            elif planner is None or planner_index != index or planner.step_index != step:
                raise PlannerAbort(
                    f"the planner joined sub-task '{sub.name}' at step {step}: it plans a sub-task only "
                    "from its start (restart the task)"
                )
            assert planner is not None and state is not None
            pregrasp = planner.pregrasp
            stamp = self.get_clock().now()
            measured = tensor_state(state)
            error = Pipeline.prediction_error(ready, measured) if ready is not None else None
            missed = ready is not None and ready.missed
            plan = self.pipeline.plan(planner, measured, ready)
            ready = None
            target = planner.command(plan, measured)[0].detach().cpu().numpy()
            # Sent under the lock: an ABORTED this node receives now is handled after the send,
            # never between the check and the send. (The sequencer's hold may still precede it.)
            with self._cond:
                if self._ended(serial):
                    raise TaskEnded  # ended during the solve: the sequencer holds the hand; send nothing
                self._send(target)
            sent = now_s(self)
            dt = self.settings.action_duration
            self.plan_pub.publish(plan_message(self.cfg, self.task, plan, sub.name, step, stamp.to_msg(), dt))
            piped = pipeline_values(self.pipeline, plan, error, missed)
            yaw0 = float(planner.zeta[0])  # the sub-task's start yaw
            self.diag_pub.publish(diagnostics_message(plan, sub.name, step, yaw0, self._now(), piped))
            if self.pipeline.enabled:  # the next step, solved while this action executes
                n, deadline = len(self.task.sequence), self._deadline(serial, sent + dt)
                ready = self.pipeline.prepare_next(planner, plan, index, n, self._subtask_planner, deadline)
            self._wait_ros_time(serial, sent + dt)
            state = self._fresh_state(serial, since=sent + dt)
            self.steps_done += 1
            if pregrasp or planner.done:
                self._report(
                    TaskEvent.FINISHED if pregrasp else TaskEvent.STEP_DONE,
                    index,
                    planner.step_index,
                    f"{sub.name} done",
                )
                expected = (index + 1, 0)
                planner = None
            else:
                self._report(TaskEvent.STEP_DONE, index, planner.step_index)
                expected = (index, planner.step_index)

    def _ended(self, serial: int) -> bool:
        """The task ``serial`` is over (or the node is stopping)."""
        return self._stop.is_set() or not self._running or self._task_serial != serial

    def _deadline(self, serial: int, switch: float) -> Callable[[], bool]:
        """A prepared solve's deadline: the switch (ROS time) or the end of the task."""
        return lambda: now_s(self) >= switch or self._ended(serial)

    def _mode_ready(self, expected: tuple[int, int] | None) -> ContactMode | None:
        """The current task's contact mode, if it is at ``expected`` (or any, when None); under the lock."""
        m = self._mode
        if m is None or stamp_s(m.header) < self._started_stamp:
            return None
        if expected is not None and (m.subtask_index, m.step) != expected:
            return None
        return m

    def _check_mode(self, mode: ContactMode) -> SubTask:
        try:
            return check_contact_mode(self.task, mode)
        except ValueError as exc:
            raise PlannerAbort(str(exc)) from None

    def _subtask_planner(self, index: int) -> SubtaskPlanner:
        s = self.settings
        return make_subtask_planner(self.cfg, self.task, self.method, index, [s.seed], s.budget, s.device)

    def _fresh_state(self, serial: int, since: float | None) -> TaskState:
        """The latest valid state, measured at or after ``since`` (ROS time), young enough to plan from."""
        max_age = self.settings.max_state_age

        def ready() -> TaskState | None:
            s = self._state
            if s is None:
                return None
            t = stamp_s(s.header)
            if since is not None and t < since:
                return None
            if now_s(self) - t > max_age:
                return None
            return s

        return self._wait(
            serial, ready, self.settings.stall_timeout, f"no valid /avo/state younger than {max_age:g} s"
        )

    def _wait_ros_time(self, serial: int, until: float) -> None:
        """Sleep until the node's clock reaches ``until``; abort if it stops advancing."""
        stall = self.settings.stall_timeout
        last, last_change = now_s(self), time.monotonic()
        while True:
            now = now_s(self)
            if now >= until:
                return
            if now != last:
                last, last_change = now, time.monotonic()
            elif time.monotonic() - last_change > stall:
                raise PlannerAbort(f"the ROS clock did not advance for {stall:g} s (is /clock published?)")
            with self._cond:
                if self._ended(serial):
                    raise TaskEnded
                self._cond.wait(0.005)

    # ------------------------------------------------------------------ outputs
    def _now(self) -> Any:
        return self.get_clock().now().to_msg()

    def _send(self, target: np.ndarray) -> None:
        try:
            self.cmd_pub.publish(joint_command(target, self._now()))
        except ValueError as exc:
            raise PlannerAbort(str(exc)) from None

    def _report(self, kind: int, index: int, step: int, detail: str = "", level: str = "info") -> None:
        msg = task_event(self.task, kind, index, step, detail, self._now())
        try:
            self.event_pub.publish(msg)
        except Exception:  # the context is going down
            if not self._stop.is_set():
                raise
            return
        text = f"report {EVENT_NAMES.get(kind, kind)} {msg.subtask}[{index}] step {step} {detail}".rstrip()
        if level == "error":  # a call site per severity: rclpy refuses one whose severity changes
            self.get_logger().error(text)
        else:
            self.get_logger().info(text)


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(lambda cfg, args, ctx: PlannerNode(cfg, context=ctx), argv, "avo_ros.planner_node")


if __name__ == "__main__":
    exit_process(main())
