"""What the avo_ros nodes share beyond :mod:`avo_rclpy` (QoS profiles, ``run_node``): the
sim-time switch, the node clock in seconds, arrays for message fields and a publisher that
logs its matched readers."""

from __future__ import annotations

import array
from typing import Any

import numpy as np
from rclpy.event_handler import PublisherEventCallbacks, UnsupportedEventTypeError
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher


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


def logged_publisher(node: Node, msg_type: Any, topic: str, qos: Any) -> Publisher:
    """A publisher that logs every change of its matched readers (for commands, which are not
    latched: one sent before a reader is matched never reaches it; on the hardware: is the
    hand's driver listening?)."""
    log = node.get_logger()
    try:
        return node.create_publisher(
            msg_type,
            topic,
            qos,
            event_callbacks=PublisherEventCallbacks(
                matched=lambda status: log.info(f"{topic}: {status.current_count} matched subscriber(s)")
            ),
        )
    except UnsupportedEventTypeError:
        log.warning(f"this RMW has no matched events: {topic} readers are not logged")
        return node.create_publisher(msg_type, topic, qos)
