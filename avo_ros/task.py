"""``avo task start|abort|status``: drive a launched graph's sequencer without ros2cli.

- ``start`` calls the sequencer's ``/avo/task/start`` (std_srvs/Trigger) and prints its answer; a
  refused start prints the sequencer's reason (no valid state, a task already running, an
  invalid contact sequence, a faulted hand) and exits 1. With ``--follow`` it then prints every
  task event and the planner's per-action diagnostics until FINISHED (exit 0) or ABORTED (1).
- ``abort`` calls ``/avo/task/abort``.
- ``status`` prints the sequencer's phase, the contact mode, the latest ``/avo/state``'s
  validity, the last task events and the planner's last diagnostics. The phase is read from
  what the sequencer publishes: its events are latched (the last ``ros.qos.events_depth`` of
  them), so the last one says whether a task runs, finished or was aborted.

With no graph running, each says which service it waited for and for how long (exit 1).
Names of topics and services are the configuration's (``ros.topics``, ``ros.services``).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

from avo_core.task.sequence import EventKind
from avo_ros.tools import Interrupted, Tool, ToolError, tool

ENDS = (EventKind.FINISHED, EventKind.ABORTED)


@dataclass
class Settings:
    """What the task tools need from the configuration."""

    services: dict[str, str]
    topics: dict[str, str]
    events_depth: int
    diagnostics_depth: int
    service_timeout_s: float
    settle_s: float
    show_events: int

    @classmethod
    def from_config(cls, cfg: dict[str, Any], timeout: float | None = None) -> Settings:
        ros = cfg["ros"]
        tools = ros["tools"]
        return cls(
            services=dict(ros["services"]),
            topics=dict(ros["topics"]),
            events_depth=int(ros["qos"]["events_depth"]),
            diagnostics_depth=int(ros["qos"]["plan_depth"]),
            service_timeout_s=float(timeout if timeout is not None else tools["task_service_timeout_s"]),
            settle_s=float(tools["task_status_settle_s"]),
            show_events=int(tools["task_status_events"]),
        )


def _no_service(name: str, waited: float) -> ToolError:
    domain = os.environ.get("ROS_DOMAIN_ID", "0 (unset)")
    return ToolError(
        f"no service {name} (std_srvs/srv/Trigger, the sequencer's) on the graph after waiting "
        f"{waited:.1f} s: start a graph first (avo launch sim), or run this in a shell with the "
        f"graph's ROS_DOMAIN_ID (here {domain}); --timeout waits longer"
    )


def _trigger(t: Tool, name: str, timeout: float) -> Any:
    """Call the Trigger service ``name``; its response. ToolError when it is not there in time."""
    from std_srvs.srv import Trigger

    client = t.node.create_client(Trigger, name)
    start = time.monotonic()
    if not t.spin_until(client.service_is_ready, start + timeout):
        raise _no_service(name, time.monotonic() - start)
    future = client.call_async(Trigger.Request())
    if not t.spin_until(future.done, time.monotonic() + timeout):
        raise ToolError(f"{name} did not answer within {timeout:.1f} s")
    return future.result()


def event_name(kind: int) -> str:
    try:
        return EventKind(kind).name
    except ValueError:
        return f"event {kind}"


def _stamp(header: Any) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def format_event(ev: Any) -> str:
    where = f"{ev.subtask}[{ev.subtask_index}] step {ev.step}"
    text = f"{_stamp(ev.header):10.2f} s  {event_name(ev.event):<16} {where}"
    return text + (f"  {ev.detail}" if ev.detail else "")


def diagnostics_values(arr: Any) -> tuple[dict[str, str], Any]:
    status = arr.status[0]
    return {kv.key: kv.value for kv in status.values}, status


def format_diagnostics(arr: Any) -> str:
    values, status = diagnostics_values(arr)
    raw = status.level  # a one-byte bytes in rclpy (the msg's byte type)
    code = raw[0] if isinstance(raw, (bytes, bytearray)) else int(raw)
    level = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}.get(code, str(code))

    def num(key: str, fmt: str) -> str:
        try:
            return format(float(values[key]), fmt)
        except (KeyError, ValueError):
            return "?"

    return (
        f"{values.get('subtask', '?')} step {values.get('step', '?')}: solve {num('solve_time_s', '.2f')} s, "
        f"{values.get('iterations', '?')} iterations, cost {num('cost', '.4g')}, violation "
        f"{num('constraint_violation', '.3g')}, J_V {num('J_V', '.4g')} ({level}: {status.message})"
    )


@dataclass
class Watch:
    """The latched topics of the sequencer and the planner, and the latest state."""

    events: list[Any] = field(default_factory=list)
    diagnostics: list[Any] = field(default_factory=list)
    mode: Any = None
    state: Any = None
    subscriptions: list[Any] = field(default_factory=list)

    def subscribe(self, t: Tool, s: Settings) -> None:
        from avo_msgs.msg import ContactMode, TaskEvent, TaskState
        from diagnostic_msgs.msg import DiagnosticArray

        from avo_rclpy import latched_qos, reliable_qos

        def on_mode(msg: Any) -> None:
            self.mode = msg

        def on_state(msg: Any) -> None:
            self.state = msg

        n = t.node
        self.subscriptions = [
            n.create_subscription(
                TaskEvent, s.topics["events"], self.events.append, latched_qos(s.events_depth)
            ),
            n.create_subscription(
                DiagnosticArray,
                s.topics["diagnostics"],
                self.diagnostics.append,
                latched_qos(s.diagnostics_depth),
            ),
            n.create_subscription(ContactMode, s.topics["contact_mode"], on_mode, latched_qos(1)),
            n.create_subscription(TaskState, s.topics["state"], on_state, reliable_qos(1)),
        ]

    def settle(self, t: Tool, s: Settings) -> None:
        """Spin until the latched history has arrived: the sequencer's events and contact-mode
        writers are matched (a sequencer always has them) and then ``settle_s`` passed with
        nothing new; at most 4x ``settle_s`` after the writers were matched, and at most
        ``service_timeout_s`` for the matching."""
        events_sub, diag_sub, mode_sub, state_sub = self.subscriptions

        def matched() -> bool:
            return events_sub.get_publisher_count() > 0 and mode_sub.get_publisher_count() > 0

        t.spin_until(matched, time.monotonic() + s.service_timeout_s)
        # The planner's diagnostics writer, when the graph has one, can match later than the
        # sequencer's (seen in a full test run: the status printed "no diagnostics yet" after a
        # finished task); a graph without a planner costs this wait once.
        # The estimator's state writer likewise (a full test run under load printed "no /avo/state
        # received" and no planner line for a running graph).
        t.spin_until(
            lambda: diag_sub.get_publisher_count() > 0 and state_sub.get_publisher_count() > 0,
            time.monotonic() + 4 * s.settle_s,
        )
        end = time.monotonic() + 4 * s.settle_s
        last, quiet_since = -1, time.monotonic()
        while time.monotonic() < end:
            seen = len(self.events) + len(self.diagnostics) + (self.mode is not None)
            seen += self.state is not None
            if seen != last:
                last, quiet_since = seen, time.monotonic()
            elif time.monotonic() - quiet_since >= s.settle_s:
                return
            t.spin_once(0.05)


def phase(events: list[Any]) -> str:
    """The sequencer's phase from its last event."""
    if not events:
        return "IDLE: no task has run since the graph started"
    last = events[-1]
    kind = last.event
    if kind == EventKind.FINISHED:
        return "FINISHED" + (f": {last.detail}" if last.detail else "")
    if kind == EventKind.ABORTED:
        return f"ABORTED: {last.detail}" if last.detail else "ABORTED"
    return f"RUNNING: sub-task {last.subtask}[{last.subtask_index}], step {last.step}"


def print_status(w: Watch, s: Settings, out: TextIO) -> None:
    out.write(f"sequencer:    {phase(w.events)}\n")
    if w.mode is None:
        out.write(f"contact mode: none published on {s.topics['contact_mode']} (no task started yet)\n")
    else:
        m = w.mode
        fingers = ", ".join(
            f"{f} {'in contact' if c else 'regrasping'}"
            for f, c in zip(m.finger_names, m.in_contact, strict=False)
        )
        out.write(f"contact mode: {m.subtask}[{m.subtask_index}] step {m.step} of {m.horizon}: {fingers}\n")
    if w.state is None:
        out.write(f"state:        no {s.topics['state']} received in {s.settle_s:.1f} s\n")
    elif w.state.valid:
        out.write("state:        valid\n")
    else:
        out.write(f"state:        invalid: {w.state.invalid_reason or 'no reason given'}\n")
    shown = w.events[-s.show_events :]
    out.write(f"last events:  {len(shown)} of the {len(w.events)} latched on {s.topics['events']}\n")
    for ev in shown:
        out.write(f"  {format_event(ev)}\n")
    if w.diagnostics:
        out.write(f"planner:      {format_diagnostics(w.diagnostics[-1])}\n")
    else:
        out.write(f"planner:      no diagnostics on {s.topics['diagnostics']} yet\n")
    out.flush()


def task_status(s: Settings, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    with tool("avo_task_status") as t:
        w = Watch()
        w.subscribe(t, s)
        from std_srvs.srv import Trigger

        name = s.services["task_start"]
        client = t.node.create_client(Trigger, name)
        start = time.monotonic()
        if not t.spin_until(client.service_is_ready, start + s.service_timeout_s):
            raise _no_service(name, time.monotonic() - start)
        w.settle(t, s)
    print_status(w, s, out)
    return 0


def task_abort(s: Settings, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    with tool("avo_task_abort") as t:
        r = _trigger(t, s.services["task_abort"], s.service_timeout_s)
    if not r.success:
        print(f"avo task abort: the sequencer refused: {r.message}", file=sys.stderr)
        return 1
    out.write(f"avo task abort: {r.message}\n")
    return 0


def task_start(s: Settings, follow: bool, out: TextIO | None = None) -> int:
    """Start a task; with ``follow`` print its events and the planner's diagnostics until it ends."""
    out = out or sys.stdout
    w = Watch()
    first = n_diag = 0
    started = False
    try:
        with tool("avo_task_start") as t:
            if follow:
                w.subscribe(t, s)
            client_name = s.services["task_start"]
            from std_srvs.srv import Trigger

            client = t.node.create_client(Trigger, client_name)
            t0 = time.monotonic()
            if not t.spin_until(client.service_is_ready, t0 + s.service_timeout_s):
                raise _no_service(client_name, time.monotonic() - t0)
            if follow:  # the latched history of earlier tasks first, so that it is not taken for this one's
                w.settle(t, s)
                first, n_diag = len(w.events), len(w.diagnostics)
            future = client.call_async(Trigger.Request())
            if not t.spin_until(future.done, time.monotonic() + s.service_timeout_s):
                raise ToolError(f"{client_name} did not answer within {s.service_timeout_s:.1f} s")
            r = future.result()
            if not r.success:
                print(f"avo task start: the sequencer refused: {r.message}", file=sys.stderr)
                return 1
            started = True
            out.write(f"avo task start: {r.message}\n")
            out.flush()
            if not follow:
                return 0
            shown_ev, shown_diag = first, n_diag
            while True:
                while shown_ev < len(w.events):
                    out.write(f"  {format_event(w.events[shown_ev])}\n")
                    shown_ev += 1
                while shown_diag < len(w.diagnostics):
                    out.write(f"  planner: {format_diagnostics(w.diagnostics[shown_diag])}\n")
                    shown_diag += 1
                out.flush()
                ended = [e for e in w.events[first:] if e.event in ENDS]
                if ended:
                    t.spin_once(0.1)  # the last diagnostics in flight
                    while shown_diag < len(w.diagnostics):
                        out.write(f"  planner: {format_diagnostics(w.diagnostics[shown_diag])}\n")
                        shown_diag += 1
                    end = ended[0]
                    out.write(f"avo task start: {phase([end])}\n")
                    return 0 if end.event == EventKind.FINISHED else 1
                t.spin_once(0.1)
    except Interrupted:
        if started:
            print(
                "avo task start: interrupted; the task goes on in the graph (avo task abort stops it)",
                file=sys.stderr,
            )
        else:
            print("avo task start: interrupted", file=sys.stderr)
        return 130
