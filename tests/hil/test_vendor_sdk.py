"""The emulated Scout Mini base driven by AgileX's own Python SDK (pyagxrobots), unmodified.

The SDK and the world's base node run in one subprocess (tests/_vendor_sdk.py) on python-can's
in-process virtual bus; tests/vcan/test_vendor_sdk_vcan.py repeats it on the kernel's SocketCAN with the
SDK's own default ``can0``.  What must hold: the SDK detects protocol V2 (it does so only from 0x241, the RC
state), switches the base to CAN command mode with 0x421, drives it with 0x111, and reads the motion state
(0x221) and RC state (0x241) the base publishes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROBE = ROOT / "tests" / "_vendor_sdk.py"

pytestmark = [pytest.mark.hil, pytest.mark.timeout(120)]


def run_probe(tmp_path: Path, *args: str) -> dict:
    # cwd: the SDK writes logfile.asc (a can.Logger) into its working directory
    proc = subprocess.run([sys.executable, str(PROBE), *args], cwd=tmp_path, capture_output=True, text=True,
                          timeout=90)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result line; stdout {proc.stdout[-2000:]!r}, stderr {proc.stderr[-2000:]!r}"
    return json.loads(lines[-1])


def test_vendor_python_sdk_detects_v2_enables_can_mode_and_drives_the_base(tmp_path):
    r = run_probe(tmp_path, "--bustype", "virtual", "--channel", "can0", "--v", "0.5", "--w", "-0.3")
    assert r["version"] == 2  # protocol V2, from 0x241
    assert r["mode_before"] == 0 and r["mode_after"] == 1 and r["base_modes"] == [0, 1]  # standby -> 0x421 -> CAN
    assert r["base_command"] == pytest.approx([0.5, -0.3])  # the SDK's 0x111 reached the wheel loops
    assert r["commands_applied"] >= 1
    # the SDK's own decoding of what the base publishes: motion state, control mode, RC switches all up
    assert (r["sdk_linear"], r["sdk_angular"], r["sdk_control_mode"]) == (0.5, -0.3, 1)
    assert r["sdk_sws"] == 0xAA
    assert (tmp_path / "logfile.asc").stat().st_size > 0  # the SDK's own log of the traffic
