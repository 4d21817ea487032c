"""Safe VM LiDAR pre-processing: VLP-16 packets from eth0 -> the 3-vector d of distances at -45, 0, +45 deg.

As in the paper (paper.tex, rover case study): the points above the rover's
height (0.5 m) are dropped, the rest converted to distances from the LiDAR and
binned by angle; ``d[i]`` is the distance at ``BIN_CENTRES_DEG[i]`` = -45, 0, +45
degrees from the LiDAR's x axis.

Frames.  Angles are those of the LiDAR frame of the decoder (ROS / REP 103):
x forward, y left, counter-clockwise positive seen from above, so -45 deg is
front-right, 0 straight ahead, +45 front-left.  Heights are measured from the
floor: ``z_floor = z_sensor + sensor_height_m``, z_sensor being the decoded z
(vertical laser offset included) of a level sensor whose origin is
``sensor_height_m`` above a flat floor -- the mounting height is the safe VM's
configuration, not a measurement.

Choices the paper leaves open, and why:

* Ranges are horizontal, ``sqrt(x^2 + y^2)``: the rover moves in the plane, so
  what it must stop short of is the horizontal distance to an obstacle; a 3D
  range would make the same wall look farther to the tilted lasers (by up to
  1 / cos 15 deg = +3.5 %).
* Floor returns are dropped too (``min_height_m``, default 0.05 m): the
  downward lasers hit the floor from about 1.5 m on (-15 deg from 0.4 m), and
  kept they would read as an obstacle ahead at all times.
* Bins are +-2.5 deg wide around each centre (``half_width_deg``) and reduce
  by the minimum: the nearest return in a direction is the one the rover could
  hit (conservative for the safety zones).  +-2.5 deg holds about 25 firing
  azimuths (0.2 deg apart, x 16 lasers), so one missing echo never empties a
  bin, while the front bin stays narrow enough not to see the side walls of the
  paper's 2 m corridor closer than 1 m / tan 2.5 deg = 22.9 m (beyond its 20 m).
  For a flat wall the minimum is the distance along the bin direction closest
  to the wall's normal: a wall facing the bin gives exactly its distance, a
  corridor wall at lateral distance w gives w / sin(45 + 2.5 deg) = 1.356 w in
  the lateral bins (a single ray at exactly 45 deg would give 1.414 w).
* A bin whose whole pass held no kept point (nothing within range below
  0.5 m) reads ``no_return_m`` (100 m, the VLP-16's range), with count 0, so
  the caller can tell "far" from "measured".

Streaming.  ``LidarPreprocessor.feed`` takes packets as they arrive; each bin's
value is updated when the head has swept past the bin's far edge, from all the
points of that pass, so d is always from complete passes (at most one
revolution, 100 ms at 10 Hz, old) whatever the phase of the 100 ms task against
the rotation.  Lost packets are detected from the packet timestamps (a gap
above 1.5 packet periods); a pass that a gap cut through is discarded, never
reported from part of its points.

Sector scan (beyond the paper).  Three bins leave the rover blind between them
(2.5 to 42.5 deg and beyond 47.5 deg on each side): a box beside the path, or
one the actor steers around, is not in d.  The same kept points are therefore
also reduced into a full-circle scan of contiguous ``scan_sector_deg`` sectors
(1 deg: 360 sectors, min horizontal range each, with the device time of the
sector's sweep), streamed with the same complete-pass rule.  The safety zones
use it to check the rover's predicted swept path (``safe_vm.rover.zones``); d
stays the paper's 3-vector, and is what the rich VM's actor gets.
"""

from __future__ import annotations

import errno
import math
import socket
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from emulator.codecs import vlp16

BIN_CENTRES_DEG = (-45.0, 0.0, 45.0)
SURFACE_M = 0.1  # kept points this close (horizontally) to a sector's nearest belong to its surface (its top height)
_PERIOD_US = vlp16.PACKET_PERIOD_NS / 1000.0
_GAP_US = 1.5 * _PERIOD_US


@dataclass(frozen=True)
class LidarBinning:
    """Parameters of the pre-processing (see the module docstring for the reasons behind the defaults)."""

    sensor_height_m: float  # LiDAR origin above the floor (mounting height)
    max_height_m: float = 0.5  # paper: points above the rover's height are dropped
    min_height_m: float = 0.05  # floor returns dropped
    bin_centres_deg: tuple[float, ...] = BIN_CENTRES_DEG
    half_width_deg: float = 2.5
    min_range_m: float = 0.1  # closer returns are the rover itself or noise (velodyne_decoder's default)
    no_return_m: float = vlp16.MAX_RANGE_M
    scan_sector_deg: float = 1.0  # the full-circle sector scan (0: off); must divide 360

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sensor_height_m) and self.sensor_height_m > 0):
            raise ValueError(f"LidarBinning.sensor_height_m: the LiDAR origin's height above the floor (> 0 m), "
                             f"got {self.sensor_height_m!r}")
        if not (math.isfinite(self.min_height_m) and math.isfinite(self.max_height_m)
                and 0 <= self.min_height_m < self.max_height_m):
            raise ValueError(f"LidarBinning: need 0 <= min_height_m < max_height_m, got {self.min_height_m} and "
                             f"{self.max_height_m}")
        if not (0 < self.half_width_deg <= 30):
            raise ValueError(f"LidarBinning.half_width_deg: in (0, 30] deg, got {self.half_width_deg}")
        c = [float(x) for x in self.bin_centres_deg]
        if not c or not all(math.isfinite(x) and -180 <= x <= 180 for x in c):
            raise ValueError(f"LidarBinning.bin_centres_deg: one or more angles in [-180, 180] deg, got {c}")
        object.__setattr__(self, "bin_centres_deg", tuple(c))
        if not (0 <= self.min_range_m < self.no_return_m):
            raise ValueError("LidarBinning: need 0 <= min_range_m < no_return_m")
        w = self.scan_sector_deg
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0 or (
                w > 0 and (w < 0.2 or w > 10 or abs(360.0 / w - round(360.0 / w)) > 1e-9)):
            raise ValueError(f"LidarBinning.scan_sector_deg: 0 (no sector scan) or a sector width in [0.2, 10] deg "
                             f"that divides 360 (e.g. 0.5, 1, 2), got {w!r}")

    @classmethod
    def from_mapping(cls, m) -> "LidarBinning":
        """From an application config block; unknown keys are an error naming the known ones."""
        known = set(cls.__dataclass_fields__)
        extra = set(m) - known
        if extra:
            raise ValueError(f"lidar: unknown key(s) {sorted(extra)}; known: {sorted(known)}")
        kw = dict(m)
        if "bin_centres_deg" in kw:
            kw["bin_centres_deg"] = tuple(kw["bin_centres_deg"])
        return cls(**kw)


def keep_mask(valid, range_m, horizontal_m, z_sensor_m, binning: LidarBinning) -> np.ndarray:
    """The points the pre-processing uses: an echo, not too close, between the floor margin and 0.5 m."""
    z_floor = np.asarray(z_sensor_m) + binning.sensor_height_m
    return (np.asarray(valid) & (np.asarray(horizontal_m) >= binning.min_range_m)
            & (z_floor >= binning.min_height_m) & (z_floor <= binning.max_height_m)
            & (np.asarray(range_m) > 0))


def angle_offset_deg(angle_deg, centre_deg: float) -> np.ndarray:
    """Signed angular difference angle - centre folded into [-180, 180)."""
    return np.mod(np.asarray(angle_deg, dtype=np.float64) - centre_deg + 180.0, 360.0) - 180.0


def bin_distances(angle_deg, horizontal_m, keep, binning: LidarBinning) -> tuple[np.ndarray, np.ndarray]:
    """One-shot binning of a set of points (e.g. one revolution): (d, counts) per bin centre.

    ``angle_deg`` counter-clockwise from x (the LiDAR frame), ``horizontal_m`` the horizontal ranges,
    ``keep`` the mask of points to use (``keep_mask``).  Empty bins read ``no_return_m`` with count 0.
    """
    a = np.asarray(angle_deg, dtype=np.float64)
    h = np.asarray(horizontal_m, dtype=np.float64)
    k = np.asarray(keep, dtype=bool)
    d = np.full(len(binning.bin_centres_deg), binning.no_return_m)
    counts = np.zeros(len(binning.bin_centres_deg), dtype=np.int64)
    for i, c in enumerate(binning.bin_centres_deg):
        sel = k & (np.abs(angle_offset_deg(a, c)) <= binning.half_width_deg)
        counts[i] = int(sel.sum())
        if counts[i]:
            d[i] = float(h[sel].min())
    return d, counts


@dataclass(frozen=True)
class LidarReading:
    """The latest d and how it was obtained.

    ``d`` (m) per bin centre; ``counts`` points kept in that bin's last pass (0: nothing within range, d is
    ``no_return_m``); ``passes`` passes completed per bin since start (unchanged between two readings: no new
    data); ``stamp_us`` the device timestamp (us since the top of the hour) of the packet that completed each
    bin's last pass, -1 before the first.
    """

    d: np.ndarray
    counts: np.ndarray
    passes: np.ndarray
    stamp_us: np.ndarray

    @property
    def complete(self) -> bool:
        """Every bin has been measured at least once."""
        return bool(np.all(self.passes > 0))


@dataclass
class LidarStats:
    packets: int = 0  # accepted packets
    malformed: int = 0  # datagrams that were not VLP-16 single-return data packets
    lost: int = 0  # packets missing by the timestamps
    gaps: int = 0  # times the stream broke
    skipped_passes: int = 0  # bin passes not reported: the stream did not cover them whole (start, gaps)
    last_problem: str | None = None

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def _ccw(alpha_deg) -> np.ndarray:
    """The sensor's clockwise azimuth -> the frame's counter-clockwise angle in (-180, 180]."""
    return -(np.mod(np.asarray(alpha_deg, dtype=np.float64) + 180.0, 360.0) - 180.0)


@dataclass(frozen=True)
class Scan:
    """The latest full-circle sector scan, in the LiDAR frame.

    ``angles_deg`` sector centres counter-clockwise from x (the decoder's frame, like d's bins);
    ``ranges_m`` the minimum horizontal range of the kept points of that sector's last complete pass
    (``no_return_m`` when it held none) and ``point_angles_deg`` that nearest point's own angle (the centre
    for an empty sector), ``point_heights_m`` the top of that surface as seen (the highest kept point within
    ``SURFACE_M`` of the nearest, above the floor) and ``blind_m`` the horizontal range inside which the
    lowest laser passes over that height (a point that close is no longer seen: the sensor
    cannot tell it is still there from the scan alone); ``stamp_us`` the device time (us since the top of the hour) of the
    pass (of its nearest point; of the sweep for an empty sector), -1 before the first; ``sector_deg`` the
    width; ``latest_us`` the device time of the newest packet fed.
    """

    angles_deg: np.ndarray
    ranges_m: np.ndarray
    point_angles_deg: np.ndarray
    point_heights_m: np.ndarray
    blind_m: np.ndarray
    stamp_us: np.ndarray
    sector_deg: float
    no_return_m: float
    latest_us: float

    @property
    def complete(self) -> bool:
        return bool(np.all(self.stamp_us >= 0))

    def ages_s(self, lag_s: float = 0.0) -> np.ndarray:
        """Seconds from each sector's measurement to the newest packet, plus ``lag_s`` (packet to now)."""
        age = np.mod(self.latest_us - self.stamp_us, vlp16.US_PER_HOUR) * 1e-6
        return np.where(self.stamp_us >= 0, age, np.inf) + lag_s

    def points(self, max_range_m: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        """(mask, xy) of the sectors with a return nearer than ``max_range_m``: xy (n, 2) of each one's nearest point.

        The mask also selects the same points' ``blind_m`` and ``point_heights_m``.
        """
        m = (self.ranges_m < self.no_return_m) & (self.ranges_m <= max_range_m) & (self.stamp_us >= 0)
        a = np.deg2rad(self.point_angles_deg[m])
        r = self.ranges_m[m]
        return m, np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


class SectorScan:
    """Streaming reduction of kept points into contiguous sectors of the sensor's clockwise azimuth.

    Sector ``u`` of the unwrapped azimuth covers [u w, (u + 1) w) deg; it is complete once a point at or
    beyond (u + 1) w has arrived, and then lands in slot u mod n.  Sectors the stream did not cover whole
    (before the first packet, across a gap) keep their previous pass.  Vectorised: an unfinished sector
    lives in its slot's ``_open_*`` entries (batches are cut to half a revolution, so two unfinished
    sectors never share a slot).
    """

    _NONE = np.iinfo(np.int64).min

    def __init__(self, sector_deg: float, no_return_m: float, sensor_height_m: float = 0.35) -> None:
        self.n = int(round(360.0 / sector_deg))
        self.sensor_height_m = float(sensor_height_m)
        # the lowest laser's elevation and its origin's offset (vlp16.py: -15 deg, +11.2 mm)
        low = int(np.argmin(vlp16.ELEVATION_DEG))
        self._low_tan = math.tan(math.radians(-float(vlp16.ELEVATION_DEG[low])))
        self._low_origin_m = self.sensor_height_m + float(vlp16.VERTICAL_CORRECTION_M[low])
        self.w = 360.0 / self.n
        self.no_return_m = float(no_return_m)
        self.ranges = np.full(self.n, self.no_return_m)
        self.stamp = np.full(self.n, -1.0)
        self.latest_us = -1.0
        self.skipped = 0
        self._done_u: int | None = None  # newest unwrapped sector index finalised
        # per slot: which unfinished sector it holds, the head's entry time, its nearest point so far
        self._open_u = np.full(self.n, self._NONE, dtype=np.int64)
        self._enter_t = np.zeros(self.n)
        self._min_h = np.full(self.n, np.inf)
        self._min_t = np.zeros(self.n)
        self._min_a = np.zeros(self.n)
        self._min_z = np.zeros(self.n)
        self.heights = np.zeros(self.n)
        # centres: alpha (clockwise) (j + 0.5) w -> counter-clockwise angle, folded into (-180, 180]
        alpha_c = (np.arange(self.n) + 0.5) * self.w
        self.angles_deg = _ccw(alpha_c)
        self.point_angles = self.angles_deg.copy()

    def restart(self) -> None:
        self._open_u[:] = self._NONE

    def consume(self, alpha_u: np.ndarray, horiz: np.ndarray, keep: np.ndarray, time_us: np.ndarray,
                cover_from: float, z_floor: np.ndarray | None = None) -> None:
        if z_floor is None:
            z_floor = np.zeros_like(horiz)
        if len(alpha_u) == 0:
            return
        # cut into pieces of at most half a revolution (azimuth is non-decreasing up to the interpolation)
        mono = np.maximum.accumulate(alpha_u)
        edges = np.arange(mono[0] + 180.0, mono[-1], 180.0)
        cuts = [0, *np.searchsorted(mono, edges, side="left").tolist(), len(alpha_u)]
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b > a:
                self._piece(alpha_u[a:b], horiz[a:b], keep[a:b], time_us[a:b], cover_from, z_floor[a:b])

    def _piece(self, alpha_u, horiz, keep, time_us, cover_from: float, z_floor) -> None:
        n = self.n
        self.latest_us = float(time_us[-1])
        u_all = np.floor(alpha_u / self.w).astype(np.int64)
        # open the sectors the head entered (first point of each), remembering when
        first = np.flatnonzero(np.concatenate([[True], u_all[1:] != u_all[:-1]]))
        uq = u_all[first]
        if len(uq) > 1 and not bool(np.all(uq[1:] > uq[:-1])):  # interpolated azimuths stepped back
            uq, first = np.unique(u_all, return_index=True)
        sl = np.mod(uq, n)
        fresh = self._open_u[sl] != uq
        if self._done_u is not None:
            fresh &= uq > self._done_u  # a late point of a finished sector opens nothing
        fs = sl[fresh]
        self._open_u[fs] = uq[fresh]
        self._enter_t[fs] = time_us[first[fresh]]
        self._min_h[fs] = np.inf
        self._min_z[fs] = 0.0
        if keep.any():
            u, h, t, a, z = u_all[keep], horiz[keep], time_us[keep], alpha_u[keep], z_floor[keep]
            order = np.argsort(u, kind="stable")
            u, h, t, a, z = u[order], h[order], t[order], a[order], z[order]
            starts = np.flatnonzero(np.concatenate([[True], u[1:] != u[:-1]]))
            gmin = np.minimum.reduceat(h, starts)
            gid = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(u))))
            pos = np.flatnonzero(h == gmin[gid])
            pos = pos[np.concatenate([[True], gid[pos][1:] != gid[pos][:-1]])]  # the first nearest per sector
            # the top of the nearest surface: the highest kept point within SURFACE_M of the sector's minimum
            ztop = np.maximum.reduceat(np.where(h <= gmin[gid] + SURFACE_M, z, -np.inf), starts)
            gs = np.mod(u[pos], n)
            held = self._open_u[gs] == u[pos]
            old_h, old_z = self._min_h[gs], self._min_z[gs]
            better = held & (h[pos] < old_h)
            # same surface as the pass's nearest so far (within SURFACE_M): its top is the higher of the two
            same = held & (np.abs(h[pos] - old_h) <= SURFACE_M)
            top = np.where(same, np.maximum(ztop, old_z), ztop)
            bs, bp = gs[better], pos[better]
            self._min_h[bs], self._min_t[bs], self._min_a[bs] = h[bp], t[bp], a[bp]
            self._min_z[bs] = top[better]
            keep_top = same & ~better
            self._min_z[gs[keep_top]] = top[keep_top]
        u_done = int(math.floor(float(alpha_u.max()) / self.w)) - 1
        if self._done_u is None:
            self._done_u = int(u_all[0]) - 1  # the sector the stream starts in is partial
        if u_done <= self._done_u:
            return
        lo = max(self._done_u + 1, u_done - n + 1)  # only the newest revolution matters
        us = np.arange(lo, u_done + 1)
        covered = us * self.w >= cover_from - 1e-9
        self.skipped += int((~covered).sum())
        us = us[covered]
        if len(us):
            slots = np.mod(us, n)
            held = self._open_u[slots] == us
            hit = held & np.isfinite(self._min_h[slots])
            self.ranges[slots] = np.where(hit, self._min_h[slots], self.no_return_m)
            self.stamp[slots] = np.where(hit, self._min_t[slots], np.where(held, self._enter_t[slots],
                                                                             self.latest_us))
            self.point_angles[slots] = np.where(hit, _ccw(self._min_a[slots]), self.angles_deg[slots])
            self.heights[slots] = np.where(hit, self._min_z[slots], 0.0)
        self._done_u = u_done
        done = (self._open_u != self._NONE) & (self._open_u <= u_done)
        self._open_u[done] = self._NONE

    def scan(self) -> Scan:
        blind = np.maximum(self._low_origin_m - self.heights, 0.0) / self._low_tan
        return Scan(self.angles_deg.copy(), self.ranges.copy(), self.point_angles.copy(), self.heights.copy(), blind,
                    self.stamp.copy(), self.w, self.no_return_m, self.latest_us)


class LidarPreprocessor:
    """Streaming VLP-16 -> d: ``feed(payloads)`` as packets arrive, ``reading()`` for the latest d."""

    def __init__(self, binning: LidarBinning) -> None:
        self.binning = binning
        nb = len(binning.bin_centres_deg)
        # each bin as a window [start, start + width) of the sensor's clockwise azimuth alpha = -angle
        self._start = np.array([np.mod(-c - binning.half_width_deg, 360.0) for c in binning.bin_centres_deg])
        self._width = 2.0 * binning.half_width_deg
        self._open: list[dict[int, tuple[float, int]]] = [{} for _ in range(nb)]
        self._last_k = np.full(nb, np.iinfo(np.int64).min // 2, dtype=np.int64)
        self._d = np.full(nb, binning.no_return_m)
        self._counts = np.zeros(nb, dtype=np.int64)
        self._passes = np.zeros(nb, dtype=np.int64)
        self._stamp = np.full(nb, -1, dtype=np.int64)
        self._rev = 0  # whole revolutions of the unwrapped azimuth
        self._last_az: int | None = None  # last block azimuth (0.01 deg)
        self._last_ts: int | None = None
        self._cover_from = math.inf  # unwrapped azimuth (deg) since which the stream has no gap
        self.stats = LidarStats()
        self.sectors = (SectorScan(binning.scan_sector_deg, binning.no_return_m, binning.sensor_height_m)
                        if binning.scan_sector_deg > 0 else None)

    # --- input ----------------------------------------------------------------------------------------------
    def feed(self, payloads: Iterable[bytes]) -> int:
        """Process datagrams in arrival order; returns how many were valid data packets."""
        good = []
        for p in payloads:
            if len(p) != vlp16.PACKET_SIZE:
                self.stats.malformed += 1
                self.stats.last_problem = f"datagram of {len(p)} bytes (a data packet is {vlp16.PACKET_SIZE})"
            else:
                good.append(p)
        if not good:
            return 0
        packets = vlp16.as_packets(good)
        problems = vlp16.packet_problems(packets)
        ok = np.array([w is None for w in problems])
        if not ok.all():
            self.stats.malformed += int((~ok).sum())
            self.stats.last_problem = next(w for w in problems if w is not None)
            packets = packets[ok]
        n = len(packets)
        if n == 0:
            return 0
        self.stats.packets += n
        ts = packets["timestamp"].astype(np.int64)
        prev = np.concatenate([[ts[0] if self._last_ts is None else self._last_ts], ts[:-1]])
        dt = np.mod(ts - prev, vlp16.US_PER_HOUR)
        breaks = np.flatnonzero(dt > _GAP_US)
        lost = np.rint(dt[breaks] / _PERIOD_US).astype(np.int64) - 1
        self.stats.lost += int(np.clip(lost, 0, None).sum())
        self.stats.gaps += len(breaks)
        if self._last_ts is None:  # the first packet ever starts the coverage
            breaks = np.concatenate([[0], breaks])
        self._last_ts = int(ts[-1])

        # unwrapped block azimuths (deg): one more revolution each time the azimuth goes down
        az = packets["blocks"]["azimuth"].astype(np.int64).reshape(-1)  # (n * 12,)
        prev_az = np.concatenate([[az[0] if self._last_az is None else self._last_az], az[:-1]])
        rev = self._rev + np.cumsum(az < prev_az)
        self._rev = int(rev[-1])
        self._last_az = int(az[-1])
        block_u = (az + vlp16.AZIMUTH_MODULUS * rev) * vlp16.AZIMUTH_UNIT_DEG  # (n * 12,)

        pts = vlp16.packet_points(packets)
        block_deg = np.repeat(az * vlp16.AZIMUTH_UNIT_DEG, vlp16.CHANNELS_PER_BLOCK)
        alpha_u = np.repeat(block_u, vlp16.CHANNELS_PER_BLOCK) + np.mod(pts.azimuth_deg - block_deg, 360.0)
        horiz = np.hypot(pts.x, pts.y)
        keep = keep_mask(pts.valid, pts.range_m, horiz, pts.z, self.binning)
        z_floor = pts.z + self.binning.sensor_height_m

        # the stretches between gaps, in order; a gap (or the first packet ever) restarts coverage
        start = 0
        for bi in (int(x) for x in breaks):
            if bi > start:
                self._consume(alpha_u, horiz, keep, start, bi, int(ts[bi - 1]), pts.time_us, z_floor)
            self._restart(float(alpha_u[bi * vlp16.POINTS_PER_PACKET]))
            start = bi
        self._consume(alpha_u, horiz, keep, start, n, int(ts[n - 1]), pts.time_us, z_floor)
        return n

    def _restart(self, alpha_u: float) -> None:
        for op in self._open:
            op.clear()
        if self.sectors is not None:
            self.sectors.restart()
        self._cover_from = alpha_u

    def _consume(self, alpha_u, horiz, keep, p0: int, p1: int, stamp: int, time_us, z_floor) -> None:
        sl = slice(p0 * vlp16.POINTS_PER_PACKET, p1 * vlp16.POINTS_PER_PACKET)
        a, h, kp = alpha_u[sl], horiz[sl], keep[sl]
        if self.sectors is not None:
            self.sectors.consume(a, h, kp, time_us[sl], self._cover_from, z_floor[sl])
        a_max = float(a.max())
        for i, s in enumerate(self._start):
            rel = a - s
            k = np.floor(rel / 360.0).astype(np.int64)
            inside = kp & ((rel - 360.0 * k) < self._width)
            op = self._open[i]
            if inside.any():
                ks, hs = k[inside], h[inside]
                for kk in np.unique(ks):
                    m = ks == kk
                    lo, cnt = float(hs[m].min()), int(m.sum())
                    if kk in op:
                        olo, ocnt = op[kk]
                        lo, cnt = min(lo, olo), cnt + ocnt
                    op[int(kk)] = (lo, cnt)
            # the latest pass whose window the head has completely swept
            k_done = math.floor((a_max - s - self._width) / 360.0)
            if k_done > self._last_k[i]:
                if s + 360.0 * k_done >= self._cover_from - 1e-9:
                    lo, cnt = op.get(k_done, (self.binning.no_return_m, 0))
                    self._d[i] = lo
                    self._counts[i] = cnt
                    self._passes[i] += 1
                    self._stamp[i] = stamp
                else:
                    self.stats.skipped_passes += 1
                self._last_k[i] = k_done
                for kk in [kk for kk in op if kk <= k_done]:
                    del op[kk]

    # --- output ---------------------------------------------------------------------------------------------
    def reading(self) -> LidarReading:
        return LidarReading(d=self._d.copy(), counts=self._counts.copy(), passes=self._passes.copy(),
                            stamp_us=self._stamp.copy())

    @property
    def d(self) -> np.ndarray:
        return self._d.copy()

    def scan(self) -> Scan | None:
        """The latest sector scan (None when ``scan_sector_deg`` is 0)."""
        return None if self.sectors is None else self.sectors.scan()


def prepare_socket(sock, rcvbuf_bytes: int = 1 << 20) -> int:
    """Make the eth0 socket non-blocking with room for a few revolutions; returns the receive buffer size.

    754 datagrams/s of 1206 bytes cost about 2 KiB of buffer each, so the default (208 KiB) holds only
    about one revolution: a late 100 ms period would lose packets.  SO_RCVBUFFORCE (root) passes
    net.core.rmem_max; otherwise the kernel caps the request there.  A socket-like in-memory link
    (lockstep) is only made non-blocking and reported as 0 (no kernel buffer).
    """
    sock.setblocking(False)
    if not isinstance(sock, socket.socket):
        return 0
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, int(rcvbuf_bytes))
            break
        except PermissionError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def drain(sock, max_datagrams: int = 4096, bufsize: int = 2048) -> list[bytes]:
    """Every datagram waiting on a non-blocking socket (or socket-like ``recv``), oldest first.

    Stops at ``max_datagrams`` so that a flood cannot hold the task past its deadline.
    """
    out: list[bytes] = []
    recv = sock.recv
    while len(out) < max_datagrams:
        try:
            out.append(recv(bufsize))
        except (BlockingIOError, InterruptedError):
            break
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                break
            raise
    return out


__all__ = ["BIN_CENTRES_DEG", "LidarBinning", "LidarPreprocessor", "LidarReading", "LidarStats", "Scan", "SectorScan",
           "angle_offset_deg",
           "bin_distances", "drain", "keep_mask", "prepare_socket"]
