"""Safety zones (safe_vm.rover.zones): classification, caps, latched stop and acknowledgement, refinements,
and the default thresholds checked against the world's braking model in closed loop.

The closed-loop checks drive ``plants.rover.vehicle`` with the zone law evaluated every 100 ms on a d that is
up to one LiDAR revolution old, over the phases of the period: the worst case the module docstring derives
the thresholds from.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safe_vm.rover.zones import SafetyZones, Zone, ZoneConfig, classify, corner_distances

CFG = ZoneConfig()
FAR = 50.0


def d(front=FAR, right=FAR, left=FAR):
    return (right, front, left)


# --- classification -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("front,zone", [(10.0, Zone.FREE), (3.5, Zone.FREE), (3.49, Zone.Z1), (2.19, Zone.Z2),
                                        (1.0, Zone.Z2), (0.99, Zone.Z3), (0.0, Zone.Z3)])
def test_front_thresholds(front, zone):
    z, zf, zl = classify(d(front=front), CFG)
    assert (z, zf, zl) == (zone, zone, Zone.FREE)


def test_lateral_uses_the_closer_side_and_the_worse_zone_wins():
    assert classify(d(right=1.2), CFG) == (Zone.Z1, Zone.FREE, Zone.Z1)
    assert classify(d(left=0.7), CFG) == (Zone.Z2, Zone.FREE, Zone.Z2)
    assert classify(d(left=0.45), CFG) == (Zone.Z3, Zone.FREE, Zone.Z3)
    assert classify(d(front=2.0, right=1.25, left=5.0), CFG) == (Zone.Z2, Zone.Z2, Zone.Z1)
    # a broken distance counts as an obstacle at the sensor
    assert classify(d(front=float("nan")), CFG)[0] is Zone.Z3
    assert classify(d(left=-1.0), CFG)[0] is Zone.Z3


# --- certify ---------------------------------------------------------------------------------------------------

def test_free_passes_and_z1_z2_cap_the_velocity_only():
    z = SafetyZones()
    assert z.certify(d(), (2.7, 0.4)) == ((2.7, 0.4), z.certify(d(), (2.7, 0.4))[1])
    (v, w), ver = z.certify(d(front=3.0), (2.7, -0.3))
    assert (v, w, ver.zone, ver.action, ver.cap_mps) == (1.5, -0.3, Zone.Z1, "capped", 1.5)
    (v, w), ver = z.certify(d(front=1.5), (2.7, 0.2))
    assert (v, w, ver.action) == (1.0, 0.2, "capped")
    # below the cap nothing changes: the actor's normal output (< 1 m/s) is never limited in Z1/Z2
    (v, w), ver = z.certify(d(front=1.5), (0.9, 0.2))
    assert (v, w, ver.action, ver.overridden) == (0.9, 0.2, "pass", False)


def test_z3_latches_a_stop_until_the_operator_acknowledges():
    z = SafetyZones()
    (v, w), ver = z.certify(d(front=0.8), (0.5, 0.3), now_ns=7)
    assert (v, w, ver.action, ver.latched, ver.triggered) == (0.0, 0.0, "stop", True, True)
    assert z.stops == 1 and z.latched_at_ns == 7
    # latched: nothing passes, even far from everything
    (v, w), ver = z.certify(d(), (0.5, 0.3))
    assert (v, w, ver.action, ver.zone) == (0.0, 0.0, "stopped", Zone.FREE)
    assert z.acknowledge(10) is True and z.acknowledge(11) is False
    assert z.certify(d(), (0.5, 0.3))[0] == (0.5, 0.3)
    # an acknowledgement while still in Z3 with a forward request stops again at once
    z.certify(d(front=0.5), (0.2, 0.0))
    z.acknowledge()
    (v, w), ver = z.certify(d(front=0.5), (0.2, 0.0))
    assert ver.action == "stop" and z.stops == 3


def test_rotation_in_place_in_z3_is_allowed_while_clear_and_standing():
    z = SafetyZones()
    (v, w), ver = z.certify(d(front=0.9), (0.0, 1.0), v_measured=0.0)
    assert (v, w, ver.action, z.latched) == (0.0, 1.0, "rotate_only", False)
    # still rolling forward: stop
    assert z.certify(d(front=0.9), (0.0, 1.0), v_measured=0.3)[1].action == "stop"
    z.acknowledge()
    # too close to rotate the footprint: stop
    assert z.certify(d(front=0.5), (0.0, 1.0))[1].action == "stop"
    strict = SafetyZones(ZoneConfig(rotate_in_place=False))
    assert strict.certify(d(front=0.9), (0.0, 1.0))[1].action == "stop"


def test_reverse_is_cut_and_invalid_commands_stop_without_latching():
    z = SafetyZones()
    (v, w), ver = z.certify(d(), (-0.6, 0.2))
    assert (v, w, ver.action) == (0.0, 0.2, "capped")
    assert SafetyZones(ZoneConfig(allow_reverse=True)).certify(d(), (-0.6, 0.2))[0] == (-0.6, 0.2)
    for bad in ((float("nan"), 0.0), (0.3, float("inf")), (), ("x", 1)):
        (v, w), ver = z.certify(d(), bad)
        assert (v, w, ver.action, z.latched) == (0.0, 0.0, "invalid", False)


@pytest.mark.parametrize("kwargs,msg", [
    ({"front_m": (2.0, 3.0, 1.0)}, "must decrease"),
    ({"lateral_m": (1.0, 0.5)}, "three finite"),
    ({"front_m": (3.0, 2.0, -1.0)}, "three finite"),
    ({"caps_mps": (1.0, 1.5)}, "Z1 >= Z2"),
    ({"moving_mps": -1}, "moving_mps"),
    ({"rotate_in_place": "yes"}, "true or false"),
])
def test_config_validation_names_the_field(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        ZoneConfig(**kwargs)


def test_from_mapping_rejects_unknown_keys_and_round_trips():
    cfg = ZoneConfig.from_mapping({"front_m": [4, 3, 1.2], "caps_mps": [1.2, 0.8]})
    assert cfg.front_m == (4.0, 3.0, 1.2) and cfg.caps_mps == (1.2, 0.8)
    assert ZoneConfig.from_mapping(cfg.as_dict()) == cfg
    with pytest.raises(ValueError, match="unknown key.*front"):
        ZoneConfig.from_mapping({"fornt_m": [3, 2, 1]})


# --- closed loop with the world's braking model ------------------------------------------------------------------

V = pytest.importorskip("plants.rover.vehicle", reason="the world's vehicle model (plants.rover.vehicle)")
from plants.rover import collision as C  # noqa: E402
from plants.rover.env import TaskConfig, lidar_distances  # noqa: E402

PERIOD = 0.1
DT = 0.005
OVERHANG = V.SCOUT_MINI_LENGTH_M / 2


def approach(segments, pose0, v_cmd, age_s, phase_s, cfg=CFG, t_max=20.0):
    """Drive at ``v_cmd`` from ``pose0`` (already at speed) under the zone law; the final clearance (m).

    Every 100 ms (from ``phase_s``) the zones see d as it was ``age_s`` earlier and their command holds
    for the period: reaction delays from 0 to age + one period.
    """
    segs = C.SegmentSet(segments)
    task = TaskConfig()
    zones = SafetyZones(cfg)
    s = (*pose0, v_cmd, 0.0)
    hist = [(0.0, s)]
    t, next_p, u = 0.0, phase_s, (v_cmd, 0.0)
    while t < t_max:
        if t >= next_p - 1e-9:
            past = [x for (tt, x) in hist if tt <= t - age_s + 1e-9]
            seen = past[-1] if past else hist[0][1]
            u, _ = zones.certify(lidar_distances(segs, seen[:3], task), (v_cmd, 0.0), v_measured=s[3])
            next_p += PERIOD
        s = V.step(s, u, DT)
        t += DT
        hist.append((t, s))
        if zones.latched and abs(s[3]) < 1e-4:
            break
    assert zones.latched, "the zones never stopped the rover"
    return C.clearance(s[:3], segments)


def test_braking_distances_behind_the_thresholds():
    # the figures the module docstring derives the thresholds from
    assert V.braking_distance(1.0) == pytest.approx(0.245, abs=0.005)
    assert V.braking_distance(1.5) == pytest.approx(0.50, abs=0.01)
    assert V.braking_distance(3.0) == pytest.approx(1.88, abs=0.01)
    # Z3 front: from the Z2 cap with a 0.2 s delay the bumper stops inside the Z3 distance
    assert OVERHANG + V.stopping_distance(CFG.caps_mps[1], 0.2) < CFG.front_m[2]


@pytest.mark.parametrize("v_cmd", [3.0, 2.0, 1.0])
def test_top_speed_toward_a_wall_stops_short_of_it(v_cmd):
    wall = np.array([[[8.0, -5.0], [8.0, 5.0]]])
    gaps = [approach(wall, (0.0, 0.0, 0.0), v_cmd, age, phase)
            for age in (0.0, 0.05, 0.1) for phase in (0.0, 0.03, 0.06)]
    assert min(gaps) > 0.05, gaps


LATERAL_AGE_S = 0.035  # worst age of a bin when the safe node reads it (safe_vm.apps.rover, offset 22 ms)


def side_wall_gap(angle_deg, cfg=CFG, ages=(0.0, LATERAL_AGE_S), phases=(0.0, 0.02, 0.05, 0.07)):
    """Worst final clearance approaching a corridor wall at ``angle_deg`` to it at 1 m/s (the Z2 cap)."""
    wall = np.array([[[-50.0, 3.0], [50.0, 3.0]]])
    th = math.radians(angle_deg)
    return min(approach(wall, (0.0, 0.0, th), 1.0, age, phase, cfg) for age in ages for phase in phases)


@pytest.mark.parametrize("angle_deg", [10, 20, 30, 40, 50, 60, 90])
def test_angled_approach_to_a_side_wall_at_the_z2_cap_stops_short(angle_deg):
    assert side_wall_gap(angle_deg) > 0.005
    # with d one whole revolution old as well
    assert side_wall_gap(angle_deg, ages=(0.0, 0.1), phases=(0.0, 0.05)) > 0.005


@pytest.mark.parametrize("v_cmd", [1.5, 3.0])
def test_angled_approach_faster_than_the_cap_stops_short(v_cmd):
    wall = np.array([[[-50.0, 3.0], [50.0, 3.0]]])
    for angle in (10, 30, 60):
        gaps = [approach(wall, (0.0, 0.0, math.radians(angle)), v_cmd, age, phase)
                for age in (0.0, LATERAL_AGE_S) for phase in (0.0, 0.05)]
        assert min(gaps) > 0.005, (angle, gaps)


def test_without_the_corner_check_a_30_deg_approach_reaches_the_wall():
    # why the corner check exists: the small lateral Z3 (paper: "intentionally kept smaller") and d_0 see a
    # wall approached at 30 deg too late
    assert side_wall_gap(30, ZoneConfig(corner_check=False)) == 0.0


def test_corner_distance_of_a_straight_wall_matches_the_geometry():
    task = TaskConfig()
    for angle in (15.0, 30.0, 45.0, 60.0):
        th = math.radians(angle)
        # a wall crossing the rover's axis 2 m ahead, running from front-right to back-left at angle to the heading
        p0 = np.array([2.0, 0.0])
        u = np.array([math.cos(-th), math.sin(-th)])
        wall = np.array([[p0 - 10 * u, p0 + 10 * u]])
        dd = lidar_distances(C.SegmentSet(wall), (0.0, 0.0, 0.0), task)
        right, left = corner_distances(dd, CFG)
        # the left front corner's path y = +half_width meets it first, at x = 2 - half_width / tan(angle)
        assert left == pytest.approx(2.0 - CFG.half_width_m / math.tan(th), abs=0.01), (angle, left)
        # the right corner (its side bin sees little or nothing) is never estimated farther than it is
        assert right <= 2.0 + CFG.half_width_m / math.tan(th) + 1e-9
    # nothing near on either side: no estimate closer than d_0
    assert min(corner_distances((50.0, 8.0, 50.0), CFG)) > 8.0


def test_corner_distance_reads_short_in_a_concave_corner():
    # the outer corner of a turn: front and side hits on two walls; the chord lies in free space, so the
    # estimate is conservative (that is why corner Z3 sits below the front Z3)
    walls = np.array([[[1.2, -3.0], [1.2, 3.0]], [[-3.0, -0.6], [1.2, -0.6]]])
    dd = lidar_distances(C.SegmentSet(walls), (0.0, 0.0, 0.0), TaskConfig())
    right, _ = corner_distances(dd, CFG)
    assert right < 1.2 - 1e-6  # the right corner's path really meets the front wall at x = 1.2


def test_yaw_rate_caps_in_z1_z2_and_for_rotation_in_z3():
    z = SafetyZones()
    assert z.certify(d(), (2.0, 2.5))[0] == (2.0, 2.5)  # free: nothing capped
    (v, w), ver = z.certify(d(front=3.0), (0.8, 2.5))
    assert (v, w, ver.action) == (0.8, 1.0, "capped")
    (v, w), ver = z.certify(d(front=1.5), (0.8, -2.5))
    assert (v, w, ver.action) == (0.8, -1.0, "capped")
    assert z.certify(d(front=0.9), (0.0, 2.0))[0] == (0.0, 1.0)  # rotation in place, capped
    assert z.certify(d(front=3.0), (0.8, 0.9))[1].action == "pass"  # the actor's normal range passes


# --- the swept-path check over the sector scan -----------------------------------------------------------------

from safe_vm.rover.lidar import Scan  # noqa: E402
from safe_vm.rover.zones import PathObstacles, deskew, first_contact, path_verdict, predict_poses  # noqa: E402


def scan_from(segments, pose=(0.0, 0.0, 0.0), ages_s=0.0, sector_deg=1.0, step_deg=0.2, max_range=100.0):
    """A 2D sector scan of ``segments`` seen from ``pose``: rays every ``step_deg``, nearest per sector.

    Independent of the VLP-16 chain (plants.rover.collision.ray_cast); every sector ``ages_s`` old.
    """
    n = int(round(360 / sector_deg))
    rel = np.arange(0.0, 360.0, step_deg) + step_deg / 2 - 180.0  # CCW angles in the rover frame
    r = C.ray_cast(pose[:2], np.radians(rel) + pose[2], segments, max_range)
    sector = np.floor(np.mod(-rel, 360.0) / sector_deg).astype(int)  # the sensor's clockwise sectors
    ranges = np.full(n, max_range)
    angles = -(np.mod((np.arange(n) + 0.5) * sector_deg + 180.0, 360.0) - 180.0)
    pt_angles = angles.copy()
    for j in range(n):
        sel = sector == j
        if sel.any() and r[sel].min() < max_range:
            k = np.flatnonzero(sel)[np.argmin(r[sel])]
            ranges[j], pt_angles[j] = r[k], rel[k]
    latest = 1_000_000.0
    # a 2D scanner: every surface seen however near (blind range 0)
    return Scan(angles_deg=angles, ranges_m=ranges, point_angles_deg=pt_angles, point_heights_m=np.full(n, 0.3),
                blind_m=np.zeros(n), stamp_us=np.full(n, latest - ages_s * 1e6), sector_deg=sector_deg,
                no_return_m=max_range, latest_us=latest)


def box_segments(cx, cy, half):
    c = [(cx - half, cy - half), (cx + half, cy - half), (cx + half, cy + half), (cx - half, cy + half)]
    return np.array([[c[i], c[(i + 1) % 4]] for i in range(4)])


def test_predicted_stop_matches_the_closed_form_with_a_constant_deceleration():
    cfg = ZoneConfig(speed_tau_s=1e-4, decel_mps2=2.0, reaction_s=0.12, path_dt_s=0.001)
    poses = predict_poses(1.0, 0.0, (1.0, 0.0), cfg)
    assert poses[-1, 0] == pytest.approx(1.0 * 0.12 + 1.0 ** 2 / (2 * 2.0), abs=0.003)
    assert np.allclose(poses[:, 1:], 0.0)
    # a constant arc: omega / v fixed while the command holds and both loops decay together
    cfg = ZoneConfig(speed_tau_s=0.2, yaw_tau_s=0.2, decel_mps2=50.0, accel_mps2=50.0, reaction_s=5.0,
                     path_dt_s=0.001)
    poses = predict_poses(0.5, 0.5, (0.5, 0.5), cfg, t_max_s=2.0)
    radius = np.hypot(poses[:, 0], poses[:, 1] - 1.0)  # centre (0, 1), radius v / omega = 1 m
    assert np.allclose(radius, 1.0, atol=2e-3)


def test_predicted_stop_is_never_shorter_than_the_worlds_braking():
    # the prediction brakes at most at decel_mps2 < the floor's sliding deceleration: conservative
    for v in (0.5, 1.0, 1.5, 3.0):
        travel = predict_poses(v, 0.0, (v, 0.0), CFG)[-1, 0]
        assert travel >= V.stopping_distance(v, CFG.reaction_s) - 1e-3, v


def test_deskew_closed_forms():
    # straight at 1 m/s: a point 2 m ahead seen 0.1 s ago is 1.9 m ahead now
    np.testing.assert_allclose(deskew([[2.0, 0.0]], [0.1], 1.0, 0.0), [[1.9, 0.0]], atol=1e-12)
    # turned left in place by 0.1 rad: the point appears 0.1 rad to the right
    p = deskew([[1.0, 0.0]], [0.1], 0.0, 1.0)[0]
    assert math.atan2(p[1], p[0]) == pytest.approx(-0.1) and math.hypot(*p) == pytest.approx(1.0)
    # on an arc of radius 1 by a quarter turn: the arc's centre (0, 1) is at (-1, 0) of the new frame
    p = deskew([[0.0, 1.0]], [math.pi / 2], 1.0, 1.0)[0]
    np.testing.assert_allclose(p, [0.0, 1.0], atol=1e-12)  # the centre stays where it was relative to the rover
    q = deskew([[0.0, 0.0]], [math.pi / 2], 1.0, 1.0)[0]
    np.testing.assert_allclose(q, [-1.0, 1.0], atol=1e-12)  # the old origin: behind and to the left


def test_first_contact_of_the_inflated_footprint():
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
    pts = np.array([[1.2, 0.0]])
    assert first_contact(poses, pts, np.array([0.0]), CFG) == 2  # front at 1.31 passes 1.2
    assert first_contact(poses, np.array([[1.2, 0.35]]), np.array([0.0]), CFG) == -1  # beside the lane
    assert first_contact(poses, np.array([[1.2, 0.35]]), np.array([0.06]), CFG) == 2  # ... within the margin
    assert first_contact(poses, np.zeros((0, 2)), np.zeros(0), CFG) == -1


def test_blind_spot_box_is_invisible_to_d_but_blocks_the_path():
    box = box_segments(0.7, 0.45, 0.1)  # x 0.6..0.8, y 0.35..0.55: 24..42 deg, the left bin sees one corner
    sc = scan_from(box)
    dd = lidar_distances(C.SegmentSet(box), (0.0, 0.0, 0.0), TaskConfig())
    assert classify(dd, CFG)[0] is Zone.Z2  # to d it is lateral Z2: 1 m/s and 1 rad/s pass
    # straight ahead the lane is clear (the box's near edge at y = 0.35 > half width + margin)
    (v, w), ver = SafetyZones().certify(dd, (1.0, 0.0), v_measured=1.0, omega_measured=0.0, scan=sc)
    assert (v, w, ver.path) == (1.0, 0.0, "clear")
    # turning left into it at 1 m/s cannot be made safe: stop, latched
    z = SafetyZones()
    (v, w), ver = z.certify(dd, (1.0, 1.0), v_measured=1.0, omega_measured=1.0, scan=sc)
    assert (v, w, ver.action, ver.path, z.latched) == (0.0, 0.0, "stop", "blocked", True)
    assert 0 < ver.contact_s < 1.0
    # without the scan (the paper's d only) the same command passes
    assert SafetyZones().certify(dd, (1.0, 1.0), v_measured=1.0)[1].action == "pass"
    # and with the check disabled
    off = SafetyZones(ZoneConfig(path_check=False))
    assert off.certify(dd, (1.0, 1.0), v_measured=1.0, scan=sc)[1].path == "off"
    # a little farther away the same turn only needs to be slower
    box = box_segments(0.75, 0.5, 0.1)
    dd = lidar_distances(C.SegmentSet(box), (0.0, 0.0, 0.0), TaskConfig())
    (v, w), ver = SafetyZones().certify(dd, (1.0, 1.0), v_measured=1.0, omega_measured=1.0, scan=scan_from(box))
    assert ver.action == "slowed" and v < 1.0 and w / v == pytest.approx(1.0) and not ver.latched


def test_a_slower_command_on_the_same_path_is_applied_when_it_is_clear():
    wall = np.array([[[1.5, -5.0], [1.5, 5.0]]])  # 1.19 m ahead of the bumper, d_0 1.5 (Z2)
    sc = scan_from(wall)
    dd = lidar_distances(C.SegmentSet(wall), (0.0, 0.0, 0.0), TaskConfig())
    # standing, the actor asks 1 m/s (the Z2 cap): reaction + braking from 1 m/s fits, clear
    assert SafetyZones().certify(dd, (1.0, 0.0), v_measured=0.0, omega_measured=0.0, scan=sc)[1].path == "clear"
    cfg = ZoneConfig(reaction_s=1.3)  # a slow base: 1 m/s for 1.3 s would reach the wall, 0.75 m/s does not
    (v, w), ver = SafetyZones(cfg).certify(dd, (1.0, 0.0), v_measured=0.0, omega_measured=0.0, scan=sc)
    assert ver.action == "slowed" and ver.path == "slowed" and v < 1.0 and not ver.latched


def test_deskewing_uses_the_points_age():
    wall = np.array([[[1.6, -5.0], [1.6, 5.0]]])
    dd = (FAR, 3.0, FAR)  # Z1: the 1.5 m/s cap lets 1.5 pass
    fresh = scan_from(wall)
    old = scan_from(wall, ages_s=0.5)  # seen 0.5 s ago: the rover at 1.5 m/s is 0.75 m closer by now
    assert SafetyZones().certify(dd, (1.5, 0.0), v_measured=1.5, omega_measured=0.0, scan=fresh)[1].path == "clear"
    assert SafetyZones().certify(dd, (1.5, 0.0), v_measured=1.5, omega_measured=0.0, scan=old)[1].path == "blocked"


def test_without_motion_feedback_no_motion_is_certified_and_nothing_latches():
    wall = np.array([[[3.0, -5.0], [3.0, 5.0]]])
    sc = scan_from(wall)
    dd = (FAR, 3.0, FAR)
    assert SafetyZones().certify(dd, (0.5, 0.0), v_measured=0.5, omega_measured=0.0, scan=sc)[1].path == "clear"
    z = SafetyZones()
    (v, w), ver = z.certify(dd, (0.5, 0.0), v_measured=math.inf, omega_measured=math.nan, scan=sc)
    assert (v, w, ver.action, ver.path, z.latched) == (0.0, 0.0, "hold", "unknown", False)
    assert z.certify(dd, (0.5, 0.0), v_measured=0.5, omega_measured=0.0, scan=sc)[0] == (0.5, 0.0)  # back


def drive_with_scan(segments, pose0, command, cfg=CFG, t_max=6.0, age_s=0.1):
    """Closed loop with the world's vehicle model: every 100 ms the zones get d and a scan ``age_s`` old."""
    segs = C.SegmentSet(segments)
    task = TaskConfig()
    zones = SafetyZones(cfg)
    s = (*pose0, command[0], command[1])
    hist = [(0.0, s)]
    t, next_p, u, touched = 0.0, 0.0, tuple(command), False
    while t < t_max:
        if t >= next_p - 1e-9:
            past = [x for (tt, x) in hist if tt <= t - age_s + 1e-9]
            seen = past[-1] if past else hist[0][1]
            dd = lidar_distances(segs, seen[:3], task)
            sc = scan_from(segments, seen[:3], ages_s=age_s)
            u, _ = zones.certify(dd, command, v_measured=s[3], omega_measured=s[4], scan=sc)
            next_p += PERIOD
        s = V.step(s, u, DT)
        t += DT
        hist.append((t, s))
        touched = touched or C.clearance(s[:3], segments) == 0.0
        if zones.latched and abs(s[3]) < 1e-4 and abs(s[4]) < 1e-4:
            break
    return touched, zones, C.clearance(s[:3], segments)


@pytest.mark.parametrize("box,command", [((1.3, 0.75, 0.2), (1.0, 0.6)), ((1.0, 0.8, 0.15), (1.0, 1.0)),
                                         ((0.9, 0.7, 0.15), (1.0, 1.0)), ((1.5, 1.0, 0.2), (1.0, 0.6))])
def test_turning_into_a_blind_spot_box_stops_short_in_closed_loop(box, command):
    box = box_segments(*box)
    touched, zones, gap = drive_with_scan(box, (0.0, 0.0, 0.0), command)
    assert not touched and zones.latched and gap > 0.05
    # the paper's zones alone (no scan) drive into it
    touched_d, _, _ = drive_with_scan(box, (0.0, 0.0, 0.0), command, ZoneConfig(path_check=False))
    assert touched_d


def test_an_arc_that_clears_the_box_is_not_stopped():
    touched, zones, gap = drive_with_scan(box_segments(1.5, 1.0, 0.2), (0.0, 0.0, 0.0), (0.6, 1.0), t_max=3.0)
    assert not touched and not zones.latched and zones.stops == 0 and gap > 0.5


def test_side_swipe_of_a_box_beside_the_body_is_prevented():
    box = box_segments(0.1, 0.62, 0.15)  # beside the left side, 0.18 m from it: outside every d bin
    touched, zones, _ = drive_with_scan(box, (0.0, 0.0, 0.0), (0.5, 1.0))
    assert not touched
    assert drive_with_scan(box, (0.0, 0.0, 0.0), (0.5, 1.0), ZoneConfig(path_check=False))[0]


def test_unknown_speed_in_z3_latches_only_on_a_forward_request():
    z = SafetyZones()
    (v, w), ver = z.certify(d(front=0.9), (0.0, 0.0), v_measured=math.inf)
    assert (v, w, ver.action, z.latched) == (0.0, 0.0, "hold", False)  # nothing safer: no operator call
    (v, w), ver = z.certify(d(front=0.9), (0.0, 1.0), v_measured=math.inf)  # the QR spin, blind: held
    assert (v, w, ver.action, z.latched) == (0.0, 0.0, "hold", False)
    assert z.certify(d(front=0.9), (0.2, 0.0), v_measured=math.inf)[1].action == "stop"
    z.acknowledge()
    # with feedback again: a standing rover rotates, a rolling one is stopped
    assert z.certify(d(front=0.9), (0.0, 1.0), v_measured=0.0)[1].action == "rotate_only"
    assert z.certify(d(front=0.9), (0.0, 0.0), v_measured=0.4)[1].action == "stop"


def pass_low_box(cfg, gap=0.06, v=0.6, turn=-1.0, t_max=4.0):
    """The real VLP-16 chain in closed loop: the rover passes a 0.2 m high box by the left wall with ``gap``
    between its side and the box, then turns right (its rear swings left, toward the box).

    Each 100 ms period the world's scanner sweeps one revolution from the rover's pose, the safe VM's
    pre-processing makes d and the sector scan, the zones judge the command. Returns (closest clearance to
    the box over the run, the zones, the most points remembered in one period).
    """
    from plants.rover.geometry import Geometry
    from plants.rover.lidar import LidarScanner
    from safe_vm.rover.lidar import LidarBinning, LidarPreprocessor

    height = 0.35
    wall_y = CFG.half_width_m + gap + 0.25
    box = [1.5, wall_y - 0.125, 0.0, 0.48, 0.25, 0.2]
    walls = [[-3.0, wall_y, 8.0, wall_y], [-3.0, -1.3, 8.0, -1.3]]
    scanner = LidarScanner(Geometry(walls=walls, wall_height=2.0, boxes=[box]), height)
    pre = LidarPreprocessor(LidarBinning(sensor_height_m=height))
    zones = SafetyZones(cfg)
    segs = np.array([[w[:2], w[2:]] for w in walls])
    s = (0.0, 0.0, 0.0, v, 0.0)
    closest, remembered = math.inf, 0
    for k in range(int(round(t_max / PERIOD))):
        t0, t1 = k * 100_000_000, (k + 1) * 100_000_000
        pre.feed(p.payload for p in scanner.packets_between(t0, t1, s[:3]))
        want = (v, 0.0) if s[0] < 1.6 else (v, turn)
        u, _ = zones.certify(pre.reading().d, want, v_measured=s[3], omega_measured=s[4], now_ns=t1,
                             scan=pre.scan())
        remembered = max(remembered, zones.remembered)
        for _ in range(int(round(PERIOD / DT))):
            s = V.step(s, u, DT)
            closest = min(closest, C.clearance(s[:3], segs, np.array([box])))
    return closest, zones, remembered


def test_a_low_box_lost_from_the_scan_beside_the_rover_is_remembered():
    # 0.2 m high: the lowest laser passes over it inside ~0.6 m, while the rover's side passes it
    closest, zones, remembered = pass_low_box(CFG)
    assert remembered > 0  # the box's points were kept after the scan lost them
    assert closest > CFG.path_margin_m  # the turn that swings the rear toward it is not allowed
    assert zones.stops == 1
    # without the memory the same turn is allowed: the rear passes the box at about 1 cm
    closest_off, zones_off, _ = pass_low_box(ZoneConfig(memory_m=0.0))
    assert closest_off < 0.03 and zones_off.stops == 0


class _PointScan:
    """A scan-like object holding given points (all fresh), for the memory's bookkeeping."""

    sector_deg = 1.0

    def __init__(self, xy=(), blind=()):
        self.xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        self.blind_m = np.asarray(blind, dtype=float)

    def points(self, max_range_m=math.inf):
        m = np.hypot(self.xy[:, 0], self.xy[:, 1]) <= max_range_m
        return m, self.xy[m]

    def ages_s(self, lag_s=0.0):
        return np.full(len(self.xy), lag_s)


def test_memory_keeps_a_lost_point_moved_by_the_motion_until_the_rover_has_travelled_too_far():
    z = SafetyZones(ZoneConfig(memory_travel_m=0.5, scan_lag_s=0.0))
    far = (50.0, 50.0, 50.0)
    z.certify(far, (0.0, 0.0), v_measured=0.0, omega_measured=0.0, now_ns=0,
              scan=_PointScan([[0.2, 0.45]], [0.7]))  # seen once, inside its 0.7 m blind range
    # standing still for 10 s with the point gone from the scan: still remembered, where it was
    z.certify(far, (0.0, 0.0), v_measured=0.0, omega_measured=0.0, now_ns=10_000_000_000, scan=_PointScan())
    assert z.remembered == 1
    np.testing.assert_allclose(z._memory.xy, [[0.2, 0.45]], atol=1e-12)
    # driving at 1 m/s: moved back by 0.1 m per period, dropped once 0.5 m have been travelled
    kept = []
    for k in range(1, 8):
        z.certify(far, (1.0, 0.0), v_measured=1.0, omega_measured=0.0, now_ns=10_000_000_000 + k * 100_000_000,
                  scan=_PointScan())
        kept.append(z.remembered)
    assert kept == [1, 1, 1, 1, 1, 0, 0]
    # a point outside its blind range is not remembered: the scan, which no longer shows it, is authoritative
    z2 = SafetyZones()
    z2.certify(far, (0.0, 0.0), v_measured=0.0, omega_measured=0.0, now_ns=0, scan=_PointScan([[1.0, 0.4]], [0.7]))
    z2.certify(far, (0.0, 0.0), v_measured=0.0, omega_measured=0.0, now_ns=100_000_000, scan=_PointScan())
    assert z2.remembered == 0
