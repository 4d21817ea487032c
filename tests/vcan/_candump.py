"""``candump -L`` into a file, for the vcan tests whose buses carry a base's continuous traffic.

A pipe nobody reads during the run would fill and stall candump, so it writes to a file that is read
afterwards; ``sync`` sends a marker frame until candump has shown it (candump has no ready signal).
"""

from __future__ import annotations

import subprocess
import time

WAIT_S = 60.0  # generous: under TCG a process start costs about a second


class CandumpToFile:
    """``candump -L <iface>`` writing to ``path``."""

    def __init__(self, path, iface: str = "vcan0") -> None:
        self.path = path
        self.iface = iface
        self._out = open(path, "wb")
        self.proc = subprocess.Popen(["candump", "-L", iface], stdout=self._out, stderr=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL)

    def lines(self) -> list[str]:
        return self.path.read_text().splitlines()

    def sync(self, iface: str | None = None) -> None:
        """Send a marker frame until candump has shown it: it has no ready signal of its own."""
        iface = iface or self.iface
        deadline = time.monotonic() + WAIT_S
        while not any(f"{iface} 7E0#5A" in ln for ln in self.lines()):
            assert self.proc.poll() is None, f"candump exited {self.proc.returncode}: {self.proc.stderr.read()!r}"
            assert time.monotonic() < deadline, f"candump {iface} never showed the marker frame 7E0#5A"
            subprocess.run(["cansend", iface, "7E0#5A"], check=True, timeout=WAIT_S)
            time.sleep(0.5)

    def stop(self) -> list[str]:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stderr.close()
        self._out.close()
        return self.lines()
