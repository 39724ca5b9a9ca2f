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
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO

import numpy as np
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from avo_core.config import load_config


class ToolError(RuntimeError):
    """A topic tool cannot do what was asked (topic absent, type not installed, ...): exit 1."""


class UsageError(ToolError):
    """The command line, or a file or folder it names, is wrong (bad value, no such bag, an
    output that exists): exit 2, as for argparse's own errors."""


@contextmanager
def tool_node(name: str) -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    """A node in its own context, with Ctrl-C / SIGTERM shutting the context down."""
    previous = signal.signal(signal.SIGINT, lambda *_: None)  # rclpy's handler below does the work
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.ALL)
    node = Node(name, context=context, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown(timeout_sec=0.5)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        signal.signal(signal.SIGINT, previous)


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


def wait_for_topics(
    node: Node, executor: SingleThreadedExecutor, wanted: list[str], timeout: float
) -> dict[str, str]:
    """Spin until every wanted topic has a publisher on the graph, or ``timeout``.

    Returns the topics found (with their types). A topic only subscribed to does not count:
    its publishers' QoS (latched or not) must be known before subscribing.
    """
    end = time.monotonic() + timeout
    while True:
        found = {
            t: typ for t, typ in topic_types(node).items() if t in wanted and node.count_publishers(t) > 0
        }
        if len(found) == len(set(wanted)) or time.monotonic() >= end or not node.context.ok():
            return found
        executor.spin_once(timeout_sec=0.05)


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


def _resolve(node: Node, executor: SingleThreadedExecutor, topic: str, timeout: float) -> tuple[str, type]:
    found = wait_for_topics(node, executor, [topic], timeout)
    if topic not in found:
        known = ", ".join(sorted(topic_types(node))) or "(none)"
        raise ToolError(
            f"topic {topic} not found on the graph (with a publisher) within {timeout:.1f} s; topics: {known}"
        )
    return found[topic], import_message(found[topic])


def _spin_until(
    executor: SingleThreadedExecutor, node: Node, done: Callable[[], bool], deadline: float
) -> None:
    while node.context.ok() and not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)


def topic_list(show_types: bool, timeout: float, settle: float, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    with tool_node("avo_topic_list") as (node, executor):
        # Let discovery settle: once another node is seen, stop when the topic set has not
        # changed for `settle` s; with no other node, wait the whole discovery timeout.
        end = time.monotonic() + timeout
        last, changed, others = topic_types(node), time.monotonic(), False
        while time.monotonic() < end and node.context.ok():
            if others and time.monotonic() - changed >= settle:
                break
            executor.spin_once(timeout_sec=0.05)
            now = topic_types(node)
            if now != last:
                last, changed = now, time.monotonic()
                others = others or any(n != node.get_name() for n in node.get_node_names())
        for name, typ in sorted(topic_types(node).items()):
            out.write(f"{name} [{typ}]\n" if show_types else f"{name}\n")
    return 0


def topic_echo(
    topic: str, count: int | None, timeout: float, wait: float | None, out: TextIO | None = None
) -> int:
    """Print messages as YAML documents; ``count`` None = until Ctrl-C; ``wait`` caps the wait."""
    out = out or sys.stdout
    with tool_node("avo_topic_echo") as (node, executor):
        _, cls = _resolve(node, executor, topic, timeout)
        seen = [0]

        def show(msg: Any) -> None:
            if count is not None and seen[0] >= count:
                return
            out.write(yaml.safe_dump(message_to_dict(msg), sort_keys=False, default_flow_style=None))
            out.write("---\n")
            out.flush()
            seen[0] += 1

        node.create_subscription(cls, topic, show, matching_qos(node, topic))
        deadline = time.monotonic() + wait if wait is not None else math.inf
        _spin_until(executor, node, lambda: count is not None and seen[0] >= count, deadline)
        if count is not None and seen[0] < count:
            print(f"avo topic echo: {seen[0]} of {count} messages on {topic} received", file=sys.stderr)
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
    """Print the receive rate of ``topic`` every ``window`` s, until Ctrl-C or ``duration``."""
    out = out or sys.stdout
    with tool_node("avo_topic_hz") as (node, executor):
        _, cls = _resolve(node, executor, topic, timeout)
        stamps: list[float] = []
        node.create_subscription(
            cls, topic, lambda _m: stamps.append(time.monotonic()), matching_qos(node, topic), raw=True
        )
        end = time.monotonic() + duration if duration is not None else math.inf
        while node.context.ok() and time.monotonic() < end:
            _spin_until(executor, node, lambda: False, min(time.monotonic() + window, end))
            cutoff = time.monotonic() - window
            recent = [t for t in stamps if t >= cutoff]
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
    return 0


def discovery_timeout(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["discovery_timeout_s"])


def list_settle(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["list_settle_s"])


def hz_window(params: str | None) -> float:
    return float(load_config(params)["ros"]["tools"]["hz_window_s"])
