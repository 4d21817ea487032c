"""Safe VM LiDAR pre-processing (safe_vm.rover.lidar): height filter, binning into d, streaming passes, drain.

Analytic geometry through the whole chain: the world's emulated VLP-16 packets
(plants.rover.lidar) are decoded and binned by the safe VM's code, and d is
compared with the distances the geometry implies.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from emulator.codecs import vlp16
from plants.rover.geometry import Geometry
from plants.rover.lidar import LidarScanner
from safe_vm.rover.lidar import (LidarBinning, LidarPreprocessor, bin_distances, drain, keep_mask,
                                 prepare_socket)

P = vlp16.PACKET_PERIOD_NS
H = 0.4
EDGE = math.radians(47.5)  # bin edge of the lateral bins: 45 + 2.5 deg


def run(geometry, seconds=0.5, pose=(0.0, 0.0, 0.0), binning=None, chunk_ns=100_000_000, sensor_height=H):
    sc = LidarScanner(geometry, sensor_height)
    pp = LidarPreprocessor(binning or LidarBinning(sensor_height_m=sensor_height))
    t = 0
    end = int(seconds * 1e9)
    while t < end:
        t1 = min(t + chunk_ns, end)
        pp.feed(p.payload for p in sc.packets_between(t, t1, pose))
        t = t1
    return pp


def facing_wall(distance, angle_deg, half_length=3.0):
    """A wall whose normal points from the origin along angle_deg (CCW from +x), at ``distance``."""
    a = math.radians(angle_deg)
    n = np.array([math.cos(a), math.sin(a)])
    t = np.array([-n[1], n[0]])
    c = distance * n
    return np.concatenate([c - half_length * t, c + half_length * t])


# --- pure parts -------------------------------------------------------------------------------------------------

def test_keep_mask_heights_are_above_the_floor():
    b = LidarBinning(sensor_height_m=0.4)
    z_sensor = np.array([-0.4, -0.36, 0.0, 0.1, 0.11, 0.5])  # floor, 4 cm, 0.4 m, 0.5 m, 0.51 m, 0.9 m
    m = keep_mask(np.ones(6, bool), np.full(6, 3.0), np.full(6, 3.0), z_sensor, b)
    np.testing.assert_array_equal(m, [False, False, True, True, False, False])
    m = keep_mask([True, False, True], [3.0, 3.0, 0.05], [3.0, 3.0, 0.05], [0.0, 0.0, 0.0], b)
    np.testing.assert_array_equal(m, [True, False, False])  # no echo; closer than min_range_m


def test_bin_distances_min_within_the_bin_and_empty_bins():
    b = LidarBinning(sensor_height_m=0.4)
    ang = np.array([-47.4, -44.0, -42.4, -2.5, 0.0, 2.51, 179.0, 47.6])
    rng = np.array([5.0, 2.0, 1.0, 4.0, 6.0, 0.5, 0.2, 0.3])
    d, n = bin_distances(ang, rng, np.ones(8, bool), b)
    np.testing.assert_array_equal(d, [2.0, 4.0, 100.0])  # -42.4 and 2.51 and 47.6 are outside; +45 empty
    np.testing.assert_array_equal(n, [2, 2, 0])
    d, n = bin_distances(ang, rng, np.array([1, 0, 1, 1, 1, 1, 1, 1], bool), b)
    assert d[0] == 5.0 and n[0] == 1
    # angles wrap: a bin at 180 deg takes -179 and 179
    d, n = bin_distances([179.0, -179.0, 0.0], [1.0, 2.0, 3.0], [True] * 3,
                         LidarBinning(sensor_height_m=0.4, bin_centres_deg=(180.0,)))
    assert d[0] == 1.0 and n[0] == 2


@pytest.mark.parametrize("kwargs, message", [
    (dict(sensor_height_m=0.0), "sensor_height_m"),
    (dict(sensor_height_m=0.4, min_height_m=0.6), "min_height_m < max_height_m"),
    (dict(sensor_height_m=0.4, half_width_deg=0.0), "half_width_deg"),
    (dict(sensor_height_m=0.4, bin_centres_deg=(270.0,)), "bin_centres_deg"),
])
def test_binning_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LidarBinning(**kwargs)


def test_binning_from_mapping():
    b = LidarBinning.from_mapping({"sensor_height_m": 0.35, "half_width_deg": 1.0, "bin_centres_deg": [-30, 30]})
    assert b.bin_centres_deg == (-30.0, 30.0) and b.half_width_deg == 1.0
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['height'\]; known: .*sensor_height_m"):
        LidarBinning.from_mapping({"sensor_height_m": 0.35, "height": 1})


# --- analytic geometry through the emulated stream --------------------------------------------------------------

def test_walls_facing_each_bin_give_their_distances():
    walls = [facing_wall(2.0, -45.0, 1.0), facing_wall(3.5, 0.0), facing_wall(1.25, 45.0, 1.0)]
    pp = run(Geometry(walls=walls, wall_height=2.0))
    r = pp.reading()
    assert r.complete
    # the min over the bin is the point nearest the wall normal: the wall distance, to the range quantum
    np.testing.assert_allclose(r.d, [2.0, 3.5, 1.25], atol=0.0011)
    assert np.all(r.counts >= 25)
    assert pp.stats.malformed == 0 and pp.stats.lost == 0


def test_corridor_walls_seen_at_the_bin_edges_and_end_wall_ahead():
    # 2.2 m corridor, rover 1.0 m from the left wall, 1.2 m from the right, end wall 9 m ahead
    walls = [[-5, 1.0, 9, 1.0], [-5, -1.2, 9, -1.2], [9, -1.2, 9, 1.0]]
    pp = run(Geometry(walls=walls, wall_height=2.0))
    d = pp.reading().d
    assert d[1] == pytest.approx(9.0, abs=0.0011)
    for w, got in ((1.2, d[0]), (1.0, d[2])):
        # nearest sampled azimuth inside the bin edge: within one 0.2 deg firing step (and 0.02 deg decode error)
        lo = w / math.sin(EDGE + math.radians(0.02)) - 0.0011
        hi = w / math.sin(EDGE - math.radians(0.2)) + 0.0011
        assert lo <= got <= hi, (w, got, lo, hi)


def test_left_is_positive_angle():
    box_left = [1.5, 1.5, 0.0, 0.3, 0.3, 0.3]  # at +45 deg
    d = run(Geometry(boxes=[box_left])).reading().d
    assert d[2] < 2.0 and d[0] == 100.0 and d[1] == 100.0


def test_heading_rotates_the_bins_with_the_rover():
    # rover at (1, 2) facing -y; a wall 2.5 m ahead of it at y = -0.5
    d = run(Geometry(walls=[[-10, -0.5, 10, -0.5]], wall_height=2.0), pose=(1.0, 2.0, -math.pi / 2)).reading().d
    assert d[1] == pytest.approx(2.5, abs=0.0011)
    # the wall is perpendicular to the front bin: the lateral bins see it at 2.5 / cos 42.5 deg at most
    assert d[0] == pytest.approx(d[2], abs=0.01) and 2.5 / math.cos(math.radians(45)) > d[0] > 3.3


def test_points_above_0_5_m_and_floor_points_are_dropped():
    # sensor mounted at 1.5 m, wall 30 m ahead: every laser that reaches the wall does so above 0.5 m
    # (the ones low enough hit the floor first), so nothing is left ahead
    g = Geometry(walls=[[30, -5, 30, 5]], wall_height=3.0)
    pp = run(g, sensor_height=1.5)
    r = pp.reading()
    assert r.d[1] == 100.0 and r.counts[1] == 0 and r.passes[1] >= 4
    # the same stream with the height limit raised to 2 m sees the wall
    pp = run(g, sensor_height=1.5, binning=LidarBinning(sensor_height_m=1.5, max_height_m=2.0))
    assert pp.reading().d[1] == pytest.approx(30.0, abs=0.0011)
    # open floor only: the stream is full of floor echoes, none reaches d
    sc = LidarScanner(Geometry(), H)
    pk = sc.packets_between(0, 200_000_000, (0, 0, 0))
    assert vlp16.packet_points(vlp16.decode_packets([p.payload for p in pk])).valid.sum() > 10_000
    r = run(Geometry()).reading()
    np.testing.assert_array_equal(r.d, [100.0] * 3)
    np.testing.assert_array_equal(r.counts, [0, 0, 0])


# --- streaming -------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("chunk_ns", [P, 37_000_000, 100_000_000, 333_000_000])
def test_reading_does_not_depend_on_how_the_stream_is_chunked(chunk_ns):
    walls = [[-5, 1.0, 9, 1.0], [-5, -1.2, 9, -1.2], [9, -1.2, 9, 1.0]]
    g = Geometry(walls=walls, wall_height=2.0, boxes=[[3.0, -0.3, 0.4, 0.3, 0.3, 0.3]])
    ref = run(g, seconds=1.0, chunk_ns=1_000_000_000).reading()
    r = run(g, seconds=1.0, chunk_ns=chunk_ns).reading()
    np.testing.assert_array_equal(r.d, ref.d)
    np.testing.assert_array_equal(r.counts, ref.counts)
    if chunk_ns <= 100_000_000:  # each revolution completes in its own feed: every pass is reported
        assert np.all((r.passes >= 9) & (r.passes <= 10))  # 10 revolutions in 1 s, the first partial for some


def test_a_pass_completes_only_once_the_head_has_swept_the_bin():
    sc = LidarScanner(Geometry(walls=[facing_wall(3.0, 0.0)], wall_height=2.0), H)  # azimuth0 = 0
    pp = LidarPreprocessor(LidarBinning(sensor_height_m=H))
    # front bin = azimuth 357.5 .. 2.5 deg; the stream starts at 0: the first pass is partial and never reported
    pp.feed(p.payload for p in sc.packets_between(0, 60_000_000, (0, 0, 0)))
    assert pp.reading().passes[1] == 0 and pp.reading().d[1] == 100.0
    t = 60_000_000
    while pp.reading().passes[1] == 0:
        pp.feed([sc.packets_between(t, t + P, (0, 0, 0))[0].payload])
        t += P
    # reported with the packet that carries azimuth 2.5 deg of the second revolution
    assert 100_000_000 < t < 100_000_000 + 2 * P + 2.5 / 360 * 100_000_000
    assert pp.reading().d[1] == pytest.approx(3.0, abs=0.0011)


def test_lost_packets_discard_the_cut_pass_and_are_counted():
    g = Geometry(walls=[facing_wall(3.0, 0.0)], wall_height=2.0)
    sc = LidarScanner(g, H)
    pk = sc.packets_between(0, 500_000_000, (0, 0, 0))
    pp = LidarPreprocessor(LidarBinning(sensor_height_m=H))
    # lose the 5 packets around azimuth 0 of the third revolution (t = 200 ms)
    k0 = 200_000_000 // P
    lost = set(range(k0 - 2, k0 + 3))
    passes_before = skipped_before = None
    for k, p in enumerate(pk):
        if k in lost:
            continue
        pp.feed([p.payload])
        if k == k0 - 3:
            passes_before = pp.reading().passes[1]
            skipped_before = pp.stats.skipped_passes
        if k == k0 + 70:  # well past the cut pass, before the next one completes
            assert pp.reading().passes[1] == passes_before
    assert pp.stats.lost == 5 and pp.stats.gaps == 1
    assert pp.stats.skipped_passes == skipped_before + 1  # the front bin's pass; the lateral bins were not cut
    assert pp.reading().passes[1] == passes_before + 2  # revolutions 4 and 5
    assert pp.reading().d[1] == pytest.approx(3.0, abs=0.0011)


def test_thrown_box_shows_after_the_next_pass():
    sc = LidarScanner(Geometry(walls=[facing_wall(8.0, 0.0)], wall_height=2.0), H)
    pp = LidarPreprocessor(LidarBinning(sensor_height_m=H))
    pp.feed(p.payload for p in sc.packets_between(0, 250_000_000, (0, 0, 0)))
    assert pp.reading().d[1] == pytest.approx(8.0, abs=0.0011)
    sc.set_geometry(sc.geometry.with_boxes([1.7, 0.0, 0.0, 0.4, 0.6, 0.4]))
    pp.feed(p.payload for p in sc.packets_between(250_000_000, 350_000_000, (0, 0, 0)))
    assert pp.reading().d[1] == pytest.approx(1.5, abs=0.0011)


def test_malformed_datagrams_are_counted_not_raised():
    sc = LidarScanner(Geometry(walls=[facing_wall(3.0, 0.0)], wall_height=2.0), H)
    good = [p.payload for p in sc.packets_between(0, 300_000_000, (0, 0, 0))]
    bad = bytearray(good[5])
    bad[1205] = 0x28  # a VLP-32C product ID
    pp = LidarPreprocessor(LidarBinning(sensor_height_m=H))
    n = pp.feed(good[:5] + [b"hello", bytes(bad)] + good[6:])
    assert n == len(good) - 1
    assert pp.stats.malformed == 2 and "0x28" in pp.stats.last_problem
    assert pp.stats.lost == 1  # the replaced packet leaves a gap in the timestamps
    assert pp.reading().d[1] == pytest.approx(3.0, abs=0.0011)


# --- socket ----------------------------------------------------------------------------------------------------------

def test_drain_reads_every_waiting_datagram_in_order():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    size = prepare_socket(rx)
    assert size >= 200_000 and rx.gettimeout() == 0.0
    sc = LidarScanner(Geometry(walls=[facing_wall(3.0, 0.0)], wall_height=2.0), H)
    pk = sc.packets_between(0, 80 * P, (0, 0, 0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for p in pk:
            tx.sendto(p.payload, rx.getsockname())
    assert drain(rx, max_datagrams=30) == [p.payload for p in pk[:30]]
    assert drain(rx) == [p.payload for p in pk[30:]]
    assert drain(rx) == []
    rx.close()


# --- the full-circle sector scan -----------------------------------------------------------------------------------

def test_sector_scan_holds_the_nearest_point_of_every_sector():
    walls = [[-5, 1.0, 9, 1.0], [-5, -1.2, 9, -1.2], [9, -1.2, 9, 1.0], [-5, -1.2, -5, 1.0]]
    box = [1.5, -0.6, 0.0, 0.3, 0.3, 0.3]  # x 1.35..1.65, y -0.75..-0.45
    sc = run(Geometry(walls=walls, wall_height=2.0, boxes=[box]), seconds=0.35).scan()
    assert sc.complete and len(sc.ranges_m) == 360 and sc.sector_deg == 1.0
    m, xy = sc.points()
    assert m.all()  # closed room: every sector has a return
    x, y = xy[:, 0], xy[:, 1]
    on_wall = (np.abs(y - 1.0) < 0.003) | (np.abs(y + 1.2) < 0.003) | (np.abs(x - 9) < 0.003) | (np.abs(x + 5) < 0.003)
    on_box = (np.abs(x - 1.35) < 0.003) & (y < -0.445) & (y > -0.755) | (np.abs(y + 0.45) < 0.003) & (x > 1.345) & (x < 1.655)
    assert np.all(on_wall | on_box)  # every nearest point is a real surface point (its own angle, not the centre)
    assert on_box.sum() >= 15  # the box spans ~ 23 deg seen from the origin
    # the box shadows the wall behind it, and the three d bins miss it entirely (it sits at -17..-29 deg)
    assert np.all(run(Geometry(walls=walls, wall_height=2.0, boxes=[box]), seconds=0.35).reading().d > 1.3)
    # centres: counter-clockwise, sector 0 just right of straight ahead
    assert sc.angles_deg[0] == -0.5 and sc.angles_deg[90] == -90.5 and sc.angles_deg[359] == 0.5


@pytest.mark.parametrize("chunk_ns", [P, 7_000_000, 100_000_000])
def test_sector_scan_does_not_depend_on_chunking_and_ages_follow_the_sweep(chunk_ns):
    g = Geometry(walls=[[-5, 1.0, 9, 1.0], [-5, -1.2, 9, -1.2], [9, -1.2, 9, 1.0]], wall_height=2.0)
    ref = run(g, seconds=0.35, chunk_ns=350_000_000).scan()
    sc = run(g, seconds=0.35, chunk_ns=chunk_ns).scan()
    np.testing.assert_array_equal(sc.ranges_m, ref.ranges_m)
    np.testing.assert_array_equal(sc.stamp_us, ref.stamp_us)
    ages = sc.ages_s()
    # one revolution: every sector measured within the last 100 ms (+ a packet), the newest about 0 old
    assert ages.max() <= 0.1 + 2 * P * 1e-9 and ages.min() < 2 * P * 1e-9
    assert sc.ages_s(0.01).min() == pytest.approx(ages.min() + 0.01)


def test_sector_scan_keeps_the_previous_pass_across_a_gap_and_can_be_off():
    g = Geometry(walls=[facing_wall(3.0, 0.0)], wall_height=2.0)
    sc = LidarScanner(g, H)
    pk = sc.packets_between(0, 300_000_000, (0, 0, 0))
    pp = LidarPreprocessor(LidarBinning(sensor_height_m=H))
    k0 = 200_000_000 // P
    pp.feed(p.payload for p in pk[:k0 - 2])
    before = pp.scan()
    pp.feed(p.payload for p in pk[k0 + 3:k0 + 10])  # 5 packets lost around azimuth 0
    after = pp.scan()
    front = np.abs(after.angles_deg) < 1.0
    np.testing.assert_array_equal(after.stamp_us[front], before.stamp_us[front])  # not refreshed from a cut pass
    assert pp.sectors.skipped > 0
    assert LidarPreprocessor(LidarBinning(sensor_height_m=H, scan_sector_deg=0)).scan() is None
    with pytest.raises(ValueError, match="divides 360"):
        LidarBinning(sensor_height_m=H, scan_sector_deg=0.7)
