"""The Scout Mini base's CAN node: the chassis controller as the host sees it on usb0 (AgileX protocol V2).

Facts from reference/agilex_scout_can.md (sections cited as "section N"):

* Power-on in standby; in standby the base answers only 0x421 (section 3, "0x421";
  section 4 "mode precondition").  0x421 byte 0 = 0x01 selects CAN command mode;
  then 0x111 motion commands drive it and 0x441 clears errors.  The RC state
  (0x241, below) reports a transmitter with its sticks centred that never drives the
  base, so nothing overrides CAN command mode.
* Published whatever the mode (the SDK detects protocol V2 passively on the first
  0x221 or 0x241 within 5 s, appendix and section 6 "emulator start-up contract"),
  at the Scout 2.0 manual v1.3.0 periods (section 2): 0x211 system state 100 ms,
  0x221 motion state 20 ms, 0x251-0x254 and 0x261-0x264 actuator states 20 ms,
  0x311 odometry 20 ms.  Every frame DLC 8 with all bytes defined (appendix).
* 0x241 RC state every ``rc_state_period_ms`` (20 ms; the reference gives no period):
  the Scout Mini's RC receiver with the transmitter on, every switch up (SWB up is the
  manual's precondition for CAN command mode, section 4) and the sticks centred.  The
  vendor's Python SDK (pyagxrobots) detects protocol V2 only from 0x241, so without it
  that SDK never leaves its detection loop.  The sticks never drive the base.
* The groups are staggered by ``stagger_ms`` (0x221 at power-on, then 0x241, 0x251-0x254,
  0x261-0x264, 0x311 and 0x211 4, 8 ... 20 ms later) rather than sent in one burst: a
  controller spreads its transmissions, and the Python SDK's detection loop reads with a
  10 ms timeout and crashes on the first gap longer than that (it dereferences the None
  of a timed-out ``recv``).
* Communication protection (section 4): after a 0x111 has been received, if no next
  one arrives within 500 ms the base sets its speed to 0.  It reports this in 0x211 as
  error code 0x0200 "high-level (host) communication" (SDK masks, section 3) and, our
  choice (the reference does not say), vehicle state 0x02 "exception" while any error
  bit is set.  The flag stays set until 0x441 clears it; driving resumes with the next
  0x111 (the SDK sends no 0x441 of its own, section 4/appendix), unless
  ``BaseCanParams.hold_stop_until_clear`` asks for the stop to be held until then.
* Commands are clamped to the Scout Mini limits (section 5, SDK ``ScoutMiniLimits``),
  since the SDK's V2 path sends whatever it is given (appendix).

The vehicle model plugs in through two calls: ``command`` (the (v, omega) the wheel
loops are asked to track now, zero in standby and under protection) and
``set_feedback(BaseFeedback)`` (measured body velocity, per-actuator speed, current
and position, wheel odometry), published on the next due frames.
``SkidSteerOdometer`` turns a body (v, omega) into such a feedback for a model that
has no wheels of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import can

from emulator.codecs import agilex as ax

NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class BaseCanParams:
    """Timing, limits and constant readings of the emulated base; periods in ms."""

    system_state_period_ms: float = 100.0  # 0x211 (section 2: Scout 2.0 manual v1.3.0)
    motion_state_period_ms: float = 20.0  # 0x221
    actuator_hs_period_ms: float = 20.0  # 0x251-0x254
    actuator_ls_period_ms: float = 20.0  # 0x261-0x264 (Scout 2.0; Tracer 100 ms)
    odometry_period_ms: float = 20.0  # 0x311
    rc_state_period_ms: float = 20.0  # 0x241 (0: not sent; no period in the reference)
    stagger_ms: float = 4.0  # group k first sent k * stagger_ms after power-on
    command_timeout_ms: float = 500.0  # 0x111 receive timeout (section 4)
    poll_ms: float = 1.0  # how often the node looks at its receive queue (emulation granularity)
    max_linear_mps: float = 3.0  # section 5, ScoutMiniLimits
    max_angular_radps: float = 2.5235  # section 5, ScoutMiniLimits
    hold_stop_until_clear: bool = False  # after a protection stop, ignore 0x111 until 0x441 clears
    # Constant readings (assumptions: the reference gives no Scout Mini values; a 24 V pack,
    # above the manual's 23.5 V under-voltage alarm, section 3 "Fault byte").
    battery_voltage_v: float = 25.0
    driver_temperature_c: int = 30
    motor_temperature_c: int = 30

    def __post_init__(self) -> None:
        problems = []
        for name in ("system_state_period_ms", "motion_state_period_ms", "actuator_hs_period_ms",
                     "actuator_ls_period_ms", "odometry_period_ms", "command_timeout_ms", "poll_ms",
                     "max_linear_mps", "max_angular_radps", "battery_voltage_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                problems.append(f"{name}={v!r}: must be a finite number > 0")
        for name in ("rc_state_period_ms", "stagger_ms"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                problems.append(f"{name}={v!r}: must be a finite number >= 0")
        for name in ("driver_temperature_c", "motor_temperature_c"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not -128 <= v <= 127:
                problems.append(f"{name}={v!r}: must be an integer in [-128, 127] degC")
        if problems:
            raise ValueError("invalid BaseCanParams: " + "; ".join(problems))


@dataclass(frozen=True)
class BaseCommand:
    """What the base asks its wheel loops for: body (v, omega), after mode gate, protection and clamp."""

    linear_mps: float = 0.0
    angular_radps: float = 0.0

    def as_tuple(self) -> tuple[float, float]:
        return (self.linear_mps, self.angular_radps)


ZERO4 = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class BaseFeedback:
    """Measurements the vehicle model hands the base; per-actuator tuples are actuators 1..4.

    Motor speed and current are what 0x251-0x254 carry (RPM, A); position is a free-running
    encoder count (wrapped to int32 on the wire); odometry is each side's travelled distance
    (m, int32 mm on the wire).  Values beyond the wire range saturate (counters wrap).
    """

    linear_mps: float = 0.0
    angular_radps: float = 0.0
    motor_rpm: tuple[float, float, float, float] = ZERO4
    motor_current_a: tuple[float, float, float, float] = ZERO4
    motor_position_pulses: tuple[int, int, int, int] = (0, 0, 0, 0)
    odometry_left_m: float = 0.0
    odometry_right_m: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        for name in ("linear_mps", "angular_radps", "odometry_left_m", "odometry_right_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                problems.append(f"{name}={v!r}: must be a finite number")
        for name in ("motor_rpm", "motor_current_a", "motor_position_pulses"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or len(v) != ax.ACTUATOR_COUNT:
                problems.append(f"{name}={v!r}: must be a tuple of {ax.ACTUATOR_COUNT} values (actuators 1..4)")
                continue
            for x in v:
                bad = isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                if name == "motor_position_pulses":
                    bad = isinstance(x, bool) or not isinstance(x, int)
                if bad:
                    problems.append(f"{name}={v!r}: {x!r} is not a finite {'integer' if name.endswith('pulses') else 'number'}")
                    break
        if problems:
            raise ValueError("invalid BaseFeedback: " + "; ".join(problems))


@dataclass(frozen=True)
class SkidSteerGeometry:
    """Wheel geometry for ``SkidSteerOdometer``.

    Track and wheel radius: AgileX's simulation model (agilexrobotics/ugv_gazebo_sim,
    scout/scout_description/urdf/scout_mini.xacro: track 0.4563536, wheel_radius 0.16);
    hub motors are assumed (gear ratio 1) and the encoder resolution is an assumption.
    Actuators are numbered counter-clockwise from the front right wheel (same file's
    comment), so 1 and 4 are on the right, 2 and 3 on the left.  The RPM sign is positive
    when the wheel drives the rover forward (our convention; the reference gives none).
    """

    track_m: float = 0.4563536
    wheel_radius_m: float = 0.16
    gear_ratio: float = 1.0
    pulses_per_rev: int = 4096
    right_actuators: tuple[int, ...] = (1, 4)
    left_actuators: tuple[int, ...] = (2, 3)

    def __post_init__(self) -> None:
        for name in ("track_m", "wheel_radius_m", "gear_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SkidSteerGeometry.{name}={v!r}: must be a finite number > 0")
        if not (isinstance(self.pulses_per_rev, int) and self.pulses_per_rev > 0):
            raise ValueError(f"SkidSteerGeometry.pulses_per_rev={self.pulses_per_rev!r}: must be an int > 0")
        if sorted(self.right_actuators + self.left_actuators) != [1, 2, 3, 4]:
            raise ValueError(f"SkidSteerGeometry: right_actuators {self.right_actuators} and left_actuators "
                             f"{self.left_actuators} must split actuators 1..4 between them")


class SkidSteerOdometer:
    """Integrates a body (v, omega) into wheel speeds, encoder positions and side odometry (pure, no I/O).

    Left wheel speed v - omega * track / 2, right v + omega * track / 2 (skid steering without slip).
    """

    def __init__(self, geometry: SkidSteerGeometry = SkidSteerGeometry()) -> None:
        self.g = geometry
        self.left_m = 0.0
        self.right_m = 0.0

    def update(self, linear_mps: float, angular_radps: float, dt_s: float,
               motor_current_a: tuple[float, float, float, float] = ZERO4) -> BaseFeedback:
        """Advance by ``dt_s`` at the given body velocity and return the feedback for the base."""
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s={dt_s!r}: must be a finite number >= 0")
        g = self.g
        half = 0.5 * angular_radps * g.track_m
        v_left, v_right = linear_mps - half, linear_mps + half
        self.left_m += v_left * dt_s
        self.right_m += v_right * dt_s
        rpm_per_mps = 60.0 * g.gear_ratio / (2.0 * math.pi * g.wheel_radius_m)
        pulses_per_m = g.pulses_per_rev * g.gear_ratio / (2.0 * math.pi * g.wheel_radius_m)
        rpm = [0.0] * 4
        pos = [0] * 4
        for a in g.right_actuators:
            rpm[a - 1] = v_right * rpm_per_mps
            pos[a - 1] = int(round(self.right_m * pulses_per_m))
        for a in g.left_actuators:
            rpm[a - 1] = v_left * rpm_per_mps
            pos[a - 1] = int(round(self.left_m * pulses_per_m))
        return BaseFeedback(float(linear_mps), float(angular_radps), tuple(rpm), tuple(motor_current_a),
                            tuple(pos), self.left_m, self.right_m)


@dataclass
class BaseCanStats:
    """Counters of the node (summary.json ``world.base``)."""

    rx_frames: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    commands_applied: int = 0
    commands_clamped: int = 0
    ignored_not_can_mode: int = 0  # 0x111 / 0x441 received outside CAN command mode
    ignored_held_stop: int = 0  # 0x111 refused while hold_stop_until_clear holds the stop
    mode_changes: int = 0
    protection_stops: int = 0
    error_clears: int = 0
    bad_frames: int = 0  # our ids with undecodable data
    foreign_frames: int = 0  # other ids, extended / remote / error / FD frames
    tx_by_id: dict[int, int] = field(default_factory=dict)
    last_bad_frame: str = ""


def _sat_round(x: float, lo: int, hi: int) -> int:
    r = int(round(x))
    return lo if r < lo else (hi if r > hi else r)


def _wrap32(n: int) -> int:
    return ((int(n) + (1 << 31)) % (1 << 32)) - (1 << 31)


def _sat(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


class ScoutBaseCanNode:
    """The base's CAN node on a python-can bus (virtual, socketcan or the SLCAN adapter's far end).

    Drive it with ``step(now_ns)`` at or before ``next_wakeup_ns()``; it drains the bus
    without blocking, applies commands, enforces the 500 ms protection and publishes the
    frames that are due.  It does not own the bus (the world's device); it never closes it.
    """

    # in the order of their first transmission (``stagger_ms`` apart): 0x221 first, at power-on, for the C++
    # SDK's detector, then 0x241 for the Python SDK's
    GROUPS = ("motion", "rc", "actuator_hs", "actuator_ls", "odometry", "system")

    def __init__(self, bus: can.BusABC, params: BaseCanParams = BaseCanParams(), *, start_ns: int = 0,
                 events: Any = None) -> None:
        if not isinstance(params, BaseCanParams):
            raise TypeError(f"params must be a BaseCanParams, got {type(params).__name__}")
        self.bus = bus
        self.p = params
        self.events = events
        self.stats = BaseCanStats()
        self.mode = ax.ControlMode.STANDBY  # power-on state without RC (section 3, 0x421)
        self.error_code = ax.ErrorCode(0)
        self.driver_faults = [ax.DriverState(0)] * ax.ACTUATOR_COUNT
        self.protection_active = False
        self.feedback = BaseFeedback()
        self._command = BaseCommand()
        self._last_cmd_ns: Optional[int] = None  # armed while not None (a 0x111 was accepted)
        self._count = 0  # 0x211 rolling counter
        self._period_ns = {
            "system": int(round(params.system_state_period_ms * NS_PER_MS)),
            "motion": int(round(params.motion_state_period_ms * NS_PER_MS)),
            "actuator_hs": int(round(params.actuator_hs_period_ms * NS_PER_MS)),
            "actuator_ls": int(round(params.actuator_ls_period_ms * NS_PER_MS)),
            "odometry": int(round(params.odometry_period_ms * NS_PER_MS)),
            "rc": int(round(params.rc_state_period_ms * NS_PER_MS)),
        }
        self._rc_count = 0
        self._timeout_ns = int(round(params.command_timeout_ms * NS_PER_MS))
        self._poll_ns = max(1, int(round(params.poll_ms * NS_PER_MS)))
        stagger = int(round(params.stagger_ms * NS_PER_MS))
        self._groups = tuple(g for g in self.GROUPS if self._period_ns[g] > 0)
        self._due = {g: int(start_ns) + k * stagger for k, g in enumerate(self._groups)}
        self._last_step_ns: Optional[int] = None
        self._start_ns = int(start_ns)

    # -- the vehicle model's side ------------------------------------------------------
    @property
    def command(self) -> BaseCommand:
        """The body velocity the wheel loops must track now (zero unless driven in CAN mode)."""
        return self._command

    def set_feedback(self, feedback: BaseFeedback) -> None:
        """Measurements to publish from the next due frames on."""
        if not isinstance(feedback, BaseFeedback):
            raise TypeError(f"feedback must be a BaseFeedback, got {type(feedback).__name__}")
        self.feedback = feedback

    def inject_error(self, errors: int) -> None:
        """Set 0x211 error bits (world faults: battery, motor communication ...); 0x441 clears them."""
        bits = int(errors)
        if not 0 <= bits <= ax.ERROR_CODE_DEFINED:
            raise ValueError(f"errors=0x{bits:X}: only bits of ErrorCode (mask 0x{ax.ERROR_CODE_DEFINED:04X})")
        self.error_code = ax.ErrorCode(self.error_code | bits)

    def inject_driver_fault(self, actuator: int, state: int) -> None:
        """Set fault bits of actuator 1..4's driver (0x261-0x264 byte 5); 0x441 0 or the actuator clears them."""
        bits = int(state)
        if not isinstance(actuator, int) or not 1 <= actuator <= ax.ACTUATOR_COUNT:
            raise ValueError(f"actuator={actuator!r}: must be 1..{ax.ACTUATOR_COUNT}")
        if bits & ~int(ax.DRIVER_FAULT_BITS):
            raise ValueError(f"state=0x{bits:02X}: only fault bits (mask 0x{int(ax.DRIVER_FAULT_BITS):02X}); "
                             "enabled/reset are the base's own")
        self.driver_faults[actuator - 1] = ax.DriverState(self.driver_faults[actuator - 1] | bits)

    @property
    def vehicle_state(self) -> ax.VehicleState:
        return ax.VehicleState.EXCEPTION if self.error_code else ax.VehicleState.NORMAL

    # -- Component-like driving --------------------------------------------------------
    def next_wakeup_ns(self) -> int:
        t = min(self._due.values())
        if self._last_cmd_ns is not None:
            t = min(t, self._last_cmd_ns + self._timeout_ns)
        base = self._last_step_ns if self._last_step_ns is not None else self._start_ns
        return min(t, base + self._poll_ns)

    def step(self, now_ns: int) -> None:
        now_ns = int(now_ns)
        if self._last_step_ns is not None and now_ns < self._last_step_ns:
            raise ValueError(f"time went backwards: step({now_ns}) after step({self._last_step_ns})")
        self._last_step_ns = now_ns
        # Frames waiting in the queue arrived before now: handle them before the deadline check.
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            self._handle(msg, now_ns)
        if self._last_cmd_ns is not None and now_ns - self._last_cmd_ns >= self._timeout_ns:
            self._protection_stop(now_ns)
        for group in self._groups:
            due = self._due[group]
            if due <= now_ns:
                self._publish(group, now_ns)
                period = self._period_ns[group]
                # Keep the phase; if steps came late, skip the periods missed rather than burst.
                self._due[group] = due + period * ((now_ns - due) // period + 1)

    # -- receive -----------------------------------------------------------------------
    def _handle(self, msg: can.Message, now_ns: int) -> None:
        self.stats.rx_frames += 1
        if (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd
                or msg.arbitration_id not in ax.HOST_TO_BASE_IDS):
            self.stats.foreign_frames += 1
            return
        try:
            frame = ax.decode(msg.arbitration_id, msg.data)
        except ax.FrameError as exc:
            self.stats.bad_frames += 1
            self.stats.last_bad_frame = str(exc)
            return
        if isinstance(frame, ax.ControlModeConfig):
            self._set_mode(frame.mode, now_ns)
        elif self.mode != ax.ControlMode.CAN_COMMAND:
            self.stats.ignored_not_can_mode += 1  # standby answers only 0x421 (section 4)
        elif isinstance(frame, ax.MotionCommand):
            self._apply(frame, now_ns)
        elif isinstance(frame, ax.ErrorClear):
            self._clear(frame.target, now_ns)

    def _set_mode(self, mode: ax.ControlMode, now_ns: int) -> None:
        if mode == self.mode:
            return
        self.stats.mode_changes += 1
        self.mode = mode
        if mode != ax.ControlMode.CAN_COMMAND:
            self._command = BaseCommand()
            self._last_cmd_ns = None
        self._emit("base_mode", now_ns, mode=mode.name.lower())

    def _apply(self, cmd: ax.MotionCommand, now_ns: int) -> None:
        if self.protection_active and self.p.hold_stop_until_clear and self.error_code & ax.ErrorCode.HOST_COMM:
            self.stats.ignored_held_stop += 1
            return
        v = _sat(cmd.linear_mps, self.p.max_linear_mps)
        w = _sat(cmd.angular_radps, self.p.max_angular_radps)
        if v != cmd.linear_mps or w != cmd.angular_radps:
            self.stats.commands_clamped += 1
        self._command = BaseCommand(v, w)
        self._last_cmd_ns = now_ns
        self.stats.commands_applied += 1
        if self.protection_active:
            self.protection_active = False
            self._emit("base_comm_resumed", now_ns)

    def _protection_stop(self, now_ns: int) -> None:
        last = self._last_cmd_ns
        self._command = BaseCommand()
        self._last_cmd_ns = None  # disarmed until the next 0x111
        self.protection_active = True
        self.error_code = ax.ErrorCode(self.error_code | ax.ErrorCode.HOST_COMM)
        self.stats.protection_stops += 1
        self._emit("base_comm_protection", now_ns, last_command_ns=last, timeout_ms=self.p.command_timeout_ms)

    def _clear(self, target: ax.ErrorClearTarget, now_ns: int) -> None:
        self.stats.error_clears += 1
        if target == ax.ErrorClearTarget.ALL:
            self.error_code = ax.ErrorCode(0)
            self.driver_faults = [ax.DriverState(0)] * ax.ACTUATOR_COUNT
        else:
            n = int(target)
            self.error_code = ax.ErrorCode(self.error_code & ~ax.motor_comm_error(n))
            self.driver_faults[n - 1] = ax.DriverState(0)
        self._emit("base_error_clear", now_ns, target=target.name.lower(), error_code=int(self.error_code))

    # -- transmit ----------------------------------------------------------------------
    def _frames(self, group: str) -> list[ax.AgilexFrame]:
        fb = self.feedback
        if group == "system":
            frame = ax.SystemState(self.vehicle_state, self.mode, self.p.battery_voltage_v,
                                   int(self.error_code), self._count)
            self._count = (self._count + 1) & 0xFF
            return [frame]
        if group == "motion":
            lim = ax.INT16[1] * ax.VELOCITY_SCALE
            return [ax.MotionState(_sat(fb.linear_mps, lim), _sat(fb.angular_radps, lim))]
        if group == "actuator_hs":
            return [ax.ActuatorHighSpeed(i + 1, _sat_round(fb.motor_rpm[i], *ax.INT16),
                                         _sat_round(fb.motor_current_a[i] / ax.CURRENT_SCALE, *ax.INT16)
                                         * ax.CURRENT_SCALE,
                                         _wrap32(fb.motor_position_pulses[i]))
                    for i in range(ax.ACTUATOR_COUNT)]
        if group == "actuator_ls":
            enabled = ax.DriverState.DRIVER_ENABLED if self.mode == ax.ControlMode.CAN_COMMAND else ax.DriverState(0)
            return [ax.ActuatorLowSpeed(i + 1, self.p.battery_voltage_v, self.p.driver_temperature_c,
                                        self.p.motor_temperature_c, int(self.driver_faults[i] | enabled))
                    for i in range(ax.ACTUATOR_COUNT)]
        if group == "odometry":
            mm = 1.0 / ax.ODOMETRY_SCALE
            return [ax.Odometry(_wrap32(round(fb.odometry_left_m * mm)) * ax.ODOMETRY_SCALE,
                                _wrap32(round(fb.odometry_right_m * mm)) * ax.ODOMETRY_SCALE)]
        if group == "rc":
            frame = ax.RcState(count=self._rc_count)
            self._rc_count = (self._rc_count + 1) & 0xFF
            return [frame]
        raise KeyError(group)

    def _publish(self, group: str, now_ns: int) -> None:
        for frame in self._frames(group):
            msg = ax.to_can_message(frame, timestamp=now_ns / 1e9)
            try:
                self.bus.send(msg)
            except can.CanError:
                self.stats.tx_errors += 1  # a full queue drops the frame, as a CAN controller would
                continue
            self.stats.tx_frames += 1
            self.stats.tx_by_id[msg.arbitration_id] = self.stats.tx_by_id.get(msg.arbitration_id, 0) + 1

    def _emit(self, kind: str, now_ns: int, **fields: Any) -> None:
        if self.events is not None:
            self.events.emit(kind, now_ns, **fields)

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {"mode": self.mode.name.lower(), "error_code": int(self.error_code),
                "protection_active": self.protection_active, "rx_frames": s.rx_frames, "tx_frames": s.tx_frames,
                "tx_errors": s.tx_errors, "commands_applied": s.commands_applied,
                "commands_clamped": s.commands_clamped, "ignored_not_can_mode": s.ignored_not_can_mode,
                "ignored_held_stop": s.ignored_held_stop, "mode_changes": s.mode_changes,
                "protection_stops": s.protection_stops, "error_clears": s.error_clears,
                "bad_frames": s.bad_frames, "foreign_frames": s.foreign_frames,
                "tx_by_id": {f"0x{k:03X}": v for k, v in sorted(s.tx_by_id.items())}}
