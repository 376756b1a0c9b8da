"""Real-time benchmark of ``usacq sim serve``: do the served streams keep their rate on a busy host?

Run::

    python benchmarks/realtime_peers.py [--seconds 60] [--hogs 2] [--out docs/results/realtime_peers.md]

For each phase (a baseline with no load, then ``--hogs`` CPU-bound processes beside
it) the benchmark starts ``python -m usacq.cli sim serve`` in a subprocess (the same
command a user runs, OS-chosen ports), connects three independent client processes
and measures, over ``--seconds``:

* the Net F/T stream, read by a **strict RDT client** written here on a raw UDP
  socket (nothing of ``usacq.devices.netft``): it sends the RDT start request
  (``!HHI`` = ``0x1234``, ``0x0002``, 0 = endless), treats 0.1 s without a record as
  a dead sensor, and then reconnects (stop request, new socket, start request),
  counting reconnects; record inter-arrival gaps (max, p99) and the mean rate
  against the nominal 83 Hz, records lost (``rdt_sequence`` gaps);
* the pose stream (TRANSFORM over the OpenIGTLink robot bridge, read by a raw TCP
  reader of OpenIGTLink headers): gaps and mean rate against 100 Hz;
* the image stream (IMAGE, the same reader): mean rate and longest gap, against
  the 20 Hz the server is configured for;
* ``netftapi2.xml``: the ``comrdtrate`` the server advertises.

The hog processes are ``while True: pass`` loops in Python that stop by themselves
after the phase.  Prints JSON to stdout and writes a markdown report.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import select
import socket
import struct
import subprocess
import sys
import time
import urllib.request
import xml.etree.ElementTree as ET
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

FT_NOMINAL = 83.0  # Hz, the simulated sensor's rate
POSE_NOMINAL = 100.0  # Hz, the robot's pose reports
IMAGE_NOMINAL = 20.0  # Hz, the served frame rate
STRICT_TIMEOUT = 0.1  # s of silence after which the strict client reconnects
TARGET_GAP = 0.025  # s, longest allowed gap (F/T and poses)
TARGET_RATE = 0.02  # relative error of the mean rate

# RDT as documented by ATI (docs/netft.md): request !HHI, record !IIIiiiiii.
RDT_REQUEST = struct.Struct("!HHI")
RDT_RECORD = struct.Struct("!IIIiiiiii")
RDT_HEADER = 0x1234
RDT_START = 0x0002
RDT_STOP = 0x0000
# OpenIGTLink header: version, type, device, timestamp, body size, crc.
IGTL_HEADER = struct.Struct(">H12s20sQQQ")

# Kernel receive stamps (Linux): when each datagram reached the socket, whenever the
# client got to run; their gaps are the stream as sent, without the client's own delays.
# SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) is 35 on Linux; Python 3.11 does not name it.
SCM_TIMESTAMPNS: int | None = getattr(
    socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None
)

HOG = "import time, sys\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"


# ---------------------------------------------------------------------------- clients
def strict_rdt_client(
    host: str,
    port: int,
    start: float,
    end: float,
    timeout: float,
    out: Any,
    niceness: int = 0,
    fifo: int = 0,
) -> None:
    """A strict third-party RDT client: 0.1 s of silence is a dead sensor; reconnect.

    Sends its result (arrival times within ``[start, end]``, reconnects, lost
    records) through the pipe ``out``.
    """
    _set_priority(niceness, fifo)

    def connect() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if SCM_TIMESTAMPNS is not None:
            s.setsockopt(socket.SOL_SOCKET, SCM_TIMESTAMPNS, 1)
        s.connect((host, port))
        s.settimeout(timeout)
        s.send(RDT_REQUEST.pack(RDT_HEADER, RDT_START, 0))
        return s

    sock = connect()
    arrivals: list[float] = []
    stamps: list[float] = []  # kernel receive time of each record's datagram (realtime clock)
    reconnects = 0
    reconnect_times: list[float] = []
    lost = 0
    malformed = 0
    last_seq: int | None = None
    while True:
        now = time.monotonic()
        if now >= end:
            break
        try:
            data, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(16))
        except (TimeoutError, ConnectionRefusedError, OSError):
            t = time.monotonic()
            if start <= t <= end:
                reconnects += 1
                reconnect_times.append(t - start)
            try:
                sock.send(RDT_REQUEST.pack(RDT_HEADER, RDT_STOP, 0))
            except OSError:
                pass
            sock.close()
            sock = connect()
            last_seq = None
            continue
        t = time.monotonic()
        stamp = float("nan")
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SCM_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = struct.unpack("qq", raw[:16])
                stamp = sec + 1e-9 * nsec
        if len(data) == 0 or len(data) % RDT_RECORD.size:
            malformed += 1
            continue
        for k in range(len(data) // RDT_RECORD.size):
            seq = RDT_RECORD.unpack_from(data, k * RDT_RECORD.size)[0]
            if start <= t <= end:
                arrivals.append(t)
                stamps.append(stamp)
                if last_seq is not None and seq != (last_seq + 1) % (1 << 32):
                    lost += (seq - last_seq - 1) % (1 << 32)
            last_seq = seq
    try:
        sock.send(RDT_REQUEST.pack(RDT_HEADER, RDT_STOP, 0))
    except OSError:
        pass
    sock.close()
    out.send(
        {
            "arrivals": arrivals,
            "stamps": stamps,
            "reconnects": reconnects,
            "reconnect_times": reconnect_times[:50],
            "lost": lost,
            "malformed": malformed,
        }
    )
    out.close()


def igtl_reader(
    host: str,
    port: int,
    start: float,
    end: float,
    out: Any,
    niceness: int = 0,
    fifo: int = 0,
    token: str | None = None,
) -> None:
    """Read an OpenIGTLink stream from raw TCP; arrival time of each message per type.

    Besides the time this reader got each message, it keeps the kernel's receive stamp
    of the read that completed it (``SO_TIMESTAMPNS`` on TCP: the stamp of the last
    segment the read consumed). Segments that queued while the reader was not running
    may have been merged into one, which then carries the latest arrival: the socket
    gaps are an upper bound of the gaps as sent, never an underestimate.
    """
    _set_priority(niceness, fifo)
    sock = socket.create_connection((host, port), timeout=5.0)
    if token:
        # the robot bridge closes a connection that has not presented the motion token
        # within 10 s (docs/safety.md): this reader stays as an authenticated client would
        from usacq.igtl.bridge import AUTH_VERB, COMMAND_PREFIX
        from usacq.igtl.codec import Message, String, encode_message

        sock.sendall(encode_message(Message(f"{COMMAND_PREFIX}1", String(f"{AUTH_VERB} {token}"))))
    if SCM_TIMESTAMPNS is not None:
        sock.setsockopt(socket.SOL_SOCKET, SCM_TIMESTAMPNS, 1)
    sock.setblocking(False)
    buf = bytearray()
    arrivals: dict[str, list[float]] = {}
    stamps: dict[str, list[float]] = {}
    while True:
        now = time.monotonic()
        if now >= end:
            break
        readable, _, _ = select.select([sock], [], [], min(0.1, end - now))
        if not readable:
            continue
        try:
            chunk, anc, _, _ = sock.recvmsg(1 << 16, socket.CMSG_SPACE(16))
        except BlockingIOError:
            continue
        if not chunk:
            break
        t = time.monotonic()
        stamp = float("nan")
        for level, kind_, raw in anc:
            if level == socket.SOL_SOCKET and kind_ == SCM_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = struct.unpack("qq", raw[:16])
                stamp = sec + 1e-9 * nsec
        buf += chunk
        while len(buf) >= IGTL_HEADER.size:
            _, kind, _, _, size, _ = IGTL_HEADER.unpack_from(buf)
            total = IGTL_HEADER.size + size
            if len(buf) < total:
                break
            del buf[:total]
            if start <= t <= end:
                name = kind.rstrip(b"\0").decode("ascii")
                arrivals.setdefault(name, []).append(t)
                stamps.setdefault(name, []).append(stamp)
    sock.close()
    out.send({"arrivals": arrivals, "stamps": stamps})
    out.close()


def _set_priority(niceness: int, fifo: int) -> None:
    """Run this measuring process at ``niceness`` (a lab's reader would run at the
    server's priority), or with ``fifo`` > 0 under the FIFO real-time policy at that
    priority (a reader on a real-time host, as an acquisition PC beside a robot would run
    it); the defaults leave it as it is."""
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except (OSError, AttributeError) as exc:
            print(f"reader: cannot use the FIFO policy: {exc}", file=sys.stderr)
    elif niceness:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, niceness)
        except OSError as exc:  # not permitted: measure at the default, and say so
            print(f"reader: cannot set niceness {niceness}: {exc}", file=sys.stderr)


def host_stall_probe(start: float, end: float, out: Any) -> None:
    """What the host does to any real-time task: a process of its own (nothing shared
    with the server) under the FIFO policy at priority 11, above the server's threads,
    that asks to wake every 1 ms and records how late it woke.  A late wake-up here is
    the host's (kernel, hypervisor), not the server's.  Sends the stalls over 5 ms as
    ``(seconds from start, ms late)`` and the longest lateness before and after
    ``start``."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(11))
        policy = "FIFO 11"
    except (OSError, AttributeError):
        policy = "normal (FIFO not permitted)"
    stalls: list[tuple[float, float]] = []
    worst_before = worst_after = 0.0
    t = time.monotonic()
    while t < end:
        t += 0.001
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        late = now - t
        if now < start:
            worst_before = max(worst_before, late)
        else:
            worst_after = max(worst_after, late)
        if late > 0.005:
            stalls.append((round(now - start, 3), round(1e3 * late, 1)))
            t = now
    out.send(
        {
            "policy": policy,
            "stalls": stalls,
            "worst_warmup_ms": round(1e3 * worst_before, 2),
            "worst_ms": round(1e3 * worst_after, 2),
        }
    )
    out.close()


# ---------------------------------------------------------------------------- phase
def _stream_stats(arrivals: list[float], window: float, nominal: float) -> dict[str, Any]:
    t = np.asarray(arrivals, dtype=np.float64)
    gaps = np.diff(t) if t.size > 1 else np.zeros(0)
    rate = t.size / window
    return {
        "samples": int(t.size),
        "rate_hz": round(rate, 3),
        "rate_error": round(rate / nominal - 1.0, 4),
        "gap_max_ms": round(1e3 * float(gaps.max()), 2) if gaps.size else None,
        "gap_p99_ms": round(1e3 * float(np.percentile(gaps, 99)), 2) if gaps.size else None,
        "gap_p50_ms": round(1e3 * float(np.median(gaps)), 2) if gaps.size else None,
        "gaps_over_25ms": int(np.count_nonzero(gaps > TARGET_GAP)),
        "gaps_over_100ms": int(np.count_nonzero(gaps > STRICT_TIMEOUT)),
    }


def _gap_stats(stamps: list[float]) -> dict[str, Any]:
    """Longest and p99 gap (ms) of kernel receive stamps; None without stamps."""
    t = np.asarray(stamps, dtype=np.float64)
    t = t[np.isfinite(t)]
    if t.size < 2:
        return {"gap_max_ms": None, "gap_p99_ms": None}
    gaps = np.diff(t)
    return {
        "gap_max_ms": round(1e3 * float(gaps.max()), 2),
        "gap_p99_ms": round(1e3 * float(np.percentile(gaps, 99)), 2),
    }


def _fetch_xml(host: str, port: int) -> dict[str, str]:
    with urllib.request.urlopen(f"http://{host}:{port}/netftapi2.xml", timeout=5.0) as r:
        root = ET.fromstring(r.read())
    return {child.tag: (child.text or "") for child in root}


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and its waited-for children (Linux /proc), s."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    ticks = sum(int(v) for v in fields[11:15])
    return ticks / os.sysconf("SC_CLK_TCK")


def _children_cpu(pid: int) -> float:
    """CPU time of the direct children of ``pid`` (the render workers), s."""
    total = 0.0
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            kids = [int(v) for v in f.read().split()]
    except OSError:
        return 0.0
    for kid in kids:
        c = _cpu_seconds(kid)
        if c == c:
            total += c
    return total


def run_phase(
    seconds: float,
    hogs: int,
    scene: str,
    warmup: float,
    hog_session: str = "same",
    reader_nice: int = 0,
    reader_fifo: int = 0,
) -> dict[str, Any]:
    """One phase: a fresh server, ``hogs`` CPU-bound processes, three clients.

    ``hog_session`` ``"same"`` runs the hogs in the server's session (on Linux with
    autogroup scheduling, in its CPU group: the harder case), ``"own"`` in sessions
    of their own, as work started from another terminal would be.
    """
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "usacq.cli",
            "sim",
            "serve",
            "--scene",
            scene,
            "--robot-port",
            "0",
            "--netft-port",
            "0",
            "--netft-http-port",
            "0",
            "--image-port",
            "0",
            "--duration",
            str(seconds + warmup + 60.0),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    hog_procs: list[subprocess.Popen[bytes]] = []
    clients: list[Any] = []
    try:
        line = server.stdout.readline() if server.stdout else ""
        if not line:
            err = server.stderr.read() if server.stderr else ""
            raise RuntimeError(f"usacq sim serve did not start: {err}")
        served = json.loads(line)
        ports = served["ports"]
        token = served.get("config", {}).get("robot", {}).get("token") or None
        host = ports["host"]
        ctx = mp.get_context("spawn")
        probe_rx, probe_tx = ctx.Pipe(duplex=False)
        t_served = time.monotonic()
        probe = ctx.Process(
            target=host_stall_probe,
            args=(t_served + 2.0 + warmup, t_served + 2.0 + warmup + seconds, probe_tx),
            daemon=True,
        )
        probe.start()
        probe_tx.close()
        clients.append(probe)
        time.sleep(2.0)  # let the server settle (render workers loading the scene)
        hog_procs = [
            subprocess.Popen(
                [sys.executable, "-c", HOG, str(seconds + warmup + 5.0)],
                start_new_session=hog_session == "own",
            )
            for _ in range(hogs)
        ]
        start = t_served + 2.0 + warmup
        end = start + seconds
        pipes = {}
        for name, target, args in (
            ("ft", strict_rdt_client, (host, ports["netft"], start, end, STRICT_TIMEOUT)),
            ("robot", igtl_reader, (host, ports["robot"], start, end)),
            ("images", igtl_reader, (host, ports["images"], start, end)),
        ):
            rx, tx = ctx.Pipe(duplex=False)
            extra = (token,) if name == "robot" else ()
            p = ctx.Process(
                target=target, args=(*args, tx, reader_nice, reader_fifo, *extra), daemon=True
            )
            p.start()
            tx.close()
            clients.append(p)
            pipes[name] = rx
        xml = _fetch_xml(host, ports["netft_http"])
        cpu0 = _cpu_seconds(server.pid) + _children_cpu(server.pid)
        load0 = os.getloadavg()
        results = {name: rx.recv() for name, rx in pipes.items()}
        host_probe = probe_rx.recv()
        cpu1 = _cpu_seconds(server.pid) + _children_cpu(server.pid)
        load1 = os.getloadavg()
        for p in clients:
            p.join(10.0)
    finally:
        server.terminate()
        try:
            server.wait(20.0)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(10.0)
        for h in hog_procs:
            h.wait(seconds + warmup + 30.0)
        for p in clients:
            if p.is_alive():
                p.terminate()
    ft = results["ft"]
    poses = results["robot"]["arrivals"].get("TRANSFORM", [])
    pose_stamps = results["robot"]["stamps"].get("TRANSFORM", [])
    images = results["images"]["arrivals"].get("IMAGE", [])
    out = {
        "hogs": hogs,
        "hog_session": hog_session,
        "reader_nice": reader_nice,
        "reader_fifo": reader_fifo,
        "seconds": seconds,
        "loadavg_start": [round(v, 2) for v in load0],
        "loadavg_end": [round(v, 2) for v in load1],
        "server_cpu_s": round(cpu1 - cpu0, 2),
        "ft": {
            **_stream_stats(ft["arrivals"], seconds, FT_NOMINAL),
            "socket_gaps": _gap_stats(ft["stamps"]),
            "reconnects": ft["reconnects"],
            "reconnect_times_s": [round(v, 2) for v in ft["reconnect_times"]],
            "lost": ft["lost"],
            "malformed": ft["malformed"],
        },
        "poses": {
            **_stream_stats(poses, seconds, POSE_NOMINAL),
            "socket_gaps": _gap_stats(pose_stamps),
        },
        "images": _stream_stats(images, seconds, IMAGE_NOMINAL),
        "host_probe": host_probe,
        "netftapi2": {k: xml.get(k) for k in ("comrdtrate", "comrdtbsiz", "cfgcpf", "scfgfu")},
    }
    return out


# ---------------------------------------------------------------------------- report
def _verdict(phase: dict[str, Any]) -> dict[str, bool]:
    ft, poses = phase["ft"], phase["poses"]
    xml_rate = float(phase["netftapi2"]["comrdtrate"] or "nan")
    return {
        "ft_gap": ft["gap_max_ms"] is not None and ft["gap_max_ms"] <= 1e3 * TARGET_GAP,
        "ft_rate": abs(ft["rate_error"]) <= TARGET_RATE,
        "pose_gap": poses["gap_max_ms"] is not None and poses["gap_max_ms"] <= 1e3 * TARGET_GAP,
        "pose_rate": abs(poses["rate_error"]) <= TARGET_RATE,
        "reconnects": ft["reconnects"] == 0,
        "comrdtrate": abs(xml_rate / (ft["rate_hz"] or float("nan")) - 1.0) <= TARGET_RATE,
    }


def _yes(ok: bool) -> str:
    return "met" if ok else "**not met**"


def write_report(
    path: Path, result: dict[str, Any], command: str, before: dict[str, Any] | None = None
) -> None:
    phases = list(result["phases"])

    def label(p: dict[str, Any]) -> str:
        if not p["hogs"]:
            return "no hogs"
        where = p.get("hog_session", "same")
        text = f"{p['hogs']} hogs ({'server' if where == 'same' else 'own'} session)"
        if p.get("reader_fifo"):
            text += f", readers FIFO {p['reader_fifo']}"
        elif p.get("reader_nice"):
            text += f", readers at nice {p['reader_nice']}"
        return text

    labels = [label(p) for p in phases]
    if before is not None:
        phases = list(before["phases"]) + phases
        labels = [f"before, {label(p)}" for p in before["phases"]] + labels
    lines = [
        "# Served simulator in real time (`usacq sim serve` on a busy host)",
        "",
        f"Run on {result['date']} ({result['machine']}, {result['cpus']} CPUs, "
        f"Python {result['python']}), with:",
        "",
        "```",
        command,
        "```",
        "",
        "Each phase starts a fresh `python -m usacq.cli sim serve` (scene "
        f"`{result['scene']}`), waits {result['warmup']:.0f} s, then measures for "
        f"{result['seconds']:.0f} s with three client processes: a strict RDT client on a raw "
        "UDP socket (written in the benchmark; 0.1 s without a record = dead sensor, "
        "it reconnects), and raw OpenIGTLink readers of the robot bridge (TRANSFORM) "
        "and the image server (IMAGE). Gaps are inter-arrival times at the client. "
        "Hogs are Python busy loops, one process each, in the server's session (on Linux "
        "with autogroup scheduling: in the server's CPU group, the harder case) or in "
        "sessions of their own (as if started from another terminal). The host probe is "
        "a process of its own, sharing nothing with the server, under the FIFO policy "
        "above the server's threads, waking every 1 ms: how late it wakes is what the "
        "host (kernel, hypervisor) does to any real-time task, whatever the server does.",
        "",
        f"Load average before the run: {result['loadavg_before']} (1, 5, 15 min; "
        "the phases add their own hogs).",
        "",
        "| Metric | Target | " + " | ".join(labels) + " |",
        "| --- | --- | " + " | ".join("---" for _ in phases) + " |",
    ]

    def row(label: str, target: str, get: Any) -> None:
        lines.append(f"| {label} | {target} | " + " | ".join(str(get(p)) for p in phases) + " |")

    row("F/T longest gap, ms", "<= 25", lambda p: p["ft"]["gap_max_ms"])
    row("F/T gap p99, ms", "", lambda p: p["ft"]["gap_p99_ms"])
    row(
        "F/T longest gap at the socket (kernel stamps), ms",
        "",
        lambda p: p["ft"].get("socket_gaps", {}).get("gap_max_ms"),
    )
    row(
        "F/T gap p99 at the socket, ms",
        "",
        lambda p: p["ft"].get("socket_gaps", {}).get("gap_p99_ms"),
    )
    row("F/T gaps > 25 ms", "0", lambda p: p["ft"]["gaps_over_25ms"])
    row("F/T mean rate, Hz", "83 +- 2 %", lambda p: p["ft"]["rate_hz"])
    row("F/T records lost (rdt_sequence)", "0", lambda p: p["ft"]["lost"])
    row("Strict client reconnects (0.1 s timeout)", "0", lambda p: p["ft"]["reconnects"])
    row("Pose longest gap, ms", "<= 25", lambda p: p["poses"]["gap_max_ms"])
    row("Pose gap p99, ms", "", lambda p: p["poses"]["gap_p99_ms"])
    row(
        "Pose longest gap at the socket (kernel stamps, upper bound), ms",
        "",
        lambda p: p["poses"].get("socket_gaps", {}).get("gap_max_ms"),
    )
    row("Pose mean rate, Hz", "100 +- 2 %", lambda p: p["poses"]["rate_hz"])
    row("Image mean rate, Hz", "20 (may drop)", lambda p: p["images"]["rate_hz"])
    row("Image longest gap, ms", "", lambda p: p["images"]["gap_max_ms"])
    row("`comrdtrate` served, Hz", "= F/T rate", lambda p: p["netftapi2"]["comrdtrate"])

    def probe(p: dict[str, Any], key: str) -> Any:
        return p.get("host_probe", {}).get(key)

    row(
        "Host probe: longest late wake-up in the warm-up, ms",
        "",
        lambda p: probe(p, "worst_warmup_ms"),
    )
    row("Host probe: longest late wake-up while measured, ms", "", lambda p: probe(p, "worst_ms"))
    row(
        "Host probe: wake-ups > 5 ms late while measured",
        "",
        lambda p: sum(1 for t, _ in (probe(p, "stalls") or []) if t >= 0),
    )
    row("Server CPU (all its processes), s", "", lambda p: p["server_cpu_s"])
    row("Load average at the end (1 min)", "", lambda p: p["loadavg_end"][0])
    lines.append("")
    if before is not None:
        lines += [
            f'"before" columns: the code before this change, measured on {before["date"]} '
            f"with the same benchmark (load average before it: {before['loadavg_before']}).",
            "",
        ]
    for name, p in zip(labels, phases, strict=True):
        v = _verdict(p)
        met = [k for k, ok in v.items() if ok]
        missed = [k for k, ok in v.items() if not ok]
        lines.append(
            f"- {name}: targets met: {', '.join(met) or 'none'}; "
            f"not met: {', '.join(missed) or 'none'}."
        )
    lines.append("")
    if result.get("note"):
        lines += [result["note"], ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured seconds per phase")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes in the load phase")
    ap.add_argument("--scene", default="forearm")
    ap.add_argument(
        "--warmup",
        type=float,
        default=15.0,
        help="s between starting the hogs and measuring (the host probe shows why: in the "
        "first seconds after a server starts, this host stalls every real-time task, a "
        "process sharing nothing with the server included, for 10-21 ms every 2.1 s)",
    )
    ap.add_argument("--no-baseline", action="store_true", help="skip the phase without hogs")
    ap.add_argument(
        "--hog-session",
        choices=("same", "own", "both"),
        default="same",
        help="hogs in the server's session (same CPU group), in their own, or a phase of each",
    )
    ap.add_argument(
        "--reader-nice",
        type=int,
        default=0,
        help="also run each hog phase with the measuring clients at this niceness "
        "(e.g. -10, the server's; 0: only at the default)",
    )
    ap.add_argument(
        "--reader-rt",
        type=int,
        default=0,
        help="also run each hog phase with the measuring clients under the FIFO policy at "
        "this priority (e.g. 10, the server's: a reader on a real-time host; 0: not)",
    )
    ap.add_argument("--note", default="", help="a line added to the report")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "realtime_peers.md")
    ap.add_argument(
        "--before", type=Path, default=None, help="JSON printed by an earlier run, shown beside"
    )
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error(f"--seconds: expected > 0, got {args.seconds}")
    if args.hogs < 0:
        ap.error(f"--hogs: expected >= 0, got {args.hogs}")
    if not 0 <= args.reader_rt <= 99:
        ap.error(f"--reader-rt: expected a FIFO priority 1..99 (0: none), got {args.reader_rt}")
    if args.before is not None and not args.before.is_file():
        ap.error(f"--before: no such file: {args.before}")
    loadavg = [round(v, 2) for v in os.getloadavg()]
    phases = []
    plan = [] if args.no_baseline else [(0, "same", 0, 0)]
    sessions = ("same", "own") if args.hog_session == "both" else (args.hog_session,)
    plan += [(args.hogs, where, 0, 0) for where in sessions]
    if args.reader_nice:
        plan += [(args.hogs, where, args.reader_nice, 0) for where in sessions]
    if args.reader_rt:
        plan += [(args.hogs, where, 0, args.reader_rt) for where in sessions]
    for hogs, where, nice, fifo in plan:
        readers = f"FIFO {fifo}" if fifo else f"nice {nice}"
        print(
            f"phase: {hogs} hogs ({where} session, readers at {readers}), {args.seconds:.0f} s ...",
            file=sys.stderr,
        )
        phases.append(run_phase(args.seconds, hogs, args.scene, args.warmup, where, nice, fifo))
    result = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "scene": args.scene,
        "seconds": args.seconds,
        "warmup": args.warmup,
        "loadavg_before": loadavg,
        "note": args.note,
        "phases": phases,
        "verdict": [_verdict(p) for p in phases],
    }
    print(json.dumps(result, indent=2))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result, indent=2))
    before = json.loads(args.before.read_text()) if args.before is not None else None
    command = "python benchmarks/realtime_peers.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    write_report(args.out, result, command, before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
