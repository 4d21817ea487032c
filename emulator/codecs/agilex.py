"""AgileX protocol V2 CAN frames (Scout 2.0 / Scout Mini base): encode and decode, nothing else.

Used by both ends of usb0: the safe VM's base driver (``safe_vm.rover.base_driver``)
and the world's emulated base (``plants.rover.base_can``).  Every layout, scale,
signedness and range below is from reference/agilex_scout_can.md (section 3,
"Byte layouts"; section numbers in comments refer to that file), which follows the
vendor SDK (``agilex_msg_parser_v2.c``) where it and the manual differ.

Conventions:

* All multi-byte fields are Motorola / big-endian, signed fields two's complement
  (section 1).  No checksum in V2 (section 1).
* Frames are classic CAN, standard 11-bit identifiers.  ``encode`` always produces
  8 data bytes with every reserved byte zero (the SDK sends DLC 8 even where the
  manual says DLC 1, and its decoder ignores the length: appendix).
* Physical values are SI (m, m/s, rad, rad/s, V, A, degC), except motor speed (RPM)
  and encoder position (pulses), as on the wire.  Decoding computes ``raw * scale``
  exactly as cantools does with config/dbc/agilex_scout_v2.dbc, so both give the
  same floats.  Encoding rounds to the nearest step (the SDK truncates toward zero,
  ``(int16)(v * 1000)``; the difference is below one step, 1 mm/s).
* Out-of-range values are refused with ``FrameError`` (never wrapped, unlike the SDK
  where 40 m/s wraps to -25536): clamp before encoding.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, Callable, Union

from ..errors import SimplexError

# -- identifiers (section 2) ------------------------------------------------------
MOTION_COMMAND_ID = 0x111
SYSTEM_STATE_ID = 0x211
MOTION_STATE_ID = 0x221
RC_STATE_ID = 0x241  # RC state; counts for protocol detection (section 1; the Python SDK pyagxrobots needs it)
ACTUATOR_HS_BASE_ID = 0x251  # 0x251..0x254: actuator 1..4 high-speed state
ACTUATOR_LS_BASE_ID = 0x261  # 0x261..0x264: actuator 1..4 low-speed state
ODOMETRY_ID = 0x311
CONTROL_MODE_ID = 0x421
ERROR_CLEAR_ID = 0x441
V1_SYSTEM_STATE_ID = 0x151  # protocol V1 state feedback; seeing it means V1 (section 1)

ACTUATOR_COUNT = 4
DLC = 8

# Scales (section 3); decode is raw * scale.
VELOCITY_SCALE = 0.001  # m/s per LSB and rad/s per LSB (0x111, 0x221)
ANGLE_SCALE = 0.001  # rad per LSB (steering angle)
VOLTAGE_SCALE = 0.1  # V per LSB (0x211 battery, 0x261 driver voltage)
CURRENT_SCALE = 0.1  # A per LSB (0x251 motor current)
ODOMETRY_SCALE = 0.001  # m per LSB (0x311 is int32 mm)

INT8 = (-(1 << 7), (1 << 7) - 1)
UINT8 = (0, (1 << 8) - 1)
INT16 = (-(1 << 15), (1 << 15) - 1)
UINT16 = (0, (1 << 16) - 1)
INT32 = (-(1 << 31), (1 << 31) - 1)


class FrameError(SimplexError, ValueError):
    """A frame cannot be encoded (value out of range) or decoded (unknown id, short or invalid data)."""


class ControlMode(IntEnum):
    """0x211 byte 1 and 0x421 byte 0 (section 3).  REMOTE_CONTROL is reported, never selectable by 0x421."""

    STANDBY = 0x00
    CAN_COMMAND = 0x01
    UART = 0x02
    REMOTE_CONTROL = 0x03


class VehicleState(IntEnum):
    """0x211 byte 0 (section 3)."""

    NORMAL = 0x00
    EMERGENCY_STOP = 0x01
    EXCEPTION = 0x02


class ErrorCode(IntFlag):
    """0x211 error code, the 16-bit big-endian value at bytes 4-5 as the SDK reads it (section 3).

    The Scout 2.0 manual v1.3.0 puts the battery/RC flags in byte 4 instead; we
    follow the SDK, since the vendor SDK is the client this base must satisfy.
    """

    BATTERY_FAULT = 0x0001
    BATTERY_WARNING = 0x0002
    RC_SIGNAL_LOSS = 0x0004
    MOTOR1_COMM = 0x0008
    MOTOR2_COMM = 0x0010
    MOTOR3_COMM = 0x0020
    MOTOR4_COMM = 0x0040
    STEERING_ENCODER = 0x0080
    MOTOR_DRIVER = 0x0100
    HOST_COMM = 0x0200  # high-level (host) communication: the 500 ms command timeout


ERROR_CODE_DEFINED = 0x03FF  # bits 10-15 are undefined


def motor_comm_error(actuator: int) -> ErrorCode:
    """The ErrorCode bit of actuator 1..4's communication fault."""
    _check_actuator(actuator)
    return ErrorCode(ErrorCode.MOTOR1_COMM << (actuator - 1))


class DriverState(IntFlag):
    """0x261-0x264 byte 5, motor driver state bits (SDK ``DRIVER_STATE_*``, section 3)."""

    INPUT_VOLTAGE_LOW = 0x01
    MOTOR_OVER_TEMPERATURE = 0x02
    DRIVER_OVERLOAD = 0x04  # manual: motor over-current
    DRIVER_OVER_TEMPERATURE = 0x08
    SENSOR_FAULT = 0x10  # manual v1.3.0: CAN link lost
    DRIVER_FAULT = 0x20
    DRIVER_ENABLED = 0x40
    DRIVER_RESET = 0x80


DRIVER_FAULT_BITS = DriverState(0x3F)  # every bit except "enabled" and "reset"


class ErrorClearTarget(IntEnum):
    """0x441 byte 0 (section 3): clear all errors, or one motor's."""

    ALL = 0x00
    MOTOR1 = 0x01
    MOTOR2 = 0x02
    MOTOR3 = 0x03
    MOTOR4 = 0x04


# -- helpers ----------------------------------------------------------------------
def _raw(name: str, value: Any, scale: float, bounds: tuple[int, int]) -> int:
    """Physical value -> integer on the wire, rounded to the nearest step, range-checked."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise FrameError(f"{name}={value!r} is not a number") from None
    if not math.isfinite(x):
        raise FrameError(f"{name}={value!r} is not finite; send a real value (0 to stop)")
    raw = round(x / scale)
    lo, hi = bounds
    if not lo <= raw <= hi:
        raise FrameError(f"{name}={x!r} is out of range [{lo * scale:g}, {hi * scale:g}] "
                         f"(raw {raw} outside [{lo}, {hi}], scale {scale:g}); clamp before encoding")
    return raw


def _int(name: str, value: Any, bounds: tuple[int, int]) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise FrameError(f"{name}={value!r} must be an integer")
    lo, hi = bounds
    if not lo <= value <= hi:
        raise FrameError(f"{name}={value} is out of range [{lo}, {hi}]")
    return int(value)


def _check_actuator(actuator: Any) -> int:
    if isinstance(actuator, bool) or not isinstance(actuator, int) or not 1 <= actuator <= ACTUATOR_COUNT:
        raise FrameError(f"actuator={actuator!r} must be 1..{ACTUATOR_COUNT}")
    return actuator


def _need(can_id: int, data: bytes, n: int) -> None:
    if len(data) < n:
        raise FrameError(f"frame 0x{can_id:03X} needs at least {n} data bytes, got {len(data)} ({data.hex()})")


def _enum(cls: type, name: str, value: int, can_id: int) -> Any:
    try:
        return cls(value)
    except ValueError:
        allowed = ", ".join(f"0x{m.value:02X} {m.name}" for m in cls)
        raise FrameError(f"frame 0x{can_id:03X}: {name} 0x{value:02X} is not defined ({allowed})") from None


# -- host -> base -----------------------------------------------------------------
@dataclass(frozen=True)
class MotionCommand:
    """0x111 (section 3): bytes 0-1 linear mm/s, 2-3 angular 0.001 rad/s (positive = counter-clockwise
    seen from above), 4-5 lateral 0.001 m/s (omni only), 6-7 steering 0.001 rad (Ackermann only); int16."""

    linear_mps: float = 0.0
    angular_radps: float = 0.0
    lateral_mps: float = 0.0
    steering_rad: float = 0.0

    can_id = MOTION_COMMAND_ID

    def encode(self) -> bytes:
        return struct.pack(">hhhh",
                           _raw("linear_mps", self.linear_mps, VELOCITY_SCALE, INT16),
                           _raw("angular_radps", self.angular_radps, VELOCITY_SCALE, INT16),
                           _raw("lateral_mps", self.lateral_mps, VELOCITY_SCALE, INT16),
                           _raw("steering_rad", self.steering_rad, ANGLE_SCALE, INT16))

    @classmethod
    def decode(cls, data: bytes) -> "MotionCommand":
        _need(cls.can_id, data, 8)
        v, w, lat, steer = struct.unpack_from(">hhhh", data)
        return cls(v * VELOCITY_SCALE, w * VELOCITY_SCALE, lat * VELOCITY_SCALE, steer * ANGLE_SCALE)


@dataclass(frozen=True)
class ControlModeConfig:
    """0x421 (section 3): byte 0 = 0x00 standby, 0x01 CAN command mode, 0x02 UART mode.

    The SDK's ``EnableCommandedMode()`` sends ``01 00 00 00 00 00 00 00`` (DLC 8);
    the manual says DLC 1; decode accepts both (appendix).
    """

    mode: ControlMode = ControlMode.CAN_COMMAND

    can_id = CONTROL_MODE_ID
    SELECTABLE = (ControlMode.STANDBY, ControlMode.CAN_COMMAND, ControlMode.UART)

    def encode(self) -> bytes:
        mode = _int("mode", int(self.mode), UINT8)
        if mode not in self.SELECTABLE:
            raise FrameError(f"mode={self.mode!r}: 0x421 selects only standby (0), CAN command (1) or UART (2)")
        return bytes([mode]) + bytes(7)

    @classmethod
    def decode(cls, data: bytes) -> "ControlModeConfig":
        _need(cls.can_id, data, 1)
        mode = _enum(ControlMode, "mode", data[0], cls.can_id)
        if mode not in cls.SELECTABLE:
            raise FrameError(f"frame 0x421: mode 0x{data[0]:02X} cannot be selected (0 standby, 1 CAN, 2 UART)")
        return cls(mode)


@dataclass(frozen=True)
class ErrorClear:
    """0x441 (section 3): byte 0 = 0x00 clear all errors, 0x01-0x04 clear motor 1-4's error."""

    target: ErrorClearTarget = ErrorClearTarget.ALL

    can_id = ERROR_CLEAR_ID

    def encode(self) -> bytes:
        target = _int("target", int(self.target), (0, ACTUATOR_COUNT))
        return bytes([target]) + bytes(7)

    @classmethod
    def decode(cls, data: bytes) -> "ErrorClear":
        _need(cls.can_id, data, 1)
        return cls(_enum(ErrorClearTarget, "target", data[0], cls.can_id))


# -- base -> host -----------------------------------------------------------------
@dataclass(frozen=True)
class SystemState:
    """0x211 (section 3): vehicle state, control mode, battery uint16 0.1 V, error code uint16
    (byte4 * 256 + byte5, SDK), byte 6 reserved, byte 7 rolling count 0-255."""

    vehicle_state: VehicleState = VehicleState.NORMAL
    control_mode: ControlMode = ControlMode.STANDBY
    battery_voltage_v: float = 0.0
    error_code: int = 0
    count: int = 0

    can_id = SYSTEM_STATE_ID

    def encode(self) -> bytes:
        return struct.pack(">BBHHxB",
                           _int("vehicle_state", int(self.vehicle_state), (0, max(VehicleState))),
                           _int("control_mode", int(self.control_mode), (0, max(ControlMode))),
                           _raw("battery_voltage_v", self.battery_voltage_v, VOLTAGE_SCALE, UINT16),
                           _int("error_code", int(self.error_code), UINT16),
                           _int("count", self.count, UINT8))

    @classmethod
    def decode(cls, data: bytes) -> "SystemState":
        _need(cls.can_id, data, 8)
        vs, mode, batt, err, count = struct.unpack_from(">BBHHxB", data)
        return cls(_enum(VehicleState, "vehicle state", vs, cls.can_id),
                   _enum(ControlMode, "control mode", mode, cls.can_id),
                   batt * VOLTAGE_SCALE, ErrorCode(err), count)

    @property
    def errors(self) -> ErrorCode:
        return ErrorCode(self.error_code)


@dataclass(frozen=True)
class MotionState:
    """0x221 (section 3): measured linear, angular, lateral velocity and steering angle, int16 x 0.001."""

    linear_mps: float = 0.0
    angular_radps: float = 0.0
    lateral_mps: float = 0.0
    steering_rad: float = 0.0

    can_id = MOTION_STATE_ID

    def encode(self) -> bytes:
        return struct.pack(">hhhh",
                           _raw("linear_mps", self.linear_mps, VELOCITY_SCALE, INT16),
                           _raw("angular_radps", self.angular_radps, VELOCITY_SCALE, INT16),
                           _raw("lateral_mps", self.lateral_mps, VELOCITY_SCALE, INT16),
                           _raw("steering_rad", self.steering_rad, ANGLE_SCALE, INT16))

    @classmethod
    def decode(cls, data: bytes) -> "MotionState":
        _need(cls.can_id, data, 8)
        v, w, lat, steer = struct.unpack_from(">hhhh", data)
        return cls(v * VELOCITY_SCALE, w * VELOCITY_SCALE, lat * VELOCITY_SCALE, steer * ANGLE_SCALE)


@dataclass(frozen=True)
class ActuatorHighSpeed:
    """0x251-0x254, actuator 1-4 (section 3): motor speed int16 RPM, current int16 0.1 A,
    position int32 encoder pulses.  ``actuator`` is 1..4 (the SDK's motor index is actuator - 1)."""

    actuator: int = 1
    speed_rpm: int = 0
    current_a: float = 0.0
    position_pulses: int = 0

    @property
    def can_id(self) -> int:
        return ACTUATOR_HS_BASE_ID + _check_actuator(self.actuator) - 1

    def encode(self) -> bytes:
        _check_actuator(self.actuator)
        return struct.pack(">hhi",
                           _raw("speed_rpm", self.speed_rpm, 1, INT16),
                           _raw("current_a", self.current_a, CURRENT_SCALE, INT16),
                           _int("position_pulses", self.position_pulses, INT32))

    @classmethod
    def decode_id(cls, can_id: int, data: bytes) -> "ActuatorHighSpeed":
        _need(can_id, data, 8)
        rpm, cur, pos = struct.unpack_from(">hhi", data)
        return cls(can_id - ACTUATOR_HS_BASE_ID + 1, rpm, cur * CURRENT_SCALE, pos)


@dataclass(frozen=True)
class ActuatorLowSpeed:
    """0x261-0x264, actuator 1-4 (section 3): driver voltage uint16 0.1 V, driver temperature int16 degC,
    motor temperature int8 degC, driver state bits (byte 5), bytes 6-7 reserved."""

    actuator: int = 1
    driver_voltage_v: float = 0.0
    driver_temperature_c: int = 0
    motor_temperature_c: int = 0
    driver_state: int = 0

    @property
    def can_id(self) -> int:
        return ACTUATOR_LS_BASE_ID + _check_actuator(self.actuator) - 1

    def encode(self) -> bytes:
        _check_actuator(self.actuator)
        return struct.pack(">HhbBxx",
                           _raw("driver_voltage_v", self.driver_voltage_v, VOLTAGE_SCALE, UINT16),
                           _raw("driver_temperature_c", self.driver_temperature_c, 1, INT16),
                           _raw("motor_temperature_c", self.motor_temperature_c, 1, INT8),
                           _int("driver_state", int(self.driver_state), UINT8))

    @classmethod
    def decode_id(cls, can_id: int, data: bytes) -> "ActuatorLowSpeed":
        _need(can_id, data, 6)
        volt, dtemp, mtemp, state = struct.unpack_from(">HhbB", data)
        return cls(can_id - ACTUATOR_LS_BASE_ID + 1, volt * VOLTAGE_SCALE, dtemp, mtemp, DriverState(state))

    @property
    def state(self) -> DriverState:
        return DriverState(self.driver_state)


@dataclass(frozen=True)
class Odometry:
    """0x311 (section 3): left and right wheel odometry, int32 mm each (here in m)."""

    left_m: float = 0.0
    right_m: float = 0.0

    can_id = ODOMETRY_ID

    def encode(self) -> bytes:
        return struct.pack(">ii",
                           _raw("left_m", self.left_m, ODOMETRY_SCALE, INT32),
                           _raw("right_m", self.right_m, ODOMETRY_SCALE, INT32))

    @classmethod
    def decode(cls, data: bytes) -> "Odometry":
        _need(cls.can_id, data, 8)
        left, right = struct.unpack_from(">ii", data)
        return cls(left * ODOMETRY_SCALE, right * ODOMETRY_SCALE)


class RcSwitch(IntEnum):
    """A switch position in 0x241 byte 0 (section 3, "0x241 RC state"): two bits each."""

    MIDDLE = 0b01  # SWB / SWC only
    UP = 0b10
    DOWN = 0b11


_RC_SWITCHES = ("swa", "swb", "swc", "swd")
_RC_TWO_WAY = ("swa", "swd")  # up / down only


@dataclass(frozen=True)
class RcState:
    """0x241 (section 3, "0x241 RC state (SDK)"): the remote controller's switches and sticks.

    Byte 0: SWA bits 0-1, SWB bits 2-3, SWC bits 4-5, SWD bits 6-7 (``RcSwitch``; SWA and SWD have no
    middle); bytes 1-5: right stick H, right stick V, left stick V, left stick H, knob VAR_A (int8);
    byte 6 reserved; byte 7 count.
    """

    swa: RcSwitch = RcSwitch.UP
    swb: RcSwitch = RcSwitch.UP
    swc: RcSwitch = RcSwitch.UP
    swd: RcSwitch = RcSwitch.UP
    right_h: int = 0
    right_v: int = 0
    left_v: int = 0
    left_h: int = 0
    var_a: int = 0
    count: int = 0

    can_id = RC_STATE_ID
    STICKS = ("right_h", "right_v", "left_v", "left_h", "var_a")

    def encode(self) -> bytes:
        sw = 0
        for i, name in enumerate(_RC_SWITCHES):
            v = getattr(self, name)
            if not isinstance(v, RcSwitch) or (name in _RC_TWO_WAY and v is RcSwitch.MIDDLE):
                raise FrameError(f"frame 0x241: {name}={v!r} is not a position of that switch")
            sw |= int(v) << (2 * i)
        sticks = [_int(n, getattr(self, n), INT8) for n in self.STICKS]
        return struct.pack(">B5bxB", sw, *sticks, _int("count", self.count, UINT8))

    @classmethod
    def decode(cls, data: bytes) -> "RcState":
        _need(cls.can_id, data, 8)
        sw, *rest = struct.unpack_from(">B5bxB", data)
        pos = [_enum(RcSwitch, name, (sw >> (2 * i)) & 0b11, cls.can_id) for i, name in enumerate(_RC_SWITCHES)]
        return cls(*pos, *rest)


AgilexFrame = Union[MotionCommand, ControlModeConfig, ErrorClear, SystemState, MotionState,
                    ActuatorHighSpeed, ActuatorLowSpeed, Odometry, RcState]

HOST_TO_BASE_IDS = frozenset({MOTION_COMMAND_ID, CONTROL_MODE_ID, ERROR_CLEAR_ID})
BASE_TO_HOST_IDS = frozenset({SYSTEM_STATE_ID, MOTION_STATE_ID, ODOMETRY_ID, RC_STATE_ID}
                             | {ACTUATOR_HS_BASE_ID + i for i in range(ACTUATOR_COUNT)}
                             | {ACTUATOR_LS_BASE_ID + i for i in range(ACTUATOR_COUNT)})
KNOWN_IDS = HOST_TO_BASE_IDS | BASE_TO_HOST_IDS


def _decoder(can_id: int) -> Callable[[bytes], AgilexFrame] | None:
    fixed = {MOTION_COMMAND_ID: MotionCommand.decode, CONTROL_MODE_ID: ControlModeConfig.decode,
             ERROR_CLEAR_ID: ErrorClear.decode, SYSTEM_STATE_ID: SystemState.decode,
             MOTION_STATE_ID: MotionState.decode, ODOMETRY_ID: Odometry.decode, RC_STATE_ID: RcState.decode}
    if can_id in fixed:
        return fixed[can_id]
    if ACTUATOR_HS_BASE_ID <= can_id < ACTUATOR_HS_BASE_ID + ACTUATOR_COUNT:
        return lambda data: ActuatorHighSpeed.decode_id(can_id, data)
    if ACTUATOR_LS_BASE_ID <= can_id < ACTUATOR_LS_BASE_ID + ACTUATOR_COUNT:
        return lambda data: ActuatorLowSpeed.decode_id(can_id, data)
    return None


def encode(frame: AgilexFrame) -> tuple[int, bytes]:
    """(standard CAN id, 8 data bytes) of a frame; FrameError if a field is out of range."""
    if not isinstance(frame, (MotionCommand, ControlModeConfig, ErrorClear, SystemState, MotionState,
                              ActuatorHighSpeed, ActuatorLowSpeed, Odometry, RcState)):
        raise FrameError(f"cannot encode {type(frame).__name__}: not an AgileX V2 frame of this codec")
    return frame.can_id, frame.encode()


def decode(can_id: int, data: bytes | bytearray | memoryview) -> AgilexFrame:
    """The frame for a standard CAN id and its data; FrameError for an id this codec does not know
    (check ``can_id in KNOWN_IDS`` first to skip foreign traffic), too few bytes or an undefined enum value."""
    dec = _decoder(int(can_id))
    if dec is None:
        raise FrameError(f"CAN id 0x{int(can_id):03X} is not an AgileX V2 frame of this codec "
                         f"(known: {', '.join(f'0x{i:03X}' for i in sorted(KNOWN_IDS))})")
    return dec(bytes(data))


def to_can_message(frame: AgilexFrame, *, timestamp: float = 0.0) -> Any:
    """A python-can ``Message`` (standard id, DLC 8) carrying ``frame``."""
    import can  # lazily: the codec itself needs no python-can

    can_id, data = encode(frame)
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=data, timestamp=timestamp)


def from_can_message(msg: Any) -> AgilexFrame:
    """Decode a python-can ``Message``; FrameError for extended, remote, error or CAN FD frames."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
        raise FrameError(f"frame 0x{msg.arbitration_id:X} is not a classic data frame with a standard id "
                         "(AgileX V2 uses only those)")
    return decode(msg.arbitration_id, msg.data)
