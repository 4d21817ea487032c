"""Rover application of the safe VM: the paper's safe_node -- LiDAR pre-processing, safety zones, actuation on CAN.

One periodic job, ``SafeNode``, every ``control_period_ms`` (100 ms, the LiDAR's
10 Hz: paper, rover "Hardware and on-board software"), on ``safe_vm.executive``:

1. operator commands from ``uart0`` (``ack``, ``status``, ``help``; also as
   ``$SHCMD,ack``): ``ack`` acknowledges a safety stop;
2. the base's feedback from ``usb0`` (``ScoutBaseDriver.poll``: protocol V2
   detection, 0x421 CAN command mode, 0x221 measured velocity);
3. every VLP-16 datagram waiting on ``eth0`` into ``LidarPreprocessor`` -> d =
   (d_-45, d_0, d_+45);
4. d on ``safe2rich`` (an ``emulator.messages`` vector, ``seq`` = the period number);
5. the actor's answer from ``rich2safe``: as in the paper ("the safe_node polls the
   Rich2Safe buffer ... The polling is supervised by a timer to guarantee that the
   task deadline is respected") the node polls every ``poll_us`` for the answer to
   *this* period's d (``VectorMsg.ref`` = its seq; ``max_answer_age`` periods of lag
   allowed, default 0) until ``answer_timeout_ms`` after the release;
6. the safety zones (``safe_vm.rover.zones``) on d and the answer -> (v, omega),
   then the zones' swept-path check of that command against the LiDAR's sector
   scan (slowed, or a safety stop, when the predicted footprint meets a point);
   no fresh answer by the timeout, a malformed or non-finite one -> stop (0, 0);
7. one 0x111 through ``ScoutBaseDriver.set_motion`` (every period, well inside the
   base's 500 ms protection);
8. a telemetry row (telemetry.csv) and a checksummed line on ``uart0``:
   ``$SHROV,t,mode,zone,d_r,d_f,d_l,v_req,w_req,v_app,w_app,v_meas*HH``.

Modes: INIT (LiDAR not yet complete or base not ready: stop), HP (the actor's
output applied as is), SAFE (the zones changed it: capped, or rotation only),
STALE (no usable actor output: stop), STOP (safety stop latched until ``ack``).

The safe node's execution time per period is measured from the release to the
0x111 (on ``ctx.clock``: it includes the wait for the rich VM, as the paper's
figure does), plus the node's own CPU time (``perf_counter_ns``, host time, also
in lockstep: reported under ``*_wall`` so determinism checks leave it out).

Phase: ``offset_ms`` (default 22 ms) places the period against the LiDAR's
sweep.  The head is at 0 deg azimuth at each whole 100 ms of the run clock (a
VLP-16 phase-locked to a PPS; both runtimes share the clock) and the world sends
its packets every 10 ms, so the three bins complete at 0.7 (front), 13.2
(right, -45 deg) and 88.2 ms (left, +45 deg) and reach the safe VM at 10, 20 and
90 ms: read at 22 ms they are 21, 9 and 34 ms old, the smallest worst age of the
three (at 12 ms the right bin would be 99 ms old).  The front thresholds hold
for d up to one revolution old; the lateral Z3 analysis uses this bound
(``safe_vm.rover.zones``).

Nothing here reads ``plants``: the world is reached through CAN, UDP and frames only.
"""

from __future__ import annotations

import gc
import math
import time
from collections import deque
from typing import Any

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from emulator import messages, nmea
from emulator.guest import Component, GuestContext
from safe_vm.apps._common import OperatorPort, command_text, percentiles
from safe_vm.executive import Executive, Task
from safe_vm.rover.base_driver import DriverParams, ScoutBaseDriver
from safe_vm.rover.lidar import LidarBinning, LidarPreprocessor, drain, prepare_socket
from safe_vm.rover.zones import ZONE_NAMES, SafetyZones, Zone, ZoneConfig

NS_PER_MS = 1_000_000
DEFAULT_LIDAR_HEIGHT_M = 0.35  # the VLP-16's origin above the floor (world: lidar_height_m)
STREAM_ADDRESS = "SHROV"
MODES = ("INIT", "HP", "SAFE", "STALE", "STOP")
SAMPLES = 100_000  # bounded rings for the percentiles (~3 h at 100 ms)
TELEMETRY_COLUMNS = ("t_s", "mode", "zone", "d_right", "d_front", "d_left", "v_req", "omega_req",
                     "v_applied", "omega_applied", "v_meas", "fresh", "node_us", "path", "contact_s")
COMMANDS = ("ack", "status", "help")


class RoverSafeParams(BaseModel):
    """``vms.safe_vm.application`` of the rover case study."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    control_period_ms: float = Field(100.0, ge=10, le=1000, description="the safe node's period (LiDAR: 100 ms)")
    offset_ms: float = Field(22.0, ge=0, description="release phase against the LiDAR sweep (see module docstring)")
    answer_timeout_ms: float = Field(50.0, gt=0, description="wait for the actor's answer after the release")
    poll_us: float = Field(1000.0, ge=50, le=50_000, description="poll interval of rich2safe while waiting")
    max_answer_age: int = Field(0, ge=0, le=5, description="periods an answer may lag this period's d")
    zones: dict[str, Any] = Field(default_factory=dict, description="safe_vm.rover.zones.ZoneConfig fields")
    zones_enabled: bool = Field(True, description="false: the actor's output goes to the motors unchecked (baseline)")
    lidar: dict[str, Any] = Field(default_factory=lambda: {"sensor_height_m": DEFAULT_LIDAR_HEIGHT_M},
                                  description="safe_vm.rover.lidar.LidarBinning fields")
    max_linear_mps: float = Field(3.0, gt=0, le=3.0, description="0x111 clamp (Scout Mini: 3 m/s)")
    max_angular_radps: float = Field(2.5235, gt=0, le=2.5235, description="0x111 clamp (Scout Mini: 2.5235 rad/s)")
    overrun: str = Field("skip", pattern="^(skip|catch_up)$")

    @model_validator(mode="after")
    def _timing(self) -> "RoverSafeParams":
        if self.offset_ms >= self.control_period_ms:
            raise ValueError(f"offset_ms ({self.offset_ms}) must be below control_period_ms ({self.control_period_ms})")
        if self.answer_timeout_ms >= self.control_period_ms:
            raise ValueError(f"answer_timeout_ms ({self.answer_timeout_ms}) must end inside the period "
                             f"({self.control_period_ms} ms)")
        return self


def validate_params(params: Any) -> tuple[RoverSafeParams, ZoneConfig, LidarBinning]:
    """The application block as models; a ValueError naming each bad field otherwise."""
    try:
        p = RoverSafeParams.model_validate(dict(params or {}))
    except ValidationError as exc:
        msgs = [f"vms.safe_vm.application.{'.'.join(str(x) for x in e['loc']) or '(block)'}: {e['msg']}"
                for e in exc.errors()]
        raise ValueError("invalid rover safe-VM parameters: " + "; ".join(msgs)
                         + f". Known fields: {sorted(RoverSafeParams.model_fields)}") from None
    try:
        zones = ZoneConfig.from_mapping(p.zones)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"vms.safe_vm.application.zones: {exc}") from None
    try:
        lidar = LidarBinning.from_mapping({"sensor_height_m": DEFAULT_LIDAR_HEIGHT_M, **p.lidar})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"vms.safe_vm.application.lidar: {exc}") from None
    return p, zones, lidar


def parse_command(line: str) -> str:
    """One operator line (plain text or ``$SHCMD,...``) -> "ack" | "status" | "help"; ValueError otherwise."""
    text = command_text(line)
    words = text.lower().split()
    if words in (["ack"], ["ack", "stop"], ["acknowledge"]):
        return "ack"
    if words in (["status"], ["?"]):
        return "status"
    if words == ["help"]:
        return "help"
    raise ValueError(f"unknown command {text[:24]!r}; try " + " | ".join(COMMANDS))


def _num(v: float, decimals: int, limit: float) -> str:
    if not math.isfinite(v):
        return ""
    return f"{max(-limit, min(limit, v)):.{decimals}f}"


def stream_line(t_s: float, mode: str, zone: Zone | None, d, v_req, w_req, v_app, w_app, v_meas) -> str:
    """The period's telemetry sentence (with CRLF); fields clamped so that its length is bounded."""
    fields = [f"{t_s:.3f}", mode, "" if zone is None else zone.name,
              *(_num(float(x), 2, 999.0) for x in d),
              _num(v_req, 3, 99.0), _num(w_req, 3, 99.0), _num(v_app, 3, 9.0), _num(w_app, 3, 9.0),
              _num(v_meas, 3, 9.0)]
    return nmea.sentence(STREAM_ADDRESS, fields)


class RoverSafe(Component):
    def __init__(self, ctx: GuestContext) -> None:
        self.ctx = ctx
        self.p, zcfg, binning = validate_params(ctx.params)
        missing = [n for n in ("safe2rich", "rich2safe") if n not in ctx.channels]
        if missing:
            raise ValueError(f"rover safe VM needs channels {missing}: declare them in channels: with "
                             "safe2rich written by safe_vm and rich2safe read by safe_vm")
        for dev, what in (("usb0", "the USB2CAN to the base"), ("eth0", "the LiDAR's ethernet")):
            if dev not in ctx.devices:
                raise ValueError(f"rover safe VM needs {dev} ({what}): add it to vms.safe_vm.devices")
        self.tx = ctx.channels["safe2rich"]
        self.rx = ctx.channels["rich2safe"]
        self.eth = ctx.devices["eth0"]
        self.rcvbuf = prepare_socket(self.eth)
        self.uart = ctx.devices.get("uart0")
        self.port = OperatorPort(self.uart, ctx.events)  # used only when the board has a uart0
        now = ctx.clock.now_ns()
        self.driver = ScoutBaseDriver(ctx.devices["usb0"], DriverParams(max_linear_mps=self.p.max_linear_mps,
                                                                        max_angular_radps=self.p.max_angular_radps),
                                      start_ns=now, events=ctx.events)
        self.pre = LidarPreprocessor(binning)
        self.zones = SafetyZones(zcfg)
        self.period_ns = int(round(self.p.control_period_ms * NS_PER_MS))
        self.timeout_ns = int(round(self.p.answer_timeout_ms * NS_PER_MS))
        self.poll_ns = int(round(self.p.poll_us * 1000))

        self.seq = 0
        self.publish_t: dict[int, int] = {}
        self._rx_seq = 0
        self._held: tuple[float, float] | None = None  # the newest well-formed, finite answer
        self._held_ref = -1  # the sample it answers
        self._e2e_ref = 0  # newest sample whose answer time is recorded
        self._waiting: tuple[int, int, int] | None = None  # (seq, release ns, deadline ns)
        self._poll_at: int | None = None
        self._cpu_ns = 0  # this period's node CPU time so far
        self.d = np.full(3, binning.no_return_m)
        self.mode = "INIT"
        self.zone: Zone | None = None
        self.last = {"v_req": math.nan, "w_req": math.nan, "v_app": 0.0, "w_app": 0.0}
        self.periods = 0
        self.mode_periods = {m: 0 for m in MODES}
        self.zone_periods = {n: 0 for n in ZONE_NAMES}
        self.zone_changes = 0
        self.stale_periods = 0
        self.answers_malformed = 0
        self.answers_invalid = 0
        self.answers_late = 0
        self.commands_sent = 0
        self.commands_refused = 0
        self.stop_latency: list[dict[str, Any]] = []
        self.path_periods = {"clear": 0, "slowed": 0, "blocked": 0, "unknown": 0}
        self.path_stops = 0
        self.node_ns: deque[int] = deque(maxlen=SAMPLES)
        self.cpu_ns: deque[int] = deque(maxlen=SAMPLES)
        self.e2e: deque[int] = deque(maxlen=SAMPLES)
        self.max_v_applied = 0.0

        if ctx.runtime == "hil":
            # this process is the safe VM: keep the cyclic collector away from what is built so far
            gc.collect()
            gc.freeze()
        task = Task("SafeNode", self.period_ns, self.period_ns, 3, self._safe_node,
                    offset_ns=int(round(self.p.offset_ms * NS_PER_MS)))
        self.exec = Executive([task], ctx.clock, overrun=self.p.overrun, events=ctx.events)

    # ------------------------------------------------------------------ Component
    def next_wakeup_ns(self) -> int:
        t = self.exec.next_wakeup_ns()
        return t if self._poll_at is None else min(t, self._poll_at)

    def step(self, now_ns: int) -> None:
        if self._poll_at is not None and now_ns >= self._poll_at:
            self._poll(now_ns)
        self.exec.step(now_ns)

    # ------------------------------------------------------------------ the period
    def _safe_node(self, now_ns: int) -> None:
        t0 = time.perf_counter_ns()
        if self._waiting is not None:  # cannot happen with answer_timeout < period; be explicit if it does
            self._act(now_ns, None, "STALE")
        self._operator(now_ns)
        self.driver.poll(now_ns)
        self.pre.feed(drain(self.eth))
        reading = self.pre.reading()
        self.d = reading.d
        if not reading.complete:
            self._cpu_ns = time.perf_counter_ns() - t0
            self._waiting = (0, now_ns, now_ns)
            self._act(now_ns, None, "INIT")
            return
        self.seq += 1
        t_pub = self.ctx.clock.now_ns() if not self.ctx.clock.is_virtual else now_ns  # hil: after the LiDAR work
        self.tx.write(messages.encode(messages.VectorMsg(self.seq, t_pub, tuple(float(x) for x in self.d))), t_pub)
        self.publish_t[self.seq] = t_pub
        self.publish_t.pop(self.seq - 16, None)
        self._waiting = (self.seq, now_ns, now_ns + self.timeout_ns)
        self._cpu_ns = time.perf_counter_ns() - t0
        self._poll(now_ns)

    def _poll(self, now_ns: int) -> None:
        t0 = time.perf_counter_ns()
        seq, _release, deadline = self._waiting
        ans = self._answer(seq, now_ns)
        self._cpu_ns += time.perf_counter_ns() - t0
        if ans is not None:
            self._act(now_ns, ans, "HP")
        elif now_ns >= deadline:
            self._act(now_ns, None, "STALE")
        else:
            self._poll_at = min(now_ns + self.poll_ns, deadline)

    def _answer(self, seq: int, now_ns: int) -> tuple[float, float] | None:
        """The actor's (v, omega) for sample ``seq`` (or up to ``max_answer_age`` before), else None."""
        sample = self.rx.read_if_newer(self._rx_seq)
        if sample is not None:
            self._rx_seq = sample.seq
            try:
                msg = messages.decode(sample.payload)
            except ValueError:
                msg = None
            if msg is None or len(msg.values) != 2:
                self.answers_malformed += 1  # the rich domain is untrusted: a malformed message is no answer
            else:
                if msg.ref > self._e2e_ref and msg.ref in self.publish_t:
                    self._e2e_ref = msg.ref
                    # hil: the read time from the clock, as the publish time is (both after the work
                    # done since the step began); the step's start would give negative latencies
                    t_read = self.ctx.clock.now_ns() if not self.ctx.clock.is_virtual else now_ns
                    self.e2e.append(t_read - self.publish_t[msg.ref])
                if not msg.all_finite():
                    self.answers_invalid += 1
                else:
                    self._held, self._held_ref = (float(msg.values[0]), float(msg.values[1])), msg.ref
        if self._held is not None and seq - self.p.max_answer_age <= self._held_ref <= seq:
            return self._held
        return None

    def _act(self, now_ns: int, ans: tuple[float, float] | None, mode: str) -> None:
        """Zones, one 0x111, telemetry; ``mode`` is INIT (no d yet), HP (an answer) or STALE (none usable)."""
        t0 = time.perf_counter_ns()
        _seq, release, _ = self._waiting
        self._waiting = None
        self._poll_at = None
        d = self.d
        fresh = ans is not None
        if mode == "STALE":
            self.stale_periods += 1
        # unknown motion (no recent 0x221): inf / NaN, the zones then certify no motion (safe_vm.rover.zones)
        motion_fresh = self.driver.motion_fresh(now_ns)
        v_meas = self.driver.measured[0] if motion_fresh else math.inf
        w_meas = self.driver.measured[1] if motion_fresh else math.nan
        proposed = ans if fresh else (0.0, 0.0)
        if all(math.isfinite(x) for x in proposed):
            proposed = self.driver.clamp(*proposed)  # what the base would execute: the zones judge and predict that
        zone = None
        path, contact = "", math.nan
        if mode == "INIT" or not self.driver.ready:
            # no d yet, or the base not detected / not in CAN command mode: nothing to certify (a prediction
            # from an unknown speed would latch a stop before the rover ever moved)
            cmd = (0.0, 0.0)
        elif self.p.zones_enabled:
            was_latched = self.zones.latched
            cmd, verdict = self.zones.certify(d, proposed, v_meas, now_ns, scan=self.pre.scan(),
                                              omega_measured=w_meas)
            zone = verdict.zone
            if verdict.path != "off":
                path = verdict.path
                self.path_periods[path] += 1
                self.path_stops += int(verdict.triggered and path == "blocked")
            if verdict.contact_s is not None:
                contact = verdict.contact_s
            if verdict.latched:
                mode = "STOP"
            elif fresh and verdict.overridden:
                mode = "SAFE"
            if verdict.latched and not was_latched:
                self._safety_stop(now_ns, verdict, proposed, v_meas)
        else:
            cmd = proposed  # the baseline without zones: whatever the actor asked (the driver clamps it)
        if zone is not None:
            self.zone_periods[zone.name] += 1
            if zone != self.zone:
                self.zone_changes += 1
                self.ctx.events.emit("zone", now_ns, zone=zone.name, d=[round(float(x), 3) for x in d])
        res = self.driver.set_motion(cmd[0], cmd[1], now_ns)
        if res.sent:
            self.commands_sent += 1
            applied = (res.command.linear_mps, res.command.angular_radps)
        else:
            self.commands_refused += 1  # base not detected / not in CAN command mode yet
            applied = (0.0, 0.0)
            if mode != "STOP":
                mode = "INIT"
        if mode != self.mode:
            self.ctx.events.emit("rover_mode", now_ns, mode=mode, previous=self.mode)
        self.mode, self.zone = mode, zone
        self.mode_periods[mode] += 1
        self.periods += 1
        self.max_v_applied = max(self.max_v_applied, applied[0])
        v_req, w_req = ans if fresh else (math.nan, math.nan)
        self.last = {"v_req": v_req, "w_req": w_req, "v_app": applied[0], "w_app": applied[1]}
        self._cpu_ns += time.perf_counter_ns() - t0
        node = now_ns - release
        self.node_ns.append(node)
        self.cpu_ns.append(self._cpu_ns)
        v_shown = v_meas if math.isfinite(v_meas) else math.nan
        if self.ctx.telemetry is not None:
            self.ctx.telemetry.row({
                "t_s": now_ns / 1e9, "mode": mode, "zone": "" if zone is None else zone.name,
                "d_right": float(d[0]), "d_front": float(d[1]), "d_left": float(d[2]),
                "v_req": v_req, "omega_req": w_req, "v_applied": applied[0], "omega_applied": applied[1],
                "v_meas": v_shown, "fresh": int(fresh), "node_us": node / 1e3, "path": path,
                "contact_s": contact,
            })
        if self.uart is not None:
            self.port.write(stream_line(now_ns / 1e9, mode, zone, d, v_req, w_req, applied[0], applied[1], v_shown),
                        now_ns)

    def _safety_stop(self, now_ns: int, verdict, proposed, v_meas: float) -> None:
        rec = {"zone_front": verdict.front.name, "zone_lateral": verdict.lateral.name,
               "cause": "path" if verdict.path == "blocked" else "zone",
               "contact_s": None if verdict.contact_s is None else round(verdict.contact_s, 3),
               "d": [round(float(x), 3) for x in self.d], "v_requested": round(float(proposed[0]), 4),
               "v_measured": round(v_meas, 4) if math.isfinite(v_meas) else None}
        if len(self.stop_latency) < 100:
            self.stop_latency.append({"t_s": round(now_ns / 1e9, 4), **rec})
        self.ctx.events.emit("safety_stop", now_ns, **rec)

    # ------------------------------------------------------------------ operator
    def _operator(self, now_ns: int) -> None:
        if self.uart is None:
            return
        for cmd in self.port.read_commands(now_ns, parse_command, str):
            if cmd == "ack":
                cleared = self.zones.acknowledge(now_ns)
                if cleared:
                    self.ctx.events.emit("safety_stop_ack", now_ns)
                self.port.write(nmea.sentence("SHACK", ["ack", "cleared" if cleared else "no stop latched"]), now_ns)
            elif cmd == "status":
                self.port.write(nmea.sentence("SHSTA", [
                    f"{now_ns / 1e9:.3f}", self.mode, "" if self.zone is None else self.zone.name,
                    "latched" if self.zones.latched else "clear", self.zones.stops,
                    self.driver.protocol.value, self.exec.stats()["SafeNode"]["deadline_misses"]]), now_ns)
            else:
                self.port.write(nmea.sentence("SHHLP", [" | ".join(COMMANDS)]), now_ns)

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict[str, Any]:
        out = self.exec.summary()
        period_s = self.period_ns / 1e9
        zone_time = {n: round(k * period_s, 6) for n, k in self.zone_periods.items()}
        out["safety"] = {
            "safety_stops": self.zones.stops,
            # the safe controller's output instead of the actor's: capped, stopped, or no actor output
            "time_in_safe_s": round((self.mode_periods["SAFE"] + self.mode_periods["STOP"]
                                     + self.mode_periods["STALE"]) * period_s, 6),
        }
        out["end_to_end_us"] = percentiles(self.e2e)
        out["time_in_zone_s"] = zone_time
        out["rover_safe"] = {
            "mode": self.mode,
            "zones_enabled": self.p.zones_enabled,
            "zones": self.zones.config.as_dict(),
            "periods": self.periods,
            "published": self.seq,
            "time_in_mode_s": {m: round(k * period_s, 6) for m, k in self.mode_periods.items()},
            "time_in_zone_s": zone_time,
            "zone_changes": self.zone_changes,
            "safety_stop_latched": self.zones.latched,
            "safety_stops": list(self.stop_latency),
            "acks": self.zones.acks,
            "stale_periods": self.stale_periods,
            "path_periods": dict(self.path_periods),
            "path_stops": self.path_stops,
            "answers_malformed": self.answers_malformed,
            "answers_invalid": self.answers_invalid,
            "answers_late": self.answers_late,
            "commands_sent": self.commands_sent,
            "commands_refused": self.commands_refused,
            "max_v_applied_mps": round(self.max_v_applied, 4),
            "safe_node_us": percentiles(self.node_ns),
            "lidar": self.pre.stats.as_dict(),
            "lidar_rcvbuf_bytes": self.rcvbuf,
            "base": self.driver.summary(),
            "uart_lines": self.port.lines,
            "uart_dropped": self.port.dropped,
            "operator_commands": self.port.commands,
            "operator_command_errors": self.port.command_errors,
        }
        # host-clock CPU time of the node's own work per period (perf_counter_ns, also in lockstep)
        out["rover_safe_cpu_wall"] = {"safe_node_cpu_us": percentiles(self.cpu_ns)}
        return out

    def close(self) -> None:
        # leave the base stopped when the application ends (fail-safe)
        try:
            if self.driver.ready:
                self.driver.stop(self.ctx.clock.now_ns())
        except (can.CanError, OSError, ValueError):
            pass  # the runtime closed the bus first: nothing drives the base any more (its 500 ms protection stops it)
        for dev in (self.tx, self.rx):
            dev.close()


def make(ctx: GuestContext) -> RoverSafe:
    return RoverSafe(ctx)
