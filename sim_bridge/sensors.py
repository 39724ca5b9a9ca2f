"""Sensor emulation for the sim bridge, free of ROS: the hand driver's joint-state stream and
a Vicon bridge with rate, noise, latency and drop-outs. All times are simulated seconds.

The physics runs at ``dt`` (1/240 s); the hand driver publishes at 333 Hz. :class:`RateSampler`
yields the sample instants of a fixed-rate stream that fall in each physics step, and the
joint state at an instant is interpolated linearly between the two physics states around it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from avo_core.objects.rotations_np import quat_multiply, rotvec_to_quat


class RateSampler:
    """Instants ``k / rate`` (k = 1, 2, ...) of a fixed-rate stream, handed out as time advances."""

    def __init__(self, rate: float, start: float = 0.0, what: str = "sample rate") -> None:
        if not rate > 0:
            raise ValueError(f"{what} must be > 0 Hz, got {rate}")
        self.rate = float(rate)
        self._k = math.floor(start * self.rate + 1e-9) + 1

    @property
    def next_time(self) -> float:
        """The next instant to be handed out."""
        return self._k / self.rate

    def due(self, t: float) -> list[float]:
        """Instants not handed out yet that are <= ``t`` (a tiny tolerance absorbs float error)."""
        out = []
        while self._k / self.rate <= t + 1e-9:
            out.append(self._k / self.rate)
            self._k += 1
        return out


def interpolate(t0: float, x0: np.ndarray, t1: float, x1: np.ndarray, t: float) -> np.ndarray:
    """Linear interpolation of ``x`` between ``(t0, x0)`` and ``(t1, x1)`` at ``t`` (clamped)."""
    if t1 <= t0:
        return x1.copy()
    s = min(1.0, max(0.0, (t - t0) / (t1 - t0)))
    return x0 + s * (x1 - x0)


@dataclass
class MocapFrame:
    """A Vicon frame: captured at ``stamp``, to be published at ``publish_at``."""

    stamp: float
    publish_at: float
    position: np.ndarray
    quat: np.ndarray


class ViconEmulator:
    """Frames at ``rate`` with Gaussian position noise (m, per axis), rotation noise (rad, a
    random rotation vector with this std per axis, applied in the world frame), a fixed
    ``latency`` (s) between capture and publication (stamped at capture, like vicon_bridge)
    and independent drop-outs with probability ``dropout``: the frame is lost
    (``dropout_mode="skip"``, vicon_bridge) or published as an all-zero pose (``"zero"``, what
    the ros2-vicon-receiver sends for an occluded subject). Seeded: reproducible."""

    def __init__(
        self,
        rate: float,
        position_noise: float = 0.0,
        rotation_noise: float = 0.0,
        latency: float = 0.0,
        dropout: float = 0.0,
        seed: int = 0,
        start: float = 0.0,
        dropout_mode: str = "skip",
    ) -> None:
        if position_noise < 0 or rotation_noise < 0 or latency < 0:
            raise ValueError("vicon noise and latency must be >= 0")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"vicon dropout is a probability in [0, 1), got {dropout}")
        if dropout_mode not in ("skip", "zero"):
            raise ValueError(f"vicon dropout_mode must be 'skip' or 'zero', got {dropout_mode!r}")
        self.dropout_mode = dropout_mode
        self.sampler = RateSampler(rate, start)
        self.position_noise = float(position_noise)
        self.rotation_noise = float(rotation_noise)
        self.latency = float(latency)
        self.dropout = float(dropout)
        self.rng = np.random.default_rng(seed)
        self._queue: deque[MocapFrame] = deque()
        self.captured = 0
        self.dropped = 0

    def capture(self, t: float, position: np.ndarray, quat: np.ndarray) -> None:
        """Capture the frames due by ``t`` from the true pose (position (3,), quat xyzw (4,))."""
        for stamp in self.sampler.due(t):
            self.captured += 1
            if self.dropout > 0 and self.rng.random() < self.dropout:
                self.dropped += 1
                if self.dropout_mode == "zero":
                    self._queue.append(MocapFrame(stamp, stamp + self.latency, np.zeros(3), np.zeros(4)))
                continue
            pos = np.asarray(position, dtype=float).copy()
            q = np.asarray(quat, dtype=float).copy()
            if self.position_noise > 0:
                pos = pos + self.rng.normal(0.0, self.position_noise, 3)
            if self.rotation_noise > 0:
                q = quat_multiply(rotvec_to_quat(self.rng.normal(0.0, self.rotation_noise, 3)), q)
                q /= np.linalg.norm(q)
            self._queue.append(MocapFrame(stamp, stamp + self.latency, pos, q))

    def ready(self, t: float) -> list[MocapFrame]:
        """Frames whose publication time has come by ``t``, oldest first."""
        out = []
        while self._queue and self._queue[0].publish_at <= t + 1e-9:
            out.append(self._queue.popleft())
        return out
