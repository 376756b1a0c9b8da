"""The GUI's cost to the acquisition: frame rate and dropped samples with and without a
browser attached.

Run::

    python benchmarks/gui_cost.py                 # writes docs/results/gui.md
    python benchmarks/gui_cost.py --sweeps 1 --no-write

Serves the GUI in this process on the served simulator (``usacq gui --sim phantom_5``:
the simulated robot, F/T sensor and ultrasound machine in their own process, reached over
the network as in the lab), connects, aligns once, then records the same sweep
``--sweeps`` times with no page open, and as many times with a page open in Debian's
chromium (headless, driven by Playwright), which polls the live image, forces, 3D view
and charts as a user's would.  Per sweep:

* the acquisition frame rate: recorded frames over the time between the first and the
  last (the image source's own timestamps);
* gaps in the image source's timestamps: consecutive recorded frames further apart than
  1.5 periods, counted in periods.  The served simulator stamps each frame at its
  nominal time and skips the frames its render workers could not make in time, so these
  are frames never sent, on the server's side (they fall with its load), not frames the
  host dropped;
* what the host dropped, from the devices' own counters over the sweep: images lost
  (invalid, overflowed in the client's buffer, lost on the wire), F/T records lost
  (sequence numbers skipped) and overflowed; every frame and record the clients accept
  is kept for the recording by the GUI's tees;
* the longest gap between two recorded frames.

Then, with the page still open, the longest the host went without a new pose or F/T
record while the GUI compounds and evaluates the last sweep (its worker process), against
as long idle, and every warning the devices report during the run.

JSON on stdout; the markdown table in ``docs/results/gui.md``.  The machine is shared:
the load average is reported beside the numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: Keeps a page open in chromium until killed (its own process, as a user's browser is).
BROWSER = f"""
import sys, time
from playwright.sync_api import sync_playwright
with sync_playwright() as pw:
    b = pw.chromium.launch(executable_path={CHROMIUM!r}, args={CHROMIUM_ARGS!r}, headless=True)
    page = b.new_page(viewport={{"width": 1500, "height": 1250}})
    page.goto(sys.argv[1], timeout=60_000)
    page.get_by_text("B-mode (live)").first.wait_for(timeout=60_000)
    print("open", flush=True)
    while True:
        page.wait_for_timeout(1000)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _counters(acq: Any) -> dict[str, int]:
    def stats(dev: Any) -> Any:
        v = dev.stats
        return v() if callable(v) else v

    feed = acq.feed
    img, ft = stats(feed.images), stats(feed.sensor)
    return {
        "images_received": int(img.received),
        "images_lost": int(img.lost),
        "ft_received": int(ft.received),
        "ft_lost": int(ft.lost),
        "ft_overflow": int(ft.dropped_overflow),
    }


_TICK = os.sysconf("SC_CLK_TCK")


def _process_table() -> tuple[dict[int, list[int]], dict[int, float]]:
    """Every live process's children and CPU seconds (user + system), from /proc."""
    children: dict[int, list[int]] = {}
    cpu: dict[int, float] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            # after the command's closing parenthesis: state, ppid, ..., utime (14), stime (15)
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        pid = int(d.name)
        children.setdefault(int(fields[1]), []).append(pid)
        cpu[pid] = (int(fields[11]) + int(fields[12])) / _TICK
    return children, cpu


def _tree_cpu(root: int, children: dict[int, list[int]], cpu: dict[int, float]) -> float:
    """CPU seconds of process ``root`` and every live descendant."""
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += cpu.get(pid, 0.0)
        todo.extend(children.get(pid, []))
    return total


def _cpu_groups(acq: Any, browser: Any) -> dict[str, float]:
    """CPU seconds so far: the served simulator, the browser, and the GUI (this process
    and its other children: the worker)."""
    table = _process_table()
    proc = acq.served.proc if acq.served else None
    sim = _tree_cpu(proc.pid, *table) if proc is not None else 0.0
    web = _tree_cpu(browser.pid, *table) if browser is not None else 0.0
    return {"simulator": sim, "browser": web, "gui": _tree_cpu(os.getpid(), *table) - sim - web}


def _longest_gap(t: np.ndarray) -> float:
    return float(np.max(np.diff(t))) if len(t) > 1 else float("nan")


def _sweep_numbers(path: Path, before: dict[str, int], after: dict[str, int]) -> dict[str, Any]:
    from usacq.io import read_sequence

    seq = read_sequence(path)
    t = np.array([f.timestamp for f in seq.frames], dtype=np.float64)
    dt = np.diff(t)
    period = float(np.min(dt))  # the source's own period: its shortest step
    missing = int(sum(max(0, round(g / period) - 1) for g in dt if g > 1.5 * period))
    out: dict[str, Any] = {
        "frames": len(t),
        "frame_rate_hz": (len(t) - 1) / float(t[-1] - t[0]),
        "source_period_ms": period * 1e3,
        "frames_missing": missing,
        "longest_frame_gap_ms": _longest_gap(t) * 1e3,
    }
    for key in ("images_lost", "ft_lost", "ft_overflow"):
        out[key] = after[key] - before[key]
    out["ft_received"] = after["ft_received"] - before["ft_received"]
    return out


def _phase(
    acq: Any, label: str, n: int, plan: dict[str, float], log: Any, browser: Any = None
) -> list[dict]:
    rows = []
    for k in range(n):
        stopped_before = acq.safety_stop()
        if stopped_before is not None:  # a watchdog while idle: counted, then reset
            log(f"safety stop before sweep {k + 1}: {stopped_before}")
            acq.reset_safety()
        before = _counters(acq)
        cpu0, t0 = _cpu_groups(acq, browser), time.monotonic()
        acq.state.set_value("error", None)
        why = acq.submit("sweep", **plan)
        if why is not None:
            raise RuntimeError(f"sweep refused: {why}")
        acq.wait()
        if acq.last_sweep is None:
            raise RuntimeError(f"sweep failed: {acq.state.snapshot()['values'].get('error')}")
        after = _counters(acq)
        cpu1, wall = _cpu_groups(acq, browser), time.monotonic() - t0
        row = {"phase": label, "sweep": k + 1, **_sweep_numbers(acq.last_sweep, before, after)}
        for group in cpu1:  # per cent of one core over the sweep
            row[f"cpu_{group}_percent"] = 100.0 * (cpu1[group] - cpu0[group]) / wall
        row["safety_stop_before"] = stopped_before
        row["stopped"] = acq.state.snapshot()["values"].get("error")
        log(json.dumps(row))
        rows.append(row)
    return rows


def _watch(acq: Any, work: Any) -> dict[str, float]:
    """The longest age of the newest pose and F/T record the host saw (ms, sampled every
    10 ms from the feed the page reads) while ``work()`` runs."""
    worst = {"robot": 0.0, "force_sensor": 0.0}
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(0.01):
            status = acq.feed.status()
            for role in worst:
                worst[role] = max(worst[role], status[role].age * 1e3)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        work()
    finally:
        stop.set()
        t.join(2.0)
    return worst


def _starvation(acq: Any, log: Any) -> dict[str, Any]:
    """The host's streams while the page is open: while the GUI compounds and evaluates
    the last sweep (CPU-bound work, in its worker process), then for as long idle."""

    def run(action: str) -> None:
        why = acq.submit(action)
        if why is not None:
            raise RuntimeError(f"{action} refused: {why}")
        acq.wait()

    t0 = time.perf_counter()
    busy = _watch(acq, lambda: (run("compound"), run("evaluate")))
    seconds = time.perf_counter() - t0
    idle = _watch(acq, lambda: time.sleep(seconds))
    out = {"seconds": seconds, "idle_ms": idle, "busy_ms": busy, "stop": acq.safety_stop()}
    log(json.dumps(out))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="phantom_5", help="simulated scene (default phantom_5)")
    ap.add_argument("--sweeps", type=int, default=2, help="sweeps per phase (default 2)")
    ap.add_argument("--length", type=float, default=30.0, help="sweep length, mm (default 30)")
    ap.add_argument("--speed", type=float, default=5.0, help="sweep speed, mm/s (default 5)")
    ap.add_argument("--no-write", action="store_true", help="JSON only, no docs/results/gui.md")
    ap.add_argument(
        "--scene-fps",
        type=int,
        default=None,
        help="frames per second of the page's 3D view (default usacq.gui.page.SCENE_FPS)",
    )
    ap.add_argument(
        "--out", default=str(ROOT / "docs" / "results" / "gui.md"), help="markdown table path"
    )
    args = ap.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"gui_cost: {CHROMIUM} is missing (apt-get install -y chromium)", file=sys.stderr)
        return 2

    from nicegui import app

    from usacq.gui import page, serve

    if args.scene_fps is not None:
        if not 1 <= args.scene_fps <= 60:
            ap.error(f"--scene-fps: expected 1-60, got {args.scene_fps}")
        page.SCENE_FPS = args.scene_fps

    port = _free_port()
    url = f"http://127.0.0.1:{port}/"
    # what the devices report during the run (a robot side that lost our heartbeat...)
    reports: list[str] = []

    class _Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            reports.append(f"{time.strftime('%H:%M:%S')} {record.getMessage()}")

    logging.getLogger("usacq").addHandler(_Keep(logging.WARNING))
    load0 = os.getloadavg()
    rows: list[dict] = []
    starvation: dict[str, Any] = {}
    failure: list[str] = []
    plan = {"length_mm": args.length, "speed_mm_s": args.speed, "force": 5.0}

    def log(message: str) -> None:
        print(f"gui_cost: {message}", file=sys.stderr, flush=True)

    def run(acq: Any) -> None:
        browser = None
        try:
            for action, kw in (("connect", {}), ("align", {"protocol": "fast"})):
                deadline = time.monotonic() + 120
                while (why := acq.submit(action, **kw)) is not None:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{action}: {why}")
                    time.sleep(0.2)
                acq.wait()
                log(f"{action} done")
            if acq.alignment is None:
                raise RuntimeError("the alignment failed")
            rows.extend(_phase(acq, "no browser", args.sweeps, plan, log))
            browser = subprocess.Popen(
                [sys.executable, "-c", BROWSER, url], stdout=subprocess.PIPE, text=True
            )
            assert browser.stdout is not None
            if browser.stdout.readline().strip() != "open":
                raise RuntimeError("the browser did not open the page")
            log("browser attached")
            time.sleep(2.0)
            rows.extend(_phase(acq, "browser attached", args.sweeps, plan, log, browser))
            starvation.update(_starvation(acq, log))
        except Exception as exc:  # noqa: BLE001 - reported, the server still shuts down
            failure.append(f"{type(exc).__name__}: {exc}")
        finally:
            if browser is not None:
                browser.kill()
                browser.wait(10)
            app.shutdown()

    # the server's own messages go to stderr: stdout is the JSON
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(sys.stderr):
        serve(
            args.scene,
            output_dir=Path(tmp) / "rec",
            port=port,
            on_ready=lambda acq: threading.Thread(target=run, args=(acq,), daemon=True).start(),
        )
    load1 = os.getloadavg()
    if failure:
        print(f"gui_cost: {failure[0]}", file=sys.stderr)
        return 1
    summary = {}
    for label in ("no browser", "browser attached"):
        sel = [r for r in rows if r["phase"] == label]
        summary[label] = {
            "frame_rate_hz": float(np.mean([r["frame_rate_hz"] for r in sel])),
            "frames": int(sum(r["frames"] for r in sel)),
            "frames_missing": int(sum(r["frames_missing"] for r in sel)),
            "images_lost": int(sum(r["images_lost"] for r in sel)),
            "ft_lost": int(sum(r["ft_lost"] for r in sel)),
            "ft_overflow": int(sum(r["ft_overflow"] for r in sel)),
            "longest_frame_gap_ms": float(max(r["longest_frame_gap_ms"] for r in sel)),
            "sweeps_stopped": int(sum(r["stopped"] is not None for r in sel)),
            "stops_while_idle": int(sum(r["safety_stop_before"] is not None for r in sel)),
            **{
                f"cpu_{g}_percent": float(np.mean([r[f"cpu_{g}_percent"] for r in sel]))
                for g in ("gui", "simulator", "browser")
            },
        }
    a, b = summary["no browser"], summary["browser attached"]
    result = {
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_before": [round(v, 2) for v in load0],
        "load_after": [round(v, 2) for v in load1],
        "command": "python benchmarks/gui_cost.py"
        + (f" --sweeps {args.sweeps}" if args.sweeps != 2 else "")
        + (f" --scene-fps {args.scene_fps}" if args.scene_fps is not None else ""),
        "scene_fps": page.SCENE_FPS,
        "scene": args.scene,
        "sweep": plan,
        "sweeps": rows,
        "summary": summary,
        "frame_rate_ratio": b["frame_rate_hz"] / a["frame_rate_hz"],
        "starvation": starvation,
        "device_reports": reports,
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        Path(args.out).write_text(_markdown(result))
    return 0


def _markdown(r: dict) -> str:
    s = r["summary"]
    lines = [
        "# The GUI's cost to the acquisition",
        "",
        f"Run on {r['date']} with `{r['command']}` ({r['machine']}; load average "
        f"{r['load_before'][0]:.1f} before, {r['load_after'][0]:.1f} after; the machine is "
        "shared). The GUI served in the acquisition's process on the served simulator "
        f"(`{r['scene']}`: robot, F/T sensor and ultrasound machine in their own process, "
        f"over the network), aligned once, then the same sweep "
        f"({r['sweep']['length_mm']:g} mm at {r['sweep']['speed_mm_s']:g} mm/s, "
        f"{r['sweep']['force']:g} N) recorded with no page open and with a page open in "
        "headless chromium (polling the live image, forces, 3D view and charts; the 3D view "
        f"drawn at {r['scene_fps']} frames/s, `usacq.gui.page.SCENE_FPS`). CPU: user and "
        "system time of each process tree over the sweeps, from /proc.",
        "",
        "| | no browser | browser attached |",
        "|---|---|---|",
    ]
    rows = [
        ("acquisition frame rate, Hz (mean over sweeps)", "frame_rate_hz", "{:.1f}"),
        ("frames recorded", "frames", "{}"),
        ("frames the source skipped (timestamp gaps > 1.5 periods)", "frames_missing", "{}"),
        ("images dropped by the host (invalid, overflow, wire)", "images_lost", "{}"),
        ("F/T records dropped by the host (sequence skipped)", "ft_lost", "{}"),
        ("F/T records overflowed on the host", "ft_overflow", "{}"),
        ("longest gap between recorded frames, ms", "longest_frame_gap_ms", "{:.0f}"),
        ("sweeps ended by a safety stop", "sweeps_stopped", "{}"),
        ("safety stops while idle before a sweep", "stops_while_idle", "{}"),
        ("CPU of the GUI process and its worker, % of a core", "cpu_gui_percent", "{:.0f}"),
        ("CPU of the served simulator and its renderer, % of a core", "cpu_simulator_percent",
         "{:.0f}"),
        ("CPU of the browser, % of a core", "cpu_browser_percent", "{:.0f}"),
    ]
    for title, key, fmt in rows:
        lines.append(
            f"| {title} | {fmt.format(s['no browser'][key])} | "
            f"{fmt.format(s['browser attached'][key])} |"
        )
    st = r["starvation"]
    lines += [
        "",
        f"Frame rate with a browser attached / without: {r['frame_rate_ratio']:.2f}.",
        "",
        "The acquisition's streams while the GUI computes (the page open): the longest "
        "time the host went without a new pose or F/T record, sampled every 10 ms from the "
        "live feed, while the GUI compounded and evaluated the last sweep "
        f"({st['seconds']:.1f} s, in its worker process, `usacq.gui.worker`) and for as "
        "long idle. The served simulator sends poses at 100 Hz and F/T records at about 84 Hz "
        "(10 and 12 ms apart); the lab's watchdogs stop the robot after 50 ms.",
        "",
        "| | idle | compounding and evaluating |",
        "|---|---|---|",
        f"| longest without a new pose, ms | {st['idle_ms']['robot']:.0f} | "
        f"{st['busy_ms']['robot']:.0f} |",
        f"| longest without a new F/T record, ms | {st['idle_ms']['force_sensor']:.0f} | "
        f"{st['busy_ms']['force_sensor']:.0f} |",
        "",
        f"Safety stop after this phase: {st['stop'] or 'none'} (the served simulator's "
        "watchdogs allow 1 s, `docs/gui.md`). Where the idle column is as long as the busy "
        "one, the shared host's load, not the GUI's work, made the gaps.",
        "",
        "Reported by the devices during the run (warnings and errors): "
        + ("; ".join(f"`{m}`" for m in r.get("device_reports", [])) or "none")
        + ".",
        "",
        "Per sweep:",
        "",
        "| phase | sweep | frames | frame rate, Hz | source skipped | images dropped | "
        "F/T dropped | longest frame gap, ms | ended by |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for w in r["sweeps"]:
        lines.append(
            f"| {w['phase']} | {w['sweep']} | {w['frames']} | {w['frame_rate_hz']:.1f} | "
            f"{w['frames_missing']} | {w['images_lost']} | {w['ft_lost']} | "
            f"{w['longest_frame_gap_ms']:.0f} | {w['stopped'] or 'its end'} |"
        )
    lines += [
        "",
        "The frame rate is the simulated ultrasound machine's (nominally 20 Hz), rendered "
        "in the served simulator's worker processes on the same two cores as the GUI, the "
        "browser and everything else on the host, so it falls with the load and its "
        "skipped frames are the server's: a lower rate with the page open is chromium "
        "taking CPU from those render workers (a lab's ultrasound machine renders on its "
        "own hardware). What the GUI costs the acquisition itself is what the host drops "
        "(the counters above: frames and records the clients accepted are all recorded; "
        "the page reads only the snapshots the device tees publish, `docs/gui.md`).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
