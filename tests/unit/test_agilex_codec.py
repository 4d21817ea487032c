"""AgileX protocol V2 codec: the reference's byte layouts, manual examples, SDK compatibility, round trips, range errors."""

from __future__ import annotations

import math
import random
import struct

import can
import pytest

from emulator.codecs import agilex as ax
from emulator.errors import SimplexError

RNG_SEED = 20240611


# -- the reference's examples and layouts ---------------------------------------------------

def test_manual_examples_of_0x111():
    # agilex_scout_can.md section 3: 0.15 m/s forward -> 00 96 00 ...; 0.05 rad/s -> 00 00 00 32 ...
    assert ax.encode(ax.MotionCommand(0.15)) == (0x111, bytes.fromhex("0096000000000000"))
    assert ax.encode(ax.MotionCommand(0.0, 0.05)) == (0x111, bytes.fromhex("0000003200000000"))


def test_big_endian_signed_fields_of_each_frame():
    assert ax.MotionCommand(-0.001, -1.0, 0.002, -0.5).encode() == bytes.fromhex("FFFF FC18 0002 FE0C")
    assert ax.MotionState(1.234, -0.5).encode() == bytes.fromhex("04D2 FE0C 0000 0000")
    # 0x211: battery uint16 0.1 V at bytes 2-3, error code = byte4 * 256 + byte5 (SDK), byte 6 reserved, count at 7
    s = ax.SystemState(ax.VehicleState.EXCEPTION, ax.ControlMode.CAN_COMMAND, 25.0, ax.ErrorCode.HOST_COMM, 200)
    assert s.encode() == bytes.fromhex("02 01 00FA 0200 00 C8")
    assert ax.SystemState(error_code=ax.ErrorCode.BATTERY_FAULT).encode()[4:6] == b"\x00\x01"
    # 0x251: rpm int16, current int16 0.1 A, position int32
    assert ax.ActuatorHighSpeed(2, -300, -1.5, -2).encode() == bytes.fromhex("FED4 FFF1 FFFFFFFE")
    assert ax.ActuatorHighSpeed(2).can_id == 0x252
    # 0x261: voltage uint16 0.1 V, driver temp int16, motor temp int8, state byte, 2 reserved
    ls = ax.ActuatorLowSpeed(4, 24.1, -20, -5, ax.DriverState.DRIVER_ENABLED | ax.DriverState.DRIVER_FAULT)
    assert ls.encode() == bytes.fromhex("00F1 FFEC FB 60 0000") and ls.can_id == 0x264
    # 0x311: int32 mm each side
    assert ax.Odometry(-0.001, 2147483.647).encode() == bytes.fromhex("FFFFFFFF 7FFFFFFF")
    assert ax.ControlModeConfig().encode() == bytes.fromhex("0100000000000000")  # SDK EnableCommandedMode
    assert ax.ErrorClear(ax.ErrorClearTarget.MOTOR3).encode() == bytes.fromhex("0300000000000000")


def test_decode_of_known_bytes():
    s = ax.decode(0x211, bytes.fromhex("00 03 0104 0208 00 07"))
    assert s == ax.SystemState(ax.VehicleState.NORMAL, ax.ControlMode.REMOTE_CONTROL, 26.0,
                               ax.ErrorCode.HOST_COMM | ax.ErrorCode.MOTOR1_COMM, 7)
    assert s.errors & ax.ErrorCode.HOST_COMM
    m = ax.decode(0x221, bytes.fromhex("FF38 0064 0000 0000"))
    assert (m.linear_mps, m.angular_radps) == (-200 * 0.001, 100 * 0.001)
    hs = ax.decode(0x254, bytes.fromhex("0BB8 0032 00010000"))
    assert hs == ax.ActuatorHighSpeed(4, 3000, 50 * 0.1, 65536)
    ls = ax.decode(0x263, bytes.fromhex("00F0 001E 81 44 0000"))
    assert ls == ax.ActuatorLowSpeed(3, 240 * 0.1, 30, -127, ax.DriverState(0x44))
    assert ls.state & ax.DriverState.DRIVER_OVERLOAD and ls.state & ax.DriverState.DRIVER_ENABLED
    o = ax.decode(0x311, bytes.fromhex("80000000 00000001"))
    assert o == ax.Odometry(-(2 ** 31) * 0.001, 0.001)


def test_undefined_error_bits_survive_decode():
    s = ax.decode(0x211, bytes.fromhex("02 01 00FA FC01 00 00"))
    assert int(s.error_code) == 0xFC01


def test_control_mode_and_error_clear_accept_dlc_1_and_8():
    # manual: DLC 1; SDK: DLC 8 (reference section 2 and appendix)
    assert ax.decode(0x421, b"\x01") == ax.ControlModeConfig(ax.ControlMode.CAN_COMMAND)
    assert ax.decode(0x421, bytes.fromhex("0000000000000000")).mode is ax.ControlMode.STANDBY
    assert ax.decode(0x441, b"\x02").target is ax.ErrorClearTarget.MOTOR2


# -- SDK compatibility ------------------------------------------------------------------------

def sdk_encode_0x111(v: float, w: float) -> bytes:
    """What ugv_sdk sends: (int16)(x * 1000), truncated toward zero, lateral/steering 0 (reference appendix)."""
    return struct.pack(">hhhh", int(v * 1000), int(w * 1000), 0, 0)


def test_sdk_truncated_frames_decode_within_one_step_of_the_value():
    rng = random.Random(RNG_SEED)
    for _ in range(2000):
        v, w = rng.uniform(-3, 3), rng.uniform(-2.5, 2.5)
        cmd = ax.decode(0x111, sdk_encode_0x111(v, w))
        assert abs(cmd.linear_mps - v) < 0.001 + 1e-12 and abs(cmd.angular_radps - w) < 0.001 + 1e-12
        ours = ax.decode(0x111, ax.MotionCommand(v, w).encode())
        assert abs(ours.linear_mps - v) <= 0.0005 + 1e-12 and abs(ours.angular_radps - w) <= 0.0005 + 1e-12


# -- round trips (property tests over seeded samples and exhaustive int16) -------------------

def test_every_int16_velocity_survives_bytes_value_bytes():
    for raw in range(-(1 << 15), 1 << 15):
        data = struct.pack(">hhhh", raw, -raw - 1, raw, raw // 2)
        for cid, cls in ((0x111, ax.MotionCommand), (0x221, ax.MotionState)):
            frame = ax.decode(cid, data)
            assert isinstance(frame, cls)
            assert ax.encode(frame) == (cid, data)


def _random_payload(rng: random.Random, cid: int) -> bytes:
    """Random bytes with reserved bytes zero and enum bytes defined: the set encode must reproduce."""
    b = bytearray(rng.getrandbits(8) for _ in range(8))
    if cid == 0x211:
        b[0] = rng.choice([0, 1, 2])
        b[1] = rng.choice([0, 1, 2, 3])
        b[6] = 0
    elif 0x261 <= cid <= 0x264:
        b[6] = b[7] = 0
    elif cid == 0x421:
        b = bytearray([rng.choice([0, 1, 2])]) + bytearray(7)
    elif cid == 0x441:
        b = bytearray([rng.randrange(5)]) + bytearray(7)
    elif cid == 0x241:  # SWA, SWD up/down; SWB, SWC also middle; byte 6 reserved
        b[0] = (rng.choice([2, 3]) | rng.choice([1, 2, 3]) << 2 | rng.choice([1, 2, 3]) << 4
                | rng.choice([2, 3]) << 6)
        b[6] = 0
    return bytes(b)


@pytest.mark.parametrize("cid", sorted(ax.KNOWN_IDS))
def test_random_payloads_survive_bytes_value_bytes(cid):
    rng = random.Random(f"{RNG_SEED}:{cid}")
    for _ in range(3000):
        data = _random_payload(rng, cid)
        frame = ax.decode(cid, data)
        assert ax.encode(frame) == (cid, data), f"0x{cid:03X} {data.hex()} -> {frame}"


def _random_frame(rng: random.Random, cid: int):
    u = rng.uniform
    if cid in (0x111, 0x221):
        cls = ax.MotionCommand if cid == 0x111 else ax.MotionState
        return cls(u(-32.768, 32.767), u(-32.768, 32.767), u(-32.768, 32.767), u(-32.768, 32.767))
    if cid == 0x211:
        return ax.SystemState(rng.choice(list(ax.VehicleState)), rng.choice(list(ax.ControlMode)),
                              u(0, 6553.5), rng.randrange(1 << 16), rng.randrange(256))
    if 0x251 <= cid <= 0x254:
        return ax.ActuatorHighSpeed(cid - 0x250, rng.randrange(-32768, 32768), u(-3276.8, 3276.7),
                                    rng.randrange(-(1 << 31), 1 << 31))
    if 0x261 <= cid <= 0x264:
        return ax.ActuatorLowSpeed(cid - 0x260, u(0, 6553.5), rng.randrange(-32768, 32768), rng.randrange(-128, 128),
                                   rng.randrange(256))
    if cid == 0x311:
        return ax.Odometry(u(-2147483.648, 2147483.647), u(-2147483.648, 2147483.647))
    if cid == 0x421:
        return ax.ControlModeConfig(rng.choice(ax.ControlModeConfig.SELECTABLE))
    return ax.ErrorClear(rng.choice(list(ax.ErrorClearTarget)))


SCALED = {"linear_mps": 0.001, "angular_radps": 0.001, "lateral_mps": 0.001, "steering_rad": 0.001,
          "battery_voltage_v": 0.1, "current_a": 0.1, "driver_voltage_v": 0.1, "left_m": 0.001, "right_m": 0.001}


@pytest.mark.parametrize("cid", sorted(ax.KNOWN_IDS))
def test_random_values_survive_value_bytes_value_within_half_a_step(cid):
    rng = random.Random(f"{RNG_SEED}:v:{cid}")
    for _ in range(2000):
        frame = _random_frame(rng, cid)
        back = ax.decode(*ax.encode(frame))
        assert type(back) is type(frame)
        for name, want in vars(frame).items():
            got = getattr(back, name)
            if name in SCALED:
                assert abs(got - want) <= SCALED[name] / 2 * (1 + 1e-9), (name, want, got)
            else:
                assert got == want, (name, want, got)


# -- refusals -------------------------------------------------------------------------------

@pytest.mark.parametrize("frame, field", [
    (ax.MotionCommand(40.0), "linear_mps"),  # the SDK would wrap this to -25536 (appendix)
    (ax.MotionCommand(0.0, -33.0), "angular_radps"),
    (ax.MotionCommand(float("nan")), "linear_mps"),
    (ax.MotionCommand(float("inf")), "linear_mps"),
    (ax.SystemState(battery_voltage_v=-1.0), "battery_voltage_v"),
    (ax.SystemState(error_code=1 << 16), "error_code"),
    (ax.SystemState(count=256), "count"),
    (ax.ActuatorHighSpeed(1, position_pulses=1 << 31), "position_pulses"),
    (ax.ActuatorHighSpeed(1, speed_rpm=40000), "speed_rpm"),
    (ax.ActuatorLowSpeed(1, motor_temperature_c=128), "motor_temperature_c"),
    (ax.Odometry(3e6, 0.0), "left_m"),
    (ax.ControlModeConfig(ax.ControlMode.REMOTE_CONTROL), "mode"),
    (ax.ErrorClear(5), "target"),
])
def test_out_of_range_values_are_refused_by_name(frame, field):
    with pytest.raises(ax.FrameError, match=field):
        ax.encode(frame)


def test_bad_actuator_and_non_frames():
    with pytest.raises(ax.FrameError, match="actuator=5 must be 1..4"):
        ax.ActuatorHighSpeed(5).encode()
    with pytest.raises(ax.FrameError, match="actuator=0"):
        ax.ActuatorLowSpeed(0).can_id
    with pytest.raises(ax.FrameError, match="not an AgileX V2 frame"):
        ax.encode("0x111")  # type: ignore[arg-type]


def test_decode_refusals_say_what_is_wrong():
    with pytest.raises(ax.FrameError, match="0x151 is not an AgileX V2 frame"):
        ax.decode(0x151, bytes(8))
    with pytest.raises(ax.FrameError, match="0x111 needs at least 8 data bytes, got 4"):
        ax.decode(0x111, bytes(4))
    with pytest.raises(ax.FrameError, match="0x421 needs at least 1 data bytes, got 0"):
        ax.decode(0x421, b"")
    with pytest.raises(ax.FrameError, match="vehicle state 0x07 is not defined"):
        ax.decode(0x211, bytes([7, 0, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(ax.FrameError, match="mode 0x03 cannot be selected"):
        ax.decode(0x421, b"\x03")
    with pytest.raises(ax.FrameError, match="target 0x05"):
        ax.decode(0x441, b"\x05")
    err = pytest.raises(ax.FrameError, ax.decode, 0x999, b"")
    assert isinstance(err.value, SimplexError) and isinstance(err.value, ValueError)


def test_python_can_message_helpers():
    msg = ax.to_can_message(ax.MotionCommand(0.5, -0.25), timestamp=1.5)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data), msg.timestamp) == \
        (0x111, False, 8, bytes.fromhex("01F4FF0600000000"), 1.5)
    assert ax.from_can_message(msg) == ax.MotionCommand(0.5, -0.25)
    ext = can.Message(arbitration_id=0x111, is_extended_id=True, data=msg.data)
    with pytest.raises(ax.FrameError, match="standard id"):
        ax.from_can_message(ext)


def test_id_sets_and_helpers():
    assert ax.HOST_TO_BASE_IDS == {0x111, 0x421, 0x441}
    assert ax.BASE_TO_HOST_IDS == {0x211, 0x221, 0x241, 0x251, 0x252, 0x253, 0x254, 0x261, 0x262, 0x263, 0x264,
                                   0x311}
    assert [int(ax.motor_comm_error(i)) for i in (1, 2, 3, 4)] == [0x08, 0x10, 0x20, 0x40]
    assert math.isclose(ax.decode(0x211, ax.SystemState(battery_voltage_v=25.3).encode()).battery_voltage_v, 25.3)


def test_rc_state_layout_and_undefined_switch_positions():
    f = ax.RcState(ax.RcSwitch.UP, ax.RcSwitch.MIDDLE, ax.RcSwitch.DOWN, ax.RcSwitch.DOWN, -5, 7, 127, -128, 3, 42)
    # byte 0: SWD 11, SWC 11, SWB 01, SWA 10 (section 3, "0x241 RC state"); sticks int8; byte 6 reserved
    assert ax.encode(f) == (0x241, bytes.fromhex("f6fb077f8003002a"))
    assert ax.decode(0x241, bytes.fromhex("f6fb077f8003002a")) == f
    with pytest.raises(ax.FrameError, match="swa"):
        ax.decode(0x241, bytes(8))  # 0b00 is no position
    with pytest.raises(ax.FrameError, match="swa"):
        ax.RcState(swa=ax.RcSwitch.MIDDLE).encode()  # SWA has no middle
