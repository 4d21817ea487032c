"""VLP-16 emulation (plants.rover.lidar): packet timing and fields, ray-cast ranges against analytic geometry
and a scalar reference caster, an independent decoder (velodyne-decoder) against the ray-cast truth, UDP.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from emulator.codecs import vlp16
from plants.rover.geometry import Geometry
from plants.rover.lidar import (KIND_BOX, KIND_BOX_TOP, KIND_FLOOR, KIND_NONE, KIND_WALL, LidarPacket, LidarParams,
                                LidarScanner, UdpLidarSender)

P = vlp16.PACKET_PERIOD_NS
H = 0.4  # sensor height used throughout


def corridor(boxes=()):
    """A 2 m wide corridor along +x from x = -2 to an end wall at x = 12, with optional boxes."""
    walls = [[-2, 1, 12, 1], [-2, -1, 12, -1], [12, -1, 12, 1], [-2, -1, -2, 1]]
    return Geometry(walls=walls, wall_height=2.0, boxes=np.array(boxes, dtype=float).reshape(-1, 6))


def decoded(packets):
    return vlp16.packet_points(vlp16.decode_packets([p.payload for p in packets]))


# --- timing and header fields ---------------------------------------------------------------------------------

def test_packets_are_due_every_1_327104_ms_and_intervals_tile():
    sc = LidarScanner(corridor(), H)
    one = sc.packets_between(0, 1_000_000_000, (0, 0, 0))
    assert len(one) == 753  # 753.5 packets/s
    assert all(isinstance(p, LidarPacket) and len(p.payload) == 1206 for p in one)
    assert [p.t_ns for p in one] == [(k + 1) * P for k in range(753)]
    cuts = [0, 1, P - 1, P, P + 1, 37_000_000, 100_000_000, 100_000_001, 555_555_555, 1_000_000_000]
    parts = []
    for a, b in zip(cuts, cuts[1:]):
        parts += sc.packets_between(a, b, (0, 0, 0))
    assert parts == one
    assert sc.packets_between(5, 5, (0, 0, 0)) == []
    assert LidarScanner.next_due_ns(0) == P and LidarScanner.next_due_ns(P) == 2 * P
    with pytest.raises(ValueError, match="before t0_ns"):
        sc.packets_between(10, 5, (0, 0, 0))


@pytest.mark.parametrize("rpm", [600.0, 1200.0])
def test_block_azimuths_and_timestamps(rpm):
    params = LidarParams(rpm=rpm, azimuth0_deg=12.5, time_origin_us=3_599_990_000)
    sc = LidarScanner(corridor(), H, params)
    pk = vlp16.decode_packets([p.payload for p in sc.packets_between(0, 200_000_000, (0, 0, 0))])
    k = np.arange(len(pk))
    # first firing of packet k at k * P ns; timestamp = us since the hour, wrapping at 3600 s
    np.testing.assert_array_equal(pk["timestamp"], (k * P // 1000 + 3_599_990_000) % vlp16.US_PER_HOUR)
    assert pk["timestamp"][-1] < pk["timestamp"][0]  # wrapped past the top of the hour
    t_block = k[:, None] * P + np.arange(12)[None, :] * vlp16.BLOCK_NS
    expect = np.rint(np.mod(12.5 + 360.0 * rpm / 60.0 * t_block * 1e-9, 360.0) * 100).astype(int) % 36000
    np.testing.assert_array_equal(pk["blocks"]["azimuth"], expect)
    step = np.mod(np.diff(pk["blocks"]["azimuth"].reshape(-1).astype(int)), 36000)
    per_block = 360.0 * rpm / 60.0 * vlp16.BLOCK_NS * 1e-9 * 100  # 39.8 cdeg at 600 rpm
    assert np.all(np.abs(step - per_block) <= 1)
    assert params.azimuth_step_deg == pytest.approx(0.199066 * rpm / 600, rel=1e-5)
    assert np.all(pk["return_mode"] == 0x37) and np.all(pk["product_id"] == 0x22)


# --- analytic geometry ------------------------------------------------------------------------------------------

def test_open_floor_gives_each_downward_laser_its_ring_and_upward_lasers_no_return():
    sc = LidarScanner(Geometry(), H)
    pts = decoded(sc.packets_between(0, 100_000_000, (3.0, -2.0, 0.7)))
    w = vlp16.ELEVATION_DEG[pts.laser]
    z0 = H + vlp16.VERTICAL_CORRECTION_M[pts.laser]
    down = w < 0
    np.testing.assert_array_equal(pts.valid, down)
    expect = z0[down] / np.sin(np.deg2rad(-w[down]))
    assert np.max(np.abs(pts.range_m[down] - expect)) <= 0.001 + 1e-9
    # the decoded points lie on the floor: z_sensor = -H to within the range quantum
    assert np.max(np.abs(pts.z[down] + H)) < 0.001


def test_wall_ahead_ranges_follow_one_over_cos():
    D = 6.0
    sc = LidarScanner(Geometry(walls=[[D, -50, D, 50]], wall_height=3.0, floor=False), H)
    rays = sc.rays_between(0, 100_000_000, (0, 0, 0))
    a = np.deg2rad(rays.azimuth_deg)
    w = np.deg2rad(rays.elevation_deg)
    fwd = np.cos(a) > 0.2
    s = D / np.cos(a[fwd])
    z = H + vlp16.VERTICAL_CORRECTION_M[rays.laser[fwd]] + s * np.tan(w[fwd])
    on_wall = (z >= 0) & (z <= 3.0)
    np.testing.assert_allclose(rays.range_m[fwd][on_wall], (s / np.cos(w[fwd]))[on_wall], rtol=1e-12)
    assert np.all(rays.kind[fwd][on_wall] == KIND_WALL)
    assert np.all(np.isnan(rays.range_m[fwd][~on_wall]))  # over the top or (no floor) under it: nothing
    assert np.all(rays.kind[np.cos(a) < 0] == KIND_NONE)  # nothing behind


def test_low_wall_is_overshot_by_the_upper_lasers():
    # a 0.3 m wall 3 m ahead: the upward lasers see nothing, -1 deg passes over it (to the floor at 23 m),
    # -3 deg hits it, the steeper ones reach the floor first
    sc = LidarScanner(Geometry(walls=[[3, -0.5, 3, 0.5]], wall_height=0.3), H)
    rays = sc.rays_between(0, 100_000_000, (0, 0, 0))
    ahead = np.abs(np.mod(rays.azimuth_deg + 180, 360) - 180) < 5
    w = rays.elevation_deg[ahead]
    kind = rays.kind[ahead]
    assert np.all(kind[w > 0] == KIND_NONE)
    assert np.all(kind[w == -1] == KIND_FLOOR)
    assert np.all(rays.horizontal_m[ahead][w == -1] > 20)
    assert np.all(kind[w == -3] == KIND_WALL)  # 0.4 - 3 tan 3 deg = 0.24 m: on the wall
    assert np.all(kind[w <= -9] == KIND_FLOOR)  # floor reached before the wall
    z = rays.z_m[ahead][kind == KIND_WALL]
    assert np.all((z >= 0) & (z <= 0.3))


def test_box_sides_and_top():
    # sensor at 1 m, a 0.5 m box from x = 1.5 to 2.5: the -15 deg laser lands on its top at 1.908 m
    box = [2.0, 0.0, 0.0, 1.0, 1.0, 0.5]
    sc = LidarScanner(Geometry(boxes=[box]), 1.0)
    rays = sc.rays_between(0, 100_000_000, (0, 0, 0))
    ahead = np.abs(np.mod(rays.azimuth_deg + 180, 360) - 180) < 0.3
    lz = rays.laser[ahead]
    kind = rays.kind[ahead]
    r = rays.range_m[ahead]
    top = lz == 0  # -15 deg
    z0 = 1.0 + vlp16.VERTICAL_CORRECTION_M[0]
    s_top = (z0 - 0.5) / math.tan(math.radians(15))
    assert np.all(kind[top] == KIND_BOX_TOP)
    a = np.deg2rad(rays.azimuth_deg[ahead][top])
    np.testing.assert_allclose(r[top], s_top / np.cos(np.deg2rad(15)), rtol=1e-9)
    assert np.all(np.abs(s_top * np.cos(a) - 2.0) <= 0.5)
    side = lz == 12  # -3 deg: hits the near face at x = 1.5, height 1 - 1.5 tan 3 deg = 0.92 > 0.5 -> over it
    assert np.all(kind[side] != KIND_BOX)
    assert np.all(kind[lz == 2] == KIND_BOX_TOP)  # -13 deg: height 0.5 at 2.21 m, over the top
    assert np.all(kind[lz == 4] == KIND_FLOOR)  # -11 deg: height 0.5 only at 2.61 m, past the box
    sc_low = LidarScanner(Geometry(boxes=[box]), 0.3)  # sensor below the top: only the face
    rays = sc_low.rays_between(0, 100_000_000, (0, 0, 0))
    ahead = np.abs(np.mod(rays.azimuth_deg + 180, 360) - 180) < 0.3
    hit = rays.kind[ahead] == KIND_BOX
    assert hit.any() and not np.any(rays.kind == KIND_BOX_TOP)
    a = np.deg2rad(rays.azimuth_deg[ahead][hit])
    np.testing.assert_allclose(rays.horizontal_m[ahead][hit], 1.5 / np.cos(a), rtol=1e-9)


def test_pose_heading_and_mount_offset():
    # rover at (5, 5) facing +y (heading 90 deg), sensor 0.2 m ahead; wall at y = 9 -> 3.8 m straight ahead
    g = Geometry(walls=[[-50, 9, 50, 9]], wall_height=3.0, floor=False)
    sc = LidarScanner(g, H, LidarParams(mount_x_m=0.2))
    rays = sc.rays_between(0, 100_000_000, (5.0, 5.0, math.pi / 2))
    ahead = np.abs(np.mod(rays.azimuth_deg + 180, 360) - 180) < 0.25
    flat = ahead & (rays.laser == 14)  # -1 deg
    np.testing.assert_allclose(rays.horizontal_m[flat], 3.8 / np.cos(np.deg2rad(rays.azimuth_deg[flat])),
                               rtol=1e-9)
    # azimuth 90 (clockwise) looks right = world +x for a rover facing +y, along the wall: nothing within
    # 100 m for rays within 2 deg of it (4 m / sin 2 deg = 115 m)
    right = np.abs(rays.azimuth_deg - 90) < 2
    assert np.all(rays.kind[right] == KIND_NONE)


def test_pose_end_interpolates_per_packet():
    g = Geometry(walls=[[10, -50, 10, 50]], wall_height=3.0, floor=False)
    sc = LidarScanner(g, H)
    t1 = 100 * P
    rays = sc.rays_between(0, t1, (0, 0, 0), pose_end=(1.0, 0, 0))
    flat = rays.laser == 14
    k = np.repeat(rays.packet_index, 384)[flat]
    x = ((k * P + P // 2) / t1)  # rover x at the middle of each packet
    a = np.deg2rad(rays.azimuth_deg[flat])
    ahead = np.cos(a) > 0.5
    np.testing.assert_allclose(rays.horizontal_m[flat][ahead], ((10 - x) / np.cos(a))[ahead], rtol=1e-9)


def test_set_geometry_adds_a_thrown_box():
    sc = LidarScanner(corridor(), H)
    before = sc.rays_between(0, 100_000_000, (0, 0, 0))
    assert not np.any(before.kind == KIND_BOX)
    sc.set_geometry(sc.geometry.with_boxes([2.0, 0.0, 0.0, 0.4, 0.4, 0.4]))
    after = sc.rays_between(0, 100_000_000, (0, 0, 0))
    ahead = np.abs(np.mod(after.azimuth_deg + 180, 360) - 180) < 3
    assert np.any(after.kind[ahead] == KIND_BOX)
    assert np.nanmin(after.horizontal_m[ahead & (after.kind == KIND_BOX)]) == pytest.approx(1.8, abs=1e-3)


# --- scalar reference caster ------------------------------------------------------------------------------------

def _reference_range(ox, oy, psi, z0, w_deg, g: Geometry, max_range):
    """Straight-line loops over every surface: walls, box faces, box tops, floor."""
    ux, uy = math.cos(psi), math.sin(psi)
    tw = math.tan(math.radians(w_deg))
    best, kind = math.inf, KIND_NONE
    segs = [(tuple(s), h, KIND_WALL) for s, h in zip(g.walls, g.wall_height)]
    segs += [(tuple(e), g.boxes[i // 4, 5], KIND_BOX) for i, e in enumerate(g.box_edges())]
    for (x0, y0, x1, y1), top, kd in segs:
        ex, ey = x1 - x0, y1 - y0
        den = ux * ey - uy * ex
        if den == 0:
            continue
        wx, wy = x0 - ox, y0 - oy
        s = (wx * ey - wy * ex) / den
        t = (wx * uy - wy * ux) / den
        z = z0 + s * tw
        if s > 1e-9 and 0 <= t <= 1 and 0 <= z <= top and s < best:
            best, kind = s, kd
    for cx, cy, yaw, length, width, height in g.boxes:
        if tw >= 0 or height >= z0:
            continue
        s = (height - z0) / tw
        px, py = ox + ux * s - cx, oy + uy * s - cy
        c, sn = math.cos(yaw), math.sin(yaw)
        if abs(c * px + sn * py) <= length / 2 and abs(-sn * px + c * py) <= width / 2 and s < best:
            best, kind = s, KIND_BOX_TOP
    if g.floor and tw < 0 and -z0 / tw < best:
        best, kind = -z0 / tw, KIND_FLOOR
    r = best / math.cos(math.radians(w_deg))
    return (r, kind) if r <= max_range else (math.nan, KIND_NONE)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_vectorised_cast_matches_a_scalar_reference(seed):
    rng = np.random.default_rng(seed)
    walls = rng.uniform(-8, 8, (10, 4))
    heights = rng.uniform(0.2, 2.0, 10)
    boxes = np.column_stack([rng.uniform(-4, 4, (6, 2)), rng.uniform(-3, 3, 6), rng.uniform(0.2, 1.0, (6, 2)),
                             rng.uniform(0.1, 0.6, 6)])
    g = Geometry(walls=walls, wall_height=heights, boxes=boxes)
    params = LidarParams(mount_x_m=0.1, mount_y_m=-0.05, max_range_m=12.0, max_pairs_per_chunk=5000)
    sc = LidarScanner(g, 0.45, params)
    pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3))
    rays = sc.rays_between(0, 100_000_000, pose)
    ox = pose[0] + math.cos(pose[2]) * 0.1 + math.sin(pose[2]) * 0.05
    oy = pose[1] + math.sin(pose[2]) * 0.1 - math.cos(pose[2]) * 0.05
    pick = rng.choice(len(rays.range_m), 1500, replace=False)
    kinds = set()
    for i in pick:
        lz = int(rays.laser[i])
        psi = pose[2] - math.radians(rays.azimuth_deg[i])
        r, kd = _reference_range(ox, oy, psi, 0.45 + vlp16.VERTICAL_CORRECTION_M[lz], vlp16.ELEVATION_DEG[lz], g,
                                 12.0)
        kinds.add(kd)
        assert rays.kind[i] == kd, f"ray {i}: kind {rays.kind[i]} vs reference {kd}"
        if kd != KIND_NONE:
            assert rays.range_m[i] == pytest.approx(r, rel=1e-9, abs=1e-9)
    assert {KIND_WALL, KIND_FLOOR} <= kinds


# --- independent decoder ---------------------------------------------------------------------------------------

def test_velodyne_decoder_agrees_with_the_ray_cast_truth():
    vd = pytest.importorskip("velodyne_decoder", reason="velodyne-decoder (a project dependency) is not installed")
    g = corridor(boxes=[[4.0, 0.6, 0.3, 0.4, 0.3, 0.35], [7.0, -0.5, 0.0, 0.5, 0.5, 0.5]])
    sc = LidarScanner(g, H, LidarParams(mount_x_m=0.1, azimuth0_deg=123.0))
    pose = (0.5, 0.2, 0.15)
    t1 = 300_000_000
    packets = sc.packets_between(0, t1, pose)
    truth = sc.rays_between(0, t1, pose)
    dec = vd.StreamDecoder(vd.Config(min_range=0.01, max_range=200.0))
    scans = []
    for p in packets:
        out = dec.decode(p.t_ns * 1e-9, p.payload)  # host clock = run clock, so the hour is the first one
        if out is not None:
            scans.append(out)
    last = dec.finish()
    if last is not None:
        scans.append(last)
    assert len(scans) >= 2
    laser_of_ring = np.argsort(vlp16.ELEVATION_DEG, kind="stable")
    n_pts = 0
    for stamp, pts in scans:
        pts = np.asarray(pts, dtype=np.float64)
        x, y, _z, inten, t_rel, ring = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3], pts[:, 4], pts[:, 6]
        laser = laser_of_ring[ring.astype(int)]
        t_us = (stamp.device + t_rel) * 1e6  # hour 0 of the epoch: us since the hour = us since run start
        # packet timestamps are whole us (floored): +0.5 us recentres before picking the firing sequence
        seq = np.rint((t_us + 0.5 - laser * 2.304) / 55.296).astype(np.int64)
        idx = seq * 16 + laser - truth.packet_index[0] * 384
        assert idx.min() >= 0 and idx.max() < len(truth.range_m)
        r_true = truth.range_m[idx]
        assert not np.any(np.isnan(r_true)), "the decoder returned a point where the truth has no return"
        w = np.deg2rad(vlp16.ELEVATION_DEG[laser])
        r_dec = np.hypot(x, y) / np.cos(w)  # its elevations carry its own vertical offsets: use ours
        assert np.max(np.abs(r_dec - r_true)) <= 0.001 + 1e-5  # half the 2 mm unit (+ float32 output)
        a_dec = np.mod(np.degrees(np.arctan2(-y, x)), 360.0)
        da = np.abs(np.mod(a_dec - truth.azimuth_deg[idx] + 180, 360) - 180)
        assert np.max(da) < 0.02  # 0.01 deg wire quantum + interpolation
        expect_refl = np.where(truth.kind[idx] == KIND_FLOOR, 15, np.where(truth.kind[idx] == KIND_WALL, 60, 140))
        np.testing.assert_array_equal(inten, expect_refl)
        n_pts += len(idx)
    assert n_pts == int(np.sum(~np.isnan(truth.range_m)))  # every return decoded once, none invented


# --- UDP -------------------------------------------------------------------------------------------------------

def test_udp_sender_delivers_datagrams_byte_for_byte():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    addr = rx.getsockname()
    sc = LidarScanner(corridor(), H)
    packets = sc.packets_between(0, 20 * P, (0, 0, 0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as txc:
        txc.connect(addr)
        with UdpLidarSender(tx, addr) as s1, UdpLidarSender(txc) as s2:
            assert s1.send(packets[:10]) == 10
            assert s2.send([p.payload for p in packets[10:]]) == 10
            got = [rx.recv(2048) for _ in range(20)]
            assert got == [p.payload for p in packets]
            assert s1.stats()["sent"] == 10 and s2.stats()["dropped"] == 0
            with pytest.raises(ValueError, match="1206"):
                s1.send([b"short"])
    rx.close()


def test_udp_sender_counts_drops_when_nobody_listens():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    closed = probe.getsockname()
    probe.close()  # the port now has no receiver: loopback answers ICMP port unreachable
    sc = LidarScanner(corridor(), H)
    packets = sc.packets_between(0, 10 * P, (0, 0, 0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.connect(closed)
        sender = UdpLidarSender(tx)
        for p in packets:
            sender.send([p])
        assert sender.dropped >= 1 and sender.sent + sender.dropped == 10
        assert "ECONNREFUSED" in sender.last_error
        sender.close()
        sender.close()
        with pytest.raises(ValueError, match="closed"):
            sender.send(packets[:1])


# --- validation ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    (dict(walls=[[0, 0, 1]]), r"walls: expected an \(N, 4\)"),
    (dict(walls=[[0, 0, 0, 0]]), "zero length"),
    (dict(walls=[[0, 0, 1, 1]], wall_height=[1, 2]), "one height per wall"),
    (dict(walls=[[0, 0, 1, 1]], wall_height=0.0), "> 0"),
    (dict(boxes=[[0, 0, 0, 1, 1]]), r"boxes: expected an \(M, 6\) array of cx, cy, yaw, length, width, height"),
    (dict(boxes=[[0, 0, 0, 1, -1, 1]]), "length, width and height must be > 0"),
    (dict(walls=[[0, 0, np.nan, 1]]), "finite"),
])
def test_geometry_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Geometry(**kwargs)


def test_geometry_is_read_only_and_box_corners():
    g = Geometry(walls=[[0, 0, 1, 0]], boxes=[[1.0, 2.0, math.pi / 2, 2.0, 1.0, 0.5]])
    with pytest.raises(ValueError):
        g.walls[0, 0] = 5.0
    c = g.box_corners()[0]
    np.testing.assert_allclose(np.sort(c[:, 0]), [0.5, 0.5, 1.5, 1.5], atol=1e-12)  # length 2 along +y
    np.testing.assert_allclose(np.sort(c[:, 1]), [1.0, 1.0, 3.0, 3.0], atol=1e-12)
    assert g.all_segments().shape == (5, 4)


@pytest.mark.parametrize("kwargs, message", [
    (dict(rpm=2000.0), "rpm"), (dict(max_range_m=200.0), "131.07"), (dict(reflectivity_wall=300), "0..255"),
    (dict(return_mode=0x39), "dual"),
])
def test_params_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LidarParams(**kwargs)


def test_params_from_mapping():
    assert LidarParams.from_mapping({"rpm": 1200.0, "mount_x_m": 0.1}).azimuth_step_deg == pytest.approx(0.398, 1e-3)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['rmp'\]; known: .*rpm"):
        LidarParams.from_mapping({"rmp": 600})


def test_scanner_validation():
    with pytest.raises(ValueError, match="sensor_height"):
        LidarScanner(corridor(), 0.0)
    with pytest.raises(TypeError, match="Geometry"):
        LidarScanner(np.zeros((3, 4)), 0.4)
    with pytest.raises(ValueError, match="pose"):
        LidarScanner(corridor(), 0.4).packets_between(0, P, (0, 0))


# --- benchmark entry point ------------------------------------------------------------------------------------------

def test_bench_lidar_reports_figures_it_measured(capsys):
    from emulator.bench_lidar import run as bench

    assert bench(["--seconds", "0.3", "--json"]) == 0
    res = __import__("json").loads(capsys.readouterr().out)
    assert res["packets"] == 300_000_000 // P
    assert res["udp_sent"] == res["udp_received"] == res["packets"] and res["udp_dropped"] == 0
    assert res["cast_encode_cpu_s"] > 0 and res["cast_encode_packets_per_cpu_s"] > 0
    assert res["cast_encode_core_fraction_at_754"] == pytest.approx(
        res["cast_encode_cpu_s"] / res["packets"] * vlp16.PACKETS_PER_SECOND)
    assert res["safe_stats"]["malformed"] == 0 and res["safe_stats"]["lost"] == 0
    assert len(res["last_d_m"]) == 3 and all(0 < d < 100 for d in res["last_d_m"])
    assert res["safe_d_only_cpu_s"] > 0 and res["sector_scan_cost_ratio"] == pytest.approx(
        res["safe_decode_bin_cpu_s"] / res["safe_d_only_cpu_s"])
    assert res["path_checks"] >= 1 and res["path_check_ms"] > 0  # the scan completes within the first revolution
    with pytest.raises(SystemExit):
        bench(["--seconds", "0"])
