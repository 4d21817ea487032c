"""The safe VM's driver of the Scout Mini base on usb0 (AgileX protocol V2), non-blocking, driven by the caller's period.

What it does, after the vendor SDK (reference/agilex_scout_can.md, sections cited as
"section N"; "appendix" = how the SDK behaves on the bus):

* Protocol detection, passive as in ``ugv_sdk`` ``ProtocolDectctor`` (section 1,
  appendix): nothing is sent; a 0x151 frame marks V1, a 0x221 or 0x241 frame marks V2
  (0x211 and 0x311 do not count); at each poll after one was seen the version is
  decided, both seen -> UNKNOWN; nothing within 5 s (``DetectProtocolVersion(5)``) ->
  UNKNOWN.  The SDK checks every 50 ms; here every ``poll`` (the caller's period).
  Only V2 is driven: V1 or UNKNOWN leave the driver refusing commands.
* On V2, ``EnableCommandedMode()``: one 0x421 ``01 00 00 00 00 00 00 00`` (DLC 8),
  as scout_ros2 does right after connecting (section 6, appendix).  Unlike the SDK,
  which never reads the mode byte of 0x211, the driver re-sends 0x421 when a 0x211
  reports standby or UART mode (a base that rebooted), unless ``reassert_mode`` is off.
* One 0x111 per ``set_motion`` call (no internal periodic sender, like the SDK); the
  caller calls it every control period, well inside the base's 500 ms timeout (section 4).
  Values are clamped to the Scout Mini limits (section 5) and rounded to 1 mm/s and
  1 mrad/s (the SDK truncates and does not clamp: appendix).
* Feedback: the latest 0x211, 0x221, 0x251-0x254, 0x261-0x264 and 0x311 with their
  receive times; ``motion_fresh`` says whether 0x221 (20 ms period) is recent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Optional

import can

from emulator.codecs import agilex as ax

NS_PER_MS = 1_000_000


class ProtocolVersion(str, Enum):
    """The SDK's ``ProtocolVersion`` (``UNKONWN`` in its spelling)."""

    UNKNOWN = "unknown"
    AGX_V1 = "agx_v1"
    AGX_V2 = "agx_v2"


class Detection(str, Enum):
    DETECTING = "detecting"
    DONE = "done"


@dataclass(frozen=True)
class DriverParams:
    detect_timeout_s: float = 5.0  # DetectProtocolVersion(5) (section 1)
    auto_enable: bool = True  # send 0x421 as soon as V2 is detected (scout_ros2, section 6)
    reassert_mode: bool = True  # re-send 0x421 when 0x211 says the base left CAN command mode
    max_linear_mps: float = 3.0  # section 5, ScoutMiniLimits
    max_angular_radps: float = 2.5235  # section 5, ScoutMiniLimits
    feedback_timeout_ms: float = 100.0  # 0x221 older than this (5 periods of 20 ms) is stale

    def __post_init__(self) -> None:
        for name in ("detect_timeout_s", "max_linear_mps", "max_angular_radps", "feedback_timeout_ms"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"DriverParams.{name}={v!r}: must be a finite number > 0")


@dataclass(frozen=True)
class CommandResult:
    """Outcome of ``set_motion``: the frame that was (or would have been) sent, and why not if not."""

    sent: bool
    command: ax.MotionCommand
    clamped: bool = False
    reason: str = ""


@dataclass
class DriverStats:
    rx_frames: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    motion_commands: int = 0
    refused_commands: int = 0
    mode_requests: int = 0
    mode_reasserts: int = 0
    error_clears: int = 0
    bad_frames: int = 0
    foreign_frames: int = 0
    last_bad_frame: str = ""


@dataclass
class BaseStateView:
    """The latest frame of each kind from the base and when it arrived (ns, caller's clock); None until seen."""

    system: Optional[ax.SystemState] = None
    system_ns: Optional[int] = None
    motion: Optional[ax.MotionState] = None
    motion_ns: Optional[int] = None
    actuator_hs: dict[int, ax.ActuatorHighSpeed] = field(default_factory=dict)  # actuator 1..4
    actuator_ls: dict[int, ax.ActuatorLowSpeed] = field(default_factory=dict)
    odometry: Optional[ax.Odometry] = None
    odometry_ns: Optional[int] = None


def _clip(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


class ScoutBaseDriver:
    """Driver of the base on a python-can bus (usually the CanTap around usb0, so can.log records it all).

    Call ``poll(now_ns)`` every period before reading feedback or commanding; then
    ``set_motion(v, omega, now_ns)``.  The driver never blocks and never owns the bus.
    """

    def __init__(self, bus: can.BusABC, params: DriverParams = DriverParams(), *, start_ns: int,
                 events: Any = None) -> None:
        if not isinstance(params, DriverParams):
            raise TypeError(f"params must be a DriverParams, got {type(params).__name__}")
        self.bus = bus
        self.p = params
        self.events = events
        self.stats = DriverStats()
        self.state = BaseStateView()
        self.protocol = ProtocolVersion.UNKNOWN
        self.detection = Detection.DETECTING
        self.mode_enabled = False  # 0x421 CAN command mode sent
        self._detect_start_ns = int(start_ns)
        self._v1_seen = False
        self._v2_seen = False
        self._detect_ns: Optional[int] = None
        self._timeout_ns = int(round(params.detect_timeout_s * 1e9))
        self._feedback_timeout_ns = int(round(params.feedback_timeout_ms * NS_PER_MS))

    # -- detection ---------------------------------------------------------------------
    def restart_detection(self, now_ns: int) -> None:
        """Start a new 5 s detection window (the SDK detects once, at start-up; this is for a later retry)."""
        self.protocol = ProtocolVersion.UNKNOWN
        self.detection = Detection.DETECTING
        self.mode_enabled = False
        self._v1_seen = self._v2_seen = False
        self._detect_start_ns = int(now_ns)
        self._detect_ns = None

    @property
    def ready(self) -> bool:
        """True when the base speaks V2 and CAN command mode has been requested: commands go out."""
        return self.protocol is ProtocolVersion.AGX_V2 and self.mode_enabled

    @property
    def detected_at_ns(self) -> Optional[int]:
        return self._detect_ns

    def _decide(self, now_ns: int) -> None:
        if self._v1_seen or self._v2_seen:
            if self._v1_seen and self._v2_seen:
                self.protocol = ProtocolVersion.UNKNOWN  # "make sure only one version is detected"
            elif self._v1_seen:
                self.protocol = ProtocolVersion.AGX_V1
            else:
                self.protocol = ProtocolVersion.AGX_V2
        elif now_ns - self._detect_start_ns >= self._timeout_ns:
            self.protocol = ProtocolVersion.UNKNOWN
        else:
            return
        self.detection = Detection.DONE
        self._detect_ns = now_ns
        self._emit("base_protocol", now_ns, protocol=self.protocol.value,
                   after_ms=(now_ns - self._detect_start_ns) / NS_PER_MS)
        if self.protocol is ProtocolVersion.AGX_V2 and self.p.auto_enable:
            self.enable_commanded_mode(now_ns)

    # -- receive -----------------------------------------------------------------------
    def poll(self, now_ns: int) -> int:
        """Drain the receive queue without blocking, update the feedback and the detection; frames read."""
        n = 0
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            n += 1
            self._handle(msg, now_ns)
        if self.detection is Detection.DETECTING:
            self._decide(now_ns)
        return n

    def _handle(self, msg: can.Message, now_ns: int) -> None:
        self.stats.rx_frames += 1
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            self.stats.foreign_frames += 1
            return
        cid = msg.arbitration_id
        if cid == ax.V1_SYSTEM_STATE_ID:
            self._v1_seen = True
        elif cid in (ax.MOTION_STATE_ID, ax.RC_STATE_ID):
            self._v2_seen = True
        if cid not in ax.BASE_TO_HOST_IDS:
            self.stats.foreign_frames += 1
            return
        try:
            frame = ax.decode(cid, msg.data)
        except ax.FrameError as exc:
            self.stats.bad_frames += 1
            self.stats.last_bad_frame = str(exc)
            return
        st = self.state
        if isinstance(frame, ax.SystemState):
            st.system, st.system_ns = frame, now_ns
            if (self.mode_enabled and self.p.reassert_mode
                    and frame.control_mode in (ax.ControlMode.STANDBY, ax.ControlMode.UART)):
                self.stats.mode_reasserts += 1
                self._emit("base_mode_reassert", now_ns, reported=frame.control_mode.name.lower())
                self._send(ax.ControlModeConfig(ax.ControlMode.CAN_COMMAND))
        elif isinstance(frame, ax.MotionState):
            st.motion, st.motion_ns = frame, now_ns
        elif isinstance(frame, ax.ActuatorHighSpeed):
            st.actuator_hs[frame.actuator] = frame
        elif isinstance(frame, ax.ActuatorLowSpeed):
            st.actuator_ls[frame.actuator] = frame
        elif isinstance(frame, ax.Odometry):
            st.odometry, st.odometry_ns = frame, now_ns

    # -- feedback views ----------------------------------------------------------------
    def motion_fresh(self, now_ns: int) -> bool:
        """A 0x221 arrived within ``feedback_timeout_ms``."""
        t = self.state.motion_ns
        return t is not None and now_ns - t <= self._feedback_timeout_ns

    @property
    def measured(self) -> tuple[float, float]:
        """(v, omega) from the latest 0x221; (0, 0) before the first one (check ``motion_fresh``)."""
        m = self.state.motion
        return (m.linear_mps, m.angular_radps) if m is not None else (0.0, 0.0)

    @property
    def base_errors(self) -> ax.ErrorCode:
        """Error bits of the latest 0x211 (0 before the first one)."""
        s = self.state.system
        return s.errors if s is not None else ax.ErrorCode(0)

    @property
    def base_mode(self) -> Optional[ax.ControlMode]:
        s = self.state.system
        return s.control_mode if s is not None else None

    # -- transmit ----------------------------------------------------------------------
    def _send(self, frame: ax.AgilexFrame) -> bool:
        try:
            self.bus.send(ax.to_can_message(frame))
        except can.CanError as exc:
            self.stats.tx_errors += 1
            self.stats.last_bad_frame = f"send 0x{frame.can_id:03X} failed: {exc}"
            return False
        self.stats.tx_frames += 1
        return True

    def enable_commanded_mode(self, now_ns: int) -> bool:
        """Send 0x421 CAN command mode (the SDK's ``EnableCommandedMode``); True if it went out."""
        self.stats.mode_requests += 1
        ok = self._send(ax.ControlModeConfig(ax.ControlMode.CAN_COMMAND))
        if ok:
            self.mode_enabled = True
            self._emit("base_mode_request", now_ns, mode="can_command")
        return ok

    def clamp(self, linear_mps: float, angular_radps: float) -> tuple[float, float]:
        """(v, omega) limited to the base's ``max_linear_mps`` / ``max_angular_radps``: what a 0x111 carries."""
        return _clip(linear_mps, self.p.max_linear_mps), _clip(angular_radps, self.p.max_angular_radps)

    def set_motion(self, linear_mps: float, angular_radps: float, now_ns: int) -> CommandResult:
        """Send one 0x111 (clamped to the limits); refused with the reason until ``ready``."""
        for name, x in (("linear_mps", linear_mps), ("angular_radps", angular_radps)):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"{name}={x!r}: a motion command must be a finite number (0 to stop)")
        v, w = self.clamp(float(linear_mps), float(angular_radps))
        cmd = ax.MotionCommand(v, w)
        clamped = v != linear_mps or w != angular_radps
        if not self.ready:
            self.stats.refused_commands += 1
            return CommandResult(False, cmd, clamped, self._not_ready_reason())
        if not self._send(cmd):
            return CommandResult(False, cmd, clamped, "bus send failed: " + self.stats.last_bad_frame)
        self.stats.motion_commands += 1
        return CommandResult(True, cmd, clamped)

    def stop(self, now_ns: int) -> CommandResult:
        return self.set_motion(0.0, 0.0, now_ns)

    def clear_errors(self, now_ns: int, target: ax.ErrorClearTarget = ax.ErrorClearTarget.ALL) -> bool:
        """Send 0x441 (the SDK's ``ResetRobotState``); the base honours it in CAN command mode only."""
        ok = self._send(ax.ErrorClear(ax.ErrorClearTarget(target)))
        if ok:
            self.stats.error_clears += 1
            self._emit("base_error_clear_request", now_ns, target=ax.ErrorClearTarget(target).name.lower())
        return ok

    def _not_ready_reason(self) -> str:
        if self.detection is Detection.DETECTING:
            return "protocol detection in progress (waiting for 0x221/0x241 from the base)"
        if self.protocol is ProtocolVersion.AGX_V1:
            return "the base speaks AgileX protocol V1; this driver speaks V2 only"
        if self.protocol is ProtocolVersion.UNKNOWN:
            return ("protocol unknown: no 0x221/0x241 within the detection timeout, or V1 and V2 frames both "
                    "seen; check usb0 and call restart_detection()")
        return "CAN command mode not requested yet (call enable_commanded_mode())"

    def _emit(self, kind: str, now_ns: int, **fields: Any) -> None:
        if self.events is not None:
            self.events.emit(kind, now_ns, **fields)

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {"protocol": self.protocol.value, "detection": self.detection.value,
                "detected_at_ns": self._detect_ns, "ready": self.ready,
                "base_errors": int(self.base_errors), "rx_frames": s.rx_frames, "tx_frames": s.tx_frames,
                "tx_errors": s.tx_errors, "motion_commands": s.motion_commands,
                "refused_commands": s.refused_commands, "mode_requests": s.mode_requests,
                "mode_reasserts": s.mode_reasserts, "error_clears": s.error_clears,
                "bad_frames": s.bad_frames, "foreign_frames": s.foreign_frames}
