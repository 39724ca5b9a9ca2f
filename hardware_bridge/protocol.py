"""Allegro hand V4 CAN protocol: pure encoding and decoding of frames, no I/O.

Wire format (HARDWARE.md): standard 11-bit identifiers ``(command << 2) | device_id``,
little-endian int16 payloads.

| command | direction | payload |
|---|---|---|
| 0x40 servo on, 0x41 servo off | host -> hand | none |
| 0x60 + f set torque of finger f | host -> hand | 4 x int16 PWM counts |
| 0x81 set periodic reporting | host -> hand | 3 x int16 periods in ms (position, IMU, temperature); 0 = off |
| 0x20 + f positions of finger f | hand -> host | 4 x int16, degrees = raw * 333.3 / 65536 |
| 0x30 IMU | hand -> host | 3 x int16 raw |
| 0x38 + f temperatures of finger f | hand -> host | 4 x int16 degrees Celsius |
| 0x80 hand info | hand -> host (on request) | u16 hw, u16 fw version, side 0 R / 1 L, i8 deg C, status |
| 0x88 serial number | hand -> host (remote request) | 8 ASCII bytes |

Status bits of the hand info: bit 0 servo on, bit 1 over-temperature, bit 2 internal
communication fault.

Every function here is deterministic and side-effect free, so the driver, the firmware
emulator and the tests share one definition of the wire format.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can
import numpy as np

N_FINGERS = 4
JOINTS_PER_FINGER = 4

CMD_SERVO_ON = 0x40
CMD_SERVO_OFF = 0x41
CMD_TORQUE = 0x60  # + finger
CMD_SET_PERIOD = 0x81
ID_POSITION = 0x20  # + finger
ID_IMU = 0x30
ID_TEMPERATURE = 0x38  # + finger
ID_HAND_INFO = 0x80
ID_SERIAL = 0x88

# degrees per raw position count
DEG_PER_COUNT = 333.3 / 65536.0
RAD_PER_COUNT = DEG_PER_COUNT * math.pi / 180.0
INT16_MIN, INT16_MAX = -32768, 32767

STATUS_SERVO_ON = 0x01
STATUS_OVER_TEMPERATURE = 0x02
STATUS_COMM_FAULT = 0x04


class ProtocolError(ValueError):
    """A frame does not follow the V4 protocol (unknown id, wrong length, bad argument)."""


def wire_id(command: int, device_id: int = 0) -> int:
    """11-bit identifier of ``command`` for hand ``device_id`` (0..3)."""
    if not 0 <= device_id <= 3:
        raise ProtocolError(f"device id {device_id} out of range 0..3 (it occupies the low two bits)")
    if not 0 <= command <= 0x1FF:
        raise ProtocolError(f"command 0x{command:x} does not fit the 9 high bits of an 11-bit id")
    return (command << 2) | device_id


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(command, device_id) of an 11-bit identifier."""
    return arbitration_id >> 2, arbitration_id & 0x3


def _check_finger(finger: int) -> None:
    if not 0 <= finger < N_FINGERS:
        raise ProtocolError(f"finger {finger} out of range 0..3 (index, middle, ring, thumb)")


def _pack4(values: np.ndarray) -> bytes:
    return struct.pack("<4h", *(int(v) for v in values))


def _frame(command: int, device_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=wire_id(command, device_id), is_extended_id=False, data=data)


# ----------------------------------------------------------------------------- conversions


def rad_to_counts(rad: np.ndarray) -> np.ndarray:
    """Joint angles (..., n) in rad -> int16 position counts (rounded, saturated)."""
    raw = np.rint(np.asarray(rad, dtype=np.float64) / RAD_PER_COUNT)
    return np.clip(raw, INT16_MIN, INT16_MAX).astype(np.int16)


def counts_to_rad(raw: np.ndarray) -> np.ndarray:
    """int16 position counts (..., n) -> joint angles in rad."""
    return np.asarray(raw, dtype=np.float64) * RAD_PER_COUNT


# ----------------------------------------------------------------------------- host -> hand


def servo_on(device_id: int = 0) -> can.Message:
    return _frame(CMD_SERVO_ON, device_id)


def servo_off(device_id: int = 0) -> can.Message:
    return _frame(CMD_SERVO_OFF, device_id)


def torque_frame(finger: int, pwm: np.ndarray, device_id: int = 0) -> can.Message:
    """Set the four motor PWMs of ``finger``; ``pwm`` (4,) must already be clamped int-valued counts."""
    _check_finger(finger)
    pwm = np.asarray(pwm)
    if pwm.shape != (JOINTS_PER_FINGER,):
        raise ProtocolError(f"torque frame needs 4 PWM values for finger {finger}, got shape {pwm.shape}")
    if not np.all(np.isfinite(pwm)) or np.any(pwm < INT16_MIN) or np.any(pwm > INT16_MAX):
        raise ProtocolError(f"PWM values {pwm.tolist()} are not finite int16 counts")
    return _frame(CMD_TORQUE + finger, device_id, _pack4(np.rint(pwm)))


def set_period_frame(position_ms: int, imu_ms: int = 0, temperature_ms: int = 0, device_id: int = 0):
    """Ask for periodic reports every ``*_ms`` milliseconds (0 switches a report off)."""
    for name, v in (("position", position_ms), ("imu", imu_ms), ("temperature", temperature_ms)):
        if not 0 <= int(v) <= INT16_MAX or int(v) != v:
            raise ProtocolError(f"{name} period {v!r} ms must be an integer in 0..{INT16_MAX}")
    data = struct.pack("<3h", int(position_ms), int(imu_ms), int(temperature_ms))
    return _frame(CMD_SET_PERIOD, device_id, data)


def remote_request(command: int, device_id: int = 0) -> can.Message:
    """Remote (RTR) frame asking the hand for ``ID_HAND_INFO`` or ``ID_SERIAL`` (or a position frame)."""
    return can.Message(arbitration_id=wire_id(command, device_id), is_extended_id=False, is_remote_frame=True)


# ----------------------------------------------------------------------------- hand -> host


def position_frame(finger: int, rad: np.ndarray, device_id: int = 0) -> can.Message:
    """Positions of ``finger``'s four joints (4,) in rad, as the hand reports them."""
    _check_finger(finger)
    rad = np.asarray(rad, dtype=np.float64)
    if rad.shape != (JOINTS_PER_FINGER,):
        raise ProtocolError(f"position frame needs 4 angles for finger {finger}, got shape {rad.shape}")
    return _frame(ID_POSITION + finger, device_id, _pack4(rad_to_counts(rad)))


def temperature_frame(finger: int, celsius: np.ndarray, device_id: int = 0) -> can.Message:
    _check_finger(finger)
    return _frame(ID_TEMPERATURE + finger, device_id, _pack4(np.rint(np.asarray(celsius))))


def imu_frame(raw: np.ndarray, device_id: int = 0) -> can.Message:
    return _frame(ID_IMU, device_id, struct.pack("<3h", *(int(v) for v in np.asarray(raw))))


@dataclass(frozen=True)
class HandInfo:
    hardware_version: int
    firmware_version: int
    right_hand: bool
    temperature_c: int
    servo_on: bool
    over_temperature: bool
    comm_fault: bool


def hand_info_frame(info: HandInfo, device_id: int = 0) -> can.Message:
    status = (
        (STATUS_SERVO_ON if info.servo_on else 0)
        | (STATUS_OVER_TEMPERATURE if info.over_temperature else 0)
        | (STATUS_COMM_FAULT if info.comm_fault else 0)
    )
    data = struct.pack(
        "<HHBbB",
        info.hardware_version,
        info.firmware_version,
        0 if info.right_hand else 1,
        info.temperature_c,
        status,
    )
    return _frame(ID_HAND_INFO, device_id, data)


def serial_frame(serial: str, device_id: int = 0) -> can.Message:
    raw = serial.encode("ascii")
    if len(raw) > 8:
        raise ProtocolError(f"serial number {serial!r} is longer than the 8 bytes of a CAN frame")
    return _frame(ID_SERIAL, device_id, raw.ljust(8, b"\0"))


# ----------------------------------------------------------------------------- decoding


@dataclass(frozen=True)
class Positions:
    finger: int
    rad: np.ndarray  # (4,)


@dataclass(frozen=True)
class Torques:
    finger: int
    pwm: np.ndarray  # (4,) int


@dataclass(frozen=True)
class Periods:
    position_ms: int
    imu_ms: int
    temperature_ms: int


@dataclass(frozen=True)
class Temperatures:
    finger: int
    celsius: np.ndarray  # (4,)


@dataclass(frozen=True)
class Imu:
    raw: np.ndarray  # (3,)


@dataclass(frozen=True)
class Serial:
    serial: str


@dataclass(frozen=True)
class ServoOn:
    pass


@dataclass(frozen=True)
class ServoOff:
    pass


@dataclass(frozen=True)
class Request:
    """A remote (RTR) frame: the sender asks for ``command``'s data."""

    command: int


Frame = Positions | Torques | Periods | Temperatures | Imu | HandInfo | Serial | ServoOn | ServoOff | Request


def _need(msg: can.Message, n: int, what: str) -> bytes:
    data = bytes(msg.data)
    if len(data) < n:
        wid = msg.arbitration_id
        raise ProtocolError(f"{what} frame 0x{wid:03x} has {len(data)} data bytes, expected {n}")
    return data[:n]


def decode(msg: can.Message) -> tuple[int, Frame]:
    """(device_id, decoded frame) of a V4 message; raises ProtocolError for anything else."""
    if msg.is_error_frame:
        raise ProtocolError("CAN error frame (bus error reported by the controller)")
    if msg.is_extended_id:
        raise ProtocolError(f"extended id 0x{msg.arbitration_id:x}: the V4 protocol uses standard ids only")
    cmd, dev = split_id(msg.arbitration_id)
    if msg.is_remote_frame:
        return dev, Request(cmd)
    if ID_POSITION <= cmd < ID_POSITION + N_FINGERS:
        raw = np.array(struct.unpack("<4h", _need(msg, 8, "position")), dtype=np.int16)
        return dev, Positions(cmd - ID_POSITION, counts_to_rad(raw))
    if CMD_TORQUE <= cmd < CMD_TORQUE + N_FINGERS:
        return dev, Torques(cmd - CMD_TORQUE, np.array(struct.unpack("<4h", _need(msg, 8, "torque"))))
    if ID_TEMPERATURE <= cmd < ID_TEMPERATURE + N_FINGERS:
        raw = struct.unpack("<4h", _need(msg, 8, "temperature"))
        return dev, Temperatures(cmd - ID_TEMPERATURE, np.array(raw, dtype=np.float64))
    if cmd == ID_IMU:
        return dev, Imu(np.array(struct.unpack("<3h", _need(msg, 6, "IMU"))))
    if cmd == CMD_SET_PERIOD:
        return dev, Periods(*struct.unpack("<3h", _need(msg, 6, "set-period")))
    if cmd == CMD_SERVO_ON:
        return dev, ServoOn()
    if cmd == CMD_SERVO_OFF:
        return dev, ServoOff()
    if cmd == ID_HAND_INFO:
        hw, fw, side, temp, status = struct.unpack("<HHBbB", _need(msg, 7, "hand-info"))
        return dev, HandInfo(
            hardware_version=hw,
            firmware_version=fw,
            right_hand=side == 0,
            temperature_c=temp,
            servo_on=bool(status & STATUS_SERVO_ON),
            over_temperature=bool(status & STATUS_OVER_TEMPERATURE),
            comm_fault=bool(status & STATUS_COMM_FAULT),
        )
    if cmd == ID_SERIAL:
        return dev, Serial(bytes(msg.data).rstrip(b"\0").decode("ascii", errors="replace"))
    raise ProtocolError(f"unknown V4 command 0x{cmd:02x} (wire id 0x{msg.arbitration_id:03x})")
