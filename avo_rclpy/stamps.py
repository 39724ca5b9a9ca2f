"""Message stamps from seconds."""

from __future__ import annotations

from builtin_interfaces.msg import Time


def to_time(t: float) -> Time:
    """``builtin_interfaces/Time`` of ``t`` seconds (nanoseconds rounded, never 1e9)."""
    sec = int(t)
    return Time(sec=sec, nanosec=min(999_999_999, round((t - sec) * 1e9)))
