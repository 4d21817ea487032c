"""The rover's safety monitor and safe controller: safety zones from the LiDAR distances d (pure, no I/O).

Paper (rover case study, "Controllers and safety monitor"): three zones of
increasing risk, from the front and lateral LiDAR rays; in Z1 and Z2 the safe
controller saturates the velocity command at 1.5 and 1 m/s; in Z3 a safety stop
is triggered and stays until the human operator acknowledges it; outside the
zones the high-performance (HP) output is used directly.  The lateral thresholds
are smaller than the front ones, "since the corridor is about two meters wide and
more conservative safety zones would have triggered many false-positive safety
stops".

d = (d_-45, d_0, d_+45) in metres, the order of ``safe_vm.rover.lidar.BIN_CENTRES_DEG``
(front-right, front, front-left; the minimum horizontal range of each +-2.5 deg
bin from the LiDAR origin, which sits at the rover's centre).  The front zone
comes from d_0 and from the paths of the two front corners (``corner_distances``,
below), the lateral one from min(d_-45, d_+45); the zone is the worse of the two.
A threshold is entered when the distance is *below* it.

How the default thresholds follow from the braking distance
-----------------------------------------------------------
Numbers from the world's vehicle model (``plants.rover.vehicle`` defaults: slip
beyond mu_s g = 3.4 m/s^2, sliding at mu_k g = 2.45 m/s^2, 0.2 s speed loop),
``braking_distance(v)``: 0.25 m from 1 m/s, 0.50 m from 1.5 m/s, 1.88 m from
3 m/s.  The reaction delay of the safe node is at most about 0.2 s: d is up to one
LiDAR revolution old (100 ms, each bin is refreshed once per revolution) when a
100 ms period reads it, and the period's command holds until the next one.  Add
the 0.31 m from the LiDAR (rover centre) to the front bumper.

* Z3 front, 1.0 m: a rover at the Z2 cap (1 m/s) that crosses it stops within
  0.31 + 1.0 x 0.2 + 0.25 = 0.76 m of d, leaving 0.24 m of margin.
* Z2 front 2.2 m and Z1 front 3.5 m: at 3 m/s (the top speed, the zone
  validation) the chain Z1 -> Z2 -> Z3 must have bled off enough speed by the Z3
  line; braking from 3 to 1.5 m/s alone takes about 1.8 m on this floor (the
  slide, then the speed loop's exponential tail), so Z1 starts 1.3 m before Z2.
  Simulated worst case over the reaction delay (0..0.2 s) and the phase of the
  period: the bumper stops 0.28 m short of the wall from 3 m/s, 0.29 m from 2 and
  0.24 m from 1 m/s (tests/unit/test_zones.py reproduces this with the vehicle model).
* Lateral 1.3 / 1.1 / 0.5 m.  Z1 and Z2 lateral are generous because their caps
  (1.5, 1 m/s) never limit the actor's normal output (tanh, below 1 m/s): in the
  paper's 2 m corridor the rover is in lateral Z1 or Z2 as soon as it leaves the
  centreline by 0.05 or 0.2 m, so a boosted actor is held to 1-1.5 m/s near the
  walls.  Only Z3 can cause a false stop, and there the paper's trade-off applies
  ("intentionally kept smaller ... more conservative safety zones would have
  triggered many false-positive safety stops"): the shipped DDPG actor passes the
  course's first box with d_+45 down to 0.56 m, so 0.5 m is the largest round
  value without a false stop on the course (0.8 m would stop it there).
* The front corners, Z1 / Z2 / Z3 at 3.5 / 2.2 / 0.8 m.  With three rays a wall the
  rover heads into at 15-40 deg is seen late: the front ray meets it at about twice
  the front corner's distance to it, the lateral ray at about that distance, so
  neither d_0 nor a small lateral Z3 stops the rover in time (a sustained 30 deg
  approach at 1 m/s reaches the wall with the lateral Z3 alone).  Assuming the
  surface between the front hit and a side hit is straight, the distance along
  the heading at which a front corner's path meets it is computed from the two
  hits and judged like d_0 (``corner_distances``).  Its Z3 (0.8 m: 0.31 + 0.385 m of
  stopping travel from 1 m/s with the delay below, + 0.1 m) is below the front one
  because the chord between two hits on different walls of a concave corner (the
  outer corner of a turn) lies inside free space and reads short: at 1.0 m the
  actor's left turn on the paper course would stop it.  Simulated: approaches to
  a side wall at 10-90 deg at 1, 1.5 or 3 m/s all stop short of it, by 1 cm at
  10 deg to 0.3 m at 90 deg.

The delay behind the lateral and corner numbers: d read at most 35 ms after the
sweep of a bin (the phase of ``safe_vm.apps.rover``), plus one period; with d one
whole revolution old the corner check still holds (1 cm to spare at 10 deg).
tests/unit/test_zones.py checks all of these statements with the vehicle model.

Three refinements the paper leaves open:

* Yaw-rate caps (``omega_caps_radps``, 1 rad/s in Z1 and Z2 and for a rotation in
  Z3): the paper saturates "the velocity command"; we saturate both of its
  components.  1 rad/s is the actor's normal range (tanh), so the cap never
  limits it, but a boosted actor can no longer swing the rover toward a wall
  faster than the zones react (with eta = 10 it asks for 2.5 rad/s at 1 m/s).

* Forward only (``allow_reverse`` False): the bins look forward (-47.5 to +47.5
  deg), so a negative v, which nothing watches, is cut to 0 ("in our case study,
  the rover was allowed to move forward only").
* Rotation in place in Z3 (``rotate_in_place`` True): the safety stop is
  triggered when the rover is in Z3 and moves or is asked to move forward (v
  requested > 0, or v measured above ``moving_mps``): that is what brings it
  closer to what d sees.  A pure rotation at standstill (the paper's "stops and
  starts rotating on itself" at the QR code, near the end wall) is allowed with
  v = 0 while every distance stays above ``rotation_clearance_m`` (the
  footprint's circumradius, 0.43 m, plus margin); otherwise it stops too.  An
  unknown speed (no fresh 0x221) with a forward request stops as moving; without one
  (a stop, or the rotation at the QR code) (0, 0) is applied without latching
  ("hold"): nothing safer exists, and the next period with the base's feedback
  decides (a 120 ms stall on a loaded host otherwise latched a stop while the rover
  was spinning at the QR code).

The stop is latched: until ``acknowledge`` every command is (0, 0).  An
acknowledgement while still in Z3 with a forward request latches again at once.

The swept-path check (``path_check``, beyond the paper)
-------------------------------------------------------
Three rays leave blind spots: the lateral bins end at 47.5 deg and nothing
looks between 2.5 and 42.5 deg on either side.  The fault campaign
(``simplex-hil experiment rover-campaign``) found the collisions that remain
with the d-zones alone all there: a thrown box the actor steers around and
then clips with the body's side, boxes by the walls met at <= 1 m/s, a frozen
output turning into a wall.  So when the LiDAR's full-circle sector scan is
available (``safe_vm.rover.lidar.Scan``, 1 deg sectors, the nearest kept point
of each), the command the d-zones let through is also checked against it:

1. Every sector's point is moved into the rover's present frame by the motion
   since its measurement (deskewing with the measured (v, omega) of 0x221 over
   its age, at most one revolution, plus ``scan_lag_s`` for the packet's trip).
2. The rover's motion is predicted from its measured (v, omega): the command
   is held for ``reaction_s`` (the period until the next command can change it,
   plus the base's pick-up), then the next period stops it; speed and yaw rate
   follow the base's first-order loops (``speed_tau_s``, ``yaw_tau_s``) limited
   to ``decel_mps2`` (below the floor's sliding friction, so the prediction
   never brakes harder than the floor) and ``accel_mps2``.
3. The footprint (``overhang_m`` x ``half_width_m`` each way from the LiDAR),
   inflated by ``path_margin_m`` plus the sector's angular width at the point's
   range, is swept along the predicted poses (every ``path_dt_s``); a point
   inside it at any pose means the command ends in a contact.
4. If it does, the same path at lower speed (``path_scales`` of v and omega:
   shorter reaction and braking) is tried; the first that is clear is applied
   (action "slowed"); when none is, the safety stop is latched as in Z3 (the
   verdict's ``path`` says "blocked").

5. The LiDAR's lowest laser (-15 deg, 0.36 m up) passes over a low obstacle once
   the rover is close: a 0.2 m box by the wall is lost from the scan inside about
   0.6 m (``Scan.blind_m``, per point from its height), just when the rover's side
   or swinging rear passes it (the campaign's closest pass, 3 mm, was such a box).
   Points within ``memory_m`` are therefore remembered from period to period,
   moved by the measured motion, while they are inside their own blind range
   (from the top of their surface: a wall's points, seen up to 0.5 m, never are)
   and until the rover has moved ``memory_travel_m`` since (odometry drifts with
   motion; standing still at a latched stop the memory holds); beyond its blind
   range the present scan is authoritative.

With the base's feedback missing (no fresh 0x221) no motion can be predicted, so
no motion command is certified: (0, 0) is applied for that period, not latched
("hold", path "unknown"; a stop cannot be made safer, and latching would turn a
feedback dropout into an operator call: on this 2-core host the SLCAN path
sometimes delivers no 0x221 for over 100 ms); points are deskewed with the last
measured motion.  A stop command (0, 0) is never checked: nothing better is left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from enum import IntEnum
from typing import Any, Mapping, Sequence

import numpy as np


class Zone(IntEnum):
    """FREE: no risk, the HP output is used as is; Z1, Z2: velocity capped; Z3: safety stop."""

    FREE = 0
    Z1 = 1
    Z2 = 2
    Z3 = 3


ZONE_NAMES = tuple(z.name for z in Zone)


def _triple(name: str, v: Any) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"ZoneConfig.{name}: three distances in metres (Z1, Z2, Z3), got {v!r}") from None
    if len(t) != 3 or not all(math.isfinite(x) and x > 0 for x in t):
        raise ValueError(f"ZoneConfig.{name}: three finite distances > 0 m (Z1, Z2, Z3), got {v!r}")
    if not t[0] > t[1] > t[2]:
        raise ValueError(f"ZoneConfig.{name}: thresholds must decrease Z1 > Z2 > Z3 (Z3 is the closest), got {t}")
    return t


@dataclass(frozen=True)
class ZoneConfig:
    """Thresholds (m of d, entered below them), caps (m/s) and the two refinements; see the module docstring."""

    front_m: tuple[float, float, float] = (3.5, 2.2, 1.0)
    lateral_m: tuple[float, float, float] = (1.3, 1.1, 0.5)
    caps_mps: tuple[float, float] = (1.5, 1.0)  # paper: Z1 1.5 m/s, Z2 1 m/s
    omega_caps_radps: tuple[float, float] = (1.0, 1.0)  # Z1, Z2 (and rotation in Z3): the actor's normal range
    corner_check: bool = True  # the front zone also from each front corner's path (see corner_distances)
    corner_m: tuple[float, float, float] = (3.5, 2.2, 0.8)  # Z1, Z2, Z3 on a corner's path distance
    overhang_m: float = 0.31  # LiDAR (rover centre) to the bumper: half the Scout Mini's 0.62 m length
    half_width_m: float = 0.2925  # half its 0.585 m width
    side_hit_deg: float = 47.5  # where a lateral bin's minimum lies on a wall the rover heads into (bin edge)
    front_hit_deg: float = 2.5  # ... and the front bin's
    allow_reverse: bool = False
    rotate_in_place: bool = True
    rotation_clearance_m: float = 0.55
    moving_mps: float = 0.05
    # the swept-path check over the LiDAR's sector scan (module docstring, last section)
    path_check: bool = True
    path_margin_m: float = 0.05
    reaction_s: float = 0.12  # the command holds one 100 ms period, + 20 ms for the base to act on the next
    scan_lag_s: float = 0.01  # newest packet -> the period's read (the world sends every 10 ms)
    speed_tau_s: float = 0.2  # the base's speed loop (world: plants.rover.vehicle tau_v)
    yaw_tau_s: float = 0.1  # ... and yaw loop (tau_omega)
    decel_mps2: float = 2.2  # below the floor's sliding deceleration (mu_kinetic g = 2.45 m/s^2)
    accel_mps2: float = 1.5  # the drive's acceleration limit (accel_max)
    path_dt_s: float = 0.02
    path_scales: tuple[float, ...] = (0.75, 0.5, 0.25)
    memory_m: float = 1.5  # remember scan points this near while the LiDAR cannot see them (0: off)
    memory_travel_m: float = 3.0  # ... until the rover has moved this far since it was seen (odometry drift)

    def __post_init__(self) -> None:
        object.__setattr__(self, "front_m", _triple("front_m", self.front_m))
        object.__setattr__(self, "lateral_m", _triple("lateral_m", self.lateral_m))
        object.__setattr__(self, "corner_m", _triple("corner_m", self.corner_m))
        try:
            caps = tuple(float(x) for x in self.caps_mps)
        except (TypeError, ValueError):
            raise ValueError(f"ZoneConfig.caps_mps: two speeds in m/s (Z1, Z2), got {self.caps_mps!r}") from None
        if len(caps) != 2 or not all(math.isfinite(c) and c >= 0 for c in caps) or caps[1] > caps[0]:
            raise ValueError(f"ZoneConfig.caps_mps: two speeds Z1 >= Z2 >= 0 m/s, got {self.caps_mps!r}")
        object.__setattr__(self, "caps_mps", caps)
        try:
            wcaps = tuple(float(x) for x in self.omega_caps_radps)
        except (TypeError, ValueError):
            raise ValueError(f"ZoneConfig.omega_caps_radps: two yaw rates in rad/s (Z1, Z2), "
                             f"got {self.omega_caps_radps!r}") from None
        if len(wcaps) != 2 or not all(math.isfinite(c) and c >= 0 for c in wcaps) or wcaps[1] > wcaps[0]:
            raise ValueError(f"ZoneConfig.omega_caps_radps: two yaw rates Z1 >= Z2 >= 0 rad/s, "
                             f"got {self.omega_caps_radps!r}")
        object.__setattr__(self, "omega_caps_radps", wcaps)
        try:
            scales = tuple(float(x) for x in self.path_scales)
        except (TypeError, ValueError):
            raise ValueError(f"ZoneConfig.path_scales: fractions of the command to try, got {self.path_scales!r}") from None
        if not all(math.isfinite(x) and 0 < x < 1 for x in scales) or list(scales) != sorted(scales, reverse=True):
            raise ValueError(f"ZoneConfig.path_scales: decreasing fractions in (0, 1), e.g. [0.75, 0.5, 0.25], "
                             f"got {self.path_scales!r}")
        object.__setattr__(self, "path_scales", scales)
        for name in ("speed_tau_s", "yaw_tau_s", "decel_mps2", "accel_mps2", "path_dt_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"ZoneConfig.{name}: a finite number > 0, got {v!r}")
        if self.path_dt_s > 0.1:
            raise ValueError(f"ZoneConfig.path_dt_s: at most 0.1 s (the swept footprint is sampled at it), "
                             f"got {self.path_dt_s!r}")
        for name in ("rotation_clearance_m", "moving_mps", "overhang_m", "half_width_m", "side_hit_deg",
                     "front_hit_deg", "path_margin_m", "reaction_s", "scan_lag_s", "memory_m",
                     "memory_travel_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"ZoneConfig.{name}: a finite number >= 0, got {v!r}")
        for name in ("allow_reverse", "rotate_in_place", "corner_check", "path_check"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ZoneConfig.{name}: true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | None) -> "ZoneConfig":
        """From the application's ``zones:`` block; unknown keys are an error naming the known ones."""
        m = dict(m or {})
        known = {f.name for f in fields(cls)}
        extra = sorted(set(m) - known)
        if extra:
            raise ValueError(f"zones: unknown key(s) {extra}; known: {sorted(known)}")
        return cls(**m)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in fields(self)}


def _zone_of(distance: float, thresholds: tuple[float, float, float]) -> Zone:
    if distance < thresholds[2]:
        return Zone.Z3
    if distance < thresholds[1]:
        return Zone.Z2
    if distance < thresholds[0]:
        return Zone.Z1
    return Zone.FREE


def _clean_d(d: Sequence[float]) -> tuple[float, float, float]:
    """d as three floats; a missing or broken distance (NaN, negative) counts as 0: an obstacle at the sensor."""
    try:
        vals = [float(x) for x in d]
    except (TypeError, ValueError):
        raise ValueError(f"d must be three distances (d_-45, d_0, d_+45) in metres, got {d!r}") from None
    if len(vals) != 3:
        raise ValueError(f"d must be three distances (d_-45, d_0, d_+45) in metres, got {len(vals)} values")
    return tuple(x if (x == x and x >= 0.0) else 0.0 for x in vals)  # type: ignore[return-value]


def _corner_distance(df: float, ds: float, cfg: ZoneConfig) -> float:
    """How far ahead (m from the LiDAR, like d_0) the path of one front corner meets the surface through the
    front and that side's hits; inf when that line does not cross the corner's path."""
    af, as_ = math.radians(cfg.front_hit_deg), math.radians(cfg.side_hit_deg)
    fx, fy = df * math.cos(af), df * math.sin(af)  # side-positive coordinates: y toward that side
    sx, sy = ds * math.cos(as_), ds * math.sin(as_)
    hw = cfg.half_width_m
    if sy <= hw:
        return sx  # the side hit is inside the corner's lane: the corner meets it there
    if fy >= hw:
        return math.inf  # both hits outside the lane: the line between them does not cross it
    t = (hw - fy) / (sy - fy)
    return fx + t * (sx - fx)


def corner_distances(d: Sequence[float], cfg: ZoneConfig) -> tuple[float, float]:
    """(right, left): where each front corner's straight path meets the wall through the front and side hits.

    The three bins see a wall the rover heads into at 15-40 deg late: the front ray meets it at about
    twice the corner's distance to it, the lateral ray at about that distance.  Assuming the surface
    between the front hit and a side hit is straight (a corridor wall), the corner (``overhang_m`` ahead,
    ``half_width_m`` to the side) meets it after travelling x - ``overhang_m``; x is compared with the
    front thresholds as d_0 is (the bumper meets a front wall after d_0 - ``overhang_m``).
    """
    dr, df, dl = _clean_d(d)
    return _corner_distance(df, dr, cfg), _corner_distance(df, dl, cfg)


def classify(d: Sequence[float], cfg: ZoneConfig) -> tuple[Zone, Zone, Zone]:
    """(zone, front zone, lateral zone) for d = (d_-45, d_0, d_+45); the corners count as front."""
    dr, df, dl = _clean_d(d)
    zf = _zone_of(df, cfg.front_m)
    if cfg.corner_check:
        zf = Zone(max(zf, _zone_of(min(corner_distances(d, cfg)), cfg.corner_m)))
    zl = _zone_of(min(dr, dl), cfg.lateral_m)
    return Zone(max(zf, zl)), zf, zl


ROTATION_ARM_M = 0.43  # the footprint's circumradius: how far a rotation moves its corners, per rad


def predict_poses(v0: float, w0: float, command: Sequence[float], cfg: ZoneConfig,
                  t_max_s: float = 6.0) -> np.ndarray:
    """Predicted poses (k, 3) = (x, y, heading) in the present rover frame, every ``path_dt_s`` from now.

    From the measured (v0, w0): ``command`` held for ``reaction_s``, then (0, 0), through the base's
    first-order speed and yaw loops with the acceleration limits of ``cfg``; ends at rest (or ``t_max_s``).
    """
    vc, wc = float(command[0]), float(command[1])
    v, w = float(v0), float(w0)
    dt = cfg.path_dt_s
    kv, kw = math.exp(-dt / cfg.speed_tau_s), math.exp(-dt / cfg.yaw_tau_s)
    x = y = th = 0.0
    out = [(0.0, 0.0, 0.0)]
    t = 0.0
    while t < t_max_s:
        tv, tw = (vc, wc) if t < cfg.reaction_s else (0.0, 0.0)
        # the first-order loops stepped exactly (exponential), the speed change limited by the accelerations
        v1 = tv + (v - tv) * kv
        if abs(v) <= abs(tv) or (v > 0) != (tv > 0) and tv != 0.0:
            v1 = min(v1, v + cfg.accel_mps2 * dt) if v1 > v else max(v1, v - cfg.accel_mps2 * dt)
        else:
            v1 = max(v1, v - cfg.decel_mps2 * dt) if v1 < v else min(v1, v + cfg.decel_mps2 * dt)
        w1 = tw + (w - tw) * kw
        vm, wm = 0.5 * (v + v1), 0.5 * (w + w1)
        thm = th + 0.5 * wm * dt
        x += vm * math.cos(thm) * dt
        y += vm * math.sin(thm) * dt
        th += wm * dt
        v, w = v1, w1
        t += dt
        out.append((x, y, th))
        if t >= cfg.reaction_s and abs(v) < 1e-3 and abs(w) < 1e-3:
            break  # what is left of the exponential tail: under v tau = 0.2 mm
    return np.array(out)


def deskew(xy: np.ndarray, ages_s: np.ndarray, v: float, w: float) -> np.ndarray:
    """Points measured ``ages_s`` ago -> the present rover frame, the rover having moved at (v, w) since."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    ages = np.asarray(ages_s, dtype=np.float64)
    dth = w * ages
    small = np.abs(dth) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(small, v * ages, v * np.sin(dth) / np.where(small, 1.0, w))
        dy = np.where(small, 0.5 * v * w * ages ** 2, v * (1.0 - np.cos(dth)) / np.where(small, 1.0, w))
    px, py = xy[:, 0] - dx, xy[:, 1] - dy
    c, s = np.cos(dth), np.sin(dth)
    return np.stack([c * px + s * py, -s * px + c * py], axis=1)


def first_contact(poses: np.ndarray, xy: np.ndarray, inflate: np.ndarray, cfg: ZoneConfig) -> int:
    """Index of the first pose whose inflated footprint holds a point, -1 when none does."""
    if len(xy) == 0:
        return -1
    px, py, th = poses[:, 0:1], poses[:, 1:2], poses[:, 2:3]
    rx, ry = xy[None, :, 0] - px, xy[None, :, 1] - py
    c, s = np.cos(th), np.sin(th)
    qx, qy = c * rx + s * ry, -s * rx + c * ry
    e = inflate[None, :]
    inside = (np.abs(qx) <= cfg.overhang_m + e) & (np.abs(qy) <= cfg.half_width_m + e)
    hits = np.flatnonzero(inside.any(axis=1))
    return int(hits[0]) if len(hits) else -1


@dataclass(frozen=True)
class PathObstacles:
    """Scan points in the present rover frame, with the footprint inflation each one needs and the range
    inside which the LiDAR no longer sees each (``Scan.blind_m``; inf when the scan does not say)."""

    xy: np.ndarray
    inflate: np.ndarray
    blind: np.ndarray | None = None
    travel_m: np.ndarray | None = None  # the rover's motion since the scan last showed the point

    def __post_init__(self) -> None:
        if self.blind is None:
            object.__setattr__(self, "blind", np.full(len(self.xy), np.inf))
        if self.travel_m is None:
            object.__setattr__(self, "travel_m", np.zeros(len(self.xy)))

    def __len__(self) -> int:
        return len(self.xy)

    def select(self, mask: np.ndarray) -> "PathObstacles":
        return PathObstacles(self.xy[mask], self.inflate[mask], self.blind[mask], self.travel_m[mask])

    @classmethod
    def concat(cls, a: "PathObstacles", b: "PathObstacles") -> "PathObstacles":
        return cls(np.concatenate([a.xy, b.xy]), np.concatenate([a.inflate, b.inflate]),
                   np.concatenate([a.blind, b.blind]), np.concatenate([a.travel_m, b.travel_m]))

    @classmethod
    def from_scan(cls, scan: Any, v: float, w: float, cfg: ZoneConfig, max_range_m: float = 6.0) -> "PathObstacles":
        """From a ``safe_vm.rover.lidar.Scan`` (or anything with its ``points``, ``ages_s``, ``sector_deg``)."""
        mask, xy = scan.points(max_range_m)
        ages = scan.ages_s(cfg.scan_lag_s)[mask]
        blind = np.asarray(getattr(scan, "blind_m", np.full(len(mask), np.inf)), dtype=np.float64)[mask]
        ok = np.isfinite(ages)
        xy, ages, blind = xy[ok], ages[ok], blind[ok]
        xy = deskew(xy, ages, v, w)
        r = np.hypot(xy[:, 0], xy[:, 1])
        inflate = cfg.path_margin_m + r * math.sin(math.radians(float(scan.sector_deg)) / 2.0)
        return cls(xy, inflate, blind)


def path_verdict(obstacles: PathObstacles, command: tuple[float, float], v0: float, w0: float,
                 cfg: ZoneConfig) -> tuple[str, tuple[float, float], float | None]:
    """("clear" | "slowed" | "blocked", the command to apply, predicted seconds to contact of ``command``)."""
    contact = None
    for i, k in enumerate((1.0, *cfg.path_scales)):
        cand = (command[0] * k, command[1] * k)
        hit = first_contact(predict_poses(v0, w0, cand, cfg), obstacles.xy, obstacles.inflate, cfg)
        if hit < 0:
            return ("clear" if i == 0 else "slowed"), cand, contact
        if i == 0:
            contact = hit * cfg.path_dt_s
    return "blocked", (0.0, 0.0), contact


@dataclass(frozen=True)
class ZoneVerdict:
    """What ``certify`` decided: the zone, whether the HP output passed, and why not."""

    zone: Zone
    front: Zone
    lateral: Zone
    action: str  # "pass" | "capped" | "slowed" | "rotate_only" | "hold" | "stop" (latched now) | "stopped" | "invalid"
    cap_mps: float | None = None
    latched: bool = False
    path: str = "off"  # swept-path check: "off" (no scan / disabled / not run), "clear", "slowed", "blocked",
    # "unknown" (no fresh motion feedback: nothing certified, (0, 0) held)
    contact_s: float | None = None  # predicted time to contact of the command before the path check changed it

    @property
    def triggered(self) -> bool:
        """This call triggered the safety stop."""
        return self.action == "stop"

    @property
    def overridden(self) -> bool:
        """The applied command is not the HP's (capped, stopped, rotation only, invalid)."""
        return self.action != "pass"


class SafetyZones:
    """The zone monitor with its latched safety stop: ``certify(d, proposed) -> (action, verdict)``."""

    def __init__(self, config: ZoneConfig | None = None) -> None:
        self.config = config or ZoneConfig()
        self.latched = False
        self.latched_at_ns: int | None = None
        self.stops = 0
        self.acks = 0
        self._motion = (0.0, 0.0)  # the last measured (v, omega): deskews the scan and the memory
        self._memory: PathObstacles | None = None
        self._memory_ns: int | None = None
        self.remembered = 0  # points of the last period that came from the memory

    def certify(self, d: Sequence[float], proposed: Sequence[float], v_measured: float = 0.0,
                now_ns: int = 0, *, scan: Any = None,
                omega_measured: float = math.nan) -> tuple[tuple[float, float], ZoneVerdict]:
        """The command to apply for the HP's ``proposed`` (v m/s, omega rad/s) at distances ``d``.

        ``v_measured``, ``omega_measured``: the base's reported motion (0x221; inf / NaN when unknown), for
        the Z3 motion test and the swept-path check; ``scan``: the LiDAR's sector scan
        (``safe_vm.rover.lidar.Scan``) for the swept-path check (None: d only, as in the paper).
        A non-finite proposal is no command at all: (0, 0), ``action`` "invalid" (not latched).
        """
        cmd, verdict = self._certify_d(d, proposed, v_measured, now_ns)
        cfg = self.config
        if not cfg.path_check or scan is None:
            return cmd, verdict
        vm, wm = float(v_measured), float(omega_measured)
        if math.isfinite(vm) and math.isfinite(wm):
            self._motion = (vm, wm)
        obstacles = self._observe(scan, now_ns)
        if verdict.latched or verdict.action == "invalid" or cmd == (0.0, 0.0):
            return cmd, verdict
        if not (math.isfinite(vm) and math.isfinite(wm)):
            return (0.0, 0.0), replace(verdict, action="hold", cap_mps=0.0, path="unknown")
        path, cmd2, contact = path_verdict(obstacles, cmd, vm, wm, cfg)
        if path == "clear":
            return cmd, replace(verdict, path="clear")
        if path == "slowed":
            return cmd2, replace(verdict, action="slowed", path="slowed", contact_s=contact)
        self.latched = True
        self.latched_at_ns = int(now_ns)
        self.stops += 1
        return (0.0, 0.0), replace(verdict, action="stop", cap_mps=0.0, latched=True, path="blocked",
                                   contact_s=contact)

    def _certify_d(self, d: Sequence[float], proposed: Sequence[float], v_measured: float,
                   now_ns: int) -> tuple[tuple[float, float], ZoneVerdict]:
        """The paper's zones on d alone."""
        cfg = self.config
        zone, zf, zl = classify(d, cfg)
        if self.latched:
            return (0.0, 0.0), ZoneVerdict(zone, zf, zl, "stopped", 0.0, True)
        try:
            v, w = float(proposed[0]), float(proposed[1])
        except (TypeError, ValueError, IndexError):
            return (0.0, 0.0), ZoneVerdict(zone, zf, zl, "invalid", 0.0, False)
        if not (math.isfinite(v) and math.isfinite(w)):
            return (0.0, 0.0), ZoneVerdict(zone, zf, zl, "invalid", 0.0, False)
        reversed_cut = False
        if v < 0.0 and not cfg.allow_reverse:
            v, reversed_cut = 0.0, True
        if zone is Zone.Z3:
            known = math.isfinite(float(v_measured))
            if not known and v == 0.0:
                # no forward request, the motion unknown (no fresh 0x221): stop this period without latching --
                # (0, 0) cannot be made safer, and a latch would turn a feedback dropout into an operator call;
                # the next period with feedback decides (a rotation needs a known standstill)
                return (0.0, 0.0), ZoneVerdict(zone, zf, zl, "hold", 0.0, False)
            vm = float(v_measured) if known else math.inf
            moving = v > 0.0 or vm > cfg.moving_mps
            clear = min(_clean_d(d)) >= cfg.rotation_clearance_m
            if moving or not cfg.rotate_in_place or not clear:
                self.latched = True
                self.latched_at_ns = int(now_ns)
                self.stops += 1
                return (0.0, 0.0), ZoneVerdict(zone, zf, zl, "stop", 0.0, True)
            wc = cfg.omega_caps_radps[1]
            return (0.0, max(-wc, min(wc, w))), ZoneVerdict(zone, zf, zl, "rotate_only", 0.0, False)
        if zone in (Zone.Z1, Zone.Z2):
            cap, wc = cfg.caps_mps[zone - 1], cfg.omega_caps_radps[zone - 1]
            v2, w2 = min(v, cap), max(-wc, min(wc, w))
            if (v2, w2) != (v, w) or reversed_cut:
                return (v2, w2), ZoneVerdict(zone, zf, zl, "capped", cap, False)
            return (v, w), ZoneVerdict(zone, zf, zl, "pass", cap, False)
        return (v, w), ZoneVerdict(zone, zf, zl, "capped" if reversed_cut else "pass", None, False)

    def _observe(self, scan: Any, now_ns: int) -> PathObstacles:
        """This period's scan points plus the remembered ones the LiDAR can no longer see (module docstring).

        Points (deskewed with the last measured motion) within ``memory_m`` are kept from period to period,
        moved by the motion since, for as long as they are inside their own blind range; beyond it the
        present scan is authoritative (it shows the obstacle, or the space through it).
        """
        cfg = self.config
        v, w = self._motion
        now = PathObstacles.from_scan(scan, v, w, cfg)
        self.remembered = 0
        if cfg.memory_m <= 0:
            return now
        seen = now
        if self._memory is not None and len(self._memory):
            dt = max(0.0, (int(now_ns) - self._memory_ns) / 1e9)
            mem = self._memory
            xy = deskew(mem.xy, np.full(len(mem), dt), v, w)
            r = np.hypot(xy[:, 0], xy[:, 1])
            # odometry drifts with motion, not with time: standing still, the memory holds
            travel = mem.travel_m + (abs(v) + ROTATION_ARM_M * abs(w)) * dt
            kept = PathObstacles(xy, mem.inflate, mem.blind, travel).select(
                (r < mem.blind) & (r <= cfg.memory_m) & (travel <= cfg.memory_travel_m))
            self.remembered = len(kept)
            seen = PathObstacles.concat(now, kept)
        r = np.hypot(seen.xy[:, 0], seen.xy[:, 1])
        self._memory = seen.select(r <= cfg.memory_m + 0.5)  # what may enter its blind range by the next period
        self._memory_ns = int(now_ns)
        return seen

    def acknowledge(self, now_ns: int = 0) -> bool:
        """The operator's acknowledgement: clears a latched stop; True if there was one."""
        if not self.latched:
            return False
        self.latched = False
        self.latched_at_ns = None
        self.acks += 1
        return True


__all__ = ["ZONE_NAMES", "PathObstacles", "SafetyZones", "Zone", "ZoneConfig", "ZoneVerdict", "classify",
           "corner_distances", "deskew", "first_contact", "path_verdict", "predict_poses"]
