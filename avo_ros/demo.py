"""``avo demo``: one task through the whole ROS node graph against the pybullet sim.

Launches ``avo launch sim`` (the supervisor, as a child process) with the user's parameter
file plus the demo's choices (``ros.planner.method/budget/seed``, ``sim.node.seed``), waits
until the estimator reports a valid state and the planner is up, starts the task on
``/avo/task/start``, follows ``/avo/events`` until FINISHED or ABORTED, prints the result and
stops the graph (SIGINT to the supervisor, which stops every node). Exit code 0 when the
task finished and the graph shut down cleanly, 1 when it was aborted, timed out, a node
died, or the shutdown was not clean; 2 for bad arguments; 130 on Ctrl-C / SIGTERM.

The result, from what the graph publishes: the angle difference of the final
``/avo/state`` orientation to the last sub-task's goal (its start yaw from the planner's
diagnostics ``subtask_start_yaw``), the yaw turned, whether it dropped (a DROPPED event, or
a tilt above ``sim.drop.max_tilt`` in any state of the task; the fingertip-distance
criterion of the offline runner needs the simulator's contact query and is not on the
graph), and the planner's solve time per action.

:func:`run_graph_trial` is the same run as a function (the ``ros_overhead_ratio`` benchmark).
"""

from __future__ import annotations

import argparse
import collections
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import yaml

from avo_core.config import ConfigError, load_config
from avo_ros.launcher import start_supervised, stop_launch


class DemoError(RuntimeError):
    """The graph could not run the task (a node died, no valid state, a timeout, ...)."""


@dataclass
class GraphTrial:
    """What one task through the graph produced."""

    finished: bool
    detail: str  # the FINISHED / ABORTED event's detail
    actions: int
    solve_s: list[float]  # per action, the planner's diagnostics
    wall_s: float  # STARTED -> FINISHED / ABORTED, wall clock at the observer
    ros_s: float  # the same span in ROS time (the events' stamps: sim time under /clock)
    angle_rad: float
    yaw_turned_rad: float
    goal_yaw_rad: float
    dropped: bool
    max_tilt_rad: float
    final_euler: list[float]
    value_warnings: int
    subtasks: list[str] = field(default_factory=list)

    @property
    def wall_per_action_s(self) -> float:
        return self.wall_s / max(self.actions, 1)


def demo_params(
    user_params: str | Path | None, out_dir: Path, overrides: dict[str, Any]
) -> tuple[Path, dict[str, Any]]:
    """Write the user's parameter file merged with ``overrides`` to ``out_dir``; check it loads.

    The user's file is checked first on its own, so that every error in it names that file (the
    merged copy the nodes read is a temporary file the user never wrote)."""
    user: dict[str, Any] = {}
    name = "demo_params.yaml"
    if user_params is not None:
        load_config(user_params)  # ConfigError naming the user's file: unreadable, a bad key or kind
        user = yaml.safe_load(Path(user_params).read_text(encoding="utf-8")) or {}
        name = f"demo_{Path(user_params).stem}.yaml"
    _merge(user, overrides)
    path = out_dir / name
    path.write_text(
        f"# {user_params or 'the shipped config'} + avo demo's choices\n"
        + yaml.safe_dump(user, sort_keys=False),
        encoding="utf-8",
    )
    try:
        return path, load_config(path)
    except ConfigError as exc:  # only the demo's own overrides are left to be wrong
        raise ConfigError(
            str(exc).replace(str(path), f"{user_params or 'the shipped config'} with avo demo's options")
        ) from None


def demo_config(
    user_params: str | Path | None, out_dir: Path, method: str, budget: str | None, seed: int
) -> tuple[Path, dict[str, Any], str]:
    """The parameter file of one demo task (written to ``out_dir``), its config and budget.

    ``method`` of the registry, ``budget`` of solver.budgets (None: commands.budget's rule), the
    start-state and planner ``seed``; a bad one raises ConfigError or ValueError naming it."""
    from avo_core.runtime import default_budget
    from avo_core.task import task_from_config
    from avo_ros.planner_io import resolve_method

    user_cfg = load_config(user_params)
    budget = budget or default_budget(user_cfg, user_cfg["ros"]["planner"]["budget"])
    if budget not in user_cfg["solver"]["budgets"]:
        raise ConfigError(
            f"--budget: unknown budget '{budget}'; available: " + ", ".join(user_cfg["solver"]["budgets"])
        )
    if seed < 0:
        raise ConfigError(f"--seed: the seed must be >= 0, got {seed}")
    overrides = {
        "ros": {"planner": {"method": method, "budget": budget, "seed": seed}},
        "sim": {"node": {"seed": seed}},
    }
    params, cfg = demo_params(user_params, out_dir, overrides)
    resolve_method(cfg, task_from_config(cfg))
    return params, cfg, budget


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> None:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v


class _Output:
    """The supervisor's output: kept (last lines) and optionally streamed."""

    def __init__(self, proc: subprocess.Popen, stream: TextIO | None, keep: int = 60) -> None:
        self.lines: collections.deque[str] = collections.deque(maxlen=keep)
        self._stream = stream
        self._thread = threading.Thread(target=self._copy, args=(proc,), daemon=True)
        self._thread.start()

    def _copy(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line.rstrip())
            if self._stream is not None:
                self._stream.write(line)
                self._stream.flush()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def tail(self, n: int = 25) -> str:
        return "\n".join(list(self.lines)[-n:])


@contextmanager
def _launched(params: Path, stream: TextIO | None) -> Iterator[tuple[subprocess.Popen, _Output]]:
    proc = start_supervised(["sim", "--params", str(params)])
    out = _Output(proc, stream)
    try:
        yield proc, out
    finally:
        stop_launch(proc)
        out.join(1.0)


def run_graph_trial(
    cfg: dict[str, Any],
    params: Path,
    progress: TextIO | None = None,
    node_output: TextIO | None = None,
) -> tuple[GraphTrial, int]:
    """Launch the sim graph with ``params`` (``cfg`` is it loaded), run one task, stop the graph.

    Returns the trial and the supervisor's exit code. Raises DemoError when the task could
    not run (the message ends with the last lines of the nodes' output).
    """
    import rclpy
    from avo_msgs.msg import TaskEvent, TaskState
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from std_srvs.srv import Trigger

    from avo_rclpy import latched_qos, reliable_qos

    ros = cfg["ros"]
    topics = ros["topics"]
    dcfg = ros["demo"]
    with _launched(params, node_output) as (proc, out):
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = Node("avo_demo", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        states = _StateTrack()
        events: list[Any] = []
        diags: list[Any] = []
        event_wall: list[float] = []

        def on_event(msg: Any) -> None:
            events.append(msg)
            event_wall.append(time.monotonic())

        node.create_subscription(TaskState, topics["state"], states.on_state, reliable_qos(10))
        node.create_subscription(
            TaskEvent, topics["events"], on_event, latched_qos(ros["qos"]["events_depth"])
        )
        # Latched like the planner's writer: its first report (the pregrasp's) still arrives when
        # discovery matches this reader only after it was published.
        node.create_subscription(
            DiagnosticArray, topics["diagnostics"], diags.append, latched_qos(ros["qos"]["plan_depth"])
        )
        start = node.create_client(Trigger, ros["services"]["task_start"])

        def spin_until(cond: Any, timeout: float, what: str) -> None:
            end = time.monotonic() + timeout
            while not cond():
                if proc.poll() is not None:
                    raise DemoError(f"the graph stopped ({what}): exit code {proc.returncode}\n{out.tail()}")
                if time.monotonic() > end:
                    raise DemoError(f"{what} within {timeout:g} s\n{out.tail()}")
                executor.spin_once(timeout_sec=0.02)

        def say(text: str) -> None:
            if progress is not None:
                progress.write(text + "\n")
                progress.flush()

        try:
            spin_until(
                lambda: (
                    states.last is not None
                    and states.last.valid
                    and bool(node.get_publishers_info_by_topic(topics["planner_events"]))
                    and start.service_is_ready()
                ),
                float(dcfg["startup_timeout_s"]),
                "no valid /avo/state with the planner and the sequencer up",
            )
            say("avo demo: graph up, state valid; starting the task")
            first = len(events)  # (a graph that ran a task before has latched events of it)
            # The sequencer judges the state by what it has received itself, which may lag the
            # demo's view by a few samples under load: a refusal is retried until the start-up
            # timeout, then reported with the sequencer's reason.
            give_up = time.monotonic() + float(dcfg["startup_timeout_s"])
            while True:
                fut = start.call_async(Trigger.Request())
                spin_until(fut.done, float(dcfg["startup_timeout_s"]), "no answer from /avo/task/start")
                if fut.result().success:
                    break
                if time.monotonic() > give_up:
                    raise DemoError(f"the sequencer refused to start: {fut.result().message}")
                time.sleep(0.5)
            spin_until(
                lambda: any(e.event == TaskEvent.STARTED for e in events[first:]), 10.0, "no STARTED event"
            )
            i_start = next(i for i in range(first, len(events)) if events[i].event == TaskEvent.STARTED)
            states.since = _stamp(events[i_start].header)
            reported = 0
            ended = (TaskEvent.FINISHED, TaskEvent.ABORTED)

            def done() -> bool:
                nonlocal reported
                while reported < len(diags):
                    values = {kv.key: kv.value for kv in diags[reported].status[0].values}
                    reported += 1
                    say(
                        f"  {values.get('subtask', '?')} step {values.get('step', '?')}: solve "
                        f"{float(values.get('solve_time_s', 'nan')):.2f} s, violation "
                        f"{float(values.get('constraint_violation', 'nan')):.3g}"
                    )
                return any(e.event in ended for e in events[i_start:])

            spin_until(done, float(dcfg["task_timeout_s"]), "the task did not end")
            i_end = next(i for i in range(i_start, len(events)) if events[i].event in ended)
            executor.spin_once(timeout_sec=0.1)  # a last diagnostics message in flight
            done()
            trial = _result(
                cfg, events[i_start : i_end + 1], event_wall[i_end] - event_wall[i_start], states, diags
            )
        finally:
            executor.shutdown(timeout_sec=0.5)
            node.destroy_node()
            rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    return trial, int(code)


def _stamp(header: Any) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


class _StateTrack:
    """The latest /avo/state, and over the valid states stamped at or after ``since``: the
    first and last object Euler angles and the largest tilt (without keeping every message)."""

    def __init__(self) -> None:
        self.last: Any = None
        self.since: float | None = None
        self.first_euler: np.ndarray | None = None
        self.last_euler: np.ndarray | None = None
        self.max_tilt = 0.0

    def on_state(self, msg: Any) -> None:
        from avo_core.objects.rotations_np import tilt_from_vertical

        self.last = msg
        if not msg.valid or self.since is None or _stamp(msg.header) < self.since:
            return
        euler = np.asarray(msg.object_euler, dtype=float)
        if self.first_euler is None:
            self.first_euler = euler
        self.last_euler = euler
        q = msg.object_orientation
        self.max_tilt = max(self.max_tilt, float(tilt_from_vertical(np.array([q.x, q.y, q.z, q.w]))))


def _result(
    cfg: dict[str, Any], events: list[Any], wall_s: float, states: _StateTrack, diags: list[Any]
) -> GraphTrial:
    import torch
    from avo_msgs.msg import TaskEvent
    from diagnostic_msgs.msg import DiagnosticStatus

    from avo_core.eval.metrics import angle_difference
    from avo_core.task import task_from_config
    from avo_core.task.outcome import DropRule

    task = task_from_config(cfg)
    last_sub = task.sequence[-1]
    if states.last_euler is None or states.first_euler is None:
        raise DemoError("no valid /avo/state was received during the task")
    final = states.last_euler
    solve_s, zeta, warnings, subtasks = [], None, 0, []
    for d in diags:
        status = d.status[0]
        values = {kv.key: kv.value for kv in status.values}
        solve_s.append(float(values["solve_time_s"]))
        warnings += status.level == DiagnosticStatus.WARN
        if values.get("subtask") not in subtasks:
            subtasks.append(values.get("subtask"))
        if values.get("subtask") == last_sub.name and "subtask_start_yaw" in values:
            zeta = float(values["subtask_start_yaw"])
    end = events[-1]
    finished = end.event == TaskEvent.FINISHED
    dropped = any(e.event == TaskEvent.DROPPED for e in events) or DropRule.from_config(cfg).tilted(
        states.max_tilt
    )
    if zeta is None:  # the last sub-task never began (aborted earlier): measure against the start yaw
        zeta = float(states.first_euler[2])
    goal = np.array([last_sub.goal.roll, last_sub.goal.pitch, zeta + last_sub.goal.yaw_offset])
    angle = float(angle_difference(torch.as_tensor(final), torch.as_tensor(goal)))
    direction = math.copysign(1.0, last_sub.goal.yaw_offset) if last_sub.goal.yaw_offset else 1.0
    return GraphTrial(
        finished=finished,
        detail=end.detail,
        actions=len(solve_s),
        solve_s=solve_s,
        wall_s=float(wall_s),
        ros_s=_stamp(end.header) - _stamp(events[0].header),
        angle_rad=angle,
        yaw_turned_rad=direction * float(final[2] - zeta),
        goal_yaw_rad=float(last_sub.goal.yaw_offset),
        dropped=bool(dropped),
        max_tilt_rad=states.max_tilt,
        final_euler=[float(v) for v in final],
        value_warnings=int(warnings),
        subtasks=[s for s in subtasks if s],
    )


def print_trial(trial: GraphTrial, stream: TextIO) -> None:
    solve = np.asarray(trial.solve_s) if trial.solve_s else np.zeros(1)
    rows = [
        ("result", "finished" if trial.finished else f"aborted: {trial.detail}"),
        ("angle difference to the goal", f"{math.degrees(trial.angle_rad):.1f} deg"),
        (
            "yaw turned",
            f"{math.degrees(trial.yaw_turned_rad):.1f} deg of {abs(math.degrees(trial.goal_yaw_rad)):.0f}",
        ),
        ("dropped", "yes" if trial.dropped else "no"),
        ("max tilt", f"{math.degrees(trial.max_tilt_rad):.1f} deg"),
        (
            "planning per action",
            f"{solve.mean():.2f} s mean, {solve.max():.2f} s max ({trial.actions} actions)",
        ),
        ("wall time per action", f"{trial.wall_per_action_s:.2f} s (solve + action + graph)"),
        ("sub-tasks", " -> ".join(trial.subtasks)),
    ]
    if trial.value_warnings:
        rows.append(("value-function warnings", f"{trial.value_warnings} solves without J_V"))
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        stream.write(f"  {key:<{width}}  {value}\n")
    stream.flush()


def demo(args: argparse.Namespace) -> int:
    """``avo demo``: exit codes as in the module docstring."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        with tempfile.TemporaryDirectory(prefix="avo_demo_") as tmp:
            from avo_core.cli import METHOD_NAMES
            from avo_core.eval.paper import method_label
            from avo_core.runtime import torch_threads

            try:
                params, cfg, budget = demo_config(args.params, Path(tmp), args.method, args.budget, args.seed)
                own = cfg["ros"]["planner"]["torch_threads"]
                threads = torch_threads(cfg, own, "ros.planner.torch_threads")
                rule = "ros.planner.torch_threads" if own is not None else "commands.torch_threads"
            except (ConfigError, ValueError) as exc:  # ExperimentError is a ValueError
                print(f"avo demo: {exc}", file=sys.stderr)
                return 2
            print(
                f"avo demo: {method_label(args.method)}, {budget} budget, seed {args.seed}, planner torch "
                f"threads {threads or 'default'} ({rule}); launching the sim graph",
                flush=True,
            )
            try:
                trial, code = run_graph_trial(
                    cfg, params, progress=sys.stdout, node_output=sys.stderr if args.verbose else None
                )
            except DemoError as exc:
                print(f"avo demo: {exc}", file=sys.stderr)
                return 1
            print_trial(trial, sys.stdout)
            if code != 0:
                print(
                    f"avo demo: the graph did not shut down cleanly (launcher exit {code})",
                    file=sys.stderr,
                )
                return 1
            print("avo demo: graph stopped")
            others = [m for m in METHOD_NAMES if m != args.method]
            budgets = [b for b in cfg["solver"]["budgets"] if b != budget]
            print(
                f"avo demo: that was {method_label(args.method)} at the {budget} budget; try "
                + ", ".join(f"--method {m} ({method_label(m)})" for m in others)
                + ", "
                + ", ".join(f"--budget {b}" for b in budgets)
            )
            return 0 if trial.finished else 1
    except KeyboardInterrupt:
        print("\navo demo: interrupted; the graph was stopped", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
