"""What the avo_ros nodes share beyond :mod:`avo_rclpy` (QoS profiles, ``run_node``): the
sim-time switch and the node clock in seconds."""

from __future__ import annotations

from typing import Any

from rclpy.node import Node
from rclpy.parameter import Parameter


def node_options(cfg: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for ``Node(...)``: the sim-time switch from ``cfg["ros"]``."""
    return {"parameter_overrides": [Parameter("use_sim_time", value=bool(cfg["ros"]["use_sim_time"]))]}


def now_s(node: Node) -> float:
    """The node's clock (sim time under /clock when use_sim_time) in seconds."""
    return node.get_clock().now().nanoseconds * 1e-9
