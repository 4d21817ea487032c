"""The emulated Scout Mini base on the python-can virtual bus, in virtual time: what the vendor SDK relies on.

Facts checked come from reference/agilex_scout_can.md: power-on standby answering only
0x421, publication periods (0x211 100 ms; 0x221, 0x251-0x254, 0x261-0x264, 0x311 20 ms),
0x221 from power-on (SDK V2 detection), the 500 ms communication protection, 0x441.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, defaultdict

import can
import pytest

from _agilex_session import Session, virtual_pair
from emulator.codecs import agilex as ax
from plants.rover.base_can import (
    BaseCanParams,
    BaseFeedback,
    ScoutBaseCanNode,
    SkidSteerGeometry,
    SkidSteerOdometer,
)

MS = 1_000_000
S = 1_000_000_000
ENABLE = bytes.fromhex("0100000000000000")  # what the SDK's EnableCommandedMode sends (appendix)


def motion(v: float, w: float = 0.0) -> bytes:
    return ax.MotionCommand(v, w).encode()


class Script:
    """Host frames at given virtual times (sent after the node's step at that time, as lockstep orders them)
    and a trace of the node's command at every millisecond."""

    def __init__(self, frames=()):
        self.frames = sorted(frames, key=lambda f: f[0])
        self.trace: list[tuple[int, tuple[float, float]]] = []

    def __call__(self, s: Session, t: int) -> None:
        self.trace.append((t, s.node.command.as_tuple()))
        while self.frames and self.frames[0][0] <= t:
            _, cid, data, kw = (self.frames.pop(0) + ({},))[:4]
            s.send(cid, data, **kw)


def session(frames=(), params=BaseCanParams()) -> tuple[Session, Script]:
    script = Script(frames)
    return Session(params, with_driver=False, control_period_ms=1.0, control=script), script


def received(s: Session, cid: int) -> list[can.Message]:
    return [m for m in s.log.received() if m.arbitration_id == cid]


def system_states(s: Session) -> list[tuple[int, ax.SystemState]]:
    return [(round(m.timestamp * 1e9), ax.decode(0x211, m.data)) for m in received(s, 0x211)]


@pytest.fixture
def closing():
    made = []
    yield made
    for s in made:
        s.close()


# -- publication ---------------------------------------------------------------------------

def test_every_feedback_frame_at_its_reference_period_from_power_on(closing):
    s, _ = session()
    closing.append(s)
    s.run_until(10 * S - 1)
    counts = Counter(m.arbitration_id for m in s.log.received())
    expect = {0x211: 100, 0x221: 500, 0x241: 500, 0x311: 500, **{i: 500 for i in range(0x251, 0x255)},
              **{i: 500 for i in range(0x261, 0x265)}}
    assert dict(counts) == expect  # 10 s of virtual time: 100 ms and 20 ms periods, nothing else
    # staggered 4 ms apart from power-on, 0x221 first: never a gap over 4 ms (the Python SDK's 10 ms recv)
    offset_ms = {0x221: 0, 0x241: 4, **{i: 8 for i in range(0x251, 0x255)}, **{i: 12 for i in range(0x261, 0x265)},
                 0x311: 16, 0x211: 20}
    times = defaultdict(list)
    for m in s.log.received():
        times[m.arbitration_id].append(round(m.timestamp * 1e9))
        assert m.dlc == 8 and not m.is_extended_id  # DLC 8, all bytes defined (appendix)
    for cid, ts in times.items():
        period = 100 * MS if cid == 0x211 else 20 * MS
        assert ts[0] == offset_ms[cid] * MS and {b - a for a, b in zip(ts, ts[1:])} == {period}, hex(cid)
    stamps = sorted({round(m.timestamp * 1e9) for m in s.log.received()})
    assert max(b - a for a, b in zip(stamps, stamps[1:])) == 4 * MS
    first = ax.decode(0x211, received(s, 0x211)[0].data)
    assert first.control_mode is ax.ControlMode.STANDBY and first.vehicle_state is ax.VehicleState.NORMAL
    assert s.log.received()[0].timestamp == 0.0  # something the SDK's detector counts goes out at power-on
    assert any(m.arbitration_id == 0x221 and m.timestamp == 0.0 for m in s.log.received())


def test_periods_are_configurable_and_counted_in_virtual_time(closing):
    s, _ = session(params=BaseCanParams(system_state_period_ms=20.0, actuator_ls_period_ms=100.0,
                                        odometry_period_ms=50.0, stagger_ms=0.0, rc_state_period_ms=0.0))
    closing.append(s)
    s.run_until(3 * S - 1)
    counts = Counter(m.arbitration_id for m in s.log.received())
    assert counts[0x211] == 150 and counts[0x261] == 30 and counts[0x311] == 60 and counts[0x221] == 150
    assert 0x241 not in counts  # rc_state_period_ms 0: not sent


def test_system_state_count_rolls_over_at_256(closing):
    s, _ = session()
    closing.append(s)
    s.run_until(26 * S)
    counts = [st.count for _, st in system_states(s)]
    assert counts[:3] == [0, 1, 2] and counts[255:258] == [255, 0, 1]


def test_feedback_from_the_vehicle_model_is_published(closing):
    s, _ = session()
    closing.append(s)
    s.node.set_feedback(BaseFeedback(1.25, -0.4, (100.0, -200.4, 300.6, 32767.9), (1.04, -2.0, 0.0, 5000.0),
                                     (1, -2, 2 ** 31, -(2 ** 31) - 1), 12.3456, -0.0004))
    s.run_until(20 * MS)
    ms = ax.decode(0x221, received(s, 0x221)[-1].data)
    assert (ms.linear_mps, ms.angular_radps, ms.lateral_mps, ms.steering_rad) == (1250 * 0.001, -400 * 0.001, 0, 0)
    hs = [ax.decode(0x251 + i, received(s, 0x251 + i)[-1].data) for i in range(4)]
    assert [h.speed_rpm for h in hs] == [100, -200, 301, 32767]  # rounded, saturated to int16
    assert [h.current_a for h in hs] == [10 * 0.1, -20 * 0.1, 0.0, 32767 * 0.1]
    assert [h.position_pulses for h in hs] == [1, -2, -(2 ** 31), 2 ** 31 - 1]  # free-running counter wraps
    od = ax.decode(0x311, received(s, 0x311)[-1].data)
    assert (od.left_m, od.right_m) == (12346 * 0.001, 0.0)
    ls = ax.decode(0x261, received(s, 0x261)[-1].data)
    assert ls.driver_voltage_v == 250 * 0.1 and ls.driver_temperature_c == 30 and ls.motor_temperature_c == 30
    assert not ls.state & ax.DriverState.DRIVER_ENABLED  # standby


# -- mode gate -----------------------------------------------------------------------------

def test_motion_commands_are_ignored_until_0x421_selects_can_mode(closing):
    frames = [(10 * MS, 0x111, motion(0.5, 0.2)),
              (50 * MS, 0x421, ENABLE),
              (54 * MS, 0x111, motion(0.5, 0.2))]  # the SDK's first 0x111 follows about 4 ms later
    s, script = session(frames)
    closing.append(s)
    s.run_until(49 * MS)
    assert s.node.command.as_tuple() == (0.0, 0.0) and s.node.stats.ignored_not_can_mode == 1
    assert s.node.mode is ax.ControlMode.STANDBY
    s.run_until(60 * MS)
    assert s.node.mode is ax.ControlMode.CAN_COMMAND
    assert s.node.command.as_tuple() == pytest.approx((0.5, 0.2), abs=1e-12)
    s.run_until(250 * MS)
    modes = [(t, st.control_mode) for t, st in system_states(s)]
    assert modes[0] == (20 * MS, ax.ControlMode.STANDBY) and modes[-1] == (220 * MS, ax.ControlMode.CAN_COMMAND)
    ls = ax.decode(0x262, received(s, 0x262)[-1].data)
    assert ls.state & ax.DriverState.DRIVER_ENABLED
    assert [e["mode"] for e in s.events.records if e["kind"] == "base_mode"] == ["can_command"]


def test_manual_dlc_1_mode_frame_is_accepted(closing):
    s, _ = session([(0, 0x421, b"\x01"), (5 * MS, 0x111, motion(-0.3))])
    closing.append(s)
    s.run_until(10 * MS)
    assert s.node.command.linear_mps == pytest.approx(-0.3)


@pytest.mark.parametrize("mode", [b"\x00", b"\x02"])
def test_leaving_can_mode_stops_and_ignores_further_commands(closing, mode):
    s, script = session([(0, 0x421, ENABLE), (5 * MS, 0x111, motion(1.0)), (30 * MS, 0x421, mode + bytes(7)),
                         (40 * MS, 0x111, motion(1.0))])
    closing.append(s)
    s.run_until(20 * MS)
    assert s.node.command.linear_mps == 1.0
    s.run_until(2 * S)
    assert s.node.command.as_tuple() == (0.0, 0.0) and s.node.stats.ignored_not_can_mode == 1
    assert s.node.stats.protection_stops == 0  # disarmed with the mode: not a communication loss
    assert s.node.error_code == 0


def test_commands_are_clamped_to_the_scout_mini_limits(closing):
    s, _ = session([(0, 0x421, ENABLE), (5 * MS, 0x111, motion(5.0, -3.0))])
    closing.append(s)
    s.run_until(10 * MS)
    assert s.node.command.as_tuple() == (3.0, -2.5235)  # agilex_scout_can.md section 5
    assert s.node.stats.commands_clamped == 1


def test_sdk_truncated_encoding_drives_the_base(closing):
    data = struct.pack(">hhhh", int(0.7777 * 1000), int(-0.3333 * 1000), 0, 0)  # (int16)(x * 1000)
    s, _ = session([(0, 0x421, ENABLE), (5 * MS, 0x111, data)])
    closing.append(s)
    s.run_until(10 * MS)
    assert s.node.command.as_tuple() == pytest.approx((0.777, -0.333), abs=1e-12)


def test_foreign_and_malformed_frames_change_nothing(closing):
    frames = [(0, 0x111, motion(1.0), {"ext": True}),  # extended id: not ours
              (1 * MS, 0x421, ENABLE, {"ext": True}),
              (2 * MS, 0x421, b"\x07" + bytes(7)),  # undefined mode
              (3 * MS, 0x421, b""),  # too short
              (4 * MS, 0x421, b"", {"is_remote_frame": True, "dlc": 1}),
              (5 * MS, 0x151, bytes(8)), (6 * MS, 0x221, bytes(8))]
    s, _ = session(frames)
    closing.append(s)
    s.run_until(20 * MS)
    assert s.node.mode is ax.ControlMode.STANDBY and s.node.command.as_tuple() == (0.0, 0.0)
    assert s.node.stats.bad_frames == 2 and s.node.stats.foreign_frames == 5
    assert "0x421" in s.node.stats.last_bad_frame


# -- communication protection ----------------------------------------------------------------

def _drive_then_silence(last_ms: int, extra=(), params=BaseCanParams()):
    frames = [(0, 0x421, ENABLE)] + [(t * MS, 0x111, motion(0.8, 0.1)) for t in range(4, last_ms + 1, 20)]
    return session(frames + list(extra), params)


def test_no_motion_command_for_500_ms_stops_the_base_and_reports_it(closing):
    s, script = _drive_then_silence(1004)
    closing.append(s)
    s.run_until(3 * S)
    stops = [e for e in s.events.records if e["kind"] == "base_comm_protection"]
    assert len(stops) == 1 and s.node.stats.protection_stops == 1
    t_stop = stops[0]["t_ns"]
    last_sent = 1004 * MS
    # 500 ms after the last command reached the node (it polls its queue every 1 ms)
    assert 500 * MS <= t_stop - last_sent <= 501 * MS
    moving = [t for t, cmd in script.trace if cmd != (0.0, 0.0)]
    assert max(moving) < t_stop and min(t for t, cmd in script.trace if t > 10 * MS and cmd == (0.0, 0.0)) >= t_stop
    states = system_states(s)
    before = [st for t, st in states if 10 * MS < t < t_stop]
    after = [st for t, st in states if t >= t_stop]
    assert all(st.error_code == 0 and st.vehicle_state is ax.VehicleState.NORMAL for st in before)
    assert after and all(st.errors & ax.ErrorCode.HOST_COMM and st.vehicle_state is ax.VehicleState.EXCEPTION
                         for st in after)
    assert all(st.control_mode is ax.ControlMode.CAN_COMMAND for st in after)  # still in CAN mode


def test_commands_at_the_sdk_rate_never_trip_the_protection(closing):
    s, _ = _drive_then_silence(5000)
    closing.append(s)
    s.run_until(5 * S + 100 * MS)
    assert s.node.stats.protection_stops == 0 and s.node.command.linear_mps == pytest.approx(0.8)


def test_protection_is_not_armed_before_the_first_command(closing):
    s, _ = session([(0, 0x421, ENABLE)])
    closing.append(s)
    s.run_until(3 * S)
    assert s.node.stats.protection_stops == 0 and s.node.error_code == 0


def test_driving_resumes_with_the_next_command_and_the_flag_stays_until_0x441(closing):
    extra = [(2000 * MS, 0x111, motion(0.4)), (2500 * MS, 0x441, bytes(8))]
    extra += [(t * MS, 0x111, motion(0.4)) for t in range(2020, 3200, 20)]
    s, _ = _drive_then_silence(504, extra)
    closing.append(s)
    s.run_until(1900 * MS)
    assert s.node.command.as_tuple() == (0.0, 0.0) and s.node.protection_active
    s.run_until(2100 * MS)
    assert s.node.command.linear_mps == pytest.approx(0.4) and not s.node.protection_active
    assert s.node.error_code & ax.ErrorCode.HOST_COMM  # latched: the host can see it happened
    s.run_until(3 * S)
    states = system_states(s)
    assert [st.error_code for t, st in states if 2100 * MS <= t < 2500 * MS] == [0x200] * 4
    assert all(st.error_code == 0 and st.vehicle_state is ax.VehicleState.NORMAL
               for t, st in states if t > 2501 * MS)
    kinds = [e["kind"] for e in s.events.records]
    assert kinds.count("base_comm_protection") == 1 and "base_comm_resumed" in kinds
    assert "base_error_clear" in kinds


def test_hold_stop_until_clear_refuses_commands_until_0x441(closing):
    extra = [(t * MS, 0x111, motion(0.4)) for t in range(1500, 2500, 20)] + [(2000 * MS, 0x441, bytes(8))]
    s, _ = _drive_then_silence(504, extra, BaseCanParams(hold_stop_until_clear=True))
    closing.append(s)
    s.run_until(1990 * MS)
    assert s.node.command.as_tuple() == (0.0, 0.0) and s.node.stats.ignored_held_stop == 25
    s.run_until(2100 * MS)
    assert s.node.command.linear_mps == pytest.approx(0.4) and s.node.error_code == 0


def test_0x441_is_ignored_in_standby_and_clears_one_motor_or_all(closing):
    s, _ = session([(0, 0x441, bytes(8)), (100 * MS, 0x421, ENABLE), (200 * MS, 0x441, b"\x02" + bytes(7)),
                    (300 * MS, 0x441, bytes(8))])
    closing.append(s)
    s.node.inject_error(ax.ErrorCode.MOTOR2_COMM | ax.ErrorCode.MOTOR3_COMM | ax.ErrorCode.BATTERY_WARNING)
    s.node.inject_driver_fault(2, ax.DriverState.DRIVER_FAULT)
    s.node.inject_driver_fault(3, ax.DriverState.SENSOR_FAULT)
    s.run_until(150 * MS)
    assert s.node.stats.ignored_not_can_mode == 1 and s.node.error_code == 0x0032  # standby answers only 0x421
    s.run_until(250 * MS)
    assert s.node.error_code == ax.ErrorCode.MOTOR3_COMM | ax.ErrorCode.BATTERY_WARNING
    ls = {i: ax.decode(0x260 + i, received(s, 0x260 + i)[-1].data).state for i in (2, 3)}
    assert not ls[2] & ax.DriverState.DRIVER_FAULT and ls[3] & ax.DriverState.SENSOR_FAULT
    s.run_until(400 * MS)
    assert s.node.error_code == 0 and system_states(s)[-1][1].error_code == 0


# -- the vehicle model's interface, validation --------------------------------------------------

def test_next_wakeup_covers_publications_polling_and_the_deadline(closing):
    bus, other = virtual_pair()
    try:
        staggered = ScoutBaseCanNode(bus, BaseCanParams(poll_ms=50.0), start_ns=7)
        staggered.step(7)
        assert staggered.next_wakeup_ns() == 7 + 4 * MS  # 0x241, staggered after 0x221
        node = ScoutBaseCanNode(bus, BaseCanParams(poll_ms=50.0, stagger_ms=0.0), start_ns=7)
        assert node.next_wakeup_ns() == 7
        node.step(7)
        assert node.next_wakeup_ns() == 7 + 20 * MS
        other.send(can.Message(arbitration_id=0x421, data=ENABLE, is_extended_id=False))
        other.send(can.Message(arbitration_id=0x111, data=motion(0.1), is_extended_id=False))
        node.step(15 * MS)
        assert node.next_wakeup_ns() == 7 + 20 * MS
        for t in range(27 * MS, 520 * MS, 20 * MS):
            node.step(t)
        assert node.next_wakeup_ns() == 515 * MS  # the command deadline, before the next publication
        with pytest.raises(ValueError, match="time went backwards"):
            node.step(0)
    finally:
        bus.shutdown()
        other.shutdown()


def test_bad_inputs_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="command_timeout_ms=0"):
        BaseCanParams(command_timeout_ms=0)
    with pytest.raises(ValueError, match="motor_temperature_c=300"):
        BaseCanParams(motor_temperature_c=300)
    with pytest.raises(ValueError, match="linear_mps=nan"):
        BaseFeedback(linear_mps=float("nan"))
    with pytest.raises(ValueError, match="motor_rpm=.*tuple of 4"):
        BaseFeedback(motor_rpm=(1.0, 2.0))
    with pytest.raises(ValueError, match="motor_position_pulses"):
        BaseFeedback(motor_position_pulses=(0, 0, 0.5, 0))
    bus, other = virtual_pair()
    try:
        node = ScoutBaseCanNode(bus)
        with pytest.raises(TypeError, match="BaseFeedback"):
            node.set_feedback((1.0, 0.0))
        with pytest.raises(ValueError, match="only bits of ErrorCode"):
            node.inject_error(0x400)
        with pytest.raises(ValueError, match="enabled/reset"):
            node.inject_driver_fault(1, ax.DriverState.DRIVER_ENABLED)
        with pytest.raises(ValueError, match="actuator=5"):
            node.inject_driver_fault(5, ax.DriverState.DRIVER_FAULT)
    finally:
        bus.shutdown()
        other.shutdown()


def test_skid_steer_odometer():
    g = SkidSteerGeometry()
    odo = SkidSteerOdometer(g)
    for _ in range(100):
        fb = odo.update(1.0, 0.0, 0.01)
    assert fb.odometry_left_m == pytest.approx(1.0) and fb.odometry_right_m == pytest.approx(1.0)
    rpm = 60.0 / (2 * math.pi * g.wheel_radius_m)
    assert fb.motor_rpm == pytest.approx((rpm, rpm, rpm, rpm))
    assert fb.motor_position_pulses[0] == round(g.pulses_per_rev / (2 * math.pi * g.wheel_radius_m))
    spin = SkidSteerOdometer(g).update(0.0, 1.0, 1.0)
    half = g.track_m / 2
    assert (spin.odometry_left_m, spin.odometry_right_m) == pytest.approx((-half, half))
    # right side: actuators 1 and 4; left: 2 and 3
    assert spin.motor_rpm[0] > 0 and spin.motor_rpm[3] > 0 and spin.motor_rpm[1] < 0 and spin.motor_rpm[2] < 0
    with pytest.raises(ValueError, match="must split actuators"):
        SkidSteerGeometry(right_actuators=(1, 2), left_actuators=(2, 3))
    with pytest.raises(ValueError, match="dt_s"):
        odo.update(0.0, 0.0, -1.0)
