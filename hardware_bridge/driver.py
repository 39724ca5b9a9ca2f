"""Allegro V4 control loop over python-can: PD to torque, command checks, watchdog, fault policy.

No ROS here: ``allegro_can.py`` wraps this in a node. One thread owns the bus. The loop is
paced by the hand: it runs once all four finger position frames of a report period have
arrived (333 Hz at 3 ms), never by a timer (which destabilised the bus in the classic driver).

Each cycle: positions -> low-pass filter -> finite-difference velocity -> target update
(homing ramp, watchdog) -> ``pwm = p (q* - q) + d (v* - v)`` -> per-joint PWM clamp -> four
torque frames. Published effort is the commanded torque ``pwm / pwm_per_nm`` (the V4 has no
torque sensing).

Commands (``command()``): refused, with the reason logged, when a name is unknown or repeated,
a value is NaN/inf, lengths differ, only efforts are given, or the servos are off. A target
beyond a joint limit or further than ``command.max_step`` from the measured position is clipped
(or, with ``command.out_of_range: refuse``, refused), naming the joints and amounts.

Watchdog: no command for ``command.watchdog_timeout`` -> hold the last target position with
zero target velocity; logged once, and again when commands return.

Fault policy (``fault`` section of hardware.yaml). A fault latches: the servos stay off until
``pdControl`` or ``home`` (nothing re-arms by itself, the start-up arm included):

- dropped / late frames (a period without a complete set; interval > ``late_ms``): hold,
  nothing is sent and the hand keeps its last torque; counted and logged.
- silent bus (no complete set for ``silent_ms``), a failed CAN read or write: ``on_silent``, either
  ``servo_off`` (zero torque, servo off; re-arm with pdControl/home) or ``hold`` (servos stay
  on with the last torque; PD resumes when reports return).
- no reports within ``STARTUP_TIMEOUT`` of start-up: fault, servos never switched on. The
  start-up arm (``driver.servo_on_at_start``) waits for ``driver.startup_settle_s`` of steady
  reports; while the servos are off a silent bus is a warning, not a fault (nothing is driven).
- hand-info status (polled every ``driver.info_poll_s``; bits in :mod:`hardware_bridge.protocol`): each
  named bit has an action in ``fault.status``: ``servo_off`` (fault), ``warn`` (logged when it
  appears and clears, WARN in the diagnostics) or ``report`` (shown in the diagnostics only).
  Bits 5-7 are logged once with the status value. Bit 0 (servo on) is checked against the
  driver's state: the hand reporting its servos off for ``servo_state_grace_s`` after the driver
  switched them on is a fault (a hand reset or power loss); on while the driver has them off,
  the servo-off frame is sent again.
- joint temperatures (``driver.temperature_period_ms``; one byte per joint): above
  ``fault.temperature_warn_c`` a warning, above ``fault.temperature_off_c`` servo off; a reading
  outside ``fault.temperature_valid_c`` is a broken sensor, reported and not acted on.
- stalled joint (at its PWM clamp, slower than ``stall_velocity``, for ``stall_time``):
  ``on_stall``, either ``relax`` (target backed off to ``relax_fraction`` of the clamp torque)
  or ``servo_off``.
- a frame that is not V4 protocol (unknown id, wrong length) or a bus error frame: counted per
  id, the first of each id logged with its bytes; the loop goes on.

Servo on is preceded by four zero-torque frames (the hand may hold the last torque it was
given). Published positions are clipped into the URDF's limits for the planner (a real hand's
joint reads a little beyond them); the PD acts on the measured ones; each joint logged once.

Every reaction is logged with its reason and recorded in ``events`` (kind, message); the
numbers are in :meth:`AllegroDriver.status` (the node's diagnostics).
"""

from __future__ import annotations

import faulthandler
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from avo_core.config import section
from avo_core.config.schema import Hardware as HardwareSettings
from avo_core.robots.command_policy import CommandResult, check_joint_command
from hardware_bridge import protocol as P
from hardware_bridge.joints import JOINT_NAMES, N_JOINTS, effort_limits, joint_limits
from hardware_bridge.rt import GcPolicy, PauseStats

_LOG = logging.getLogger("hardware_bridge.driver")
STARTUP_TIMEOUT = 1.0  # s without any complete position set after start: the hand is not there

OFF, ENABLED, FAULT = "off", "enabled", "fault"


@dataclass
class DriverState:
    """One control cycle's snapshot; arrays are (16,) in joint_0.0..joint_15.0 order."""

    stamp: float  # time.time() of the cycle
    cycle: int
    q: np.ndarray
    v: np.ndarray
    effort: np.ndarray  # commanded torque, Nm
    target: np.ndarray
    mode: str
    fault: str
    q_measured: np.ndarray | None = None  # as the hand reported them (q is clipped to the limits)


class AllegroDriver:
    """Drives one Allegro V4 hand on a python-can bus.

    ``cfg`` is the loaded config (section ``hardware`` is used). ``bus`` may be given (tests
    share a virtual bus with the emulator); otherwise it is opened from ``hardware.can``.
    A given bus is left open on ``stop()`` unless ``owns_bus``.
    ``on_cycle(state)`` is called from the bus thread after each control cycle.
    """

    def __init__(
        self,
        cfg: dict[str, Any],
        bus: can.BusABC | None = None,
        on_cycle: Callable[[DriverState], None] | None = None,
        log: Callable[[int, str], None] | None = None,
        owns_bus: bool = False,
    ) -> None:
        hw: HardwareSettings = section(cfg, "hardware")  # kinds and ranges checked by the schema
        drv, cmd, flt = hw.driver, hw.command, hw.fault
        self.device_id = hw.can.device_id
        self.period = drv.period_ms / 1000.0
        self.p = np.asarray(drv.p_gain, dtype=np.float64)
        self.d = np.asarray(drv.d_gain, dtype=np.float64)
        self.pwm_limit = np.asarray(drv.pwm_limit, dtype=np.float64)
        self.pwm_per_nm = drv.pwm_per_nm
        self.cutoff = drv.velocity_cutoff_hz
        self.home = np.asarray(drv.home, dtype=np.float64)
        self.home_speed = drv.home_speed
        self.servo_on_at_start = drv.servo_on_at_start
        self.startup_settle = drv.startup_settle_s
        self.max_step = cmd.max_step
        self.refuse_out_of_range = cmd.out_of_range == "refuse"
        self.watchdog_timeout = cmd.watchdog_timeout
        self.silent = flt.silent_ms / 1000.0
        self.hold_on_silent = flt.on_silent == "hold"
        self.stall_time = flt.stall_time
        self.stall_velocity = flt.stall_velocity
        self.servo_off_on_stall = flt.on_stall == "servo_off"
        self.relax_fraction = flt.relax_fraction
        self.late = flt.late_ms / 1000.0
        self.temperature_period_ms = drv.temperature_period_ms
        self.info_poll = drv.info_poll_s
        self.temp_warn = flt.temperature_warn_c
        self.temp_off = flt.temperature_off_c
        self.temp_valid = (flt.temperature_valid_c[0], flt.temperature_valid_c[1])
        status_cfg = dict(flt.status)
        unknown = sorted(set(status_cfg) - set(P.STATUS_BITS))
        missing = sorted(set(P.STATUS_BITS) - set(status_cfg))
        if unknown or missing:
            raise ValueError(
                f"hardware.fault.status names {unknown or 'no'} unknown and misses {missing or 'no'} bits; "
                f"the bits are {', '.join(P.STATUS_BITS)}"
            )
        self.status_actions: dict[str, str] = status_cfg
        self.servo_state_grace = flt.servo_state_grace_s
        self.gc_freeze = drv.gc_freeze
        self.gc_period = drv.gc_collect_period_s
        self.stall_dump = drv.stall_dump_ms / 1000.0
        self.lower, self.upper = joint_limits()
        if np.any(self.home < self.lower) or np.any(self.home > self.upper):
            raise ValueError("hardware.driver.home is outside the joint limits; fix the config")
        # A configuration may lower the clamps, never raise them above the hand's own.
        ceiling = effort_limits() * self.pwm_per_nm
        above = np.flatnonzero(self.pwm_limit > ceiling + 1e-6)
        if above.size:
            detail = ", ".join(f"{JOINT_NAMES[i]} {self.pwm_limit[i]:g} > {ceiling[i]:g}" for i in above)
            raise ValueError(
                f"hardware.driver.pwm_limit above the hand's clamps (URDF effort x pwm_per_nm): {detail}"
            )
        self._own_bus = bus is None or owns_bus
        if bus is None:
            bus = can.Bus(interface=hw.can.interface, channel=hw.can.channel, bitrate=hw.can.bitrate)
        self.bus = bus
        self.on_cycle = on_cycle
        self._log = log or (lambda level, msg: _LOG.log(level, msg))
        self.events: deque[tuple[float, str, str]] = deque(maxlen=500)

        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = False
        self.mode = OFF
        self.fault = ""
        self.hand_info: P.HandInfo | None = None
        self.serial: str | None = None
        self._startup_arm = self.servo_on_at_start  # armed once the reports are steady, unless cancelled
        self._steady = 0  # consecutive complete sets at most silent_ms / 2 apart (start-up arm)
        self._t_mode = -math.inf  # monotonic time of the last servo on / off sent
        self._status_seen = 0  # status bits already reported (warn / unknown), to log each once
        self._unknown_logged = 0
        self.temperatures = np.full(N_JOINTS, math.nan)  # deg C, joint_0.0..joint_15.0
        self._temp_state = np.zeros(N_JOINTS, dtype=np.int8)  # 0 ok, 1 warn, 2 off, -1 implausible
        self.warnings: dict[str, str] = {}  # current warnings by key (diagnostics)
        self.bad_frames: dict[int, int] = {}  # frames that are not V4 protocol, per wire id
        self.bus_errors = 0
        self.beyond_limits: dict[str, float] = {}  # joint -> the first measured value beyond a limit
        self.lib_cmd_count = 0
        self.lib_cmd_result = ""
        self.info_replies = 0
        # measurement
        self._raw = np.zeros(N_JOINTS)
        self._seen = np.zeros(4, dtype=bool)
        self._have_q = False
        self.q = np.zeros(N_JOINTS)
        self._qf = np.zeros(N_JOINTS)
        self.v = np.zeros(N_JOINTS)
        # control
        self.target = np.zeros(N_JOINTS)
        self.v_target = np.zeros(N_JOINTS)
        self._homing = False
        self.pwm = np.zeros(N_JOINTS)
        self._stall_since = np.full(N_JOINTS, math.nan)
        # timing
        self.cycles = 0
        self.cycle_times: deque[float] = deque(maxlen=2000)  # monotonic time of each cycle
        self.cycle_gaps = PauseStats()  # between complete position sets
        self.loop_gaps = PauseStats()  # between iterations of the loop
        self.late_cycles = 0
        self.dropouts = 0
        self._t_start = 0.0
        self._t_cycle = math.nan
        self._t_cmd = -math.inf
        self._watchdog_tripped = False
        self._holding_blind = False
        self._read_failed = False  # the interface's last read raised (reported once per outage)
        self._t_info = 0.0

    # ------------------------------------------------------------------ helpers

    def _event(self, level: int, kind: str, msg: str) -> None:
        self.events.append((time.monotonic(), kind, msg))
        self._log(level, f"[{kind}] {msg}")

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, timeout=self.period)
            return True
        except can.CanError as exc:
            self._on_fault(f"CAN write failed ({exc})", force_off=False)
            return False

    def _names(self, mask: np.ndarray) -> str:
        return ", ".join(JOINT_NAMES[i] for i in np.flatnonzero(mask))

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> AllegroDriver:
        """Ask for periodic positions and the hand's identity, then run the loop in a thread."""
        self._running = True
        self._t_start = time.monotonic()
        if self.gc_freeze:
            GcPolicy.acquire(self.gc_period)
        period_ms = int(round(self.period * 1000))
        self._send(P.set_period_frame(period_ms, 0, self.temperature_period_ms, self.device_id))
        self._send(P.remote_request(P.ID_HAND_INFO, self.device_id))
        self._send(P.remote_request(P.ID_SERIAL, self.device_id))
        self._t_info = self._t_start
        self._thread = threading.Thread(target=self._loop, name="allegro-can", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Zero torque, servos off (fingers go limp), stop reports, close the bus if we opened it."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        with self._lock:
            self._servo_off("driver stopped")
        try:
            self.bus.send(P.set_period_frame(0, 0, 0, self.device_id), timeout=self.period)
        except can.CanError:
            pass
        if self._own_bus:
            self.bus.shutdown()
        if self.gc_freeze and self._t_start:
            GcPolicy.release()
            self._t_start = 0.0

    def __enter__(self) -> AllegroDriver:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ operator interface

    def lib_cmd(self, word: str) -> CommandResult:
        """Classic lib_cmd words: ``pdControl`` (servo on, hold here), ``home``, ``off``."""
        with self._lock:
            res = self._lib_cmd(word.strip())
            self.lib_cmd_count += 1
            self.lib_cmd_result = f"{word.strip()}: {'ok' if res.accepted else 'refused'}: {res.message}"
            return res

    def _lib_cmd(self, word: str) -> CommandResult:
        if word == "off":
            self._startup_arm = False
            was, fault = self.mode, self.fault
            self._servo_off("lib_cmd off")
            if was == FAULT:  # still latched: only pdControl / home re-arm, and the reason stays shown
                self.mode, self.fault = FAULT, fault
                return CommandResult(True, f"servos off (fault latched: {fault})")
            return CommandResult(True, "servos off")
        if word in ("pdControl", "home"):
            if not self._have_q or self._reports_silent(time.monotonic()):
                msg = f"lib_cmd {word} refused: no fresh position reports from the hand"
                self._event(logging.WARNING, "refuse", msg)
                return CommandResult(False, msg)
            hot = self._temp_state >= 2
            if np.any(hot):
                msg = (
                    f"lib_cmd {word} refused: {self._names(hot)} above {self.temp_off:g} C "
                    f"(fault.temperature_off_c): let the hand cool down"
                )
                self._event(logging.WARNING, "refuse", msg)
                return CommandResult(False, msg)
            self._startup_arm = False
            self._arm(f"lib_cmd {word}")
            if self.mode != ENABLED:
                return CommandResult(False, f"lib_cmd {word} failed: {self.fault or 'servo-on not sent'}")
            self._homing = word == "home"
            return CommandResult(True, "homing" if self._homing else "holding current position")
        msg = f"lib_cmd {word!r} not supported; use one of: home, off, pdControl"
        self._event(logging.WARNING, "refuse", msg)
        return CommandResult(False, msg)

    def command(
        self,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float] = (),
        efforts: Sequence[float] = (),
    ) -> CommandResult:
        """Set position targets (and optional target velocities) of the named joints."""
        with self._lock:
            res = self._check_command(list(names), positions, velocities, efforts)
            if not res.accepted:
                self._event(logging.WARNING, "refuse", res.message)
            return res

    def _check_command(self, names, positions, velocities, efforts) -> CommandResult:
        res = check_joint_command(
            names, positions, velocities, efforts, self.q, self.lower, self.upper, self.max_step,
            self.refuse_out_of_range,
        )  # fmt: skip
        if not res.accepted:
            return res
        if self.mode != ENABLED:
            why = f"servos are {self.mode}" + (f" ({self.fault})" if self.fault else "")
            return CommandResult(False, f"joint_cmd refused: {why}; send pdControl on lib_cmd")
        if res.clipped:
            self._event(logging.WARNING, "clip", res.message)
        self.target[res.index] = res.position
        self.v_target[res.index] = res.velocity
        self._homing = False
        self._t_cmd = time.monotonic()
        if self._watchdog_tripped:
            self._event(logging.INFO, "watchdog", "joint_cmd stream resumed")
        self._watchdog_tripped = False
        return res

    def state(self) -> DriverState:
        with self._lock:
            return self._snapshot()

    def _snapshot(self) -> DriverState:
        return DriverState(
            stamp=time.time(),
            cycle=self.cycles,
            q=np.clip(self.q, self.lower, self.upper),
            v=self.v.copy(),
            effort=self.pwm / self.pwm_per_nm,
            target=self.target.copy(),
            mode=self.mode,
            fault=self.fault,
            q_measured=self.q.copy(),
        )

    def status(self) -> dict[str, Any]:
        """What the diagnostics show: mode, fault, the hand's report, warnings, counters, timing."""
        with self._lock:
            info = self.hand_info
            out: dict[str, Any] = {
                # "starting": off, and the start-up arm still waits for steady reports (no fault yet)
                "servos": "on" if self.mode == ENABLED else ("starting" if self._starting() else self.mode),
                "fault": self.fault,
                "warnings": dict(self.warnings),
                "serial": self.serial or "",
                "cycles": self.cycles,
                "late_cycles": self.late_cycles,
                "dropouts": self.dropouts,
                "bad_frames": sum(self.bad_frames.values()),
                "bus_errors": self.bus_errors,
                "beyond_limits": dict(self.beyond_limits),
                "lib_cmd_count": self.lib_cmd_count,
                "info_replies": self.info_replies,
                "lib_cmd_result": self.lib_cmd_result,
                "temperatures_c": self.temperatures.copy(),
            }
            gaps = {"cycle_gap": self.cycle_gaps.copy(), "loop_gap": self.loop_gaps.copy()}
            if info is not None:
                out["hand"] = {
                    "hardware_version": f"0x{info.hardware_version:04x}",
                    "firmware_version": f"0x{info.firmware_version:04x}",
                    "side": "right" if info.right_hand else "left",
                    "palm_temperature_c": info.temperature_c,
                    "status": f"0x{info.status:02x}",
                }
        out.update({k: g.summary_ms() for k, g in gaps.items()})  # outside the loop's lock
        return out

    def status_key(self) -> tuple:
        """Changes whenever the servo state, the fault, a warning or a lib_cmd result does."""
        with self._lock:
            return (
                self.mode,
                self._starting(),
                self.fault,
                tuple(sorted(self.warnings.items())),
                self.lib_cmd_count,
            )

    def _starting(self) -> bool:
        return self.mode == OFF and self._startup_arm

    # ------------------------------------------------------------------ mode changes (lock held)

    def _arm(self, reason: str) -> None:
        self.target = self.q.copy()
        self.v_target[:] = 0.0
        self._stall_since[:] = math.nan
        self._t_cmd = time.monotonic()
        self._watchdog_tripped = False
        self.pwm[:] = 0.0
        # zero torque first: the hand may still hold the last torque it was given before servo off
        for f in range(4):
            if not self._send(P.torque_frame(f, np.zeros(4), self.device_id)):
                return
        if self._send(P.servo_on(self.device_id)):
            self.mode, self.fault = ENABLED, ""
            self._t_mode = time.monotonic()
            self._holding_blind = False
            self._event(logging.INFO, "mode", f"servos on, holding measured position ({reason})")

    def _servo_off(self, reason: str) -> None:
        self.pwm[:] = 0.0
        self._homing = False
        try:
            for f in range(4):
                self.bus.send(P.torque_frame(f, np.zeros(4), self.device_id), timeout=self.period)
            self.bus.send(P.servo_off(self.device_id), timeout=self.period)
        except can.CanError as exc:
            reason += f"; servo-off frames could not be sent ({exc})"
        if self.mode != OFF or reason != "driver stopped":
            self._event(logging.WARNING, "mode", f"servos off: {reason}")
        self.mode = OFF
        self._t_mode = time.monotonic()

    def _on_fault(self, reason: str, force_off: bool) -> None:
        """Apply the fault policy (lock held); ``force_off`` ignores ``on_silent: hold``."""
        self._startup_arm = False  # a fault latches: the start-up arm is cancelled too
        if self.mode == FAULT or (self._holding_blind and not force_off):
            return
        if self.mode == ENABLED and self.hold_on_silent and not force_off:
            self._holding_blind = True
            self._event(logging.ERROR, "fault", f"{reason}: policy hold, servos stay on with the last torque")
            return
        self._servo_off(reason)  # best effort: on a dead bus the frames fail, which it notes
        self.mode, self.fault = FAULT, reason
        self._event(logging.ERROR, "fault", f"{reason}: servos off, send pdControl or home to re-arm")

    def _reports_silent(self, now: float) -> bool:
        return math.isnan(self._t_cycle) or now - self._t_cycle > self.silent

    # ------------------------------------------------------------------ the loop

    def _loop(self) -> None:
        t_iter = time.monotonic()
        try:
            self._loop_body(t_iter)
        finally:
            if self.stall_dump:
                faulthandler.cancel_dump_traceback_later()

    def _loop_body(self, t_iter: float) -> None:
        # driver.stall_dump_ms: faulthandler's watchdog is a C thread, so it prints every thread's
        # stack even while one of them holds the GIL (how the logging stall of rosnode.py was found).
        stall_dump = self.stall_dump
        while self._running:
            if stall_dump:
                faulthandler.dump_traceback_later(stall_dump, file=sys.stderr)
            try:
                msg = self.bus.recv(timeout=0.002)
            except can.CanError as exc:  # interface gone (USB adapter unplugged, link down)
                with self._lock:
                    reported = self.mode == FAULT or self._holding_blind  # _on_fault will say nothing
                    self._on_fault(f"CAN read failed ({exc})", force_off=False)
                    if reported and not self._read_failed:
                        # Another check was first (the bus fell silent while this thread still
                        # waited in recv): name the cause, once.
                        self._event(
                            logging.ERROR, "fault", f"CAN read failed ({exc}): the CAN interface is gone"
                        )
                    self._read_failed = True
                time.sleep(self.period)
                continue
            self._read_failed = False
            now = time.monotonic()
            self.loop_gaps.add(now - t_iter)
            t_iter = now
            publish: DriverState | None = None
            with self._lock:
                if msg is not None:
                    self._handle(msg)
                if self._seen.all():
                    self._seen[:] = False
                    prev = self._t_cycle
                    self._cycle(now)
                    if self._startup_arm:
                        self._startup_when_steady(now, prev)
                    publish = self._snapshot()
                self._supervise(now)
            if publish is not None and self.on_cycle is not None:
                self.on_cycle(publish)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.bus_errors += 1
            if self.bus_errors == 1 or self.bus_errors % 1000 == 0:
                self._event(
                    logging.WARNING,
                    "protocol",
                    f"CAN bus error frame #{self.bus_errors} (wrong bitrate, termination or wiring; "
                    "`avo can-check` says which)",
                )
            return
        try:
            dev, frame = P.decode(msg)
        except P.ProtocolError as exc:
            wid = msg.arbitration_id
            n = self.bad_frames.get(wid, 0) + 1
            self.bad_frames[wid] = n
            if n == 1 or n % 1000 == 0:
                self._event(logging.WARNING, "protocol", f"ignored frame #{n} of id 0x{wid:03x}: {exc}")
            return
        if dev != self.device_id:
            return
        if isinstance(frame, P.Positions):
            self._raw[4 * frame.finger : 4 * frame.finger + 4] = frame.rad
            self._seen[frame.finger] = True
        elif isinstance(frame, P.HandInfo):
            self.hand_info = frame
            self.info_replies += 1
            self._check_status(frame)
        elif isinstance(frame, P.Temperatures):
            self._check_temperatures(frame)
        elif isinstance(frame, P.Serial):
            self.serial = frame.serial

    def _warn(self, key: str, msg: str | None) -> None:
        """Set (``msg``) or clear (None) the warning ``key``; logged when it appears and when it clears."""
        if msg is None:
            if self.warnings.pop(key, None) is not None:
                self._event(logging.INFO, "status", f"{key} cleared")
            return
        new = key not in self.warnings
        self.warnings[key] = msg
        if new:
            self._event(logging.WARNING, "status", msg)

    def _check_status(self, info: P.HandInfo) -> None:
        status = info.status
        unknown = info.unknown_bits & ~self._unknown_logged
        if unknown:
            self._unknown_logged |= unknown
            self._event(
                logging.WARNING,
                "status",
                f"hand status 0x{status:02x} has bits unknown to this driver (0x{unknown:02x}); ignored",
            )
        for key, bit in P.STATUS_BITS.items():
            action, on = self.status_actions[key], bool(status & bit)
            what = f"hand status 0x{status:02x}: bit {bit.bit_length() - 1} ({key.replace('_', ' ')})"
            if action == "servo_off":
                if on:
                    self._on_fault(what, force_off=True)
            elif action == "warn":
                self._warn(key, f"{what} set" if on else None)
        since = time.monotonic() - self._t_mode
        if self.mode == ENABLED and not info.servo_on and since > self.servo_state_grace:
            self._on_fault(
                f"hand status 0x{status:02x}: the hand reports its servos off {since:.1f} s after servo on "
                "(hand reset, power loss or a stop on the hand's side)",
                force_off=True,
            )
        elif self.mode != ENABLED and info.servo_on and since > self.servo_state_grace:
            self._event(
                logging.WARNING,
                "status",
                f"hand status 0x{status:02x}: the hand reports its servos on while this driver has them "
                f"{self.mode}; servo off sent again",
            )
            self._t_mode = time.monotonic()
            try:
                self.bus.send(P.servo_off(self.device_id), timeout=self.period)
            except can.CanError:
                pass

    def _check_temperatures(self, frame: P.Temperatures) -> None:
        j = slice(4 * frame.finger, 4 * frame.finger + 4)
        self.temperatures[j] = frame.celsius
        lo, hi = self.temp_valid
        for k, c in zip(range(j.start, j.stop), frame.celsius, strict=True):
            state = -1 if not lo <= c <= hi else 2 if c > self.temp_off else 1 if c > self.temp_warn else 0
            if state == self._temp_state[k]:
                continue
            self._temp_state[k] = state
            name = JOINT_NAMES[k]
            if state == -1:
                self._warn(
                    f"temperature {name}",
                    f"{name} temperature reads {c:.0f} C, outside {lo:g}..{hi:g} C: a broken sensor, ignored",
                )
            elif state == 2:
                self._warn(f"temperature {name}", f"{name} at {c:.0f} C > {self.temp_off:g} C")
                self._on_fault(
                    f"{name} at {c:.0f} C, above fault.temperature_off_c {self.temp_off:g} C", True
                )
            elif state == 1:
                self._warn(f"temperature {name}", f"{name} at {c:.0f} C > {self.temp_warn:g} C (warning)")
            else:
                self._warn(f"temperature {name}", None)

    def _startup_when_steady(self, now: float, prev: float) -> None:
        """The start-up arm, once the reports came steadily for ``driver.startup_settle_s``: the
        process's own start (rclpy, discovery, the first spins) pauses it most on a loaded machine."""
        self._steady = self._steady + 1 if now - prev <= 0.5 * self.silent else 0
        if self._steady * self.period >= self.startup_settle:
            self._startup_arm = False
            self._arm(f"start-up, after {self._steady} steady position sets")

    def _supervise(self, now: float) -> None:
        if now - self._t_info > self.info_poll:
            self._t_info = now
            self._send(P.remote_request(P.ID_HAND_INFO, self.device_id))
        if math.isnan(self._t_cycle):
            if now - self._t_start > STARTUP_TIMEOUT and self.mode != FAULT:
                self._on_fault(f"no position reports within {STARTUP_TIMEOUT} s of start-up", force_off=True)
            return
        if now - self._t_cycle > self.silent:
            gap_ms = 1000 * (now - self._t_cycle)
            if self.mode == OFF:  # nothing is driven: nothing to stop; shown, and pdControl waits for reports
                self._warn("silent", f"silent bus: no complete position set for {gap_ms:.0f} ms (servos off)")
                self._steady = 0
            else:
                self._on_fault(f"silent bus: no complete position set for {gap_ms:.1f} ms", force_off=False)

    def _cycle(self, now: float) -> None:
        q = self._raw.copy()
        if not self._have_q:
            self._qf[:] = q
            self._have_q = True
            dt = self.period
        else:
            dt = float(np.clip(now - self._t_cycle, 0.5 * self.period, 5.0 * self.period))
            gap = now - self._t_cycle
            self.cycle_gaps.add(gap)
            if gap > self.late:
                self.late_cycles += 1
                self.dropouts += int(gap / self.period + 0.5) - 1
                if self.late_cycles <= 10 or self.late_cycles % 100 == 0:
                    self._event(logging.WARNING, "late", f"position set {1000 * gap:.1f} ms after the last")
        if "silent" in self.warnings:
            self._warn("silent", None)
        if self._holding_blind:
            self._holding_blind = False
            gap_ms = 1000 * (now - self._t_cycle)
            self._event(logging.WARNING, "fault", f"position reports back after {gap_ms:.1f} ms")
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.cutoff * dt)
        qf = self._qf + alpha * (q - self._qf)
        self.v = (qf - self._qf) / dt
        self._qf = qf
        self.q = q
        out = (q < self.lower) | (q > self.upper)
        if np.any(out):
            self._note_beyond_limits(out, q)
        self._t_cycle = now
        self.cycles += 1
        self.cycle_times.append(now)
        if self.mode != ENABLED:
            return
        if now - self._t_cmd > self.watchdog_timeout and not self._watchdog_tripped:
            self._watchdog_tripped = True
            self.v_target[:] = 0.0
            self._event(
                logging.WARNING,
                "watchdog",
                f"no joint_cmd for {self.watchdog_timeout} s: holding the last target, target velocity 0",
            )
        if self._homing:
            step = self.home_speed * dt
            self.target += np.clip(self.home - self.target, -step, step)
            if np.allclose(self.target, self.home):
                self._homing = False
        elif np.any(self.v_target):  # velocity feed-forward: the target moves, on a leash
            lo = np.maximum(self.lower, q - self.max_step)
            hi = np.minimum(self.upper, q + self.max_step)
            self.target = np.clip(self.target + self.v_target * dt, lo, hi)
        pwm = self.p * (self.target - q) + self.d * (self.v_target - self.v)
        pwm = np.clip(pwm, -self.pwm_limit, self.pwm_limit)
        self._check_stall(now, pwm)
        if self.mode != ENABLED:
            return
        self.pwm = np.rint(pwm)
        for f in range(4):
            if not self._send(P.torque_frame(f, self.pwm[4 * f : 4 * f + 4], self.device_id)):
                return

    def _note_beyond_limits(self, out: np.ndarray, q: np.ndarray) -> None:
        for i in np.flatnonzero(out):
            name = JOINT_NAMES[i]
            if name in self.beyond_limits:
                continue
            self.beyond_limits[name] = float(q[i])
            side, lim = (
                ("below its lower", self.lower[i])
                if q[i] < self.lower[i]
                else ("above its upper", self.upper[i])
            )
            self._event(
                logging.WARNING,
                "limits",
                f"{name} measured {q[i]:.3f} rad, {side} URDF limit {lim:.3f}: published clipped at the "
                "limit (the planner's state); the PD acts on the measured position (logged once)",
            )

    def _check_stall(self, now: float, pwm: np.ndarray) -> None:
        stalled = (np.abs(pwm) >= self.pwm_limit) & (np.abs(self.v) < self.stall_velocity)
        self._stall_since[~stalled] = math.nan
        self._stall_since[stalled & np.isnan(self._stall_since)] = now
        over = stalled & (now - self._stall_since >= self.stall_time)
        if not np.any(over):
            return
        names = self._names(over)
        reason = f"{names} at the PWM clamp without moving for {self.stall_time} s (stalled or stuck)"
        if self.servo_off_on_stall:
            self._on_fault(reason, force_off=True)
        else:
            # back the target off so that the joint pushes with relax_fraction of its clamp: a
            # squeezing grasp keeps (part of) its force, a blocked motor stops drawing stall current
            err = self.target[over] - self.q[over]
            p = np.maximum(self.p[over], 1e-9)
            offset = np.sign(err) * np.minimum(np.abs(err), self.relax_fraction * self.pwm_limit[over] / p)
            self.target[over] = self.q[over] + offset
            self.v_target[over] = 0.0
            pwm[over] = np.clip(self.p[over] * offset - self.d[over] * self.v[over], -self.pwm_limit[over],
                                self.pwm_limit[over])  # fmt: skip
            self._stall_since[over] = math.nan
            self._event(
                logging.ERROR,
                "stall",
                f"{reason}: target backed off to {self.relax_fraction:.0%} of the clamp torque",
            )
