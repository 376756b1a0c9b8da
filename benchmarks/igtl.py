"""OpenIGTLink benchmark: 640x480 uint8 IMAGE over loopback, usacq.igtl vs pyigtl.

Run::

    python benchmarks/igtl.py [--frames 2000] [--latency-seconds 10] [--out docs/results/igtl.md]

A sender subprocess streams frames to a receiver in this process (the receiver is
what is measured; the sender plays the ultrasound machine or PLUS server):

* sustained throughput: as many frames as the sender can push; delivered frames per
  second between the first and the last received, and how many of ``--frames``
  never arrived.  Ours checks the CRC64 of every body; pyigtl checks none.
* latency at 60 msg/s: receive-and-decode time minus the header timestamp, which
  the sender sets just before sending (same host clock).
* memory: the receiver's RSS sampled every 100 frames of the throughput run.

pyigtl runs its own ``OpenIGTLinkServer`` / ``OpenIGTLinkClient`` on the same
stream, fire-and-forget (``send_message(wait=False)``, the producer never blocks)
and with ``wait=True`` (its default); its client keeps only the latest message per
device, polled here every 0.5 ms.  Speeds are also given as ratios to pyigtl
measured in the same run (the machines are shared and noisy).  Prints JSON to
stdout and writes a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from datetime import date
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import pyigtl
from tqdm import tqdm

from usacq.igtl import Client, ConnectionClosedError, Image, Message, Server, crc64

SHAPE = (480, 640)
DEVICE = "Image_Reference"
ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc; max RSS elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def _frame_pixels(base: np.ndarray, index: int) -> np.ndarray:
    pixels = base.copy()
    pixels[0, :4] = np.frombuffer(index.to_bytes(4, "little"), dtype=np.uint8)
    return pixels


def _index_of(frame: np.ndarray) -> int:
    return int.from_bytes(bytes(frame[0, :4]), "little")


# ------------------------------------------------------------------------- senders


def _paced(index: int, start: float, rate: float | None) -> None:
    if rate:
        delay = start + index / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)


def _send_ours(frames: int, rate: float | None) -> dict[str, Any]:
    base = np.random.default_rng(0).integers(0, 256, SHAPE, dtype=np.uint8)
    with Server(port=0) as server:
        print(f"PORT {server.port}", flush=True)
        if not server.wait_for_clients(1, 60):
            raise SystemExit("no receiver connected")
        start = time.perf_counter()
        for i in range(frames):
            _paced(i, start, rate)
            server.broadcast(Message(DEVICE, Image(_frame_pixels(base, i))), timeout=60)
        server.flush(60)
        elapsed = time.perf_counter() - start
        stats = server.stats()
    return {"sent": stats.tx_messages, "tx_dropped": stats.tx_dropped, "seconds": elapsed}


def _send_pyigtl(frames: int, rate: float | None, wait: bool) -> dict[str, Any]:
    base = np.random.default_rng(0).integers(0, 256, SHAPE, dtype=np.uint8)
    # Port 0 works with socketserver; pyigtl's own .port attribute stays 0.
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    print(f"PORT {server.server_address[1]}", flush=True)
    deadline = time.monotonic() + 60
    while not server.is_connected() and time.monotonic() < deadline:
        time.sleep(0.01)
    start = time.perf_counter()
    for i in range(frames):
        _paced(i, start, rate)
        # (1, rows, cols): pyigtl would send a 2-D array as a one-column volume.
        pixels = _frame_pixels(base, i)[np.newaxis]
        server.send_message(pyigtl.ImageMessage(pixels, device_name=DEVICE), wait=wait)
    elapsed = time.perf_counter() - start
    deadline = time.monotonic() + 10
    while server.outgoing_messages and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)  # let the last frame leave the socket before stopping
    server.stop()
    return {"sent": None, "seconds": elapsed}


def sender_main(impl: str, frames: int, rate: float | None) -> None:
    if impl == "ours":
        result = _send_ours(frames, rate)
    else:
        result = _send_pyigtl(frames, rate, wait=impl == "pyigtl-wait")
    result["rss_max_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    print("RESULT " + json.dumps(result), flush=True)


# ----------------------------------------------------------------------- receivers


def _start_sender(impl: str, frames: int, rate: float | None) -> tuple[subprocess.Popen[str], int]:
    args = [sys.executable, __file__, "--sender", impl, "--frames", str(frames)]
    if rate:
        args += ["--rate", str(rate)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("PORT "):
        proc.kill()
        raise RuntimeError(f"sender {impl} did not start: {line!r}")
    return proc, int(line.split()[1])


def _finish_sender(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=120)
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return dict(json.loads(line[7:]))
    return {}


def _summary(
    impl: str, frames: int, indices: list[int], times: list[float], latencies: list[float]
) -> dict[str, Any]:
    unique = sorted(set(indices))
    span = times[-1] - times[0] if len(times) > 1 else float("nan")
    out: dict[str, Any] = {
        "impl": impl,
        "frames": frames,
        "delivered": len(unique),
        "lost": frames - len(unique),
        "in_order": indices == sorted(indices) and len(unique) == len(indices),
        "msg_per_s": (len(times) - 1) / span if len(times) > 1 else 0.0,
    }
    if latencies:
        ms = np.array(latencies) * 1e3
        out["latency_ms"] = {
            "p50": float(np.percentile(ms, 50)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()),
        }
    return out


def receive_ours(frames: int, rate: float | None, label: str) -> dict[str, Any]:
    proc, port = _start_sender("ours", frames, rate)
    indices: list[int] = []
    times: list[float] = []
    latencies: list[float] = []
    rss: list[float] = []
    with Client(port=port, reconnect=False) as client:
        if not client.wait_connected(30):
            raise RuntimeError("could not connect to our sender")
        with tqdm(total=frames, desc=label, unit="frame", file=sys.stderr, leave=False) as bar:
            while True:
                try:
                    record = client.receive(timeout=60)
                except ConnectionClosedError:
                    break
                now = time.time()
                assert isinstance(record.content, Image)
                indices.append(_index_of(record.content.frame))
                times.append(now)
                latencies.append(now - record.timestamp)
                if len(indices) % 100 == 0:
                    rss.append(_rss_mb())
                bar.update()
        stats = client.stats()
    out = _summary("usacq.igtl", frames, indices, times, latencies if rate else [])
    out.update(
        crc_checked=True,
        rx_lost_counted=stats.rx_lost,
        rx_crc_errors=stats.rx_crc_errors,
        sender=_finish_sender(proc),
    )
    if rss:
        out["rss_mb"] = _rss_stats(rss)
    return out


def receive_pyigtl(frames: int, rate: float | None, impl: str, label: str) -> dict[str, Any]:
    proc, port = _start_sender(impl, frames, rate)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    indices: list[int] = []
    times: list[float] = []
    latencies: list[float] = []
    rss: list[float] = []
    last_new = time.monotonic()
    with tqdm(total=frames, desc=label, unit="frame", file=sys.stderr, leave=False) as bar:
        while True:
            messages = client.get_latest_messages()
            now = time.time()
            for message in messages:
                index = _index_of(message.image[0])
                if indices and index == indices[-1]:
                    continue
                indices.append(index)
                times.append(now)
                latencies.append(now - message.timestamp)
                if len(indices) % 100 == 0:
                    rss.append(_rss_mb())
                bar.update()
                last_new = time.monotonic()
            if not messages:
                idle = time.monotonic() - last_new
                if (proc.poll() is not None and idle > 1.0) or idle > 60:
                    break
                time.sleep(0.0005)
    client.stop()
    out = _summary(impl, frames, indices, times, latencies if rate else [])
    out.update(crc_checked=False, sender=_finish_sender(proc))
    if rss:
        out["rss_mb"] = _rss_stats(rss)
    return out


def _rss_stats(samples: list[float]) -> dict[str, float]:
    warm = samples[1:] or samples  # skip the first 100 frames (allocator warm-up)
    return {
        "start": warm[0],
        "end": warm[-1],
        "max": max(warm),
        "growth": warm[-1] - warm[0],
        "samples": len(samples),
    }


def crc_speed() -> dict[str, float]:
    data = np.random.default_rng(1).integers(0, 256, SHAPE, dtype=np.uint8).tobytes()
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        crc64(data)
        times.append(time.perf_counter() - t0)
    seconds = statistics.median(times)
    return {"ms_per_frame": seconds * 1e3, "mb_per_s": len(data) / seconds / 1e6}


# --------------------------------------------------------------------------- report


def _fmt(value: Any, digits: int = 0) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def write_markdown(result: dict[str, Any], path: Path, command: str) -> None:
    burst = {r["impl"]: r for r in result["throughput"]}
    paced = {r["impl"]: r for r in result["latency_60hz"]}
    ours, ff, wt = burst["usacq.igtl"], burst["pyigtl"], burst["pyigtl-wait"]
    lat_ours, lat_py = paced["usacq.igtl"], paced["pyigtl"]
    rss = ours.get("rss_mb", {})
    rss_py = ff.get("rss_mb", {})

    def ratio(a: float, b: float) -> str:
        return f"{a / b:.2f}x" if b else "n/a"

    def lat(r: dict[str, Any], key: str) -> str:
        return _fmt(r.get("latency_ms", {}).get(key), 2)

    rows = [
        (
            "Sustained throughput, delivered msg/s",
            ">= 1000",
            _fmt(ours["msg_per_s"]),
            _fmt(ff["msg_per_s"]),
            _fmt(wt["msg_per_s"]),
            f"{ratio(ours['msg_per_s'], ff['msg_per_s'])} / "
            f"{ratio(ours['msg_per_s'], wt['msg_per_s'])}",
        ),
        (
            f"Frames lost of {ours['frames']} (throughput run)",
            "0",
            _fmt(ours["lost"]),
            _fmt(ff["lost"]),
            _fmt(wt["lost"]),
            "",
        ),
        (
            f"Frames lost of {lat_ours['frames']} at 60 msg/s",
            "0",
            _fmt(lat_ours["lost"]),
            _fmt(lat_py["lost"]),
            "",
            "",
        ),
        (
            "Latency p50 at 60 msg/s, ms",
            "",
            lat(lat_ours, "p50"),
            lat(lat_py, "p50"),
            "",
            ratio(lat_ours["latency_ms"]["p50"], lat_py["latency_ms"]["p50"]),
        ),
        (
            "Latency p99 at 60 msg/s, ms",
            "<= 5",
            lat(lat_ours, "p99"),
            lat(lat_py, "p99"),
            "",
            ratio(lat_ours["latency_ms"]["p99"], lat_py["latency_ms"]["p99"]),
        ),
        (
            "Receiver RSS start -> end (max), MB",
            "flat",
            f"{_fmt(rss.get('start'), 1)} -> {_fmt(rss.get('end'), 1)} ({_fmt(rss.get('max'), 1)})",
            f"{_fmt(rss_py.get('start'), 1)} -> {_fmt(rss_py.get('end'), 1)} "
            f"({_fmt(rss_py.get('max'), 1)})",
            "",
            "",
        ),
        ("CRC64 checked on receive", "yes", "yes", "no", "no", ""),
    ]
    crc = result["crc64"]
    lines = [
        "# OpenIGTLink transport benchmark",
        "",
        f"Run on {result['date']} ({result['machine']}), with:",
        "",
        "```",
        command,
        "```",
        "",
        "640x480 uint8 IMAGE messages (307 KB body) over 127.0.0.1, a sender subprocess into a",
        "receiver in the benchmark process. pyigtl is measured in the same run with its own",
        "OpenIGTLinkServer/OpenIGTLinkClient, fire-and-forget (`wait=False`) and with",
        "`wait=True`; its client keeps only the latest message per device, polled every 0.5 ms.",
        "Ratios are usacq.igtl / pyigtl (fire-and-forget / wait=True).",
        "",
        "| Metric | Target | usacq.igtl | pyigtl wait=False | pyigtl wait=True | Ratio |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    verdict = []
    if ours["msg_per_s"] < 1000:
        verdict.append(
            f"- Throughput target **not reached**: {ours['msg_per_s']:.0f} msg/s (CRC64 "
            f"{crc['mb_per_s']:.0f} MB/s here, {crc['ms_per_frame']:.3f} ms per frame)."
        )
    else:
        verdict.append(
            f"- Throughput target reached: {ours['msg_per_s']:.0f} msg/s (CRC64 by anycrc, "
            f"{crc['mb_per_s']:.0f} MB/s here, {crc['ms_per_frame']:.3f} ms per frame)."
        )
    p99 = lat_ours["latency_ms"]["p99"]
    reached = "reached" if p99 <= 5 else "**not reached**"
    verdict.append(f"- Latency p99 {p99:.2f} ms at 60 msg/s: target {reached}.")
    verdict.append(
        f"- Loss: usacq.igtl {ours['lost'] + lat_ours['lost']} frames (target 0); pyigtl "
        f"{ff['lost']} (wait=False) and {wt['lost']} (wait=True) of {ff['frames']} in the "
        "throughput run, where its 100-message deque and latest-only receive dictionary drop."
    )
    growth = rss.get("growth")
    if growth is not None:
        verdict.append(
            f"- Receiver memory grew {growth:+.1f} MB over the throughput run "
            f"({rss.get('samples')} samples, first 100 frames excluded)."
        )
    lines += ["", *verdict, ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000, help="frames in the throughput run")
    parser.add_argument("--latency-seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "igtl.md")
    parser.add_argument(
        "--sender", choices=["ours", "pyigtl", "pyigtl-wait"], help=argparse.SUPPRESS
    )
    parser.add_argument("--rate", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.sender:
        sender_main(args.sender, args.frames, args.rate)
        return 0

    rate = 60.0
    paced_frames = int(args.latency_seconds * rate)
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, pyigtl {version('pyigtl')}, "
        f"anycrc {version('anycrc')}, numpy {np.__version__}",
        "crc64": crc_speed(),
        "throughput": [
            receive_ours(args.frames, None, "usacq.igtl burst"),
            receive_pyigtl(args.frames, None, "pyigtl", "pyigtl burst"),
            receive_pyigtl(args.frames, None, "pyigtl-wait", "pyigtl wait=True burst"),
        ],
        "latency_60hz": [
            receive_ours(paced_frames, rate, "usacq.igtl 60 Hz"),
            receive_pyigtl(paced_frames, rate, "pyigtl", "pyigtl 60 Hz"),
        ],
    }
    command = "python benchmarks/igtl.py" + "".join(f" {a}" for a in (argv or sys.argv[1:]))
    print(json.dumps(result, indent=2))
    write_markdown(result, args.out, command)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
