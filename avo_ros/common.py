"""What the avo_ros nodes share beyond :mod:`avo_rclpy` (QoS profiles, ``run_node``): the
sim-time switch, the node clock in seconds and arrays for message fields."""

from __future__ import annotations

import array
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter


def node_options(cfg: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for ``Node(...)``: the sim-time switch from ``cfg["ros"]``."""
    return {"parameter_overrides": [Parameter("use_sim_time", value=bool(cfg["ros"]["use_sim_time"]))]}


def now_s(node: Node) -> float:
    """The node's clock (sim time under /clock when use_sim_time) in seconds."""
    return node.get_clock().now().nanoseconds * 1e-9


def float64_field(values: Any) -> array.array:
    """``values`` (any shape) flattened as the ``array('d')`` a float64[] message field holds.

    Assigning a numpy array to such a field converts it element by element in Python (0.2 ms
    for 1,440 values here, 50x the cost of this copy); an ``array('d')`` is taken as it is.
    """
    return array.array("d", np.ascontiguousarray(values, dtype=np.float64).reshape(-1).tobytes())


def uint32_field(values: Any) -> array.array:
    """``values`` flattened as the ``array('I')`` a uint32[] message field holds (see float64_field).

    Raises ValueError for a value outside [0, 2^32)."""
    v = np.asarray(values).reshape(-1)
    if v.size and (v.min() < 0 or v.max() > np.iinfo(np.uint32).max):
        raise ValueError(f"uint32 field: values must lie in [0, 2^32), got {v.min()}..{v.max()}")
    return array.array("I", v.astype(np.uint32).tolist())  # (a few hundred indices: the list is cheap)
