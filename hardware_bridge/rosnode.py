"""What the hardware_bridge nodes share beyond :mod:`avo_rclpy` (QoS profiles, ``run_node``, stamps):
a logger callable for the rclpy-free driver code."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable

from rclpy.node import Node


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
