"""``avo faults``: the fault matrix through the launched sim graph (README "Faults").

Each row of ``ros.faults.rows`` starts a task on a launched ``avo launch sim`` graph, waits
until ``inject_after_steps`` actions were executed, injects its fault and records:

- how the graph noticed and after how long (wall-clock seconds from the injection): the first
  invalid ``/avo/state`` (the estimator), the launcher's line about a dead node, the ABORTED
  event (with its reason), the launcher's exit;
- what the hand did: the sequencer's hold (its log line, within ``hold_window_s`` of the abort),
  or that it kept the last target while the graph paused;
- how the task ended: finished (resumed after the fault: the first executed action after it),
  aborted, or the graph stopped (every node gone, how fast, nothing left running).

Faults: ``kill`` (SIGKILL one node; the launcher's ``on_exit`` policy then restarts it or stops
the graph), ``stream`` (the sim bridge's ``/sim/fault`` silences mocap, joint_states or /clock for
``duration_s`` of sim time), ``starve`` (busy-looping processes compete for the CPUs for
``duration_s``), ``signal`` (SIGTERM, SIGINT or SIGKILL to the launcher). Rows that keep the graph up share
one graph, a ``/sim/reset`` before each task; each row that stops it runs on a graph of its own.

``--graph hardware`` runs ``ros.faults.hardware_rows`` the same way through ``avo launch hardware
--emulate`` (the CAN driver against its firmware emulator in the driver's loop process, the Vicon
adapter publishing an emulated pose): no world to reset (each task starts where the hand is), kill
targets include ``hardware_bridge.loop_process`` (its pid from the driver's start-up line), and a
``stream`` row silences the emulated Vicon through ``ros.faults.emulator_fault_service``. Its stop
rows also record the hand's servo-off line (the driver's stop, or the loop process's when its node
died) and count the loop process among the processes that must be gone.

:func:`run_matrix` is the command; :class:`FaultRig` and :func:`run_row` are what the tests use.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from avo_core.config import ConfigError, load_config
from avo_ros.launcher import start_supervised

FAULT_KINDS = ("kill", "stream", "starve", "signal")
OUTCOMES = ("finished", "aborted", "stopped")
GRAPHS = ("sim", "hardware")
# the README's two tables: sim, hardware (--emulate)
README_MARKERS = {
    "sim": ("<!-- faults:begin -->", "<!-- faults:end -->"),
    "hardware": ("<!-- faults-hardware:begin -->", "<!-- faults-hardware:end -->"),
}
README_BEGIN, README_END = README_MARKERS["sim"]
# the CAN driver's loop process (hardware_bridge.loop_process): not the launcher's child but the
# driver node's; its pid is on the node's start-up line "... (loop process PID)"
LOOP_PROCESS = "hardware_bridge.loop_process"


class FaultError(RuntimeError):
    """The matrix could not run a row (the graph did not come up, a task did not start, ...)."""


@dataclass(frozen=True)
class FaultRow:
    name: str
    fault: str
    target: str
    duration_s: float
    expect: str

    @property
    def ends_graph(self) -> bool:
        return self.expect == "stopped"

    def title(self) -> str:
        if self.fault == "kill":
            if self.target == LOOP_PROCESS:
                return f"CAN loop process ({LOOP_PROCESS}) killed (SIGKILL)"
            return f"{self.target} killed (SIGKILL)"
        if self.fault == "stream":
            what = {
                "mocap": "mocap silent",
                "joint_states": "joint_states stalled",
                "clock": "/clock stopped",
            }
            return f"{what.get(self.target, self.target + ' silent')} {self.duration_s:g} s"
        if self.fault == "starve":
            return f"CPU starved: {self.target} busy process(es) for {self.duration_s:g} s"
        return f"{self.target} to the launcher"


def read_rows(cfg: dict[str, Any], names: Sequence[str] | None = None, graph: str = "sim") -> list[FaultRow]:
    """The rows of ``ros.faults.rows`` (``graph`` sim) or ``ros.faults.hardware_rows`` (hardware),
    those named in their order; ValueError naming what is wrong."""
    if graph not in GRAPHS:
        raise ValueError(f"graph '{graph}'; use one of {', '.join(GRAPHS)}")
    key = "rows" if graph == "sim" else "hardware_rows"
    rows = []
    for i, entry in enumerate(cfg["ros"]["faults"][key]):
        where = f"ros.faults.{key}[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"name", "fault", "target", "duration_s", "expect"}:
            raise ValueError(
                f"{where}: expected a mapping with name, fault, target, duration_s, expect; got {entry!r}"
            )
        row = FaultRow(
            str(entry["name"]),
            str(entry["fault"]),
            str(entry["target"]),
            float(entry["duration_s"]),
            str(entry["expect"]),
        )
        if row.fault not in FAULT_KINDS:
            raise ValueError(
                f"{where} ({row.name}): fault '{row.fault}'; use one of {', '.join(FAULT_KINDS)}"
            )
        if row.expect not in OUTCOMES:
            raise ValueError(f"{where} ({row.name}): expect '{row.expect}'; use one of {', '.join(OUTCOMES)}")
        if row.fault == "signal" and row.target not in ("SIGTERM", "SIGINT", "SIGKILL"):
            raise ValueError(
                f"{where} ({row.name}): a signal row's target is SIGTERM, SIGINT or SIGKILL, "
                f"got '{row.target}'"
            )
        if row.fault in ("stream", "starve") and not row.duration_s > 0:
            raise ValueError(f"{where} ({row.name}): duration_s must be > 0, got {row.duration_s}")
        if graph == "hardware" and row.fault == "stream" and row.target != "mocap":
            raise ValueError(
                f"{where} ({row.name}): the hardware graph's emulators silence only mocap, got '{row.target}'"
            )
        if graph == "sim" and row.target == LOOP_PROCESS:
            raise ValueError(f"{where} ({row.name}): the sim graph has no {LOOP_PROCESS}")
        rows.append(row)
    if names:
        known = {r.name: r for r in rows}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ValueError(f"unknown {graph} rows {', '.join(unknown)}; the rows: {', '.join(known)}")
        rows = [known[n] for n in names]
    return rows


@dataclass
class RowResult:
    name: str
    title: str
    expect: str
    outcome: str = ""  # finished | aborted | stopped | failed
    detail: str = ""  # the ABORTED / FINISHED detail, or the launcher's line
    injected_after_steps: int = 0
    detections: list[tuple[str, float]] = field(default_factory=list)  # (what, seconds after injection)
    hand: str = ""
    resumed_after_s: float | None = None  # first executed action after the fault's end
    stop_s: float | None = None  # injection -> launcher exit (stopped rows)
    launcher_exit: int | None = None
    leftover_pids: list[int] = field(default_factory=list)
    solve_s_before: list[float] = field(default_factory=list)
    solve_s_during: list[float] = field(default_factory=list)
    value_warnings: int = 0

    @property
    def matches(self) -> bool:
        return self.outcome == self.expect


class _Lines:
    """The launcher's output lines with their arrival time (time.monotonic())."""

    def __init__(self, proc: subprocess.Popen, stream: TextIO | None) -> None:
        self.items: list[tuple[float, str]] = []
        self._stream = stream
        self._thread = threading.Thread(target=self._copy, args=(proc,), daemon=True)
        self._thread.start()

    def _copy(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.items.append((time.monotonic(), line.rstrip()))
            if self._stream is not None:
                self._stream.write(line)
                self._stream.flush()

    def first(self, pred: Callable[[str], bool], since: float = 0.0) -> tuple[float, str] | None:
        for t, line in list(self.items):
            if t >= since and pred(line):
                return t, line
        return None

    def started(self) -> dict[str, int]:
        """Module -> pid of its newest start (the launcher's "started M (pid N)" lines)."""
        return dict(s for _, line in list(self.items) if (s := _started(line)) is not None)

    def pid(self, module: str) -> int | None:
        return self.started().get(module)

    def pids(self) -> list[int]:
        """Every pid the launcher started, and every CAN loop process its driver nodes started."""
        out = []
        for _, line in list(self.items):
            start = _started(line)
            if start is not None:
                out.append(start[1])
            loop = _loop_pid(line)
            if loop is not None:
                out.append(loop)
        return out

    def loop_pid(self) -> int | None:
        """The newest CAN loop process's pid (the driver node's start-up line)."""
        pid = None
        for _, line in list(self.items):
            pid = _loop_pid(line) or pid
        return pid

    def tail(self, n: int = 30) -> str:
        return "\n".join(line for _, line in self.items[-n:])

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def _started(line: str) -> tuple[str, int] | None:
    """(module, pid) of a launcher's "[launcher] started M (pid N)" line, else None."""
    if not line.startswith("[launcher] started ") or " (pid " not in line:
        return None
    module, pid = line[len("[launcher] started ") :].rsplit(" (pid ", 1)
    return module, int(pid.rstrip(")"))


def _loop_pid(line: str) -> int | None:
    if not line.startswith("[hardware_bridge.allegro_can]") or "(loop process " not in line:
        return None
    digits = line.rsplit("(loop process ", 1)[1].split(")", 1)[0]
    return int(digits) if digits.isdigit() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (FileNotFoundError, IndexError):
        return False


class FaultRig:
    """A launched graph (``graph``: sim, or hardware with ``--emulate``) and an observer node in
    this process: tasks, injections, what happened."""

    def __init__(
        self, cfg: dict[str, Any], params: Path, node_output: TextIO | None = None, graph: str = "sim"
    ) -> None:
        import rclpy
        from avo_msgs.msg import TaskEvent, TaskState
        from avo_msgs.srv import InjectFault, ResetSim
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions
        from std_srvs.srv import Trigger

        from avo_rclpy import latched_qos, reliable_qos

        if graph not in GRAPHS:
            raise ValueError(f"graph '{graph}'; use one of {', '.join(GRAPHS)}")
        self.cfg = cfg
        self.graph = graph
        self.fcfg = cfg["ros"]["faults"]
        ros = cfg["ros"]
        topics = ros["topics"]
        self.TaskEvent = TaskEvent
        self.WARN = DiagnosticStatus.WARN
        launch = ["sim"] if graph == "sim" else ["hardware", "--emulate"]
        self.proc = start_supervised([*launch, "--params", str(params)])
        self.lines = _Lines(self.proc, node_output)
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("avo_faults", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.events: list[tuple[float, Any]] = []
        self.states: list[tuple[float, bool, str]] = []  # validity changes: (time, valid, reason)
        self.last_state: Any = None
        self.diags: list[tuple[float, Any]] = []
        self.node.create_subscription(
            TaskEvent,
            topics["events"],
            lambda m: self.events.append((time.monotonic(), m)),
            latched_qos(ros["qos"]["events_depth"]),
        )
        self.node.create_subscription(TaskState, topics["state"], self._on_state, reliable_qos(10))
        self.node.create_subscription(
            DiagnosticArray,
            topics["diagnostics"],
            lambda m: self.diags.append((time.monotonic(), m)),
            latched_qos(ros["qos"]["plan_depth"]),
        )
        self.start_client = self.node.create_client(Trigger, ros["services"]["task_start"])
        self.abort_client = self.node.create_client(Trigger, ros["services"]["task_abort"])
        self.reset_client = self.node.create_client(ResetSim, cfg["sim"]["node"]["reset_service"])
        self.fault_service = str(
            cfg["sim"]["node"]["fault_service"] if graph == "sim" else self.fcfg["emulator_fault_service"]
        )
        self.fault_client = self.node.create_client(InjectFault, self.fault_service)
        self.Trigger, self.ResetSim, self.InjectFault = Trigger, ResetSim, InjectFault
        self.planner_events_topic = topics["planner_events"]
        from avo_msgs.srv import EvaluateValue

        self.value_client = self.node.create_client(EvaluateValue, ros["services"]["evaluate_value"])
        self.closed = False

    def _on_state(self, msg: Any) -> None:
        if self.last_state is None or msg.valid != self.last_state.valid:
            self.states.append((time.monotonic(), bool(msg.valid), str(msg.invalid_reason)))
        self.last_state = msg

    # --------------------------------------------------------------------- waiting
    def spin_until(
        self, cond: Callable[[], Any], timeout: float, what: str, graph_may_stop: bool = False
    ) -> Any:
        end = time.monotonic() + timeout
        while True:
            value = cond()
            if value:
                return value
            if self.proc.poll() is not None and not graph_may_stop:
                raise FaultError(
                    f"the graph stopped ({what}): exit code {self.proc.returncode}\n{self.lines.tail()}"
                )
            if time.monotonic() > end:
                raise FaultError(f"{what} within {timeout:g} s\n{self.lines.tail()}")
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, client: Any, request: Any, timeout: float, what: str) -> Any:
        self.spin_until(client.service_is_ready, timeout, f"no {what} service")
        fut = client.call_async(request)
        return self.spin_until(
            lambda: fut.result() if fut.done() else None, timeout, f"no answer from {what}"
        )

    def ready(self, timeout: float | None = None) -> None:
        """Until the state is valid and every node of the graph answers (after restarts too)."""
        timeout = float(self.fcfg["startup_timeout_s"]) if timeout is None else timeout

        def up() -> bool:
            return bool(
                self.last_state is not None
                and self.last_state.valid
                and self.node.get_publishers_info_by_topic(self.planner_events_topic)
                and self.start_client.service_is_ready()
                and (self.graph != "sim" or self.reset_client.service_is_ready())
                and self.fault_client.service_is_ready()
                and self.value_client.service_is_ready()
            )

        self.spin_until(up, timeout, "no valid /avo/state with every node up")

    def _restarted_ready(self, since: float, timeout: float) -> None:
        """Every node the launcher restarted after ``since`` said 'ready'."""
        restarted = []
        for t, line in list(self.lines.items):
            if t >= since and line.startswith("[launcher] node ") and "restarting it" in line:
                restarted.append(line.split()[2])
        for module in restarted:
            self.spin_until(
                lambda m=module: self.lines.first(
                    lambda ln: ln.startswith(f"[{m}] [INFO]") and ln.endswith("]: ready"), since
                ),
                timeout,
                f"restarted {module} not ready",
            )

    # --------------------------------------------------------------------- one task
    def start_task(self, timeout: float) -> int:
        """Reset the world (sim; the hardware's task starts where the hand is), start a task; the
        index of its STARTED event in ``events``."""
        if self.graph == "sim":
            reset = self.ResetSim.Request()
            reset.seed = int(self.fcfg["seed"])
            resp = self.call(self.reset_client, reset, timeout, "/sim/reset")
            if not resp.success:
                raise FaultError(f"/sim/reset refused: {resp.message}")
        first = len(self.events)
        give_up = time.monotonic() + timeout
        while True:
            resp = self.call(self.start_client, self.Trigger.Request(), timeout, "/avo/task/start")
            if resp.success:
                break
            if time.monotonic() > give_up:
                raise FaultError(f"the sequencer refused to start: {resp.message}")
            self._spin_for(0.3)
        found = self.spin_until(
            lambda: [
                i for i in range(first, len(self.events)) if self.events[i][1].event == self.TaskEvent.STARTED
            ],
            10.0,
            "no STARTED event",
        )
        return int(found[0])

    def _spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def steps_since(self, start: int) -> int:
        return sum(1 for _, e in self.events[start:] if e.event == self.TaskEvent.STEP_DONE)

    def end_of_task(self, start: int) -> tuple[float, Any] | None:
        ended = (self.TaskEvent.FINISHED, self.TaskEvent.ABORTED)
        return next(((t, e) for t, e in self.events[start:] if e.event in ended), None)

    def solve_times(self, since: float, until: float = float("inf")) -> list[float]:
        out = []
        for t, d in self.diags:
            if since <= t < until:
                values = {kv.key: kv.value for kv in d.status[0].values}
                out.append(float(values.get("solve_time_s", "nan")))
        return out

    def close(self) -> int | None:
        """Stop the graph (SIGINT, then a kill after 10 s) and the observer; the launcher's exit code."""
        if self.closed:
            return self.proc.returncode
        self.closed = True
        import rclpy

        try:
            self.executor.shutdown(timeout_sec=0.5)
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.lines.join(1.0)
        return self.proc.returncode


def _inject(rig: FaultRig, row: FaultRow) -> Callable[[], None]:
    """Inject ``row``'s fault now; returns a clean-up (stops busy processes)."""
    if row.fault == "kill":
        pid = rig.lines.loop_pid() if row.target == LOOP_PROCESS else rig.lines.pid(row.target)
        if pid is None:
            raise FaultError(f"{row.name}: the launcher started no {row.target}")
        os.kill(pid, signal.SIGKILL)
        return lambda: None
    if row.fault == "stream":
        req = rig.InjectFault.Request()
        req.fault, req.duration_s = row.target, float(row.duration_s)
        resp = rig.call(rig.fault_client, req, 10.0, rig.fault_service)
        if not resp.success:
            raise FaultError(f"{row.name}: {rig.fault_service} refused: {resp.message}")
        return lambda: None
    if row.fault == "starve":
        code = (
            f"import time\nend = time.monotonic() + {row.duration_s}\n"
            "while time.monotonic() < end:\n    pass\n"
        )
        hogs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(int(row.target))]

        def stop() -> None:
            for p in hogs:
                if p.poll() is None:
                    p.kill()
                p.wait()

        return stop
    rig.proc.send_signal(getattr(signal, row.target))
    return lambda: None


def run_row(rig: FaultRig, row: FaultRow, progress: Callable[[str], None] | None = None) -> RowResult:
    """One row on ``rig``'s graph: a task, the fault after ``inject_after_steps`` actions, the outcome."""
    fcfg = rig.fcfg
    timeout = float(fcfg["row_timeout_s"])
    result = RowResult(row.name, row.title(), row.expect)
    rig.ready()
    start = rig.start_task(timeout)
    t_started = rig.events[start][0]
    k = int(fcfg["inject_after_steps"])
    rig.spin_until(
        lambda: rig.steps_since(start) >= k or rig.end_of_task(start), timeout, f"{k} executed actions"
    )
    if rig.end_of_task(start):
        raise FaultError(f"{row.name}: the task ended before the fault ({rig.end_of_task(start)[1].detail})")  # type: ignore[index]
    result.injected_after_steps = rig.steps_since(start)
    result.solve_s_before = rig.solve_times(t_started)
    if progress:
        progress(f"  {row.name}: injecting {row.title()} after {result.injected_after_steps} actions")
    t0 = time.monotonic()
    cleanup = _inject(rig, row)
    try:
        if row.ends_graph:
            _observe_stop(rig, row, result, t0, timeout)
        else:
            _observe_task(rig, row, result, start, t0, timeout)
    finally:
        cleanup()
    return result


def _observe_stop(rig: FaultRig, row: FaultRow, result: RowResult, t0: float, timeout: float) -> None:
    pids = rig.lines.pids()
    rig.spin_until(
        lambda: rig.proc.poll() is not None, timeout, "the launcher did not exit", graph_may_stop=True
    )
    rig.lines.join(1.0)
    result.launcher_exit = rig.proc.returncode
    # every node gone: at once after the launcher's stop, or by themselves once it was killed
    end = time.monotonic() + 10.0
    while any(_alive(p) for p in pids) and time.monotonic() < end:
        time.sleep(0.02)
    result.stop_s = time.monotonic() - t0
    result.leftover_pids = [p for p in pids if _alive(p)]
    line = rig.lines.first(lambda ln: ln.startswith("[launcher] node ") and "exited with code" in ln, t0)
    if line is not None:
        result.detections.append(("launcher: node exited", line[0] - t0))
        result.detail = line[1].removeprefix("[launcher] ")
    stopping = rig.lines.first(lambda ln: ln == "[launcher] stopping all nodes", t0)
    if stopping is not None:
        result.detections.append(("launcher: signal", stopping[0] - t0))
        result.detail = f"{row.target}: stopping all nodes"
    stopped = rig.lines.first(lambda ln: ln.startswith("[launcher] stopped: "), t0)
    if stopped is not None:
        result.detail += "; " + stopped[1].removeprefix("[launcher] ")
    if row.target == "SIGKILL":  # no launcher to stop them: each node notices its parent is gone
        result.detail = "SIGKILL: no stop sequence; each node saw its launcher gone (AVO_LAUNCHER_PID)"
    if rig.graph == "hardware":
        _hardware_stop(rig, result, t0)
    result.detections.append(("every node gone", result.stop_s))
    result.outcome = "stopped" if not result.leftover_pids else "failed"
    if rig.graph == "hardware":
        pass  # _hardware_stop said what the hand did
    elif row.target == "sim_bridge.node":
        result.hand = "the simulated hand ends with its bridge; the others are stopped"
    else:
        result.hand = "sim: stops with the bridge (hardware: the CAN driver's exit switches the servos off)"


def _hardware_stop(rig: FaultRig, result: RowResult, t0: float) -> None:
    """The hardware graph's stop: who noticed, and what the hand's driver did with the servos."""
    invalid = next(((t, r) for t, v, r in rig.states if t >= t0 and not v), None)
    if invalid is not None:
        result.detections.append((f"estimator: state invalid ({invalid[1]})", invalid[0] - t0))
    driver = "[hardware_bridge.allegro_can]"

    def said(text: str) -> tuple[float, str] | None:
        return rig.lines.first(lambda ln: ln.startswith(driver) and text in ln, t0)

    loop_exit = said("the CAN loop process exited")
    orphan = said("[loop] [fault] the driver node is gone")
    stop = said("servos off: driver stopped")
    if loop_exit is not None:
        result.detections.insert(0, ("driver node: its loop process exited", loop_exit[0] - t0))
        result.hand = (
            "not driven: the emulated hand ended with the loop process; the driver node said so and exited "
            "(a real hand gets no more torque frames; the launcher stops the graph)"
        )
    elif orphan is not None:
        result.detections.append(("loop process: servos off, its node gone", orphan[0] - t0))
        servos = orphan[1].rsplit("the emulated hand's servos: ", 1)
        result.hand = "servos switched off by the loop process once its node's socket closed" + (
            f" (the emulated hand reports servos {servos[1]})" if len(servos) == 2 else ""
        )
    elif stop is not None:
        result.detections.append(("driver: servos off (its stop)", stop[0] - t0))
        result.hand = "servos switched off by the driver's stop (zero torque, servo off), then the loop ended"
    else:
        result.hand = "no servo-off line from the driver seen"


def _observe_task(
    rig: FaultRig, row: FaultRow, result: RowResult, start: int, t0: float, timeout: float
) -> None:
    steps_at = rig.steps_since(start)
    ended = rig.spin_until(lambda: rig.end_of_task(start), timeout, "the task did not end after the fault")
    t_end, end = ended
    rig._spin_for(0.3)  # a last diagnostics message, the hold's log line
    result.detail = str(end.detail)
    result.outcome = "finished" if end.event == rig.TaskEvent.FINISHED else "aborted"
    fault_over = t0 + (row.duration_s if row.fault in ("stream", "starve") else 0.0)
    # the first executed action after the fault (resumption)
    for t, e in rig.events[start:]:
        if e.event == rig.TaskEvent.STEP_DONE and t > fault_over and rig.steps_since(start) > steps_at:
            if t > t0:
                result.resumed_after_s = t - t0
                break
    invalid = next(((t, r) for t, v, r in rig.states if t >= t0 and not v), None)
    if invalid is not None:
        result.detections.append((f"estimator: state invalid ({invalid[1]})", invalid[0] - t0))
    line = rig.lines.first(lambda ln: ln.startswith("[launcher] node ") and "exited with code" in ln, t0)
    if line is not None:
        result.detections.append(
            ("launcher: node exited, " + line[1].split("; ", 1)[-1].split(" (")[0], line[0] - t0)
        )
        module = line[1].split()[2]
        back = rig.lines.first(
            lambda ln: ln.startswith(f"[{module}] [INFO]") and ln.endswith("]: ready"), line[0]
        )
        if back is not None:
            result.detections.append((f"{module} back (ready)", back[0] - t0))
    warn = [d for t, d in rig.diags if t >= t0 and d.status[0].level == rig.WARN]
    result.value_warnings = len(warn)
    first_warn = next((t for t, d in rig.diags if t >= t0 and d.status[0].level == rig.WARN), None)
    if first_warn is not None:
        result.detections.append(("planner: solved without J_V (diagnostics WARN)", first_warn - t0))
    if result.outcome == "aborted":
        result.detections.append(("ABORTED: " + result.detail, t_end - t0))
        hold = rig.lines.first(
            lambda ln: ln.startswith("[avo_ros.sequencer]") and "hold commanded" in ln, t_end - 0.5
        )
        if hold is not None and hold[0] - t_end <= float(rig.fcfg["hold_window_s"]):
            result.hand = "held at the last measured joints (the sequencer's hold)"
        else:
            result.hand = "no hold seen"
    else:
        result.hand = "kept its last target while the graph paused, then went on"
    if row.fault == "starve":
        result.solve_s_during = rig.solve_times(t0, t0 + row.duration_s)
        result.hand = "held each action's target while the slower solves ran (no deadline: actions wait)"
    rig._restarted_ready(t0, float(rig.fcfg["startup_timeout_s"]))


# ------------------------------------------------------------------------ the command
def matrix_params(user_params: str | Path | None, out_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The graph's parameter file: the user's + the matrix's planner method."""
    from avo_ros.demo import demo_params

    base = load_config(user_params)
    return demo_params(
        user_params, out_dir, {"ros": {"planner": {"method": base["ros"]["faults"]["method"]}}}
    )


@contextmanager
def rig_for(
    cfg: dict[str, Any], params: Path, node_output: TextIO | None = None, graph: str = "sim"
) -> Iterator[FaultRig]:
    rig = FaultRig(cfg, params, node_output, graph)
    try:
        yield rig
    finally:
        rig.close()


def run_matrix(
    cfg: dict[str, Any],
    params: Path,
    rows: Sequence[FaultRow],
    progress: Callable[[str], None] | None = None,
    node_output: TextIO | None = None,
    graph: str = "sim",
) -> list[RowResult]:
    """Every row: those that keep the graph up on one graph, in order, then each stopping row on its own."""
    results: dict[str, RowResult] = {}
    keep = [r for r in rows if not r.ends_graph]
    if keep:
        with rig_for(cfg, params, node_output, graph) as rig:
            for row in keep:
                results[row.name] = _guarded(rig, row, progress)
    for row in (r for r in rows if r.ends_graph):
        with rig_for(cfg, params, node_output, graph) as rig:
            results[row.name] = _guarded(rig, row, progress)
    return [results[r.name] for r in rows]


def _guarded(rig: FaultRig, row: FaultRow, progress: Callable[[str], None] | None) -> RowResult:
    try:
        res = run_row(rig, row, progress)
    except FaultError as exc:
        res = RowResult(row.name, row.title(), row.expect, outcome="failed", detail=str(exc).splitlines()[0])
    if progress:
        progress(
            f"  {row.name}: {res.outcome} ({'as expected' if res.matches else 'expected ' + row.expect}); "
            + ("; ".join(f"{w} after {s:.2f} s" for w, s in res.detections) or res.detail)
        )
    return res


def _from_json(row: dict[str, Any]) -> RowResult:
    fields = {k: v for k, v in row.items() if k != "matches"}
    fields["detections"] = [tuple(d) for d in fields.get("detections", [])]
    return RowResult(**fields)


def render_table(results: Sequence[RowResult], header: str) -> str:
    rows = [
        "| fault (injected after N actions) | detected by (s after the fault) | the hand | the task "
        "| as expected |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        detected = "; ".join(f"{w} ({s:.2f})" for w, s in r.detections) or "nothing needed to"
        if r.outcome == "finished":
            task = "finished" + (
                f", resumed {r.resumed_after_s:.2f} s after the fault" if r.resumed_after_s else ""
            )
        elif r.outcome == "aborted":
            task = "aborted"
        elif r.outcome == "stopped":
            task = f"graph stopped in {r.stop_s:.2f} s, launcher exit {r.launcher_exit}, nothing left running"
        else:
            task = f"row failed: {r.detail}"
        if r.solve_s_during:
            before = max(r.solve_s_before) if r.solve_s_before else float("nan")
            task += f" (solve max {before:.2f} s before, {max(r.solve_s_during):.2f} s during)"
        if r.value_warnings:
            task += f" ({r.value_warnings} solves without J_V)"
        rows.append(
            f"| {r.title} ({r.injected_after_steps}) | {_cell(detected)} | {_cell(r.hand)} | {_cell(task)} | "
            f"{'yes' if r.matches else 'no: expected ' + r.expect} |"
        )
    return header + "\n\n" + "\n".join(rows) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "/").replace("\n", " ")


def faults_command(args: Any) -> int:
    """``avo faults``: exit 0 when every row ended as expected, 1 otherwise, 2 for bad arguments."""
    from avo_core.eval.report import ReportError, check_marked_section, replace_marked_section

    graph = str(getattr(args, "graph", "sim"))
    begin, end = README_MARKERS.get(graph, README_MARKERS["sim"])
    what = "fault matrix" if graph == "sim" else f"fault matrix ({graph} graph)"
    try:
        if args.update and not (args.json and Path(args.json).is_file()):
            raise ValueError("--update needs --json FILE of an earlier run (its other rows are kept)")
        cfg0 = load_config(args.params)
        rows = read_rows(cfg0, args.rows.split(",") if args.rows else None, graph)
        if args.readme:
            check_marked_section(args.readme, begin, end, what)
    except (ConfigError, ValueError, ReportError) as exc:
        print(f"avo faults: {exc}", file=sys.stderr)
        return 2

    def say(text: str) -> None:
        print(text, flush=True)

    with tempfile.TemporaryDirectory(prefix="avo_faults_") as tmp:
        try:
            params, cfg = matrix_params(args.params, Path(tmp))
        except (ConfigError, ValueError) as exc:
            print(f"avo faults: {exc}", file=sys.stderr)
            return 2
        say(
            f"avo faults: {len(rows)} rows through the "
            + ("sim graph" if graph == "sim" else "hardware graph (avo launch hardware --emulate)")
            + f" (planner method {cfg['ros']['planner']['method']})"
        )
        t0 = time.monotonic()
        results = run_matrix(cfg, params, rows, say, sys.stderr if args.verbose else None, graph)
        wall = time.monotonic() - t0
    if args.update:  # the rows run now replace theirs in the JSON file; the others are kept from it
        old = json.loads(Path(args.json).read_text(encoding="utf-8"))
        fresh = {r.name: r for r in results}
        results = [fresh.pop(o["name"], None) or _from_json(o) for o in old["rows"]] + list(fresh.values())
        wall += float(old.get("wall_s", 0.0))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    seq = cfg["ros"]["sequencer"]
    header = (
        f"Generated by `avo faults{' --graph hardware' if graph == 'hardware' else ''}"
        f"{' --params ' + str(args.params) if args.params else ''}"
        f"{' --json ' + str(args.json) if args.json else ''} --readme README.md`"
        + (f" (rows {args.rows} rerun with --update)" if args.update else "")
        + f" in {wall:.0f} s "
        f"(load average {load:.1f} at the end), planner `{cfg['ros']['planner']['method']}`, budget "
        f"`{cfg['ros']['planner']['budget'] or cfg['commands']['budget']}`, sequencer invalid_grace_s "
        f"{seq['invalid_grace_s']:g} s, planner_stall_s {seq['planner_stall_s']:g} s"
        + (
            f", driver silent_ms {cfg['hardware']['fault']['silent_ms']:g} ms."
            if graph == "hardware"
            else "."
        )
    )
    table = render_table(results, header)
    print(table)
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "graph": graph,
                    "wall_s": wall,
                    "load_average": load,
                    "rows": [asdict(r) | {"matches": r.matches} for r in results],
                },
                indent=1,
            )
            + "\n",
            encoding="utf-8",
        )
    if args.readme:
        replace_marked_section(args.readme, table, begin, end, what)
    return 0 if all(r.matches for r in results) else 1
