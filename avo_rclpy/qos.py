"""The QoS profiles of the avo graph: keep-last with an explicit depth everywhere."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def qos(depth: int, reliable: bool = True, latched: bool = False) -> QoSProfile:
    """Keep-last ``depth``; reliable or best effort; transient local when ``latched``.

    A latched profile is reliable: a late subscriber gets the last ``depth`` messages.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE if reliable or latched else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def sensor_qos(depth: int) -> QoSProfile:
    """Best effort, volatile (rclpy's sensor-data profile with our depth)."""
    return qos(depth, reliable=False)


def reliable_qos(depth: int) -> QoSProfile:
    """Reliable, volatile: commands and events."""
    return qos(depth, reliable=True)


def latched_qos(depth: int) -> QoSProfile:
    """Reliable, transient local: a late subscriber gets the last ``depth`` messages."""
    return qos(depth, latched=True)
