"""config/dbc/agilex_scout_v2.dbc: cantools loads it and decodes every frame the base and the safe VM send to the
same physical values as emulator.codecs.agilex; `candump ... | python -m cantools decode <dbc>` works."""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from _agilex_session import Session
from emulator.codecs import agilex as ax
from emulator.recorder import candump_line
from plants.rover.base_can import BaseCanParams, SkidSteerOdometer

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "config" / "dbc" / "agilex_scout_v2.dbc"
MS = 1_000_000
S = 1_000_000_000

ERROR_SIGNALS = {"BatteryFault": ax.ErrorCode.BATTERY_FAULT, "BatteryWarning": ax.ErrorCode.BATTERY_WARNING,
                 "RcSignalLoss": ax.ErrorCode.RC_SIGNAL_LOSS, "Motor1CommError": ax.ErrorCode.MOTOR1_COMM,
                 "Motor2CommError": ax.ErrorCode.MOTOR2_COMM, "Motor3CommError": ax.ErrorCode.MOTOR3_COMM,
                 "Motor4CommError": ax.ErrorCode.MOTOR4_COMM, "SteeringEncoderError": ax.ErrorCode.STEERING_ENCODER,
                 "MotorDriverError": ax.ErrorCode.MOTOR_DRIVER, "HostCommLoss": ax.ErrorCode.HOST_COMM}
DRIVER_SIGNALS = {"InputVoltageLow": ax.DriverState.INPUT_VOLTAGE_LOW,
                  "MotorOverTemperature": ax.DriverState.MOTOR_OVER_TEMPERATURE,
                  "DriverOverload": ax.DriverState.DRIVER_OVERLOAD,
                  "DriverOverTemperature": ax.DriverState.DRIVER_OVER_TEMPERATURE,
                  "SensorFault": ax.DriverState.SENSOR_FAULT, "DriverFault": ax.DriverState.DRIVER_FAULT,
                  "DriverEnabled": ax.DriverState.DRIVER_ENABLED, "DriverReset": ax.DriverState.DRIVER_RESET}


def codec_signals(frame: ax.AgilexFrame) -> dict[str, float]:
    """The codec's decoded values under the DBC's signal names (raw enum / flag integers)."""
    if isinstance(frame, (ax.MotionCommand, ax.MotionState)):
        return {"LinearVelocity": frame.linear_mps, "AngularVelocity": frame.angular_radps,
                "LateralVelocity": frame.lateral_mps, "SteeringAngle": frame.steering_rad}
    if isinstance(frame, ax.ControlModeConfig):
        return {"ControlMode": int(frame.mode)}
    if isinstance(frame, ax.ErrorClear):
        return {"Target": int(frame.target)}
    if isinstance(frame, ax.SystemState):
        err = int(frame.error_code)
        return {"VehicleState": int(frame.vehicle_state), "ControlMode": int(frame.control_mode),
                "BatteryVoltage": frame.battery_voltage_v, "Count": frame.count, "ErrorReserved": err >> 10,
                **{name: int(bool(err & bit)) for name, bit in ERROR_SIGNALS.items()}}
    if isinstance(frame, ax.ActuatorHighSpeed):
        return {"MotorSpeed": frame.speed_rpm, "MotorCurrent": frame.current_a, "MotorPosition": frame.position_pulses}
    if isinstance(frame, ax.ActuatorLowSpeed):
        st = int(frame.driver_state)
        return {"DriverVoltage": frame.driver_voltage_v, "DriverTemperature": frame.driver_temperature_c,
                "MotorTemperature": frame.motor_temperature_c,
                **{name: int(bool(st & bit)) for name, bit in DRIVER_SIGNALS.items()}}
    if isinstance(frame, ax.Odometry):
        return {"LeftWheelOdometry": frame.left_m, "RightWheelOdometry": frame.right_m}
    if isinstance(frame, ax.RcState):
        return {"SWA": int(frame.swa), "SWB": int(frame.swb), "SWC": int(frame.swc), "SWD": int(frame.swd),
                "RightStickH": frame.right_h, "RightStickV": frame.right_v, "LeftStickV": frame.left_v,
                "LeftStickH": frame.left_h, "VarA": frame.var_a, "Count": frame.count}
    raise AssertionError(f"no DBC mapping for {frame!r}")


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))  # strict: overlapping or out-of-frame signals would raise


@pytest.fixture(scope="module")
def capture():
    """Every frame of a realistic run: detection, enable, driving with turns and reversing, a protection stop
    with its 0x211 report, injected faults, error clear -- both directions, as can.log records them."""
    odo = SkidSteerOdometer()
    plan = [(0, 1.2, 0.5), (1 * S, -0.8, -1.1), (2 * S, 2.9, 0.0), (3 * S, None, None), (4 * S, 0.4, 2.5)]

    def control(s: Session, t: int) -> None:
        v, w = next((v, w) for t0, v, w in reversed(plan) if t >= t0)
        if v is not None:
            s.driver.set_motion(v, w, t)
        if t == 3900 * MS:
            s.driver.clear_errors(t)
        if t == 4500 * MS:
            s.driver.clear_errors(t, ax.ErrorClearTarget.MOTOR2)
        cmd = s.node.command
        s.node.set_feedback(odo.update(cmd.linear_mps * 0.97, cmd.angular_radps * 0.95, 0.1,
                                       motor_current_a=(1.5, -1.5, 2.25, -0.75)))

    s = Session(BaseCanParams(), control=control)
    s.node.inject_error(ax.ErrorCode.MOTOR2_COMM | ax.ErrorCode.BATTERY_WARNING)
    s.node.inject_driver_fault(2, ax.DriverState.DRIVER_OVERLOAD | ax.DriverState.SENSOR_FAULT)
    try:
        s.run_until(5 * S)
        assert s.node.stats.protection_stops == 1 and s.driver.ready
        yield list(s.log.frames)
    finally:
        s.close()


def test_dbc_covers_exactly_the_codec_frames(db):
    assert {m.frame_id for m in db.messages} == set(ax.KNOWN_IDS)
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame
        assert m.senders == (["Host"] if m.frame_id in ax.HOST_TO_BASE_IDS else ["ScoutBase"])
    p = BaseCanParams()
    cycle = {0x111: 20, 0x211: p.system_state_period_ms, 0x221: p.motion_state_period_ms,
             0x311: p.odometry_period_ms, 0x241: p.rc_state_period_ms,
             **{0x251 + i: p.actuator_hs_period_ms for i in range(4)},
             **{0x261 + i: p.actuator_ls_period_ms for i in range(4)}}
    assert {m.frame_id: m.cycle_time for m in db.messages if m.cycle_time} == cycle
    assert db.dbc.attributes["Baudrate"].value == 500000


def test_every_frame_sent_by_the_base_and_the_safe_vm_decodes_to_the_codec_values(db, capture):
    seen = set()
    for msg in capture:
        cid, data = msg.arbitration_id, bytes(msg.data)
        want = codec_signals(ax.decode(cid, data))
        got = db.decode_message(cid, data, decode_choices=False)
        assert got == want, f"0x{cid:03X} {data.hex()}"
        seen.add((cid, msg.is_rx))
    # both directions, every id: the base's frames arrive (rx), the driver's go out (tx)
    assert seen == {(cid, True) for cid in ax.BASE_TO_HOST_IDS} | {(cid, False) for cid in ax.HOST_TO_BASE_IDS}
    nonzero = {cid for cid, data in ((m.arbitration_id, bytes(m.data)) for m in capture) if any(data)}
    assert nonzero == set(ax.KNOWN_IDS)  # no id was only ever all zeros: the comparison has teeth


def test_random_payloads_decode_alike_and_re_encode_to_the_same_bytes(db):
    rng = random.Random(7)
    for cid in sorted(ax.KNOWN_IDS):
        for _ in range(400):
            b = bytearray(rng.getrandbits(8) for _ in range(8))
            if cid == 0x211:
                b[0], b[1], b[6] = rng.randrange(3), rng.randrange(4), 0
            elif 0x261 <= cid <= 0x264:
                b[6] = b[7] = 0
            elif cid in (0x421, 0x441):
                b = bytearray([rng.randrange(3 if cid == 0x421 else 5)]) + bytearray(7)
            elif cid == 0x241:
                b[0] = rng.choice([2, 3]) | rng.choice([1, 2, 3]) << 2 | rng.choice([1, 2, 3]) << 4 | rng.choice([2, 3]) << 6
                b[6] = 0
            data = bytes(b)
            frame = ax.decode(cid, data)
            signals = db.decode_message(cid, data, decode_choices=False)
            assert signals == codec_signals(frame), f"0x{cid:03X} {data.hex()}"
            assert db.encode_message(cid, signals) == data == frame.encode()


def test_choices_name_the_modes(db):
    assert db.decode_message(0x421, bytes.fromhex("0100000000000000"))["ControlMode"] == "can_command"
    st = db.decode_message(0x211, ax.SystemState(ax.VehicleState.EXCEPTION, ax.ControlMode.REMOTE_CONTROL).encode())
    assert (st["VehicleState"], st["ControlMode"]) == ("exception", "remote_control")


def cantools_decode(lines: list[str]) -> list[str]:
    """Run the user's pipeline: ``... | python -m cantools decode --single-line <dbc>``."""
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
                          input="".join(lines), capture_output=True, text=True, timeout=60, check=True)
    out = proc.stdout.splitlines()
    assert len(out) == len(lines), proc.stderr
    for line in out:
        assert " :: " in line and "Unknown frame id" not in line and "Wrong data size" not in line, line
    return out


def test_candump_log_piped_into_cantools_decode(capture):
    # `candump -L vcan0` lines (can.log's format), as the recorder writes them
    out = cantools_decode([candump_line(m, "vcan0") for m in capture])
    by_id: dict[int, list[str]] = {}
    for line, msg in zip(out, capture):
        by_id.setdefault(msg.arbitration_id, []).append(line)
    assert any("MotionCommand(LinearVelocity: 1.2 m/s, AngularVelocity: 0.5 rad/s" in ln for ln in by_id[0x111])
    assert any("MotionCommand(LinearVelocity: -0.8 m/s" in ln for ln in by_id[0x111])
    assert all("ControlModeConfig(ControlMode: can_command)" in ln for ln in by_id[0x421])
    assert any("ErrorClear(Target: motor2)" in ln for ln in by_id[0x441])
    assert any("HostCommLoss: 1" in ln and "VehicleState: exception" in ln for ln in by_id[0x211])
    assert any("HostCommLoss: 0" in ln and "ControlMode: can_command" in ln for ln in by_id[0x211])
    assert any("DriverOverload: 1" in ln for ln in by_id[0x262])
    assert any("LeftWheelOdometry:" in ln and " m," in ln for ln in by_id[0x311])


def test_plain_candump_output_piped_into_cantools_decode():
    # what `candump vcan0` prints without -L (the manual's 0.15 m/s example, then 0x211 reporting the protection)
    out = cantools_decode(["  vcan0  111   [8]  00 96 00 00 00 00 00 00\n",
                           "  vcan0  211   [8]  02 01 00 FA 02 00 00 05\n"])
    assert out[0].endswith(":: MotionCommand(LinearVelocity: 0.15 m/s, AngularVelocity: 0.0 rad/s, "
                           "LateralVelocity: 0.0 m/s, SteeringAngle: 0.0 rad)")
    assert "SystemState(VehicleState: exception, ControlMode: can_command, BatteryVoltage: 25.0 V" in out[1]
    assert "HostCommLoss: 1" in out[1] and "Count: 5" in out[1]
