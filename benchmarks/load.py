"""Sustained acquisition load: the host's recording and live output, hours of data at the
lab's rates, with four Slicer-like viewers attached (docs/safety.md, "Load").

Run::

    python benchmarks/load.py [--minutes 30] [--accel 4] [--out docs/results/load.md]

What runs is the session's own recording path (``usacq.acquisition.session._Recorder``,
the code ``Session.sweep`` feeds) and its live output (``SlicerLink``, the session's
defaults) over loopback TCP to four viewers, each an OpenIGTLink client in a thread of
its own that receives and counts every message as 3D Slicer's connector would. The
inputs are what the devices deliver, on a simulated clock run ``--accel`` times faster
than real time: B-mode frames of the simulator (256 x 512 uint8, rendered once and
cycled) at 40 frames/s, robot poses at 100 Hz and F/T samples at 83 Hz, handed to the
recorder every 50 ms of wall time as ``Session`` does. The acquisition is split into
sweeps of ``--sweep-seconds`` (60 s by default); each sweep's file is reloaded and
checked frame by frame, then deleted (30 min would be 9.4 GB).

Measured:

* lost: frames produced minus frames in the reloaded files (the recorder skips only
  frames outside the pose stream's span: the first, before any pose), and for every
  viewer the IMAGE and TRANSFORM messages sent minus those it received; the live
  output's drops (``SlicerLinkStats.dropped``) and the transport's ``rx_lost``.
* memory: the process's resident set sampled every tick; the peak above the level at
  the end of the first sweep, and the growth between the first and the last sweep.
* throughput: frames recorded per second of wall time, and per second of the
  recorder's own time (``feed`` and closing each file: its capacity), in frames/s and
  MB/s of pixels.

Prints JSON and writes a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FRAME_RATE = 40.0  # Hz
POSE_RATE = 100.0  # Hz
FORCE_RATE = 83.0  # Hz
VIEWERS = 4
TICK = 0.05  # s of wall time between two feeds, as Session's recording loop


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class Viewer(threading.Thread):
    """A Slicer-like client: receives and counts every message, by device name."""

    def __init__(self, port: int) -> None:
        from usacq.igtl import Client

        super().__init__(daemon=True)
        self.client = Client(port=port, receive_queue_size=64).start()
        self.counts: dict[str, int] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        from usacq.igtl import ConnectionClosedError

        while not self.stop.is_set():
            try:
                rec = self.client.receive(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosedError:
                return
            self.counts[rec.device_name] = self.counts.get(rec.device_name, 0) + 1


def _frames(n: int = 8) -> list[Any]:
    """``n`` B-mode frames of the simulator, without the ground truth a real scanner lacks."""
    from dataclasses import replace

    from usacq.acquisition import Session

    with Session.simulated("phantom_0", seed=0) as s:
        s.robot.wait(n / 20.0 + 0.1)
        frames = s.images.drain()[:n]
        rig = s.rig
    return [replace(f, extras={}) for f in frames], rig


def run(
    sim_seconds: float,
    accel: float,
    sweep_seconds: float = 60.0,
    workdir: Path | None = None,
    viewers: int = VIEWERS,
    progress: bool = False,
    queue_size: int | None = None,
) -> dict[str, Any]:
    """Run the load and return the measurements (see the module docstring)."""
    from dataclasses import replace

    from usacq.acquisition import SweepConfig
    from usacq.acquisition.live import SlicerLink
    from usacq.acquisition.session import _Recorder
    from usacq.devices.base import PoseBatch, WrenchBatch
    from usacq.io import read_sequence
    from usacq.plugins import PluginHost, SweepContext

    images, rig = _frames()
    frame_bytes = images[0].image.nbytes
    plan = SweepConfig(length=0.02, speed=0.005, force=5.0)
    own = workdir is None
    work = Path(tempfile.mkdtemp(prefix="usacq-load-")) if workdir is None else workdir
    link = (
        SlicerLink(port=0) if queue_size is None else SlicerLink(port=0, queue_size=queue_size)
    ).start()
    clients = [Viewer(link.port) for _ in range(viewers)]
    for c in clients:
        c.start()
    if not link.wait_for_clients(viewers, 10.0):
        raise RuntimeError(f"{viewers} viewers did not connect")
    ctx = SweepContext(robot=None, sensor=None)
    host = PluginHost(plugins=[])
    dt = TICK * accel  # simulated seconds per tick
    t_sim = 0.0
    k_pose = k_force = k_frame = 0
    produced = recorded = skipped = 0
    busy = 0.0
    rss: list[float] = []
    rss_first_sweep = None
    per_sweep_peak: list[float] = []
    sweep_peak = 0.0
    sweeps = 0
    start = time.monotonic()
    next_tick = start
    try:
        while t_sim < sim_seconds:
            sweep_end = min(sim_seconds, t_sim + sweep_seconds)
            path = work / f"sweep_{sweeps + 1:03d}.igs.mha"
            rec = _Recorder(path, rig, plan, host, ctx, link, {})
            made = 0
            while t_sim < sweep_end:
                next_tick += TICK
                delay = next_tick - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t_sim = min(sweep_end, t_sim + dt)
                n_pose = int(np.floor(t_sim * POSE_RATE + 1e-9)) + 1
                tp = np.arange(k_pose, n_pose) / POSE_RATE
                k_pose = n_pose
                poses = np.tile(np.eye(4), (len(tp), 1, 1))
                poses[:, 0, 3] = 0.5 + 0.005 * tp  # 5 mm/s along the base's x
                poses[:, 2, 3] = 0.2
                n_force = int(np.floor(t_sim * FORCE_RATE + 1e-9)) + 1
                tf = np.arange(k_force, n_force) / FORCE_RATE
                k_force = n_force
                wrench = np.zeros((len(tf), 6))
                wrench[:, 2] = -5.0 + 0.1 * np.sin(tf)
                n_frame = int(np.floor(t_sim * FRAME_RATE + 1e-9)) + 1
                frames = [
                    replace(images[k % len(images)], timestamp=k / FRAME_RATE, frame_number=k)
                    for k in range(k_frame, n_frame)
                ]
                k_frame = n_frame
                made += len(frames)
                t0 = time.perf_counter()
                rec.feed(PoseBatch(tp, poses), WrenchBatch(tf, wrench), frames)
                busy += time.perf_counter() - t0
                r = _rss_mb()
                rss.append(r)
                sweep_peak = max(sweep_peak, r)
            t0 = time.perf_counter()
            rec.feed(
                PoseBatch(np.zeros(0), np.zeros((0, 4, 4))),
                WrenchBatch(np.zeros(0), np.zeros((0, 6))),
                [],
                final=True,
            )
            count, _, _ = rec.close()
            busy += time.perf_counter() - t0
            seq = read_sequence(path)
            if len(seq.frames) != count or count + rec.skipped != made:
                raise RuntimeError(
                    f"{path}: {len(seq.frames)} frames reloaded, {count} written, "
                    f"{rec.skipped} skipped, {made} produced"
                )
            stamps = np.asarray(seq.timestamps)
            if np.any(np.abs(np.diff(stamps) - 1 / FRAME_RATE) > 1e-6):
                raise RuntimeError(f"{path}: a frame missing between two others")
            del seq
            path.unlink()
            produced += made
            recorded += count
            skipped += rec.skipped
            sweeps += 1
            per_sweep_peak.append(sweep_peak)
            if rss_first_sweep is None:
                rss_first_sweep = rss[-1]
            sweep_peak = 0.0
            if progress:
                print(
                    f"sweep {sweeps}: {count} frames, t = {t_sim:.0f} s simulated, "
                    f"{time.monotonic() - start:.0f} s wall, RSS {rss[-1]:.0f} MB",
                    file=sys.stderr,
                    flush=True,
                )
        wall = time.monotonic() - start
        # every message the link queued must reach every viewer
        deadline = time.monotonic() + 30.0
        expected = recorded  # one IMAGE and one TRANSFORM per recorded frame, per viewer
        while time.monotonic() < deadline and any(
            c.counts.get("Image_Reference", 0) < expected
            or c.counts.get("ProbeToReference", 0) < expected
            for c in clients
        ):
            time.sleep(0.05)
        stats = link.stats()
        lost_live = [
            2 * expected - c.counts.get("Image_Reference", 0) - c.counts.get("ProbeToReference", 0)
            for c in clients
        ]
        rx_lost = [c.client.stats().rx_lost for c in clients]
    finally:
        for c in clients:
            c.stop.set()
        for c in clients:
            c.join(2.0)
            c.client.close()
        link.close()
        if own:
            shutil.rmtree(work, ignore_errors=True)
    base = rss_first_sweep if rss_first_sweep is not None else rss[0]
    return {
        "simulated_s": sim_seconds,
        "accel": accel,
        "wall_s": wall,
        "realtime_factor": sim_seconds / wall,
        "sweeps": sweeps,
        "frames_produced": produced,
        "frames_recorded": recorded,
        "frames_skipped_before_first_pose": skipped,
        "frames_lost": produced - recorded - skipped,
        "poses": k_pose,
        "forces": k_force,
        "viewers": viewers,
        "live_messages_per_viewer": 2 * recorded,
        "live_lost_per_viewer": lost_live,
        "live_dropped": stats.dropped,
        "rx_lost": rx_lost,
        "frame_bytes": frame_bytes,
        "rss_first_sweep_mb": base,
        "rss_peak_mb": max(rss),
        "rss_peak_above_first_sweep_mb": max(rss) - base,
        "rss_growth_first_to_last_sweep_mb": per_sweep_peak[-1] - per_sweep_peak[0],
        "rss_growth_second_half_mb": per_sweep_peak[-1] - per_sweep_peak[len(per_sweep_peak) // 2],
        "recorded_fps_wall": recorded / wall,
        "recorder_capacity_fps": recorded / busy,
        "recorder_capacity_mb_s": recorded * frame_bytes / busy / 1e6,
        "recorder_busy_fraction": busy / wall,
    }


def _table(r: dict[str, Any], cmd: str, load: str) -> str:
    lost_live = max(r["live_lost_per_viewer"]) if r["live_lost_per_viewer"] else 0
    rows = [
        (
            "acquisition",
            f"{r['simulated_s'] / 60:.0f} min simulated in {r['wall_s'] / 60:.1f} min "
            f"(x{r['realtime_factor']:.2f} real time), {r['sweeps']} sweeps",
        ),
        (
            "inputs",
            f"{r['frames_produced']} frames at 40/s, {r['poses']} poses at 100 Hz, "
            f"{r['forces']} F/T samples at 83 Hz",
        ),
        (
            "frames lost in the recording",
            f"{r['frames_lost']} (reloaded and checked; "
            f"{r['frames_skipped_before_first_pose']} before the first pose of a sweep, not a loss)",
        ),
        (
            "live messages lost, per viewer",
            f"{lost_live} of {r['live_messages_per_viewer']} "
            f"({r['viewers']} viewers; link drops {r['live_dropped']}, rx_lost {max(r['rx_lost'])})",
        ),
        (
            "memory",
            f"RSS {r['rss_first_sweep_mb']:.0f} MB after the first sweep, peak "
            f"{r['rss_peak_mb']:.0f} MB (+{r['rss_peak_above_first_sweep_mb']:.0f} MB), growth first "
            f"to last sweep {r['rss_growth_first_to_last_sweep_mb']:+.0f} MB, over the second half "
            f"{r['rss_growth_second_half_mb']:+.0f} MB",
        ),
        (
            "recording throughput",
            f"{r['recorded_fps_wall']:.0f} frames/s sustained; recorder "
            f"capacity {r['recorder_capacity_fps']:.0f} frames/s = "
            f"{r['recorder_capacity_mb_s']:.0f} MB/s of pixels (busy "
            f"{100 * r['recorder_busy_fraction']:.0f} % of the time)",
        ),
    ]
    lines = [
        "# Sustained acquisition load",
        "",
        f"Reproduce: `{cmd}` ({date.today().isoformat()}, {platform.python_version()}, "
        f"{os.cpu_count()} cores, load average {load} before the run; the machine is shared).",
        "",
        "The session's recorder and live output (`benchmarks/load.py`, docstring), fed the",
        "lab's rates on a simulated clock run faster than real time, four Slicer-like viewers",
        "attached over loopback. Targets (issue: 0 messages lost, memory bounded): a loss is",
        "any frame not in the reloaded file or any live message not received by a viewer; the",
        "memory bound is 200 MB above the level after the first sweep, with no growth over",
        "the second half beyond 20 MB. `benchmarks/load.py --queue-size 4` reruns it with the",
        "live output's earlier queue (`load_queue4.json` beside this file).",
        "",
        "| measure | result |",
        "|---|---|",
        *[f"| {a} | {b} |" for a, b in rows],
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="simulated minutes")
    parser.add_argument("--accel", type=float, default=4.0, help="simulated s per wall s")
    parser.add_argument("--sweep-seconds", type=float, default=60.0)
    parser.add_argument(
        "--queue-size", type=int, default=None, help="live output queue (default: the session's)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/load.md")
    args = parser.parse_args(argv)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    r = run(
        args.minutes * 60.0,
        args.accel,
        args.sweep_seconds,
        progress=True,
        queue_size=args.queue_size,
    )
    r["queue_size"] = args.queue_size
    r["load_before"] = load
    r["load_after"] = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(json.dumps(r))
    if args.json is not None:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    cmd = f"python benchmarks/load.py --minutes {args.minutes:g} --accel {args.accel:g}"
    if args.queue_size is not None:
        cmd += f" --queue-size {args.queue_size}"
    args.out.write_text(_table(r, cmd, load))
    ok = r["frames_lost"] == 0 and max(r["live_lost_per_viewer"]) == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
