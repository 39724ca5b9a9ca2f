"""The hand's side of the V4 CAN wire, for the firmware emulator: written from the documentation
(docs/HARDWARE.md section 4, the V4 manual's protocol as the public drivers and a real hand's
capture show it), independently of :mod:`hardware_bridge.protocol`, which it must never import.

The driver decodes with ``protocol``; the emulator encodes with this module. A disagreement
between the two about the wire (an id, a length, a scale, a byte order) then shows up as a test
failure instead of being shared by both sides. ``tests/hardware/test_firmware_wire.py`` runs
both against frames of a real hand.

What the firmware sends (hand -> host), identifier ``(command << 2) | device``:

- positions of finger f: command 0x20 + f, 8 bytes: four little-endian signed 16-bit encoder
  counts, 65536 counts = 333.3 degrees;
- temperatures of finger f: command 0x38 + f, 4 bytes: one unsigned byte per joint, deg C;
- IMU: command 0x30, 6 bytes (three signed 16-bit values);
- hand info: command 0x80, 7 bytes: hardware version (u16 LE), firmware version (u16 LE), side
  (0 right, 1 left), palm temperature (u8, deg C), status byte;
- serial number: command 0x88, 8 ASCII bytes, zero padded.

What it understands (host -> hand): 0x40 servo on, 0x41 servo off, 0x60 + f four signed 16-bit
PWM values for finger f, 0x81 three unsigned 16-bit report periods in ms (position, IMU,
temperature), and remote requests of 0x80, 0x88, 0x20 + f, 0x38 + f.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

POSITION, IMU, TEMPERATURE, INFO, SERIAL = 0x20, 0x30, 0x38, 0x80, 0x88
SERVO_ON, SERVO_OFF, TORQUE, PERIOD = 0x40, 0x41, 0x60, 0x81
COUNTS_PER_DEGREE = 65536 / 333.3

# status byte: bit 0 servo on; bits 1-4 as the public V4 drivers name them (faults and flags)
STATUS_SERVO = 1 << 0


def _id(command: int, device: int) -> int:
    return command * 4 + device


def _le16(value: int) -> bytes:
    return (int(value) & 0xFFFF).to_bytes(2, "little")


def _signed16(lo: int, hi: int) -> int:
    v = lo | (hi << 8)
    return v - 0x10000 if v >= 0x8000 else v


def _msg(command: int, device: int, payload: bytes) -> can.Message:
    return can.Message(arbitration_id=_id(command, device), is_extended_id=False, data=payload)


def encoder_counts(radians: float) -> int:
    """A joint angle as the hand's encoder count: rounded to the nearest, saturated at 16 bits."""
    counts = round(math.degrees(radians) * COUNTS_PER_DEGREE)
    return max(-32768, min(32767, counts))


def positions(finger: int, radians: list[float] | tuple[float, ...], device: int = 0) -> can.Message:
    return _msg(POSITION + finger, device, b"".join(_le16(encoder_counts(r)) for r in radians))


def temperatures(finger: int, celsius: list[int] | tuple[int, ...], device: int = 0) -> can.Message:
    return _msg(TEMPERATURE + finger, device, bytes(max(0, min(255, int(c))) for c in celsius))


def imu(device: int = 0) -> can.Message:
    return _msg(IMU, device, bytes(6))


def hand_info(hw: int, fw: int, right: bool, palm_c: int, status: int, device: int = 0) -> can.Message:
    payload = _le16(hw) + _le16(fw) + bytes([0 if right else 1, max(0, min(255, palm_c)), status & 0xFF])
    return _msg(INFO, device, payload)


def serial(text: str, device: int = 0) -> can.Message:
    raw = text.encode("ascii")[:8]
    return _msg(SERIAL, device, raw + bytes(8 - len(raw)))


@dataclass(frozen=True)
class HostFrame:
    """A host -> hand frame as the firmware reads it."""

    kind: str  # "servo_on", "servo_off", "torque", "period", "request", "other"
    device: int
    finger: int = -1
    values: tuple[int, ...] = ()  # PWM counts (torque) or periods in ms (period)
    command: int = -1  # the requested command (request) or the unknown one (other)


def read_host_frame(msg: can.Message) -> HostFrame:
    """What a host frame asks of the hand; anything it does not understand is ``other``."""
    command, device = msg.arbitration_id >> 2, msg.arbitration_id & 3
    data = bytes(msg.data)
    if msg.is_error_frame or msg.is_extended_id:
        return HostFrame("other", device, command=command)
    if msg.is_remote_frame:
        return HostFrame("request", device, command=command)
    if command == SERVO_ON:
        return HostFrame("servo_on", device)
    if command == SERVO_OFF:
        return HostFrame("servo_off", device)
    if TORQUE <= command < TORQUE + 4 and len(data) == 8:
        pwm = tuple(_signed16(data[k], data[k + 1]) for k in range(0, 8, 2))
        return HostFrame("torque", device, finger=command - TORQUE, values=pwm)
    if command == PERIOD and len(data) >= 6:
        periods = tuple(data[k] | (data[k + 1] << 8) for k in range(0, 6, 2))
        return HostFrame("period", device, values=periods)
    return HostFrame("other", device, command=command)
