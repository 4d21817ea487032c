"""The rover in HIL on the kernel's vcan0, watched by a real ``candump -L vcan0``.

Runs inside ../shared/vcan-vm (``.ci/vcan-stage.sh``); skipped elsewhere (see conftest.py).
The twin of tests/hil/test_rover_hil.py (the same run on the SLCAN fallback).  Real
processes for the safe VM (``safe_vm.apps.rover``), the rich VM (``_scripted_rich``: a
constant (v, omega) answering each d with its seq; the product's rich app imports torch
and OpenCV with its module, which would cost minutes in the VM) and the world (``plants.rover.world``: the AgileX base CAN
node on vcan0, the VLP-16 over UDP; its LiDAR catch-up is bounded by ``max_catchup_ms``, which
the emulated CPU needs: it cannot cast the full VLP-16 stream in real time).  No camera (usb1) and no
Zenoh (eth1): neither is used in these seconds, and both cost much CPU under emulation.

The emulated CPU is 12-50 times slower than the host and shared with the other
work on this machine, so this is a functional test on the real kernel CAN stack,
not a timing one: the rover runs slower than real time (the plant skips what its
step could not replay) and the timeouts are generous.  Three VM processes importing
numpy, pydantic and python-can in parallel took 8-52 s to boot (each run's
``vm_ready`` events record it; the test prints them), beyond the manager's default
60 s boot timeout under load; a TCG guest stalls for over a second at times, beyond
the layout's 1 s heartbeat timeouts.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

import _rover_case as rc
from _candump import CandumpToFile

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]

DURATION_S = 10.0
BOOT_TIMEOUT_S = 300.0  # the manager's default (60 s) is for a host CPU, not for software emulation
STOP_GRACE_S = 30.0
V_CMD = 0.6
HEARTBEAT_TIMEOUT_MS = 10_000.0  # every process's, VMs (config) and world (the manager's WORLD_SUPERVISION)
WAIT_S = 60.0
HERE = os.path.dirname(os.path.abspath(__file__))


def test_rover_hil_on_vcan0_candump_sees_both_ends_and_the_rover_drives(tmp_path, monkeypatch):
    # the VM processes import _scripted_rich through the manager's PYTHONPATH
    monkeypatch.setenv("PYTHONPATH", HERE)
    import emulator.hil.manager as manager

    monkeypatch.setattr(manager, "WORLD_SUPERVISION",
                        {**manager.WORLD_SUPERVISION, "timeout_ms": HEARTBEAT_TIMEOUT_MS})
    # 0.6 m/s straight down the paper course's first leg (8 m to its wall from the start); rich poll 5 ms
    # (the product's default 1 ms): it shares an emulated CPU with the world, and 5 ms is well inside the
    # safe node's 50 ms answer window
    # no sector scan and no swept-path check: under TCG they cost the safe node its period (the node ran
    # 136 ms per 100 ms period with them, its polls late, the base's 0x221 "stale", the rover held at (0, 0));
    # this test is about the kernel CAN stack, the path check has its own tests
    config = rc.rover_config(tmp_path, controller=None, camera=False, zenoh=False,
                             rich_app={"constant": [V_CMD, 0.0], "poll_us": 5000},
                             vm_timeout_ms=HEARTBEAT_TIMEOUT_MS,
                             safe_app={"zones": {**rc.ZONES, "path_check": False},
                                       "lidar": {"sensor_height_m": 0.35, "scan_sector_deg": 0}})
    capture = rc.RunCapture(boot_timeout_s=BOOT_TIMEOUT_S, stop_grace_s=STOP_GRACE_S)
    console: list[str] = []
    dump = CandumpToFile(tmp_path / "candump.log")
    try:
        dump.sync()
        t0 = time.monotonic()
        summary, path = capture.execute(monkeypatch, config, rc.scenario(tmp_path, DURATION_S), tmp_path / "run",
                                        echo=console.append)
        wall = time.monotonic() - t0
        time.sleep(1.0)  # candump writes what it has read; let the last frames reach the file
    finally:
        seen = dump.stop()
    boots = {e["vm"]: e["boot_ms"] for e in rc.read_events(path) if e["kind"] == "vm_ready"}
    print(f"rover on vcan0: execute() took {wall:.1f} s for a {DURATION_S:g} s run; boot ms per process: {boots}")

    rc.assert_completed(summary)
    # the binding: the kernel's vcan0, and the console said so
    assert "usb0: socketcan (AF_CAN works and vcan0 is up)" in summary["bindings"], summary["bindings"]
    assert any("usb0: socketcan (AF_CAN works and vcan0 is up)" in ln for ln in console), console
    # no torch anywhere in this run: not on the board (the scripted rich VM), not in the test process
    assert "torch" not in sys.modules
    for name, proc in capture.result.processes.items():
        assert proc["modules"] and "torch" not in proc["modules"], (name, "torch" in (proc["modules"] or []))

    world = rc.check_rover_moved_safely(summary, path, min_distance_m=0.2)
    print(f"rover on vcan0: world {world['wakeups']} steps, LiDAR {world['lidar_catchup_bound']}, "
          f"moved {world['distance_m']} m; safe VM modes {summary['components']['rover_safe']['time_in_mode_s']}")
    assert summary["components"]["rover_rich"]["controller"].startswith("scripted")
    # on an open straight at 0.6 m/s the zones let the command through as asked, and never stop the rover
    assert summary["safety"]["safety_stops"] == 0, summary["components"]["rover_safe"]["safety_stops"]
    hp = [r for r in rc.read_telemetry(path) if r["mode"] == "HP"]
    assert hp and all(abs(float(r["v_applied"]) - V_CMD) < 1e-9 for r in hp), hp[:3]

    # candump, an independent reader on vcan0, saw both ends of the cable
    frames = [rc.candump_frame(ln) for ln in seen]
    assert {iface for iface, _, _ in frames} == {"vcan0"}
    ids = {fid for _, fid, _ in frames}
    assert rc.SAFE_VM_IDS <= ids, f"no 0x421/0x111 from the safe VM on vcan0; saw {sorted(hex(i) for i in ids)}"
    assert rc.BASE_IDS <= ids, f"no 0x211/0x221/0x311 from the base on vcan0; saw {sorted(hex(i) for i in ids)}"
    # decoded with the shipped DBC (what `candump vcan0 | python -m cantools decode` shows a user)
    assert rc.decode(seen, 0x421, limit=1)[0]["ControlMode"] == "can_command"
    state = rc.decode(seen, 0x211, limit=10_000)
    assert state[-1]["ControlMode"] == "can_command", state[-1]
    # a stalled emulated CPU can leave the base without a 0x111 for its 500 ms: then, and only then, 0x211
    # reports the communication-loss error (latched until a 0x441) -- the base says on CAN what it did
    faulty = [m for m in state if m["VehicleState"] != "normal"]
    assert all(m["VehicleState"] == "exception" and m["HostCommLoss"] == 1 for m in faulty), faulty[:3]
    assert bool(faulty) == (world["base"]["protection_stops"] > 0), (len(faulty), world["base"])
    cmds = rc.decode(seen, 0x111, limit=10_000)
    assert all(abs(c["LinearVelocity"]) <= 3.0 for c in cmds) and max(c["LinearVelocity"] for c in cmds) > 0.1
    odo = rc.decode(seen, 0x311, limit=10_000)
    left = odo[-1]["LeftWheelOdometry"] - odo[0]["LeftWheelOdometry"]
    right = odo[-1]["RightWheelOdometry"] - odo[0]["RightWheelOdometry"]
    assert left > 0.15 and right > 0.15, (odo[0], odo[-1])
    assert abs((left + right) / 2 - world["distance_m"]) < 0.5, (left, right, world["distance_m"])

    # can.log: the safe VM's own record, under the kernel interface's name, in candump's very text
    ours = (path / "can.log").read_text().splitlines()
    log_frames = [rc.candump_frame(ln) for ln in ours]
    assert {iface for iface, _, _ in log_frames} == {"vcan0"}
    sent = [f for f in log_frames if f[1] in rc.SAFE_VM_IDS]
    assert sent and sent == [f for f in frames if f[1] in rc.SAFE_VM_IDS], \
        "the safe VM's frames in can.log differ from what candump saw on vcan0"
    assert {fid for _, fid, _ in log_frames} >= rc.BASE_IDS  # and what it received from the base
    assert os.path.getsize(path / "summary.json") > 0
