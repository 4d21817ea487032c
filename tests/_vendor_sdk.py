"""Drive the emulated Scout Mini base with AgileX's own Python SDK (pyagxrobots), as a user would.

Run as a subprocess by tests/unit/test_vendor_sdk.py (python-can's in-process virtual bus) and by
tests/vcan/test_vendor_sdk_vcan.py (kernel SocketCAN, the SDK's default ``can0``).  In this process: the
world's base node (``plants.rover.base_can.ScoutBaseCanNode``) stepped every millisecond in a thread with an
ideal vehicle behind it, and the vendor SDK opening the same channel, detecting the protocol, switching the
base to CAN command mode and driving it.  Prints one JSON line with what each side saw, then ``os._exit``:
the SDK starts a non-daemon thread that never ends.

Two workarounds for the SDK, both outside its code: ``pysdkugv`` imports ``transient_function_wrapper``
from ``wrapt.wrappers``, where wrapt >= 1.13 no longer has it (it lives on as ``wrapt.transient_function_wrapper``),
so the name is put back before the import; and its detection loop dereferences the ``None`` of a timed-out
``recv(0.01)`` (AttributeError) -- counted and retried here, reported as ``detect_retries``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bustype", default="socketcan")
    ap.add_argument("--channel", default="can0")
    ap.add_argument("--high-level", action="store_true",
                    help="use pysdkugv.ScoutMiniBase() (opens socketcan can0 itself), not agxrobots.UGV(...)")
    ap.add_argument("--v", type=float, default=0.5)
    ap.add_argument("--w", type=float, default=-0.3)
    args = ap.parse_args()

    import can
    import wrapt
    import wrapt.wrappers

    from plants.rover.base_can import BaseCanParams, BaseFeedback, ScoutBaseCanNode

    if not hasattr(wrapt.wrappers, "transient_function_wrapper"):
        wrapt.wrappers.transient_function_wrapper = wrapt.transient_function_wrapper

    kw = {"interface": args.bustype, "channel": args.channel}
    if args.bustype == "virtual":
        kw["receive_own_messages"] = False
    bus = can.Bus(**kw)
    node = ScoutBaseCanNode(bus, BaseCanParams(), start_ns=time.monotonic_ns())
    stop = threading.Event()
    modes = []

    def world() -> None:
        while not stop.is_set():
            node.step(time.monotonic_ns())
            c = node.command
            node.set_feedback(BaseFeedback(linear_mps=c.linear_mps, angular_radps=c.angular_radps))
            if not modes or modes[-1] != int(node.mode):
                modes.append(int(node.mode))
            time.sleep(0.001)

    threading.Thread(target=world, daemon=True).start()

    import pyagxrobots.UGVConfigMsg as state
    from pyagxrobots import agxrobots, pysdkugv

    out: dict = {"detect_retries": 0}
    t0 = time.monotonic()
    sdk = None
    while sdk is None:
        try:
            sdk = pysdkugv.ScoutMiniBase() if args.high_level else agxrobots.UGV(bustype=args.bustype,
                                                                               channel=args.channel)
        except AttributeError:  # the SDK's recv-timeout bug (module docstring)
            out["detect_retries"] += 1
            if out["detect_retries"] > 20:
                raise
    out["detect_s"] = round(time.monotonic() - t0, 3)
    out["version"] = sdk.baseversion if args.high_level else sdk.base_version
    out["mode_before"] = int(node.mode)
    sdk.EnableCAN() if args.high_level else sdk.EnableCANCtrl()
    deadline = time.monotonic() + 20.0  # generous: under software emulation (the vcan VM) everything is slow
    while time.monotonic() < deadline:
        sdk.SetMotionCommand(args.v, args.w) if args.high_level else sdk.SetMotionCommand(linear_vel=args.v,
                                                                                           angular_vel=args.w)
        time.sleep(0.05)
        # done once the SDK has read back the motion and the CAN command mode (0x211, every 100 ms)
        if (abs(state.GetLinearVelocity() - args.v) < 1e-9 and abs(state.GetAngularVelocity() - args.w) < 1e-9
                and state.GetControlMode() == 1):
            break
    c = node.command
    out.update({"mode_after": int(node.mode), "base_command": [c.linear_mps, c.angular_radps],
                "sdk_linear": state.GetLinearVelocity(), "sdk_angular": state.GetAngularVelocity(),
                "sdk_control_mode": state.GetControlMode(), "sdk_sws": state.GetSws(), "base_modes": modes,
                "commands_applied": node.stats.commands_applied, "python_can": can.__version__})
    print(json.dumps(out), flush=True)
    stop.set()
    os._exit(0)


if __name__ == "__main__":
    main()
