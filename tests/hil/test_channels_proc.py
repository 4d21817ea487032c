"""Channels between real processes: no torn reads under a full-speed writer, read-only mappings
enforced by the MMU, file rights per uid, CAB holds across processes, and the benchmark's output.

The cross-process tests run on the C hot paths (emulator._shmatomic) and on the pure-Python
reference, and with a C writer against a Python reader and the reverse.

Child processes are fresh interpreters (``python -c``) or, where a uid must be
dropped, forked children that call ``os.setuid``.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from emulator import channels
from emulator.channels import CAB, SAMPLING, ChannelSpec, create_shm_channel, open_reader, open_writer, shm_paths
from emulator.errors import ChannelPermissionError

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[2]
_ids = itertools.count()
TWO_CPUS = len(os.sched_getaffinity(0)) >= 2
needs_c = pytest.mark.skipif(channels._shmatomic is None, reason="emulator._shmatomic is not built")
IMPLS = [pytest.param("c", marks=needs_c), "python"]


def _spec(semantics, size=64):
    return ChannelSpec("safe2rich", size, semantics, ("rich_vm",), "safe_vm")


@pytest.fixture
def run_id():
    return f"hil{os.getpid()}-{next(_ids)}"


def _child(code: str, *args: str, **kw) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONFAULTHANDLER"}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


# Writes at full speed until killed: message k has length 16 + 37k mod 1009, a body of (len - 8)
# bytes all equal to k mod 256, then k as 8 little-endian bytes; t_ns = 7k.
_TORN_WRITER = """
    import os, sys
    from emulator.channels import ChannelSpec, open_writer
    sem, run_id, cpu, impl = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    w = open_writer(ChannelSpec("safe2rich", 1024, sem, ("rich_vm",), "safe_vm"), run_id, impl=impl)
    write = w.write
    k = 0
    while True:
        k += 1
        n = 16 + (k * 37) % 1009
        write(bytes((k & 0xFF,)) * (n - 8) + k.to_bytes(8, "little"), 7 * k)
        if k == 1:  # after the first message: a reader told "ready" always finds one
            print("ready", w.impl, flush=True)
"""


def _check_sample(s) -> str | None:
    k, p = s.seq, s.payload
    n = 16 + (k * 37) % 1009
    if len(p) != n:
        return f"seq {k}: length {len(p)}, expected {n}"
    if p[:-8] != bytes((k & 0xFF,)) * (n - 8):
        return f"seq {k}: body bytes not all {k & 0xFF}: {sorted(set(p[:-8]))[:8]}"
    if int.from_bytes(p[-8:], "little") != k:
        return f"seq {k}: trailer says {int.from_bytes(p[-8:], 'little')}"
    if s.t_ns != 7 * k:
        return f"seq {k}: t_ns {s.t_ns}, expected {7 * k}"
    return None


@pytest.mark.timeout(120)
@pytest.mark.parametrize("semantics", [SAMPLING, CAB])
@pytest.mark.parametrize("writer_impl, reader_impl", [
    pytest.param("c", "c", marks=needs_c), ("python", "python"),
    pytest.param("c", "python", marks=needs_c), pytest.param("python", "c", marks=needs_c)])
def test_no_torn_sample_under_a_full_speed_writer(run_id, semantics, writer_impl, reader_impl):
    sp = ChannelSpec("safe2rich", 1024, semantics, ("rich_vm",), "safe_vm")
    cpu_w, cpu_r = (1, 0) if TWO_CPUS else (-1, -1)
    aff0 = os.sched_getaffinity(0)
    with create_shm_channel(sp, run_id), open_reader(sp, run_id, "rich_vm", impl=reader_impl) as r:
        proc = _child(_TORN_WRITER, semantics, run_id, str(cpu_w), writer_impl)
        try:
            assert proc.stdout.readline().strip() == f"ready {writer_impl}", proc.stderr.read()
            if cpu_r >= 0:
                os.sched_setaffinity(0, {cpu_r})
            deadline = time.monotonic() + 30
            while r.read() is None:
                assert time.monotonic() < deadline, "writer never wrote"
            reads, distinct, prev, bad = 0, set(), 0, []
            read, read_if_newer = r.read, r.read_if_newer
            while reads < 200_000:
                s = read() if reads % 2 else read_if_newer(prev - 1)
                reads += 1
                if s is None:
                    continue
                err = _check_sample(s)
                if err:
                    bad.append(err)
                if s.seq < prev:
                    bad.append(f"seq went backwards {prev} -> {s.seq}")
                prev = s.seq
                distinct.add(s.seq)
            assert proc.poll() is None, f"writer died during the test: {proc.stderr.read()}"
        finally:
            os.sched_setaffinity(0, aff0)
            _stop(proc)
    assert not bad, f"{len(bad)} inconsistent samples out of {reads}, first: {bad[:3]}"
    assert len(distinct) > 1000, f"only {len(distinct)} distinct samples seen: the writer did not run concurrently"
    print(f"{semantics} {writer_impl}->{reader_impl}: {reads} reads, {len(distinct)} distinct samples, "
          f"{r.retries} retries, {r.fallbacks} fallbacks")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("impl", IMPLS)
def test_cab_hold_across_processes_is_never_overwritten(run_id, impl):
    sp = ChannelSpec("safe2rich", 1024, CAB, ("rich_vm",), "safe_vm")
    with create_shm_channel(sp, run_id), open_reader(sp, run_id, "rich_vm", impl=impl) as r:
        proc = _child(_TORN_WRITER, CAB, run_id, "1" if TWO_CPUS else "-1", impl)
        try:
            assert proc.stdout.readline().strip() == f"ready {impl}", proc.stderr.read()
            for _ in range(20):
                with r.hold() as s:
                    assert s is not None
                    copy = bytes(s.payload)
                    assert _check_sample(s._replace(payload=copy)) is None
                    # Keep holding until the writer has published 200 newer messages (copy reads while
                    # holding leave the hold announced), checking the lent buffer each time.
                    deadline = time.monotonic() + 30
                    latest = s.seq
                    while latest < s.seq + 200:
                        assert s.payload == copy, "held buffer changed under the reader"
                        latest = r.read().seq
                        assert time.monotonic() < deadline, f"writer stalled: {proc.poll()} {proc.stderr}"
                    assert s.payload == copy
            assert proc.poll() is None, proc.stderr.read()
        finally:
            _stop(proc)


_RO_CHILD = """
    import ctypes, sys
    from emulator.channels import ChannelSpec, open_reader, open_writer
    from emulator.errors import ChannelPermissionError
    sem, run_id, side, path, impl = sys.argv[1:6]
    spec = ChannelSpec("safe2rich", 64, sem, ("rich_vm",), "safe_vm")
    ep = open_reader(spec, run_id, "rich_vm", impl=impl) if side == "reader" else open_writer(spec, run_id, impl=impl)
    print("impl", ep.impl, flush=True)
    if side == "reader":
        s = ep.read()
        print("read", s.seq, s.payload.decode(), flush=True)
        try:
            ep.write(b"x", 1)
        except ChannelPermissionError:
            print("endpoint-write-refused", flush=True)
        try:
            ep._mm[0:1] = b"x"
        except TypeError:
            print("python-write-refused", flush=True)
    for line in open("/proc/self/maps"):
        fields = line.split()
        if len(fields) >= 6 and fields[5] == path:
            start = int(fields[0].split("-")[0], 16)
            print("perms", fields[1], flush=True)
            break
    else:
        raise SystemExit("mapping not found in /proc/self/maps")
    print("raw-write", flush=True)
    ctypes.memset(start + 40, 0x5A, 1)  # header padding: harmless if it lands
    print("survived", flush=True)
"""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("semantics", [SAMPLING, CAB])
@pytest.mark.parametrize("impl", IMPLS)
def test_wrong_way_write_is_stopped_by_the_mmu(run_id, semantics, impl):
    sp = _spec(semantics)
    with create_shm_channel(sp, run_id) as h, open_writer(sp, run_id, impl=impl) as w:
        w.write(b"payload", 1)
        path = h.paths["channel"]
        reader = _child(_RO_CHILD, semantics, run_id, "reader", path, impl)
        out, err = reader.communicate(timeout=30)
        assert f"impl {impl}" in out and "read 1 payload" in out, (out, err)
        assert "endpoint-write-refused" in out and "python-write-refused" in out, (out, err)
        assert "perms r--s" in out, out
        assert "raw-write" in out and "survived" not in out, (out, err)
        assert reader.returncode == -signal.SIGSEGV, (reader.returncode, err)
        with open(path, "rb") as fh:
            assert fh.read(64)[40] == 0, "the reader's raw write must not have landed"
        # Control: the same raw write from the writer's process lands, so the SIGSEGV above is the MMU
        # enforcing PROT_READ, not a broken test.
        writer = _child(_RO_CHILD, semantics, run_id, "writer", path, impl)
        out, err = writer.communicate(timeout=30)
        assert writer.returncode == 0 and "perms rw-s" in out and "survived" in out, (out, err)
        with open(path, "rb") as fh:
            assert fh.read(64)[40] == 0x5A


def _as_uid(uid: int, fn) -> tuple[int, str]:
    """Run ``fn()`` in a forked child with uid/gid ``uid`` and no groups; return (exit code, its text)."""
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: never return into pytest
        code = 1
        try:
            os.close(rfd)
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
            text = fn()
            code = 0
        except BaseException as exc:  # report whatever happened to the parent
            text = f"{type(exc).__name__}: {exc}"
        finally:
            try:
                os.write(wfd, text.encode())
            finally:
                os._exit(code)
    os.close(wfd)
    chunks = []
    while True:
        b = os.read(rfd, 65536)
        if not b:
            break
        chunks.append(b)
    os.close(rfd)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), b"".join(chunks).decode()


WRITER_UID, READER_UID = 65533, 65534


@pytest.mark.timeout(60)
@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to other uids needs root (the partition manager's uid mode)")
@pytest.mark.parametrize("semantics", [SAMPLING, CAB])
def test_only_the_writers_uid_can_open_the_channel_for_writing(run_id, semantics):
    sp = _spec(semantics)
    paths = shm_paths(sp, run_id)

    def writer_side():
        with open_writer(sp, run_id) as w:
            seq = w.write(b"from the writer uid", 5)
        notes = [f"wrote {seq}"]
        for role, p in paths.items():
            if role.startswith("hazard:"):
                try:
                    os.open(p, os.O_RDWR)
                    notes.append("hazard-writable")
                except PermissionError:
                    notes.append("hazard-refused")
        return " ".join(notes)

    def reader_side():
        with open_reader(sp, run_id, "rich_vm") as r:
            s = r.read()
        notes = [f"read {s.seq} {s.payload.decode()}"]
        for what, action in (("open-rdwr", lambda: os.open(paths["channel"], os.O_RDWR)),
                             ("open_writer", lambda: open_writer(sp, run_id)),
                             ("unlink", lambda: os.unlink(paths["channel"]))):
            try:
                action()
                notes.append(f"{what}-ALLOWED")
            except PermissionError:
                notes.append(f"{what}-refused")
        return " ".join(notes)

    with create_shm_channel(sp, run_id, uids={"safe_vm": WRITER_UID, "rich_vm": READER_UID}):
        code, text = _as_uid(WRITER_UID, writer_side)
        assert code == 0, text
        assert text.startswith("wrote 1")
        if semantics == CAB:
            assert "hazard-refused" in text, "the writer must not be able to fake a reader's hold"
        code, text = _as_uid(READER_UID, reader_side)
        assert code == 0, text
        assert text == "read 1 from the writer uid open-rdwr-refused open_writer-refused unlink-refused"
        assert all(os.path.exists(p) for p in paths.values())


@pytest.mark.timeout(180)
@pytest.mark.skipif(not TWO_CPUS, reason="the benchmark pins its two processes to two different CPUs")
@pytest.mark.parametrize("impl", ["auto", pytest.param("both", marks=needs_c)])
def test_bench_channels_json_via_the_cli(tmp_path, impl):
    # A separate process, as a user runs it (matplotlib keeps font files open in the process that plots).
    out_dir = tmp_path / "bench"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "emulator.cli", "bench", "channels", "--samples", "300",
                           "--warmup", "50", "--block", "100", "--json", "--out", str(out_dir), "--timeout", "60",
                           "--impl", impl],
                          env=env, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"--json prints exactly one object, got {proc.stdout!r}"
    res = json.loads(lines[0])
    for key in ("p50_us", "p99_us", "p999_us", "max_us", "floor_p50_us", "floor_p99_us", "ratio_p99", "samples",
                "cpus"):
        assert key in res, key
    assert res["samples"] == 300 and len(res["cpus"]) == 2 and res["cpus"][0] != res["cpus"][1]
    assert 0 < res["min_us"] <= res["p50_us"] <= res["p99_us"] <= res["p999_us"] <= res["max_us"]
    assert 0 < res["floor_p50_us"] <= res["floor_p99_us"] <= res["floor_max_us"]
    assert res["ratio_p99"] == pytest.approx(res["p99_us"] / res["floor_p99_us"])
    assert res["affinity"] == {"safe": [res["cpus"][0]], "rich": [res["cpus"][1]]}
    impls = ["c", "python"] if impl == "both" else [channels.implementation()]
    assert res["impl"] == impls[0] and list(res["impls"]) == impls
    for i in impls:
        r = res["impls"][i]
        assert 0 < r["min_us"] <= r["p50_us"] <= r["p99_us"] <= r["p999_us"] <= r["max_us"]
        assert r["ratio_p99"] == pytest.approx(r["p99_us"] / res["floor_p99_us"])
    assert res["p99_us"] == res["impls"][impls[0]]["p99_us"]
    assert (out_dir / "histogram.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out_dir / "rtt_ns.csv").read_text().splitlines()
    assert rows[0] == "path,rtt_ns" and len(rows) == 1 + (len(impls) + 1) * 300
    assert {r.split(",")[0] for r in rows[1:]} == {"floor", *(f"channel_{i}" for i in impls)}
    assert json.loads((out_dir / "result.json").read_text())["p99_us"] == res["p99_us"]
