"""Shared plumbing of the hardware_bridge nodes: QoS profiles, stamps, and the node ``main``.

(hardware_bridge depends on avo_core only, so it does not borrow avo_ros' helpers.)
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from avo_core.config import ConfigError, load_config


def qos(depth: int, reliable: bool) -> QoSProfile:
    """Keep-last ``depth``, volatile; reliable for commands, best effort for sensor data."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def to_time(t: float) -> Time:
    sec = int(t)
    return Time(sec=sec, nanosec=min(999_999_999, round((t - sec) * 1e9)))


def ros_logger(node: Node) -> Callable[[int, str], None]:
    """A ``log(level, message)`` callable writing to the node's rclpy logger."""
    log = node.get_logger()

    def emit(level: int, msg: str) -> None:
        if not node.context.ok():  # after shutdown (the servo-off on exit): rosout is gone
            print(f"[{logging.getLevelName(level)}] [{node.get_name()}]: {msg}", file=sys.stderr, flush=True)
            return
        if level >= logging.ERROR:
            log.error(msg)
        elif level >= logging.WARNING:
            log.warning(msg)
        else:
            log.info(msg)

    return emit


def run_node(
    factory: Callable[[dict[str, Any], argparse.Namespace, Context], Node],
    argv: Sequence[str] | None,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """Parse ``--params FILE`` (+ extra flags), load the config, spin ``factory(cfg, args, ctx)``.

    Exits 0 on Ctrl-C / SIGTERM (rclpy's handlers shut the context down), 2 on a bad config or
    a node that cannot start (the message says why).
    """
    parser = argparse.ArgumentParser(prog=description, description=description)
    parser.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    if add_arguments is not None:
        add_arguments(parser)
    args, _ = parser.parse_known_args(argv)  # --ros-args ... pass through untouched
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"{description}: {exc}", file=sys.stderr)
        return 2
    # rclpy's handlers shut the context down, then call the previous handler: make that a no-op,
    # so a Ctrl-C cannot raise KeyboardInterrupt in the middle of the clean-up (servo off).
    signal.signal(signal.SIGINT, lambda *_: None)
    context = Context()
    # rclpy installs its SIGINT/SIGTERM handlers only for the default context unless asked:
    # without them Ctrl-C cannot interrupt the executor's wait and SIGTERM kills without cleanup
    # (the servo-off on shutdown would never be sent).
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.ALL)
    node: Node | None = None
    try:
        try:
            node = factory(cfg, args, context)
        except Exception as exc:
            if not context.ok():  # stopped (Ctrl-C / SIGTERM) while starting up: a clean exit
                return 0
            if isinstance(exc, (ValueError, OSError)):  # bad config, CAN interface missing, ...
                print(f"{description}: cannot start: {exc}", file=sys.stderr)
                return 2
            raise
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
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0
