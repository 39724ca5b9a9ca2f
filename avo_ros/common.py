"""Shared plumbing of the avo_ros nodes: QoS profiles, clock helpers, the node ``main``.

Every node module has a small node class taking the loaded config and ``main(argv)``;
:func:`run_node` is that ``main``: it parses ``--params FILE``, loads the configuration,
spins the node and exits 0 on Ctrl-C or SIGTERM (rclpy's signal handlers shut the context
down and the spin returns). A configuration or start-up error exits 2 with the message.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from avo_core.config import ConfigError, load_config


def sensor_qos(depth: int) -> QoSProfile:
    """Best effort, volatile, keep last ``depth`` (rclpy's sensor-data profile with our depth)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def reliable_qos(depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def latched_qos(depth: int) -> QoSProfile:
    """Reliable + transient local: a late subscriber gets the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def node_options(cfg: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for ``Node(...)``: the sim-time switch from ``cfg["ros"]``."""
    return {"parameter_overrides": [Parameter("use_sim_time", value=bool(cfg["ros"]["use_sim_time"]))]}


def now_s(node: Node) -> float:
    """The node's clock (sim time under /clock when use_sim_time) in seconds."""
    return node.get_clock().now().nanoseconds * 1e-9


def parse_params(argv: Sequence[str] | None, description: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    # ROS-style arguments (--ros-args ...) are passed through to rclpy untouched.
    args, _ = parser.parse_known_args(argv)
    return args


def run_node(
    factory: Callable[[dict[str, Any], Context | None], Node], argv: Sequence[str] | None, description: str
) -> int:
    """Load the config, build the node with ``factory(cfg, context)``, spin until shutdown."""
    args = parse_params(argv, description)
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"{description}: {exc}", file=sys.stderr)
        return 2
    # rclpy's handlers (below) shut the context down and then call the previous handler:
    # make that a no-op so a Ctrl-C does not also raise KeyboardInterrupt in the clean-up.
    signal.signal(signal.SIGINT, lambda *_: None)
    context = Context()
    # A non-default context gets no signal handlers unless asked: without them SIGTERM kills
    # the process uncleanly and SIGINT waits for the next callback to run.
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.ALL)
    node: Node | None = None
    try:
        node = factory(cfg, context)
        node.get_logger().info("ready")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # A callback that was running when Ctrl-C / SIGTERM shut the context down fails on its
            # next publish ("context is invalid"): that is the shutdown, not a fault of the node.
            if context.ok():
                raise
        finally:
            executor.shutdown(timeout_sec=0.5)
    except Exception as exc:
        if not context.ok():  # stopped (Ctrl-C / SIGTERM) while starting up: a clean exit
            return 0
        if isinstance(exc, (ValueError, OSError)):  # bad config, unreadable checkpoint, ...
            print(f"{description}: cannot start: {exc}", file=sys.stderr)
            return 2
        raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0
