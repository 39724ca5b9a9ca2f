"""What the planner node reads and sends, as pure functions (no node, no threads).

:mod:`avo_ros.planner_node` is the node shell and its worker protocol; here are its settings,
the method it resolves (its value terms over the value service or local), the checks of a
contact mode against the task file, the conversion of a measured state into the planner's, and
every outgoing message: the joint command, the planner events, ``/avo/plan`` and
``/avo/planner/diagnostics``. The planning step itself (seeds, zeta, the command a step
executes, the pregrasp's press) is :mod:`avo_core.planner`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from avo_msgs.msg import ContactMode, Plan, TaskEvent, TaskState
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectoryPoint

from avo_core.methods import USES_VALUE, Method, ValueTerm, build_method
from avo_core.planner import Pipeline, PlanStep
from avo_core.robots.names import JOINT_NAMES
from avo_core.runtime import default_budget, torch_threads
from avo_core.task import KnotLayout, TaskSpec, full_joints, planner_state
from avo_core.task.spec import SubTask
from avo_core.value import ValueCost
from avo_ros.common import float64_field
from avo_ros.remote_value import ServiceEvaluator

DIAGNOSTIC_NAME = "avo_planner"

EVENT_NAMES = {
    TaskEvent.STARTED: "STARTED",
    TaskEvent.SUBTASK_SWITCHED: "SUBTASK_SWITCHED",
    TaskEvent.STEP_DONE: "STEP_DONE",
    TaskEvent.DROPPED: "DROPPED",
    TaskEvent.FINISHED: "FINISHED",
    TaskEvent.ABORTED: "ABORTED",
}


@dataclass
class Settings:
    method: str
    budget: str
    seed: int
    action_duration: float
    max_state_age: float
    stall_timeout: float
    value_source: str
    device: str
    torch_threads: int

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> Settings:
        p = cfg["ros"]["planner"]
        duration = p["action_duration_s"]
        duration = float(cfg["sim"]["action_duration"] if duration is None else duration)
        if not duration > 0:
            raise ValueError(f"ros.planner.action_duration_s must be > 0 (or null), got {duration}")
        budget = default_budget(cfg, p["budget"])
        if budget not in cfg["solver"]["budgets"]:
            where = "ros.planner.budget" if p["budget"] is not None else "commands.budget"
            raise ValueError(
                f"{where} '{budget}' is not in solver.budgets ({', '.join(cfg['solver']['budgets'])})"
            )
        threads = torch_threads(cfg, p["torch_threads"], "ros.planner.torch_threads")
        for key in ("max_state_age_s", "stall_timeout_s"):
            if not float(p[key]) > 0:
                raise ValueError(f"ros.planner.{key} must be > 0, got {p[key]}")
        return cls(
            method=str(p["method"]),
            budget=budget,
            seed=int(p["seed"]),
            action_duration=duration,
            max_state_age=float(p["max_state_age_s"]),
            stall_timeout=float(p["stall_timeout_s"]),
            value_source=str(p["value_source"]),
            device=str(p["device"]),
            torch_threads=threads,
        )


def value_source(cfg: dict[str, Any]) -> str:
    """``ros.planner.value_source`` ('service' or 'local'); ValueError naming the setting."""
    source = str(cfg["ros"]["planner"]["value_source"])
    if source not in ("service", "local"):
        raise ValueError(f"ros.planner.value_source must be 'service' or 'local', got '{source}'")
    return source


def uses_value_service(cfg: dict[str, Any]) -> bool:
    """Whether the planner's method takes J_V from the value service."""
    return value_source(cfg) == "service" and str(cfg["ros"]["planner"]["method"]) in USES_VALUE


def resolve_method(cfg: dict[str, Any], task: TaskSpec, client: Any = None, on_failure: Any = None) -> Method:
    """The planner's method (extra costs, initialisers) of the registry :data:`avo_core.methods.METHODS`.

    A value method (AVO, Single VF, Hybrid) with ``value_source: service`` evaluates its value
    terms on the value service through ``client`` (Single VF asks for its one member), so no
    checkpoint is loaded here; with ``local`` the method's checkpoints load into this process.
    Either way J_V is :class:`avo_core.value.ValueCost`'s. ``client`` None with the service: the
    method is resolved for its checks only. Raises ValueError naming the setting.
    """
    name = str(cfg["ros"]["planner"]["method"])
    if not uses_value_service(cfg):
        return build_method(name, cfg, task)
    timeout = float(cfg["value"]["service_timeout_s"])

    def service(term: ValueTerm) -> ServiceEvaluator:
        return ServiceEvaluator(client, term.mode, term.zeta_dim, timeout, term.members)

    return build_method(name, cfg, task, service, on_failure=on_failure)


def check_contact_mode(task: TaskSpec, mode: ContactMode) -> SubTask:
    """The task file's sub-task that ``mode`` announces; ValueError when they disagree."""
    index = int(mode.subtask_index)
    if not 0 <= index < len(task.sequence):
        raise ValueError(
            f"contact mode names sub-task {index} but the task has {len(task.sequence)} sub-tasks"
        )
    sub = task.sequence[index]
    bits = tuple(bool(b) for b in sub.mode.bits)
    if mode.subtask != sub.name or tuple(bool(b) for b in mode.in_contact) != bits:
        raise ValueError(
            f"contact mode '{mode.subtask}' {list(mode.in_contact)} at index {index} does not match the "
            f"task file's '{sub.name}' {list(bits)}: planner and sequencer read different task files"
        )
    if int(mode.horizon) + int(mode.step) != int(sub.horizon):
        raise ValueError(
            f"contact mode '{sub.name}' has horizon {mode.horizon} at step {mode.step}; the task file's "
            f"horizon is {sub.horizon}"
        )
    return sub


def stamp_s(header: Any) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def tensor_state(state: TaskState) -> torch.Tensor:
    """A TaskState as the planner state (1, 15)."""
    q = torch.as_tensor(np.asarray(state.position, dtype=float)).reshape(1, 16)
    e = torch.as_tensor(np.asarray(state.object_euler, dtype=float)).reshape(1, 3)
    return planner_state(q, e)


def joint_command(target: np.ndarray, stamp: Time) -> JointState:
    """The command for ``target`` (16,) by name; ValueError when a target is not finite."""
    if not np.all(np.isfinite(target)):
        raise ValueError("the planned joint targets are not finite")
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(JOINT_NAMES)
    msg.position = [float(v) for v in target]
    return msg


def task_event(task: TaskSpec, kind: int, index: int, step: int, detail: str, stamp: Time) -> TaskEvent:
    msg = TaskEvent()
    msg.header.stamp = stamp
    msg.event = int(kind)
    msg.subtask = task.sequence[index].name if index < len(task.sequence) else ""
    msg.subtask_index = int(index)
    msg.step = int(step)
    msg.detail = detail
    return msg


def plan_message(
    cfg: dict[str, Any], task: TaskSpec, plan: PlanStep, subtask: str, step: int, stamp: Time, dt: float
) -> Plan:
    """``/avo/plan``: the best particle's joints (a trajectory, knots ``dt`` apart), object
    angles and contact forces, and every particle's joints (for viewers)."""
    layout = KnotLayout.of(task.subtask(subtask).mode)
    best = plan.best[0].detach().to(torch.float64).cpu()  # (T, nv)
    q = full_joints(best[:, layout.q], cfg["scene"]["hand"]["ring_hold"]).numpy()  # (T, 16)
    msg = Plan()
    msg.header.stamp = stamp
    msg.header.frame_id = "world"
    msg.subtask = subtask
    msg.step = int(step)
    msg.joints.header = msg.header
    msg.joints.joint_names = list(JOINT_NAMES)
    for t in range(q.shape[0]):
        point = JointTrajectoryPoint()
        point.positions = [float(v) for v in q[t]]
        sec = t * dt
        point.time_from_start = Duration(sec=int(sec), nanosec=int(round((sec - int(sec)) * 1e9)) % 10**9)
        msg.joints.points.append(point)
    msg.object_euler = best[:, layout.o].reshape(-1).numpy()
    forces = np.zeros((q.shape[0], len(task.fingers), 3))
    for j, finger in enumerate(layout.contact):
        forces[:, finger] = best[:, layout.force(j)].numpy()
    msg.contact_forces = forces.reshape(-1)
    particles = plan.result.particles[0].detach().to(torch.float64).cpu()  # (N, T, nv)
    ring = cfg["scene"]["hand"]["ring_hold"]
    msg.particle_joints = float64_field(full_joints(particles[..., layout.q], ring).numpy())  # (N, T, 16)
    return msg


def pipeline_values(
    pipeline: Pipeline, plan: PlanStep, error: tuple[float, float] | None, missed: bool
) -> dict[str, str]:
    """The diagnostics' pipelining entries for ``plan``: how it came about (solved / prepared /
    corrected), its prepared solve's time, the prediction's error (rad: joints, object angles)
    and whether that solve missed its deadline, and the task's counts so far."""
    values = {
        "pipeline": "on" if pipeline.enabled else "off",
        "action_source": plan.source,
        "prepare_time_s": f"{plan.prepare_s:.6f}",
        "deadline_missed": str(bool(missed)).lower(),
        "stopped_early": str(bool(plan.stopped_early)).lower(),
    }
    if error is not None:
        values["prediction_error_joint_rad"] = f"{error[0]:.6g}"
        values["prediction_error_object_rad"] = f"{error[1]:.6g}"
    values.update(
        {f"actions_{k}" if k != "deadline_misses" else k: str(v) for k, v in pipeline.stats.as_dict().items()}
    )
    return values


def diagnostics_message(
    plan: PlanStep,
    subtask: str,
    step: int,
    start_yaw: float,
    stamp: Time,
    extra: dict[str, str] | None = None,
) -> DiagnosticArray:
    """``/avo/planner/diagnostics`` of one solve: time, iterations, cost, violation, J_V and the
    value term's status (WARN when the solve ran without it: the service failed); ``extra``
    entries appended (:func:`pipeline_values`). solve_time_s is the time from the measured state
    to the action (for a prepared action, without the prepared solve: prepare_time_s);
    ``start_yaw`` (the sub-task's zeta) is reported at step 0."""
    res = plan.result
    b = int(res.best_index[0])
    j_v = 0.0
    value_status = "none (the method has no value term)"
    level = DiagnosticStatus.OK
    message = f"{subtask} step {step}: solved"
    value = next((c for c in plan.extra_costs if isinstance(c, ValueCost)), None)
    if value is not None:
        if value.error is not None:
            value_status = f"unavailable: {value.error}; J_V = 0 for this solve"
            level = DiagnosticStatus.WARN
            message = f"{subtask} step {step}: solved without the value function ({value.error})"
        else:
            value_status = f"ok ({value.calls} queries, {value.eval_s:.3f} s)"
            if value.last_cost is not None:
                j_v = float(value.last_cost[0, b])
    values = {
        "subtask": subtask,
        "step": str(step),
        "solve_time_s": f"{plan.plan_s:.6f}",
        "iterations": str(plan.iterations),
        "cost": f"{float(res.cost[0, b]):.9g}",
        "constraint_violation": f"{float(res.violation[0, b]):.9g}",
        "J_V": f"{j_v:.9g}",
        "value_service": value_status,
        "fallbacks": str(res.fallbacks),
    }
    if step == 0:  # the goal's reference: the yaw the sub-task started from
        values["subtask_start_yaw"] = f"{start_yaw:.9g}"
    values.update(extra or {})
    status = DiagnosticStatus(
        level=level,
        name=DIAGNOSTIC_NAME,
        message=message,
        hardware_id="",
        values=[KeyValue(key=k, value=v) for k, v in values.items()],
    )
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [status]
    return arr
