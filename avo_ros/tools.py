"""``avo topic list|echo|hz``: look at the live graph without the ros2 CLI.

Topic types come from the graph (``get_topic_names_and_types``); message classes are
imported by name (``pkg.msg``, then the class), so every installed interface package works,
avo_msgs included. A subscription copies the QoS its publishers offer (reliable only when
all of them are, transient local only when all of them are), so it matches every
publisher and a latched topic's history is seen.
"""

from __future__ import annotations

import importlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO

import numpy as np
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from avo_core.config import load_config
from avo_rclpy.watchdog import flush_and_arm


class ToolError(RuntimeError):
    """A topic tool cannot do what was asked (topic absent, type not installed, ...): exit 1."""


class UsageError(ToolError):
    """The command line, or a file or folder it names, is wrong (bad value, no such bag, an
    output that exists): exit 2, as for argparse's own errors."""


class Interrupted(Exception):
    """Ctrl-C or SIGTERM stopped the tool.

    A tool that runs until it is stopped (``topic hz``, ``topic echo`` without a count, ``bag
    record``, ``task start --follow``) catches it and ends normally; elsewhere the command exits
    130 with one line on stderr, never a traceback."""


class Tool:
    """A tool's node and executor. ``spin_once`` raises :class:`Interrupted` once Ctrl-C or
    SIGTERM has arrived (``stopped``); the context stays valid until the tool's own clean-up."""

    def __init__(self, node: Node, executor: SingleThreadedExecutor, stopped: threading.Event) -> None:
        self.node, self.executor, self.stopped = node, executor, stopped

    def ok(self) -> bool:
        return not self.stopped.is_set() and self.node.context.ok()

    def spin_once(self, timeout: float = 0.05) -> None:
        if not self.ok():
            raise Interrupted
        try:
            self.executor.spin_once(timeout_sec=timeout)
        except ExternalShutdownException:
            raise Interrupted from None
        if not self.ok():
            raise Interrupted

    def spin_until(self, done: Callable[[], bool], deadline: float) -> bool:
        """Spin until ``done()`` or the monotonic ``deadline``; returns ``done()``."""
        while not done() and time.monotonic() < deadline:
            self.spin_once(min(0.05, max(0.0, deadline - time.monotonic())))
        return done()


# Both signals stop a tool the same way: a Python handler notes the stop, and the tool's next
# spin (every wait of a tool is 0.1 s or shorter) raises Interrupted on the main thread. rclpy's
# own handlers are not installed: they shut the context down from a thread of their own while
# the main thread may be inside a graph query or creating a subscription, and once in CI a
# ``bag record`` sent SIGTERM that way never exited (killed after 30 s, no summary written).
# Now everything after the signal, the node's and context's clean-up included, runs on the
# main thread in order, as in ``run_node(poll=True)``.
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def tool(name: str) -> Iterator[Tool]:
    """A node in its own context; after Ctrl-C / SIGTERM the body raises :class:`Interrupted`
    (any error raised once the stop has arrived counts as it). The node and its context are
    cleaned up when the block ends, or, inside :func:`owning_the_process`, once the command's exit
    status is known."""
    stopped = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stopped.set()) for s in _STOP_SIGNALS}
    context = Context()
    node: Node | None = None
    executor: SingleThreadedExecutor | None = None

    def clean_up() -> None:
        try:
            if executor is not None:
                executor.shutdown(timeout_sec=0.5)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown(context=context)
        finally:  # a signal during the clean-up only notes the stop, as before it
            for s, h in previous.items():
                signal.signal(s, h)

    try:
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = Node(name, context=context, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if stopped.is_set():  # a signal while the node was made
            raise Interrupted
        yield Tool(node, executor, stopped)
    except (ToolError, Interrupted):
        raise
    except Exception:
        if context.ok() and not stopped.is_set():
            raise
        raise Interrupted from None  # a failure caused by the stop
    finally:
        if _deferred is not None:
            _deferred.append(clean_up)
        else:
            clean_up()


# The clean-ups of the tools of a command that owns its process (owning_the_process), run once its
# exit status is known; None elsewhere (a test or a library calling tool() cleans up in place).
_deferred: list[Callable[[], None]] | None = None


def owning_the_process(command: Callable[[], int], timeout_s: float) -> int:
    """Run ``command`` (its exit status) as the one command of this process (``avo topic ...``
    from a shell): its tools' ROS clean-up waits until the status is known, its output is flushed,
    and the clean-up runs under an :class:`avo_rclpy.watchdog.ExitWatchdog` that ends the process
    with that status if the clean-up has not finished within ``timeout_s``.

    Why: Fast DDS can spin without end in a participant's destruction, holding the GIL
    (avo_rclpy.watchdog says when). The tool's work is done by then, and its exit status is what a
    script reads; what is skipped is only the participant's goodbye (the others drop it at its lease).
    """
    global _deferred
    if _deferred is not None:
        raise RuntimeError("owning_the_process: a command already owns this process")
    _deferred = []
    status = 1  # an exception escaping the command: Python's status for it
    try:
        status = command()
        return status
    except KeyboardInterrupt:
        status = 130
        raise
    finally:
        pending, _deferred = _deferred, None
        if pending:
            _clean_up_all(pending, status, timeout_s)


def _clean_up_all(pending: list[Callable[[], None]], status: int, timeout_s: float) -> None:
    watchdog = flush_and_arm(timeout_s, status, "avo")
    try:
        for clean_up in reversed(pending):
            clean_up()
    finally:
        if watchdog is not None:
            watchdog.cancel()


def teardown_timeout(params: str | None) -> float:
    """ros.tools.teardown_timeout_s: how long a tool's ROS clean-up may take (owning_the_process)."""
    return float(load_config(params)["ros"]["tools"]["teardown_timeout_s"])


def import_message(type_name: str) -> type:
    """'sensor_msgs/msg/JointState' -> the class, by importing sensor_msgs.msg."""
    parts = type_name.split("/")
    if len(parts) != 3:
        raise ToolError(f"type name '{type_name}' is not of the form pkg/msg/Name")
    pkg, kind, cls = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
    except ImportError:
        raise ToolError(f"type {type_name}: the Python package '{pkg}' is not installed") from None
    try:
        return getattr(module, cls)
    except AttributeError:
        raise ToolError(f"type {type_name}: {pkg}.{kind} has no {cls}") from None


def topic_types(node: Node) -> dict[str, str]:
    return {name: types[0] for name, types in node.get_topic_names_and_types() if types}


def wait_for_topics(t: Tool, wanted: list[str], timeout: float) -> dict[str, str]:
    """Spin until every wanted topic has a publisher on the graph, or ``timeout``.

    Returns the topics found (with their types). A topic only subscribed to does not count:
    its publishers' QoS (latched or not) must be known before subscribing.
    """
    end = time.monotonic() + timeout
    while True:
        found = {
            name: typ
            for name, typ in topic_types(t.node).items()
            if name in wanted and t.node.count_publishers(name) > 0
        }
        if len(found) == len(set(wanted)) or time.monotonic() >= end:
            return found
        t.spin_once(0.05)


def matching_qos(node: Node, topic: str, depth: int = 100) -> QoSProfile:
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def message_to_dict(msg: Any) -> Any:
    """A ROS message as plain Python values (nested dicts, lists, numbers, strings)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {f: message_to_dict(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [message_to_dict(v) for v in msg]
    if isinstance(msg, bytes):
        return list(msg)
    if isinstance(msg, float) and not math.isfinite(msg):
        return str(msg)
    return msg


def _resolve(t: Tool, topic: str, timeout: float) -> tuple[str, type]:
    found = wait_for_topics(t, [topic], timeout)
    if topic not in found:
        known = ", ".join(sorted(topic_types(t.node))) or "(none)"
        raise ToolError(
            f"topic {topic} not found on the graph (with a publisher) within {timeout:.1f} s; topics: {known}"
        )
    return found[topic], import_message(found[topic])


def topic_list(show_types: bool, timeout: float, settle: float, out: TextIO | None = None) -> int:
    """Print the graph's topics once discovery has settled; Ctrl-C prints those seen so far (130)."""
    out = out or sys.stdout
    last: dict[str, str] = {}
    code = 0
    try:
        with tool("avo_topic_list") as t:
            # Let discovery settle: once another node is seen, stop when the topic set has not
            # changed for `settle` s; with no other node, wait the whole discovery timeout.
            end = time.monotonic() + timeout
            last, changed, others = topic_types(t.node), time.monotonic(), False
            while time.monotonic() < end:
                if others and time.monotonic() - changed >= settle:
                    break
                t.spin_once(0.05)
                now = topic_types(t.node)
                if now != last:
                    last, changed = now, time.monotonic()
                    others = others or any(n != t.node.get_name() for n in t.node.get_node_names())
    except Interrupted:
        print("avo topic list: interrupted; the topics seen so far:", file=sys.stderr)
        code = 130
    for name, typ in sorted(last.items()):
        out.write(f"{name} [{typ}]\n" if show_types else f"{name}\n")
    out.flush()
    return code


def topic_echo(
    topic: str, count: int | None, timeout: float, wait: float | None, out: TextIO | None = None
) -> int:
    """Print messages as YAML documents; ``count`` None = until Ctrl-C (exit 0).

    ``wait`` caps the whole run, discovery included: with ``-n N`` fewer than N messages by
    then exit 1, and Ctrl-C before the N-th exits 130."""
    out = out or sys.stdout
    start = time.monotonic()
    deadline = start + wait if wait is not None else math.inf
    seen = [0]
    try:
        with tool("avo_topic_echo") as t:
            _, cls = _resolve(t, topic, min(timeout, wait) if wait is not None else timeout)

            def show(msg: Any) -> None:
                if count is not None and seen[0] >= count:
                    return
                out.write(yaml.safe_dump(message_to_dict(msg), sort_keys=False, default_flow_style=None))
                out.write("---\n")
                out.flush()
                seen[0] += 1

            t.node.create_subscription(cls, topic, show, matching_qos(t.node, topic))
            t.spin_until(lambda: count is not None and seen[0] >= count, deadline)
    except Interrupted:
        if count is None:
            return 0
        print(
            f"avo topic echo: interrupted; {seen[0]} of {count} messages on {topic} received", file=sys.stderr
        )
        return 130
    if count is not None and seen[0] < count:
        print(
            f"avo topic echo: {seen[0]} of {count} messages on {topic} received in "
            f"{time.monotonic() - start:.1f} s (--wait {wait:g})",
            file=sys.stderr,
        )
        return 1
    return 0


def rate_stats(stamps: list[float]) -> dict[str, float]:
    """Rate figures of receive times (s): mean rate, min/max/std of the periods, count."""
    periods = np.diff(np.asarray(stamps, dtype=float))
    if periods.size == 0:
        return {"rate": 0.0, "min": math.nan, "max": math.nan, "std": math.nan, "n": float(len(stamps))}
    return {
        "rate": float(1.0 / periods.mean()) if periods.mean() > 0 else math.inf,
        "min": float(periods.min()),
        "max": float(periods.max()),
        "std": float(periods.std()),
        "n": float(periods.size),
    }


def topic_hz(
    topic: str, window: float, duration: float | None, timeout: float, out: TextIO | None = None
) -> int:
    """Print the receive rate of ``topic`` every ``window`` s, until Ctrl-C / SIGTERM (exit 0)
    or ``duration``."""
    out = out or sys.stdout
    stamps: list[float] = []
    try:
        with tool("avo_topic_hz") as t:
            _, cls = _resolve(t, topic, timeout)
            t.node.create_subscription(
                cls, topic, lambda _m: stamps.append(time.monotonic()), matching_qos(t.node, topic), raw=True
            )
            end = time.monotonic() + duration if duration is not None else math.inf
            while time.monotonic() < end:
                t.spin_until(lambda: False, min(time.monotonic() + window, end))
                cutoff = time.monotonic() - window
                recent = [s for s in stamps if s >= cutoff]
                del stamps[: len(stamps) - len(recent)]
                s = rate_stats(recent)
                if s["n"] >= 1:
                    out.write(
                        f"average rate: {s['rate']:.3f} Hz  min {s['min']:.4f} s  max {s['max']:.4f} s  "
                        f"std {s['std']:.5f} s  window {int(s['n'])}\n"
                    )
                else:
                    out.write(f"no messages on {topic} in the last {window:.1f} s\n")
                out.flush()
    except Interrupted:
        pass  # Ctrl-C is how hz is stopped
    return 0


def discovery_timeout(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["discovery_timeout_s"])


def list_settle(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["list_settle_s"])


def hz_window(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["hz_window_s"])
