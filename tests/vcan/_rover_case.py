"""The rover HIL run shared by tests/vcan/test_rover_vcan.py (kernel vcan0) and tests/hil/test_rover_hil.py (SLCAN).

One short HIL run of the KR260 rover layout (config/rover.yaml) with the real
product on every side of the board: the safe VM's rover app
(``safe_vm.apps.rover``: LiDAR -> d, zones, 0x421/0x111 on usb0), the rover
world (``plants.rover.world``: vehicle, the AgileX base CAN node on the far end
of usb0, the VLP-16 over UDP) and the rich VM's rover app
(``rich_vm.apps.rover``).  The rich VM's controller is chosen per test: the
trained DDPG actor (imports torch) on the host, the app's torch-free
``scripted`` pilot in the vcan VM, where every import costs seconds.

The configuration is config/rover.yaml rewritten to tmp_path with the rover
entry points (the lead's switch of the default configuration, done here so these
tests do not depend on when it lands) and the rich VM's trusted-image hashes
recomputed, as tests/lockstep/test_rover_lockstep.py does.  Options drop the
camera (usb1: no QR in a few seconds, and rendering is the costliest part of
the world) and eth1 (Zenoh: not needed when no fault is injected).

Kept light on imports (yaml, and emulator.run only when a run starts): the vcan
subset runs under software CPU emulation.
"""

from __future__ import annotations

import csv
import functools
import json
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "config" / "dbc" / "agilex_scout_v2.dbc"
WEIGHTS = "rich_vm/rover/weights/rover_actor.npz"
RICH_IMAGE = ("rich_vm/__init__.py", "rich_vm/apps/__init__.py", "rich_vm/apps/rover.py", "rich_vm/faults.py",
              "rich_vm/rover/__init__.py", "rich_vm/rover/actor.py", "rich_vm/rover/qr.py")
SCRIPTED_RICH = Path(__file__).resolve().parent / "_scripted_rich.py"  # the torch-free rich VM of the vcan test
# the zone thresholds of tests/lockstep/test_rover_lockstep.py, also given to the world for its zone times
ZONES = {"front_m": [3.5, 2.2, 1.0], "lateral_m": [1.3, 1.1, 0.5]}

# reference/agilex_scout_can.md, section 2: what the safe VM sends and what the base publishes
SAFE_VM_IDS = {0x421, 0x111}  # control-mode config (CAN command mode), motion command
BASE_IDS = {0x211, 0x221, 0x311}  # system state, motion state, odometry


def rover_config(tmp_path: Path, *, controller: str | None, camera: bool = False, zenoh: bool = True,
                 rich_app: dict | None = None, world: dict | None = None,
                 world_entry: str = "plants.rover.world:make", vm_timeout_ms: float | None = None,
                 safe_app: dict | None = None) -> Path:
    """config/rover.yaml with the rover apps and world, rewritten to ``tmp_path/rover.yaml`` (hashes recomputed).

    ``controller``: the product rich app's (actor | scripted | constant); None: the torch-free
    ``_scripted_rich`` component instead, with ``rich_app`` as its application block.
    ``vm_timeout_ms``: both VMs' heartbeat timeout (supervision.timeout_ms) instead of the layout's.
    ``safe_app``: fields merged over the safe application block.
    """
    from emulator.trusted_image import sha256_file

    cfg = yaml.safe_load((ROOT / "config" / "rover.yaml").read_text())
    safe, rich = cfg["vms"]["safe_vm"], cfg["vms"]["rich_vm"]
    safe["entry_point"] = "safe_vm.apps.rover:make"
    safe["application"] = {"control_period_ms": 100, "zones": dict(ZONES), **(safe_app or {})}
    if controller is None:
        rich["entry_point"] = "_scripted_rich:make"
        rich["application"] = dict(rich_app or {})
        image_root, files = SCRIPTED_RICH.parent, [SCRIPTED_RICH.name]
    else:
        rich["entry_point"] = "rich_vm.apps.rover:make"
        rich["application"] = {"controller": controller, **({"weights": WEIGHTS} if controller == "actor" else {}),
                               **({} if camera else {"qr": False}), **(rich_app or {})}
        image_root, files = ROOT, list(RICH_IMAGE) + ([WEIGHTS] if controller == "actor" else [])
    drop = set() if camera else {"usb1"}
    # ports of this run only: other runs on a shared machine may hold the defaults (2368, 7447)
    cfg["bindings"]["eth0"]["port"] = free_port(udp=True)
    if not zenoh:
        drop.add("eth1")
        cfg["bindings"].pop("eth1", None)
    else:
        cfg["bindings"]["eth1"]["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    if not camera:
        cfg["bindings"].pop("usb1", None)
    rich["devices"] = [d for d in rich["devices"] if d not in drop]
    if vm_timeout_ms is not None:
        for vm in (safe, rich):
            vm["supervision"]["timeout_ms"] = vm_timeout_ms
    rich["supervision"]["trusted_image"] = {
        "root": str(image_root),
        "files": [{"path": p, "sha256": sha256_file(image_root / p)} for p in files if (image_root / p).is_file()],
    }
    # the paper's course without the small boxes by the walls: a few seconds down its first straight
    cfg["world"] = {"entry_point": world_entry,
                    "params": {"zones": dict(ZONES), "keep_boxes": False, **(world or {})}}
    path = tmp_path / "rover.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def free_port(udp: bool = False) -> int:
    import socket

    with socket.socket(type=socket.SOCK_DGRAM if udp else socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scenario(tmp_path: Path, duration_s: float, name: str = "rover-can-short") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "description": "a few seconds down the first straight",
                                    "duration_s": duration_s, "seed": 1, "runtime": "hil", "faults": []},
                                   sort_keys=False))
    return path


class RunCapture:
    """``emulator.run.execute`` with the partition manager's options set, keeping its ``HilResult``.

    ``execute`` calls ``emulator.hil.manager.run_hil`` with the manager's defaults; under
    software CPU emulation three VM processes import numpy, pydantic and python-can for
    tens of seconds, so the vcan test gives them a longer boot timeout.  The result also
    carries what summary.json leaves out (each process's loaded modules).
    """

    def __init__(self, **options: Any) -> None:
        self.options = options
        self.result = None

    def execute(self, monkeypatch, config: Path, scen: Path, out: Path, echo=lambda *_: None):
        import emulator.hil.manager as manager
        from emulator.run import execute

        real = manager.run_hil

        @functools.wraps(real)
        def run_hil(*args, **kwargs):
            self.result = real(*args, **{**kwargs, **self.options})
            return self.result

        monkeypatch.setattr(manager, "run_hil", run_hil)
        return execute(str(config), str(scen), "hil", None, None, str(out), echo=echo)


def read_telemetry(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "telemetry.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in (run_dir / "events.jsonl").read_text().splitlines() if ln.strip()]


def candump_frame(line: str) -> tuple[str, int, bytes]:
    """'(1700000000.123456) vcan0 111#0096000000320000' -> ('vcan0', 0x111, b'...') (data frames only)."""
    _stamp, iface, frame = line.split()
    ident, _, data = frame.partition("#")
    return iface, int(ident, 16), bytes.fromhex(data)


def decode(lines: list[str], ident: int, limit: int = 5) -> list[dict[str, float]]:
    """The first ``limit`` frames with ``ident`` in ``lines`` decoded by cantools with the shipped DBC."""
    import cantools

    db = _dbc(str(DBC))
    msg = db.get_message_by_frame_id(ident)
    out = []
    for ln in lines:
        _iface, fid, data = candump_frame(ln)
        if fid == ident:
            out.append(msg.decode(data))
            if len(out) >= limit:
                break
    return out


@functools.lru_cache(maxsize=2)
def _dbc(path: str):
    import cantools

    return cantools.database.load_file(path)


def assert_completed(summary: dict[str, Any]) -> None:
    assert summary["runtime"] == "hil", summary["runtime"]
    assert summary["outcome"] == "completed", (summary["outcome"], summary["outcome_reason"], summary["supervision"])


def check_rover_moved_safely(summary: dict[str, Any], run_dir: Path, *, min_distance_m: float) -> dict[str, Any]:
    """The behaviour both twins assert: the run completed, the rover drove under HP, nothing hit anything.

    Returns the world's summary for further checks.  Every failure message ends with the run's key
    figures (a run under software emulation is hard to reproduce: say what it did).
    """
    assert_completed(summary)
    comps = summary["components"]
    world, safe, rich = comps["rover_world"], comps["rover_safe"], comps["rover_rich"]
    rows = read_telemetry(run_dir)
    v_meas = [float(r["v_meas"]) for r in rows if r["v_meas"] not in ("", "nan")]  # nan: no 0x221 read yet
    figures = (f" [world: {world['distance_m']} m, max {world['max_speed_mps']} m/s, {world['wakeups']} steps; "
               f"safe VM: modes {safe['time_in_mode_s']}, {safe['commands_sent']} commands, max v_meas "
               f"{max(v_meas, default=None)}; rich VM: {rich['answers']} answers; timing {summary['timing']}]")
    assert summary["safety"]["collisions"] == 0, f"{world['collisions']}{figures}"
    # the safe VM found the base on usb0 (protocol V2 from 0x221), put it in CAN command mode and drove it
    base_drv = safe["base"]
    assert base_drv["protocol"] == "agx_v2" and base_drv["ready"], f"{base_drv}{figures}"
    assert base_drv["mode_requests"] >= 1 and base_drv["motion_commands"] >= 5, f"{base_drv}{figures}"
    # the rich VM answered the safe VM's d samples and those answers reached the motors
    assert rich["answers"] >= 5, figures
    assert safe["time_in_mode_s"]["HP"] > 0, figures
    assert any(r["mode"] == "HP" and float(r["v_applied"]) > 0.1 for r in rows), figures
    # the base node at the far end of the cable took the commands in CAN command mode
    node = world["base"]
    assert node["mode"] == "can_command", f"{node}{figures}"
    assert node["commands_applied"] >= 5, f"{node}{figures}"
    for ident in ("0x211", "0x221", "0x311"):
        assert node["tx_by_id"].get(ident, 0) > 0, f"{node['tx_by_id']}{figures}"
    # the rover moved, and not by a hair; the safe VM saw it on 0x221
    assert world["distance_m"] >= min_distance_m, figures
    assert world["max_speed_mps"] > 0.2, figures
    assert v_meas and max(v_meas) > 0.05, f"0x221 never reported the rover moving{figures}"
    assert world["ground_truth"]["min_clearance_m"] > 0.1, f"{world['ground_truth']}{figures}"
    return world
