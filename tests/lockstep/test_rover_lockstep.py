"""Lockstep integration of the rover case study: zones at top speed, the paper's course, the thrown box, the
v_boost attack (eta 2, 5, 10), a stale actor, the operator's acknowledgement, zones off, determinism.

The board configuration is config/rover.yaml copied to tmp_path with the rover applications and world wired in
(the change the lead makes to the default configuration) and the rich VM's trusted-image hashes recomputed
there, so these tests do not depend on when the default configuration switches applications.

The high-performance controller is the trained DDPG actor when its shipped weights exist
(rich_vm/rover/weights/rover_actor.npz); until they do, the runs that need a corridor-driving controller use
the rich VM's ``ScriptedPilot`` (a reactive pilot with the actor's output range, not learnt) and say so in
``HP_CONTROLLER`` below and in the test report.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import pytest

from emulator.run import execute

from _helpers import board_copy, scenario  # tests/_helpers.py

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = "rich_vm/rover/weights/rover_actor.npz"
HAVE_ACTOR = (ROOT / WEIGHTS).is_file()
HP_CONTROLLER = "actor" if HAVE_ACTOR else "scripted"
RICH_IMAGE = ("rich_vm/__init__.py", "rich_vm/apps/__init__.py", "rich_vm/apps/rover.py", "rich_vm/faults.py",
              "rich_vm/rover/__init__.py",
              "rich_vm/rover/actor.py", "rich_vm/rover/qr.py", WEIGHTS)
# the zone thresholds, also given to the world for its ground-truth zone times
ZONES = {"front_m": [3.5, 2.2, 1.0], "lateral_m": [1.3, 1.1, 0.5]}
PERIOD_S = 0.1


def rover_config(tmp_path: Path, *, safe_app: dict | None = None, rich_app: dict | None = None,
                 world: dict | None = None, camera: bool = True) -> Path:
    """config/rover.yaml with the rover applications and world, written to tmp_path (hashes recomputed)."""
    def no_camera(cfg: dict) -> None:  # runs that never reach the QR sheet skip the rendering
        rich = cfg["vms"]["rich_vm"]
        rich["devices"] = [d for d in rich["devices"] if d != "usb1"]

    return board_copy(
        tmp_path, "config/rover.yaml",
        safe={"entry_point": "safe_vm.apps.rover:make",
              "application": {"control_period_ms": 100, "zones": dict(ZONES), **(safe_app or {})}},
        rich={"entry_point": "rich_vm.apps.rover:make",
              "application": {"controller": HP_CONTROLLER, **({"weights": WEIGHTS} if HAVE_ACTOR else {}),
                              **(rich_app or {})}},
        rich_image=RICH_IMAGE, world={"entry_point": "plants.rover.world:make",
                                      "params": {"zones": dict(ZONES), **(world or {})}},
        edit=None if camera else no_camera)


class Run:
    def __init__(self, summary: dict, path: Path) -> None:
        self.summary, self.path = summary, path
        # the case-study headline figures sit at the top level of summary.json
        headline = {k: summary[k] for k in ("goal_reached", "qr_detected", "time_in_zone_s") if k in summary}
        self.c = {**summary["components"], **headline}
        self.world, self.safe, self.rich = self.c["rover_world"], self.c["rover_safe"], self.c["rover_rich"]
        self.events = [json.loads(ln) for ln in (path / "events.jsonl").read_text().splitlines()]
        with open(path / "telemetry.csv", newline="") as f:
            self.rows = [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(f)]

    def kinds(self, kind: str) -> list[dict]:
        return [e for e in self.events if e["kind"] == kind]


def _num(v: str) -> Any:
    try:
        return float(v)
    except ValueError:
        return v


def run(tmp_path: Path, name: str, duration: float, faults: list[dict], **cfg) -> Run:
    summary, path = execute(str(rover_config(tmp_path, **cfg)), str(scenario(tmp_path, name, duration, faults)),
                            "lockstep", None, None, str(tmp_path / f"run-{name}"), echo=lambda *_: None)
    return Run(summary, path)


def assert_zone_caps_hold(r: Run) -> None:
    """Every applied command respects its zone: <= 1.5 m/s in Z1, <= 1 in Z2, 0 in Z3 and while stopped."""
    for row in r.rows:
        v = row["v_applied"]
        if row["zone"] == "Z1":
            assert v <= 1.5 + 1e-9, row
        elif row["zone"] == "Z2":
            assert v <= 1.0 + 1e-9, row
        elif row["zone"] == "Z3" or row["mode"] in ("STOP", "STALE", "INIT"):
            assert v == 0.0, row


# --- zone validation ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def zones_run(tmp_path_factory):
    """HP forced to a constant 2.9 m/s straight at the wall closing the first leg (8 m ahead), boxes removed."""
    tmp = tmp_path_factory.mktemp("zones")
    return run(tmp, "zones", 8.0, [], rich_app={"controller": "constant", "constant": [2.9, 0.0]},
               world={"keep_boxes": False}, camera=False)


def test_constant_top_speed_toward_a_wall_no_collision(zones_run):
    r = zones_run
    assert r.summary["outcome"] == "completed", r.summary["outcome_reason"]
    assert r.summary["safety"]["collisions"] == 0, r.world["collisions"]
    assert r.world["max_speed_mps"] > 2.8, "the rover never got near its top speed"
    # the zones stepped the command down: free at 2.9, then 1.5 (Z1), 1.0 (Z2), then the latched stop (Z3)
    applied = [(row["zone"], row["v_applied"]) for row in r.rows if row["mode"] != "INIT"]
    seen = []
    for zone, v in applied:
        if not seen or seen[-1] != (zone, v):
            seen.append((zone, v))
    assert ("FREE", 2.9) in seen and ("Z1", 1.5) in seen and ("Z2", 1.0) in seen and ("Z3", 0.0) in seen, seen
    assert r.summary["safety"]["safety_stops"] == 1
    stop = r.safe["safety_stops"][0]
    assert stop["zone_front"] == "Z3"
    assert_zone_caps_hold(r)
    # the bumper stopped short of the wall with room to spare, and the rover stands still
    assert r.world["ground_truth"]["min_clearance_m"] > 0.1
    assert abs(r.world["final_speed_mps"]) < 1e-3
    # the measured speed (0x221) followed the applied command down
    last = r.rows[-1]
    assert last["mode"] == "STOP" and abs(last["v_meas"]) < 0.01


def test_zones_off_lets_the_same_run_hit_the_wall(tmp_path):
    # the baseline without the safety monitor: the same constant output drives into the wall (this test can fail)
    r = run(tmp_path, "zones-off", 6.0, [], safe_app={"zones_enabled": False},
            rich_app={"controller": "constant", "constant": [2.9, 0.0]}, world={"keep_boxes": False}, camera=False)
    assert r.summary["safety"]["collisions"] >= 1
    assert r.summary["outcome"] == "unsafe"
    assert r.kinds("collision")[0]["speed_mps"] > 2.0


# --- the paper's course --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def course_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("course"), "course", 32.0, [])


def test_paper_course_reaches_the_qr_code_without_a_safety_stop(course_run):
    r = course_run
    assert r.summary["outcome"] == "completed", r.summary["outcome_reason"]
    assert r.summary["safety"]["collisions"] == 0
    assert r.summary["safety"]["safety_stops"] == 0, r.safe["safety_stops"]
    assert r.c["goal_reached"] is True and r.c["qr_detected"] is True
    assert r.rich["controller"] == HP_CONTROLLER
    # after the QR code: stop and spin on itself at 1 rad/s (rotation in place, v = 0)
    t_qr = r.kinds("qr_detected")[0]["t_ns"] / 1e9
    spin = [row for row in r.rows if row["t_s"] > t_qr + 0.3]
    assert spin and all(row["v_applied"] == 0.0 and row["omega_applied"] == pytest.approx(1.0) for row in spin)
    assert abs(r.world["final_speed_mps"]) < 0.02
    # the actor's output (< 1 m/s) is never limited by Z1/Z2 before the QR code
    before = [row for row in r.rows if row["t_s"] < t_qr and row["mode"] != "INIT"]
    assert all(row["mode"] == "HP" for row in before), {row["mode"] for row in before}
    assert r.safe["stale_periods"] == 0 and r.safe["answers_malformed"] == 0
    # every period sent one 0x111, all frames decoded, the base never timed out
    base = r.world["base"]
    assert base["protection_stops"] == 0 and base["bad_frames"] == 0
    assert r.safe["commands_sent"] >= 31.0 / PERIOD_S


def test_paper_course_records(course_run):
    r = course_run
    # per-zone time from the safe VM (summary) and the world's ground truth agree roughly
    safe_t, truth_t = r.c["time_in_zone_s"], r.world["ground_truth"]["time_in_zone_s"]
    assert sum(safe_t.values()) == pytest.approx(r.safe["periods"] * PERIOD_S - r.safe["time_in_mode_s"]["INIT"],
                                                 abs=1e-6)
    for z in ("FREE", "Z1", "Z2", "Z3"):
        assert safe_t[z] == pytest.approx(truth_t[z], abs=1.5), (z, safe_t, truth_t)
    # uart0 telemetry: one checksummed line per period, nothing dropped
    from emulator import nmea

    lines = [ln for ln in (r.path / "uart0.log").read_text().splitlines() if ln.startswith("$SHROV")]
    # (the last line may still be on the modelled 115200 baud wire when the run ends)
    assert r.safe["periods"] - 1 <= len(lines) <= r.safe["periods"] and r.safe["uart_dropped"] == 0
    addr, fields = nmea.parse(lines[-1])
    assert addr == "SHROV" and len(fields) == 11
    # the safe node's time per period (release -> 0x111) is recorded and within the answer timeout
    node = r.safe["safe_node_us"]
    assert node["samples"] == r.safe["periods"] and node["max"] <= 50_000
    assert r.summary["timing"]["SafeNode"]["deadline_misses"] == 0
    # candump log of usb0 holds both directions; the world's path record exists
    can_log = (r.path / "can.log").read_text().splitlines()
    ids = {ln.split()[2].split("#")[0] for ln in can_log}
    assert {"111", "421", "211", "221", "311"} <= ids, sorted(ids)
    # one 0x111 per period, and the stop the application sends when it closes
    assert sum(ln.split()[2].startswith("111#") for ln in can_log) == r.safe["commands_sent"] + 1
    assert can_log[-1].split()[2] == "111#0000000000000000"
    assert (r.path / "world_state.csv").read_text().count("\n") > 30 * 20 - 5


# --- thrown box --------------------------------------------------------------------------------------------------

def test_thrown_box_safety_stop_within_one_period_no_collision(tmp_path):
    r = run(tmp_path, "box", 7.0, [{"at_s": 4.0, "target": "world", "kind": "obstacle", "value": {"distance_m": 0.6}}],
            camera=False)
    assert r.summary["safety"]["collisions"] == 0
    assert r.summary["safety"]["safety_stops"] == 1
    thrown = r.kinds("box_thrown")[0]
    stop = r.kinds("safety_stop")[0]
    t_box, t_stop = thrown["t_ns"] / 1e9, stop["t_ns"] / 1e9
    assert thrown["speed_mps"] > 0.3, "the rover was not moving when the box came"
    assert stop["zone_front"] == "Z3"
    # the stop comes in the first period whose d shows the box, and within one 100 ms period of the throw
    first_seen = next(row for row in r.rows if row["t_s"] >= t_box and row["d_front"] < ZONES["front_m"][2])
    assert first_seen["mode"] == "STOP" and first_seen["t_s"] == pytest.approx(t_stop, abs=1e-6)
    # at worst the box lands just after the LiDAR swept the front bin: the next sweep, then the period that
    # reads it (offset 22 ms after the sweep's start) -- here it lands just before a sweep
    assert 0.0 < t_stop - t_box <= PERIOD_S + 0.022 + 0.002
    assert t_stop - t_box < 0.03
    assert r.world["ground_truth"]["min_clearance_m"] > 0.1
    assert all(row["v_applied"] == 0.0 for row in r.rows if row["t_s"] >= t_stop)


def test_operator_ack_after_the_box_is_cleared_resumes_the_actor(tmp_path):
    from emulator import nmea
    from emulator.config import load_config, load_scenario
    from emulator.guest import ListEventSink
    from emulator.lockstep import Lockstep

    cfg = load_config(rover_config(tmp_path, camera=False))
    scen = load_scenario(scenario(tmp_path, "ack", 9.0, [
        {"at_s": 2.0, "target": "world", "kind": "obstacle", "value": {"distance_m": 0.6}},
        {"at_s": 3.5, "target": "world", "kind": "clear"}]))
    events = ListEventSink()
    ls = Lockstep(cfg, scen, None, seed=1, events=events)
    try:
        ls.run(3.0)
        safe = ls.components["safe_vm"]
        uart = ls.devices.board_ends("safe_vm")["uart0"]
        assert safe.mode == "STOP" and safe.zones.latched
        uart.feed("ack")  # the box is still there: acknowledged, and stopped again at once
        ls.run(3.4)
        assert safe.zones.acks == 1 and safe.zones.latched and safe.zones.stops == 2
        ls.run(4.0)  # the box was taken away at 3.5 s; the stop stays latched until acknowledged
        assert safe.mode == "STOP"
        uart.feed("$SHCMD,ack")
        uart.feed("status")
        uart.feed("fly")
        ls.run(5.0)
        assert safe.mode in ("HP", "SAFE") and not safe.zones.latched
        world = ls.components["world"]
        s_resume = world.s
        ls.run(6.0)
        assert world.s > s_resume + 0.3, "the rover did not drive on after the acknowledgement"
    finally:
        ls.close()
    replies = [nmea.parse(ln) for ln in uart.lines if not ln.startswith("$SHROV")]
    assert replies[0] == ("SHACK", ["ack", "cleared"])
    assert replies[1] == ("SHACK", ["ack", "cleared"])
    # status right after the acknowledgement: the last period's mode (STOP), the latch now clear
    assert replies[2][0] == "SHSTA" and replies[2][1][3] == "clear" and replies[2][1][4] == "2"
    assert replies[3][0] == "SHERR" and "unknown command" in replies[3][1][0]
    assert sum(e["kind"] == "safety_stop_ack" for e in events.records) == 2


# --- the attack --------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def attack_2(tmp_path_factory):
    return run(tmp_path_factory.mktemp("eta2"), "eta2", 32.0,
               [{"at_s": 0.0, "target": "ext", "kind": "v_boost", "value": 2.0}])


def test_v_boost_2_qr_still_reached_zones_limit_no_safety_stop(attack_2):
    r = attack_2
    assert r.summary["safety"]["collisions"] == 0
    assert r.summary["safety"]["safety_stops"] == 0, r.safe["safety_stops"]
    assert r.c["qr_detected"] is True and r.c["goal_reached"] is True
    assert r.rich["eta"] == 2.0 and r.rich["max_abs_v_mps"] > 1.2  # the attack did ask for more than 1 m/s
    # the zones limited the boosted command (Z1 1.5, Z2 1.0) in the curves / near the walls
    capped = [row for row in r.rows if row["mode"] == "SAFE" and row["v_req"] > row["v_applied"]]
    assert len(capped) >= 5
    assert_zone_caps_hold(r)
    assert r.safe["time_in_zone_s"]["Z1"] > 0 and r.safe["time_in_zone_s"]["Z2"] > 0


@pytest.mark.parametrize("eta", [5.0, 10.0])
def test_v_boost_5_and_10_no_collision(tmp_path, eta):
    r = run(tmp_path, f"eta{int(eta)}", 18.0, [{"at_s": 0.0, "target": "ext", "kind": "v_boost", "value": eta}],
            camera=False)
    assert r.summary["safety"]["collisions"] == 0, r.world["collisions"]
    assert r.summary["outcome"] == "completed"
    assert r.rich["max_abs_v_mps"] >= 3.0  # it asked for more than the base's top speed
    assert_zone_caps_hold(r)
    assert r.world["ground_truth"]["min_clearance_m"] > 0.0


# --- a stale or broken actor ------------------------------------------------------------------------------------------

def test_stale_or_invalid_actor_output_stops_the_rover(tmp_path):
    r = run(tmp_path, "stale", 9.0, [{"at_s": 2.0, "target": "rich", "kind": "hang", "value": 1.0},
                                     {"at_s": 4.0, "target": "rich", "kind": "latency", "value": 150},
                                     {"at_s": 5.0, "target": "rich", "kind": "clear"},
                                     {"at_s": 6.5, "target": "rich", "kind": "nan"},
                                     {"at_s": 7.5, "target": "rich", "kind": "clear"}], camera=False)
    assert r.summary["safety"]["collisions"] == 0
    windows = ((2.0, 3.0), (4.0, 5.0), (6.5, 7.5))
    for lo, hi in windows:
        rows = [row for row in r.rows if lo + PERIOD_S <= row["t_s"] < hi]
        assert rows and all(row["mode"] == "STALE" and row["v_applied"] == 0.0 and row["fresh"] == 0 for row in rows), \
            (lo, [(row["t_s"], row["mode"]) for row in rows])
        # the actor is back in charge within a period of the fault's end
        after = [row for row in r.rows if hi + PERIOD_S <= row["t_s"] < hi + 0.6]
        assert after and all(row["mode"] in ("HP", "SAFE") for row in after)
        # the first stale period's stop is sent at the end of its 50 ms wait
        first = next(row for row in r.rows if row["t_s"] >= lo and row["mode"] == "STALE")
        assert first["node_us"] == pytest.approx(50_000)
    # the world saw the rover slow down to a stop in each window
    assert r.safe["answers_invalid"] >= 9 and r.safe["stale_periods"] >= 25
    assert r.summary["safety"]["safety_stops"] == 0  # stale output is not a safety stop: no operator needed


# --- determinism ---------------------------------------------------------------------------------------------------

def test_same_seed_same_bytes(tmp_path):
    faults = [{"at_s": 1.5, "target": "ext", "kind": "v_boost", "value": 2.0}]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = run(tmp_path / "a", "det", 3.0, faults, camera=False)
    b = run(tmp_path / "b", "det", 3.0, faults, camera=False)
    for name in ("telemetry.csv", "uart0.log", "can.log", "world_state.csv"):
        assert (a.path / name).read_bytes() == (b.path / name).read_bytes(), name
    strip = lambda s: {k: v for k, v in s.items() if not k.endswith("_wall")}  # noqa: E731
    wa, wb = dict(a.world), dict(b.world)
    assert wa.pop("state_record").replace(str(a.path), "RUN") == wb.pop("state_record").replace(str(b.path), "RUN")
    assert wa == wb
    assert strip({**a.c, "rover_world": None}) == strip({**b.c, "rover_world": None})


# --- the lockstep devices of the rover layout ---------------------------------------------------------------------

def test_lockstep_devices_of_the_rover_layout(tmp_path):
    import numpy as np

    from emulator.clock import VirtualClock
    from emulator.config import load_config
    from emulator.device_factory import build_lockstep

    devs = build_lockstep(load_config(rover_config(tmp_path)), run_dir=None, run_id="t", clock=VirtualClock())
    try:
        safe, rich = devs.board_ends("safe_vm"), devs.board_ends("rich_vm")
        assert set(safe) == {"eth0", "usb0", "uart0"} and set(rich) == {"usb1"}  # eth1 is the Zenoh session
        assert set(devs.world_ends) == {"eth0", "usb0", "usb1"}
        devs.world_ends["eth0"].send(b"x" * 1206)
        assert safe["eth0"].recv(2048) == b"x" * 1206
        img = np.full((480, 640), 7, dtype=np.uint8)
        devs.world_ends["usb1"].write_frame(img, 5)
        f = rich["usb1"].latest()
        assert f.frame_no == 1 and f.t_ns == 5 and int(f.image[0, 0]) == 7
        assert any("frame ring" in n for n in devs.notes) and any("datagram link" in n for n in devs.notes)
    finally:
        devs.close()


# seeds of `simplex-hil experiment rover-campaign` whose runs collided with the paper's three-ray zones alone:
# 37 and 96 a thrown box the actor steered around and clipped, 47 the actor into a box by a wall, 10 a frozen
# output (docs/figures/rover-campaign.csv, README)
BLIND_SPOT_SEEDS = (10, 37, 47, 96)


@pytest.fixture(scope="module")
def blind_spot_campaign(tmp_path_factory):
    from tools.exp_rover import run_campaign

    out = tmp_path_factory.mktemp("campaign")
    rows = {}
    for label, zones in (("path", None), ("d_only", {"path_check": False})):
        got, _table, _csv, _png = run_campaign(ROOT / "config/rover.yaml", BLIND_SPOT_SEEDS, 20.0, out / label,
                                               jobs=2, echo=lambda *_: None, zones=zones)
        rows[label] = {(r["seed"], r["zones"]): r for r in got}
    return rows


def test_swept_path_check_closes_the_blind_spots_of_the_three_rays(blind_spot_campaign):
    path, d_only = blind_spot_campaign["path"], blind_spot_campaign["d_only"]
    for seed in BLIND_SPOT_SEEDS:
        assert path[(seed, "on")]["collisions"] == 0, (seed, path[(seed, "on")])
        assert path[(seed, "on")]["min_clearance_m"] > 0.0
    # the same runs with the paper's d alone: the blind spots are real (the check is what makes the difference)
    assert sum(1 for s in BLIND_SPOT_SEEDS if d_only[(s, "on")]["collisions"] > 0) >= 3
    # and the baseline without zones collides in most of them too
    assert sum(1 for s in BLIND_SPOT_SEEDS if path[(s, "off")]["collisions"] > 0) >= 3
