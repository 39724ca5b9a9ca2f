"""Allegro hand V4 CAN protocol, the host's side: encoding of host -> hand frames and decoding
of everything on the bus. Pure functions, no I/O.

Wire format (docs/HARDWARE.md section 4; the V4 manual's CAN protocol page, read through the public drivers:
simlabrobotics allegro_hand_ros_v4 / allegro_hand_linux_v4, Wonik's allegro_hand_ros2 v4 SDK and
a public python-can V4 driver that carries a capture of a real hand, hardware 0x0402, firmware
0x0406): standard 11-bit identifiers ``(command << 2) | device_id``, little-endian payloads.

| command | direction | payload (DLC) |
|---|---|---|
| 0x40 servo on, 0x41 servo off | host -> hand | none (0) |
| 0x60 + f set torque of finger f | host -> hand | 4 x int16 PWM counts (8) |
| 0x81 set periodic reporting | host -> hand | 3 x uint16 ms: position, IMU, temperature; 0 = off (6 or 8) |
| 0x20 + f positions of finger f | hand -> host | 4 x int16, degrees = raw * 333.3 / 65536 (8) |
| 0x30 IMU | hand -> host | 3 x int16 raw (6) |
| 0x38 + f temperatures of finger f | hand -> host | 4 x uint8 degrees Celsius, one per joint (4) |
| 0x80 hand info | hand -> host (request) | u16 hw, u16 fw, u8 side 0 R / 1 L, u8 palm C, u8 status (7) |
| 0x88 serial number | hand -> host (remote request) | up to 8 ASCII bytes |

A frame of a known id with another length is a :class:`ProtocolError` naming the id, the length
and the bytes; so is an unknown id.

Status byte of the hand info, as the public sources read it (a real hand reports 0x05 while it
runs normally: bits 0 and 2):

| bit | allegro_hand_linux_v4, Wonik SDK | public python driver | this driver |
|---|---|---|---|
| 0 | servo on | motor on | servo state (checked against ours) |
| 1 | high-temperature fault | joint temperature fault | ``fault.status.joint_over_temperature`` |
| 2 | internal communication fault | joint temperature throttle | ``fault.status.temperature_throttle`` |
| 3 | (reserved) | joint communication fault | ``fault.status.joint_communication_fault`` |
| 4 | (reserved) | palm temperature fault | ``fault.status.palm_over_temperature`` |
| 5-7 | reserved | - | unknown: logged once with the value |

The hand's side of the wire (the frames the firmware sends) is encoded independently by the
emulator (:mod:`hardware_bridge.firmware_wire`), which never imports this module, so the two can
disagree in a test.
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
STATUS_JOINT_OVER_TEMPERATURE = 0x02
STATUS_TEMPERATURE_THROTTLE = 0x04
STATUS_JOINT_COMM_FAULT = 0x08
STATUS_PALM_OVER_TEMPERATURE = 0x10
# The status bits the policy knows by name (config key, bit): fault.status.<key> in hardware.yaml.
STATUS_BITS: dict[str, int] = {
    "joint_over_temperature": STATUS_JOINT_OVER_TEMPERATURE,
    "temperature_throttle": STATUS_TEMPERATURE_THROTTLE,
    "joint_communication_fault": STATUS_JOINT_COMM_FAULT,
    "palm_over_temperature": STATUS_PALM_OVER_TEMPERATURE,
}
KNOWN_STATUS = STATUS_SERVO_ON | sum(STATUS_BITS.values())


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
    """Set the four motor PWMs of ``finger``; ``pwm`` (4,) must already be clamped int-valued counts.

    (Sent four times a cycle, 1,333 times a second: checked and packed in a few array operations.)
    """
    _check_finger(finger)
    pwm = np.asarray(pwm, dtype=np.float64)
    if pwm.shape != (JOINTS_PER_FINGER,):
        raise ProtocolError(f"torque frame needs 4 PWM values for finger {finger}, got shape {pwm.shape}")
    if not (INT16_MIN <= pwm.min() and pwm.max() <= INT16_MAX):  # NaN fails both comparisons
        raise ProtocolError(f"PWM values {pwm.tolist()} are not finite int16 counts")
    if not 0 <= device_id <= 3:
        raise ProtocolError(f"device id {device_id} out of range 0..3 (it occupies the low two bits)")
    data = np.rint(pwm).astype("<i2").tobytes()
    wid = ((CMD_TORQUE + finger) << 2) | device_id
    return can.Message(arbitration_id=wid, is_extended_id=False, data=data)


def set_period_frame(position_ms: int, imu_ms: int = 0, temperature_ms: int = 0, device_id: int = 0):
    """Ask for periodic reports every ``*_ms`` milliseconds (0 switches a report off)."""
    for name, v in (("position", position_ms), ("imu", imu_ms), ("temperature", temperature_ms)):
        if not 0 <= int(v) <= 0xFFFF or int(v) != v:
            raise ProtocolError(f"{name} period {v!r} ms must be an integer in 0..65535")
    data = struct.pack("<3H", int(position_ms), int(imu_ms), int(temperature_ms))
    return _frame(CMD_SET_PERIOD, device_id, data)


def remote_request(command: int, device_id: int = 0) -> can.Message:
    """Remote (RTR) frame asking the hand for ``ID_HAND_INFO`` or ``ID_SERIAL`` (or a position frame)."""
    return can.Message(arbitration_id=wire_id(command, device_id), is_extended_id=False, is_remote_frame=True)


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
class HandInfo:
    hardware_version: int
    firmware_version: int
    right_hand: bool
    temperature_c: int  # palm (main board), deg C
    status: int  # the raw status byte; see the table in the module docstring

    @property
    def servo_on(self) -> bool:
        return bool(self.status & STATUS_SERVO_ON)

    def bit(self, key: str) -> bool:
        """Whether the status bit named ``key`` (a key of :data:`STATUS_BITS`) is set."""
        return bool(self.status & STATUS_BITS[key])

    @property
    def unknown_bits(self) -> int:
        return self.status & ~KNOWN_STATUS & 0xFF


@dataclass(frozen=True)
class Temperatures:
    finger: int
    celsius: np.ndarray  # (4,) deg C as the hand sends them (0..255; see driver temperature checks)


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


def frame_text(msg: can.Message) -> str:
    """``0E0 [4] 2B 2A 29 25``: a frame as candump prints it (id, length, bytes)."""
    if msg.is_remote_frame:
        return f"{msg.arbitration_id:03X} [{msg.dlc}] remote request"
    return f"{msg.arbitration_id:03X} [{len(msg.data)}] " + " ".join(f"{b:02X}" for b in bytes(msg.data))


def _need(msg: can.Message, sizes: tuple[int, ...], what: str) -> bytes:
    data = bytes(msg.data)
    if len(data) not in sizes:
        want = " or ".join(str(n) for n in sizes)
        raise ProtocolError(f"{what} frame with {len(data)} data bytes, expected {want}: {frame_text(msg)}")
    return data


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
        raw = np.array(struct.unpack("<4h", _need(msg, (8,), "position")), dtype=np.int16)
        return dev, Positions(cmd - ID_POSITION, counts_to_rad(raw))
    if CMD_TORQUE <= cmd < CMD_TORQUE + N_FINGERS:
        return dev, Torques(cmd - CMD_TORQUE, np.array(struct.unpack("<4h", _need(msg, (8,), "torque"))))
    if ID_TEMPERATURE <= cmd < ID_TEMPERATURE + N_FINGERS:
        raw = struct.unpack("<4B", _need(msg, (4,), "temperature"))
        return dev, Temperatures(cmd - ID_TEMPERATURE, np.array(raw, dtype=np.float64))
    if cmd == ID_IMU:
        return dev, Imu(np.array(struct.unpack("<3h", _need(msg, (6,), "IMU"))))
    if cmd == CMD_SET_PERIOD:
        return dev, Periods(*struct.unpack("<3H", _need(msg, (6, 8), "set-period")[:6]))
    if cmd == CMD_SERVO_ON:
        return dev, ServoOn()
    if cmd == CMD_SERVO_OFF:
        return dev, ServoOff()
    if cmd == ID_HAND_INFO:
        hw, fw, side, temp, status = struct.unpack("<HHBBB", _need(msg, (7,), "hand-info"))
        return dev, HandInfo(hw, fw, side == 0, temp, status)
    if cmd == ID_SERIAL:
        if len(msg.data) > 8:
            raise ProtocolError(f"serial frame with {len(msg.data)} data bytes: {frame_text(msg)}")
        return dev, Serial(bytes(msg.data).rstrip(b"\0").decode("ascii", errors="replace"))
    raise ProtocolError(f"unknown V4 command 0x{cmd:02x}: {frame_text(msg)}")
