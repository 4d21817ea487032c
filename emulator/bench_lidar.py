"""LiDAR benchmark: cost of the emulated VLP-16 full-rate stream (754 packets/s) and of the safe VM's binning.

The rover drives the corridor's centreline at ``--speed`` m/s; the world's loop
is emulated in ``--step-ms`` steps, each casting and encoding the packets due in
that step (``LidarScanner.packets_between``), optionally sending them as UDP
datagrams over loopback to a bound socket (``UdpLidarSender``), which this
process drains.  The safe VM's side (``LidarPreprocessor.feed``: decode, height
filter, binning into d and the 1 deg sector scan) then runs over the same
payloads in 100 ms batches, as its period would; again without the sector scan
(the paper's d alone), and the zones' swept-path check (``SafetyZones.certify``
with the scan, at 1 m/s and 0.5 rad/s) once per batch.

Costs are CPU time of this process (``time.process_time``), so the figures
count only the work and not the machine's other load; the fraction of a core is
CPU seconds per second of stream at 753.5 packets/s.  Everything printed is
measured in this run.

The emulator never imports plants or guests: the scanner, the corridor and the
safe VM's pre-processing are loaded by their entry points, as the runtimes do.

``simplex-hil bench lidar [--seconds S] [--corridor paper|random:SEED] [--step-ms MS] [--speed V] [--no-udp] [--json]``
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time

from .codecs import vlp16
from .entrypoints import load_entry_point

SCANNER = "plants.rover.lidar:LidarScanner"
SENDER = "plants.rover.lidar:UdpLidarSender"
CORRIDOR = "plants.rover.corridor:make_corridor"
PREPROCESSOR = "safe_vm.rover.lidar:LidarPreprocessor"
BINNING = "safe_vm.rover.lidar:LidarBinning"
DRAIN = "safe_vm.rover.lidar:drain"
ZONES = "safe_vm.rover.zones:SafetyZones"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="simplex-hil bench lidar", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="seconds of stream to generate (default 10)")
    p.add_argument("--corridor", default="paper", help="'paper' (default) or 'random:SEED'")
    p.add_argument("--step-ms", type=float, default=10.0,
                   help="world step: packets are cast per step, from the pose at its start (default 10)")
    p.add_argument("--speed", type=float, default=1.0, help="rover speed along the centreline, m/s (default 1)")
    p.add_argument("--sensor-height", type=float, default=0.4, help="LiDAR origin above the floor, m (default 0.4)")
    p.add_argument("--no-udp", action="store_true", help="skip the loopback UDP send")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results, nothing else")
    return p


def _check(args) -> None:
    if not (0 < args.seconds <= 600):
        raise SystemExit("bench lidar: --seconds must be in (0, 600]")
    if not (0.5 <= args.step_ms <= 1000):
        raise SystemExit("bench lidar: --step-ms must be in [0.5, 1000]")
    if not (0 <= args.speed <= 5):
        raise SystemExit("bench lidar: --speed must be in [0, 5] m/s")


def run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    _check(args)
    LidarScanner = load_entry_point(SCANNER)
    corridor = load_entry_point(CORRIDOR)(args.corridor)
    geometry = corridor.geometry()
    scanner = LidarScanner(geometry, args.sensor_height)
    total_ns = int(args.seconds * 1e9)
    step_ns = int(args.step_ms * 1e6)
    s0, s_end = 0.5, max(0.6, corridor.length - 1.0)

    # --- world side: cast + encode, then (separately timed) UDP send ---------------------------------------------
    rx = tx = sender = None
    if not args.no_udp:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        try:
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        except OSError:
            pass
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.connect(rx.getsockname())
        sender = load_entry_point(SENDER)(tx)
        drain = load_entry_point(DRAIN)
    payloads: list[bytes] = []
    received = 0
    cast_cpu = send_cpu = 0.0
    wall0 = time.perf_counter()
    t = 0
    try:
        while t < total_ns:
            t1 = min(t + step_ns, total_ns)
            s = min(s0 + args.speed * t * 1e-9, s_end)
            pose = corridor.pose_at(s)
            c0 = time.process_time()
            packets = scanner.packets_between(t, t1, pose)
            c1 = time.process_time()
            cast_cpu += c1 - c0
            if sender is not None:
                sender.send(packets)
                send_cpu += time.process_time() - c1
                received += len(drain(rx))
            payloads.extend(p.payload for p in packets)
            t = t1
    finally:
        for sock in (tx, rx):
            if sock is not None:
                sock.close()
    wall = time.perf_counter() - wall0
    n = len(payloads)

    # --- safe VM side: decode + filter + bin in 100 ms batches --------------------------------------------------
    binning = load_entry_point(BINNING)
    per_batch = int(round(0.1 * vlp16.PACKETS_PER_SECOND))
    zones_cls = load_entry_point(ZONES)
    d_only = load_entry_point(PREPROCESSOR)(binning(sensor_height_m=args.sensor_height, scan_sector_deg=0))
    c0 = time.process_time()
    for i in range(0, n, per_batch):
        d_only.feed(payloads[i:i + per_batch])
    d_only_cpu = time.process_time() - c0
    pre = load_entry_point(PREPROCESSOR)(binning(sensor_height_m=args.sensor_height))
    safe_cpu = path_cpu = 0.0
    batches = path_checks = 0
    for i in range(0, n, per_batch):
        c0 = time.process_time()
        pre.feed(payloads[i:i + per_batch])
        c1 = time.process_time()
        safe_cpu += c1 - c0
        batches += 1
        scan = pre.scan()
        if scan is not None and scan.complete:
            zones_cls().certify(pre.reading().d, (1.0, 0.5), 1.0, scan=scan, omega_measured=0.5)
            path_cpu += time.process_time() - c1
            path_checks += 1
    reading = pre.reading()

    stream_s = total_ns * 1e-9
    res = {
        "corridor": args.corridor,
        "walls": int(len(geometry.walls)),
        "boxes": int(len(geometry.boxes)),
        "stream_seconds": stream_s,
        "packets": n,
        "packets_per_stream_second": n / stream_s,
        "step_ms": args.step_ms,
        "cast_encode_cpu_s": cast_cpu,
        "cast_encode_packets_per_cpu_s": n / cast_cpu if cast_cpu > 0 else None,
        "cast_encode_core_fraction_at_754": cast_cpu / n * vlp16.PACKETS_PER_SECOND if n else None,
        "udp_send_cpu_s": send_cpu if sender is not None else None,
        "udp_core_fraction_at_754": send_cpu / n * vlp16.PACKETS_PER_SECOND if sender is not None and n else None,
        "udp_sent": sender.sent if sender is not None else None,
        "udp_dropped": sender.dropped if sender is not None else None,
        "udp_received": received if sender is not None else None,
        "safe_decode_bin_cpu_s": safe_cpu,
        "safe_core_fraction_at_754": safe_cpu / n * vlp16.PACKETS_PER_SECOND if n else None,
        "safe_packets_per_cpu_s": n / safe_cpu if safe_cpu > 0 else None,
        "safe_d_only_cpu_s": d_only_cpu,
        "safe_d_only_core_fraction_at_754": d_only_cpu / n * vlp16.PACKETS_PER_SECOND if n else None,
        "sector_scan_cost_ratio": safe_cpu / d_only_cpu if d_only_cpu > 0 else None,
        "safe_batch_ms": 1e3 * safe_cpu / batches if batches else None,
        "path_checks": path_checks,
        "path_check_ms": 1e3 * path_cpu / path_checks if path_checks else None,
        "safe_stats": pre.stats.as_dict(),
        "last_d_m": [round(float(x), 4) for x in reading.d],
        "wall_s": wall,
        "python": sys.version.split()[0],
    }
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"VLP-16 stream: {n} packets in {stream_s:g} s of stream ({res['packets_per_stream_second']:.1f}/s), "
          f"corridor {args.corridor} ({res['walls']} walls, {res['boxes']} boxes), world step {args.step_ms:g} ms")
    print(f"  cast + encode : {cast_cpu:.3f} CPU s -> {res['cast_encode_packets_per_cpu_s']:.0f} packets per CPU-s, "
          f"{100 * res['cast_encode_core_fraction_at_754']:.1f} % of a core at 753.5 packets/s")
    if sender is not None:
        print(f"  UDP send      : {send_cpu:.3f} CPU s -> {100 * res['udp_core_fraction_at_754']:.1f} % of a core; "
              f"sent {sender.sent}, dropped {sender.dropped}, received {received}")
    print(f"  safe VM decode + bin + sector scan: {safe_cpu:.3f} CPU s -> "
          f"{100 * res['safe_core_fraction_at_754']:.1f} % of a core ({res['safe_packets_per_cpu_s']:.0f} packets per "
          f"CPU-s, {res['safe_batch_ms']:.2f} ms per 100 ms batch); last d = {res['last_d_m']} m")
    print(f"  ... d alone (no sector scan): {d_only_cpu:.3f} CPU s -> "
          f"{100 * res['safe_d_only_core_fraction_at_754']:.1f} % of a core; with the scan "
          f"{res['sector_scan_cost_ratio']:.2f}x that")
    if path_checks:
        print(f"  zones' swept-path check: {res['path_check_ms']:.2f} ms CPU per period ({path_checks} periods)")
    return 0


def main() -> int:  # pragma: no cover - convenience: python -m emulator.bench_lidar
    return run(sys.argv[1:])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
