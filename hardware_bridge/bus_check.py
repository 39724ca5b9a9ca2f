"""Read-only check of an Allegro V4 on a CAN bus: identity, status, report rate, position sanity.

Never switches the servos on and never sends torque. It listens passively first; if another
host is already sending torque frames (a driver is running) it reports that and does not touch
the hand's reporting period. Otherwise it asks for positions every ``driver.period_ms``, the
hand info and serial number, measures for ``duration`` seconds and switches reporting off again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.joints import JOINT_NAMES, N_JOINTS, joint_limits

PASSIVE_LISTEN = 0.1  # s of listening before sending anything


@dataclass
class BusReport:
    hand_info: P.HandInfo | None = None
    serial: str | None = None
    other_controller: bool = False
    position_sets: int = 0
    rate_hz: float = 0.0
    max_gap_ms: float = 0.0
    frames_per_finger: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    undecodable: int = 0
    q_last: np.ndarray | None = None
    out_of_limits: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = []
        if self.hand_info is not None:
            h = self.hand_info
            out.append(
                f"hand: {'right' if h.right_hand else 'left'}, hardware 0x{h.hardware_version:04x}, "
                f"firmware 0x{h.firmware_version:04x}, {h.temperature_c} C, "
                f"servo {'on' if h.servo_on else 'off'}"
            )
        out.append(f"serial: {self.serial if self.serial is not None else '(no answer)'}")
        out.append(
            f"position sets: {self.position_sets} at {self.rate_hz:.1f} Hz, "
            f"longest gap {self.max_gap_ms:.1f} ms, "
            f"frames per finger {self.frames_per_finger}"
        )
        if self.q_last is not None:
            out.append("last positions (rad): " + " ".join(f"{x:+.3f}" for x in self.q_last))
        out += [f"PROBLEM: {p}" for p in self.problems]
        out.append("OK" if self.ok else f"{len(self.problems)} problem(s)")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems


def check_bus(bus: can.BusABC, cfg: dict[str, Any], duration: float, limit_margin: float = 0.05) -> BusReport:
    """Run the check on an open bus; see the module docstring."""
    hw = cfg["hardware"]
    dev = int(hw["can"]["device_id"])
    period_ms = int(hw["driver"]["period_ms"])
    lower, upper = joint_limits()
    rep = BusReport()
    q = np.full(N_JOINTS, np.nan)
    seen = np.zeros(4, dtype=bool)
    set_times: list[float] = []

    def handle(msg: can.Message, now: float) -> None:
        try:
            d, frame = P.decode(msg)
        except P.ProtocolError:
            rep.undecodable += 1
            return
        if d != dev:
            return
        if isinstance(frame, P.Torques):
            rep.other_controller = True
        elif isinstance(frame, P.Positions):
            q[4 * frame.finger : 4 * frame.finger + 4] = frame.rad
            rep.frames_per_finger[frame.finger] += 1
            seen[frame.finger] = True
            if seen.all():
                seen[:] = False
                set_times.append(now)
        elif isinstance(frame, P.HandInfo):
            rep.hand_info = frame
        elif isinstance(frame, P.Serial):
            rep.serial = frame.serial

    def listen(seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = bus.recv(timeout=min(left, 0.01))
            if msg is not None:
                handle(msg, time.monotonic())

    listen(PASSIVE_LISTEN)
    if rep.other_controller:
        rep.problems.append("another host is sending torque frames: a driver is running; stop it first")
        return rep
    set_times.clear()
    bus.send(P.set_period_frame(period_ms, 0, 0, dev))
    bus.send(P.remote_request(P.ID_HAND_INFO, dev))
    bus.send(P.remote_request(P.ID_SERIAL, dev))
    listen(duration)
    bus.send(P.set_period_frame(0, 0, 0, dev))

    rep.position_sets = len(set_times)
    if len(set_times) >= 2:
        t = np.asarray(set_times)
        rep.rate_hz = (len(t) - 1) / (t[-1] - t[0])
        rep.max_gap_ms = 1000.0 * float(np.max(np.diff(t)))
    expected = 1000.0 / period_ms
    if rep.hand_info is None:
        rep.problems.append(
            "no answer to the hand-info request (wrong bus, bitrate or device id, or hand off)"
        )
    else:
        if rep.hand_info.over_temperature:
            rep.problems.append("hand reports over-temperature")
        if rep.hand_info.comm_fault:
            rep.problems.append("hand reports an internal communication fault")
    if rep.position_sets < 2:
        rep.problems.append(f"no periodic position reports after asking for them every {period_ms} ms")
    elif abs(rep.rate_hz - expected) > 0.05 * expected:
        rep.problems.append(f"position reports at {rep.rate_hz:.1f} Hz, expected {expected:.1f} Hz +- 5%")
    if np.all(np.isfinite(q)):
        rep.q_last = q.copy()
        bad = (q < lower - limit_margin) | (q > upper + limit_margin)
        rep.out_of_limits = [JOINT_NAMES[i] for i in np.flatnonzero(bad)]
        if rep.out_of_limits:
            rep.problems.append(
                f"positions beyond the joint limits (+- {limit_margin} rad) for {rep.out_of_limits}: "
                "check the encoder offsets / joint calibration"
            )
    if rep.undecodable:
        rep.problems.append(f"{rep.undecodable} frames that are not V4 protocol frames")
    return rep
