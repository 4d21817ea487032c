"""AgileX's own Python SDK (pyagxrobots), unmodified, drives the emulated base on the kernel's SocketCAN.

Runs inside ../shared/vcan-vm (``.ci/vcan-stage.sh``); skipped elsewhere (see conftest.py).  The SDK's
``ScoutMiniBase()`` takes no channel: it opens socketcan ``can0``, as on a robot's computer.  So a vcan
interface named can0 is made for it (root in the guest), the world's base node
(``plants.rover.base_can``) is put on it, and a real ``candump -L can0`` records the exchange: the SDK's
0x421 and 0x111 on the wire, the base's 0x221 / 0x241, and the base executing the SDK's command.  The
SDK and the base node share one subprocess (tests/_vendor_sdk.py; the SDK leaves a thread that never ends).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from _candump import CandumpToFile

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]

HERE = os.path.dirname(os.path.abspath(__file__))
PROBE = os.path.join(os.path.dirname(HERE), "_vendor_sdk.py")
IFACE = "can0"


@pytest.fixture
def can0():
    made = not os.path.isdir(f"/sys/class/net/{IFACE}")
    if made:
        subprocess.run(["ip", "link", "add", "dev", IFACE, "type", "vcan"], check=True, timeout=60)
    subprocess.run(["ip", "link", "set", "up", IFACE], check=True, timeout=60)
    yield IFACE
    if made:
        subprocess.run(["ip", "link", "del", "dev", IFACE], check=False, timeout=60)


def test_vendor_sdk_on_can0_detects_v2_and_drives_the_emulated_base(tmp_path, can0):
    dump = CandumpToFile(tmp_path / "candump.log", can0)
    try:
        dump.sync()
        proc = subprocess.run([sys.executable, PROBE, "--high-level", "--v", "0.4", "--w", "0.25"], cwd=tmp_path,
                              capture_output=True, text=True, timeout=400)
    finally:
        lines = dump.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1])
    print(f"\nvendor SDK on {can0}: {result}")
    assert result["version"] == 2 and result["mode_after"] == 1
    assert result["base_command"] == pytest.approx([0.4, 0.25])
    assert (result["sdk_linear"], result["sdk_angular"], result["sdk_control_mode"]) == (0.4, 0.25, 1)
    frames = [ln.split()[2] for ln in lines if f" {can0} " in ln]
    ids = {f.split("#")[0] for f in frames}
    assert {"421", "111", "221", "241", "211", "311"} <= ids, sorted(ids)
    assert "421#01" in {f[:6] for f in frames if f.startswith("421#")}  # CAN command mode selected
    assert "111#019000FA00000000" in frames  # the SDK's 0x111: 0.4 m/s, 0.25 rad/s, big-endian mm/s, mrad/s
