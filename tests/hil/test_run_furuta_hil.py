"""HIL end to end through the CLI: the default Furuta scenario with real processes.

A user's view: `simplex-hil run` in HIL, a serial monitor (pyserial) attached to
the uart0 symlink while it runs, a push injected over Zenoh by the scenario, and
the run directory read afterwards.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulator import nmea

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.hil, pytest.mark.skipif(os.geteuid() != 0, reason="HIL isolation tests need root")]


def _scenario(tmp_path: Path) -> Path:
    path = tmp_path / "furuta-short.yaml"
    path.write_text(
        "name: furuta-short\n"
        "description: swing-up, HP, a push at 5 s\n"
        "duration_s: 8\n"
        "seed: 3\n"
        "runtime: hil\n"
        "faults:\n"
        "  - {at_s: 5.0, target: world, kind: push, value: {value: 5.0, mode: kick, joint: pendulum}}\n"
    )
    return path


# A safe VM frozen this long (its 2 ms SafetyMonitor job's worst response) is the machine, not the run: this
# host is itself a VM, and a burst of hypervisor steal time stops every process, SCHED_FIFO or not (seen in
# a CI run: 356 ms, the pendulum fell meanwhile). Such a run is retried once, and says so.
HOST_STALL_US = 100_000


def _attempt(tmp_path: Path, out: Path):
    cmd = [sys.executable, "-m", "emulator.cli", "run", str(ROOT / "config" / "partitions.yaml"),
           "--scenario", str(_scenario(tmp_path)), "--runtime", "hil", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    replies: list[str] = []
    try:
        link = out / "uart0"
        deadline = time.monotonic() + 60
        while not link.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        if not link.exists():
            proc.kill()
            early, _ = proc.communicate()
            pytest.fail(f"uart0 symlink never appeared; the run said:\n{early}")
        import serial

        with serial.Serial(str(link), 115200, timeout=1) as port:
            # the pty exists while the VMs boot; lines start with the run (100 per second)
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and sum(ln.startswith("$SHFUR") for ln in lines) < 150:
                raw = port.readline()
                if raw:
                    lines.append(raw.decode("ascii", "replace"))
            port.write(b"status\r\n")
            t_end = time.monotonic() + 2
            while time.monotonic() < t_end:
                raw = port.readline()
                if raw.startswith(b"$SHSTA"):
                    replies.append(raw.decode())
                    break
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        if proc.stdout is not None and not proc.stdout.closed:
            proc.communicate()
    return proc, stdout, lines, replies


def _host_stall_us(out: Path) -> float:
    try:
        summary = json.loads((out / "summary.json").read_text())
        return float(summary["timing"]["SafetyMonitor"]["response_max_us"])
    except (OSError, KeyError, TypeError, ValueError):
        return 0.0


def test_furuta_hil_run_with_a_serial_monitor_attached(tmp_path):
    out = tmp_path / "run"
    proc, stdout, lines, replies = _attempt(tmp_path, out)
    stall = _host_stall_us(out)
    if proc.returncode != 0 and stall > HOST_STALL_US:
        print(f"\nhost stall: the safe VM's SafetyMonitor waited {stall / 1e3:.0f} ms once (the machine froze it); "
              "retrying the run once")
        out = tmp_path / "run-retry"
        proc, stdout, lines, replies = _attempt(tmp_path, out)
    assert proc.returncode == 0, stdout
    # the Stream task's lines arrive on the serial side with valid checksums (100 per second)
    good = [ln for ln in lines if ln.startswith("$SHFUR")]
    assert len(good) >= 150, lines[:5]
    for ln in good[1:]:  # the first may be cut by attaching mid-line
        nmea.parse(ln)
    assert replies, "no reply to the 'status' operator command"

    summary = json.loads((out / "summary.json").read_text())
    assert summary["runtime"] == "hil" and summary["outcome"] == "completed", summary["outcome_reason"]
    assert summary["safety"]["falls"] == 0
    reasons = [s["reason"] for s in summary["switches"]]
    assert reasons[:2] == ["entered_R", "entered_S"], reasons
    # the push (at 5 s, delivered over Zenoh) throws the state out of R; the monitor is in SAFE
    # afterwards (by left_R, or already by a stale answer of the loaded rich VM) and HP re-engages
    import csv

    with open(out / "telemetry.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if float(r["t_s"]) >= 5.0]
    assert max(float(r["index"]) for r in rows) > 1.0, "the push never left R"
    assert any(s["to"] == "HP" and s["t_ns"] > 5.1e9 for s in summary["switches"]), reasons
    assert any(f["kind"] == "push" for f in summary["faults"])
    assert summary["timing"]["Control"]["jobs"] > 1500
    assert summary["end_to_end_us"]["samples"] > 1000
    for dim in ("cpu", "memory", "uid", "network"):
        assert summary["isolation"][dim]["level"] == "enforced", summary["isolation"][dim]
    for name in ("events.jsonl", "telemetry.csv", "summary.json"):
        assert (out / name).stat().st_size > 0
    assert "== simplex-hil run" in stdout and "entered_S" in stdout
