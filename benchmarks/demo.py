"""The main job's time per step: ``usacq demo`` on the simulated forearm.

Run::

    nice -n 10 python benchmarks/demo.py                 # writes docs/results/demo.md
    python benchmarks/demo.py --quick --no-write         # the short variant, JSON only

Runs the demo in this process (``usacq.demo.run_demo``, the steps ``usacq demo`` runs,
defaults as there) into a temporary folder and measures each step's wall time and CPU
time (``time.process_time``: every thread of the process), the report's, and the whole
run from the first import (the imports are part of what a user waits for). The target:
the whole job within 3 minutes on 2 cores. The machine is shared: the load average before
and after is reported beside the times, and the CPU time, which the other processes on
the machine hardly change, says what the run costs on an idle machine of the same speed.
JSON on stdout; the markdown table in ``docs/results/demo.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

T_START = time.perf_counter()
C_START = time.process_time()

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 180.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the short variant (usacq demo --quick)")
    ap.add_argument("--scene", default="forearm", help="simulated scene (default forearm)")
    ap.add_argument("--no-write", action="store_true", help="JSON only, no docs/results/demo.md")
    ap.add_argument(
        "--out", default=str(ROOT / "docs" / "results" / "demo.md"), help="markdown table path"
    )
    args = ap.parse_args()

    load0 = os.getloadavg()
    from usacq.demo import DemoOptions, run_demo
    from usacq.progress import Progress

    opts = DemoOptions.quick_variant(scene=args.scene) if args.quick else DemoOptions(scene=args.scene)
    with tempfile.TemporaryDirectory() as tmp:
        t_import = time.perf_counter() - T_START
        t0 = time.perf_counter()
        run = run_demo(opts, Path(tmp) / "run_001", Progress(bars=False))
        t_run = time.perf_counter() - t0
        step_total = sum(s.seconds for s in run.steps)
    total = time.perf_counter() - T_START
    cpu_total = time.process_time() - C_START
    load1 = os.getloadavg()
    result = {
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_before": [round(v, 2) for v in load0],
        "load_after": [round(v, 2) for v in load1],
        "command": "python benchmarks/demo.py" + (" --quick" if args.quick else ""),
        "options": {k: getattr(opts, k) for k in opts.__dataclass_fields__},
        "ok": run.ok,
        "steps": [
            {
                "name": s.name,
                "status": s.status,
                "wall_s": round(s.seconds, 2),
                "cpu_s": round(s.cpu_seconds, 2),
                "result": s.error or s.summary,
            }
            for s in run.steps
        ],
        "imports_s": round(t_import, 2),
        "report_s": round(t_run - step_total, 2),
        "total_wall_s": round(total, 2),
        "total_cpu_s": round(cpu_total, 2),
        "target_s": TARGET_S,
        "target_met_wall": total <= TARGET_S,
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        Path(args.out).write_text(_markdown(result))
    return 0 if run.ok else 1


def _markdown(r: dict) -> str:
    lines = [
        "# The main job (`usacq demo`): time per step",
        "",
        f"Run on {r['date']} with `{r['command']}` ({r['machine']}; load average "
        f"{r['load_before'][0]:.1f} before, {r['load_after'][0]:.1f} after: the machine is "
        "shared, so the wall times include waiting for the CPU while the CPU times are what "
        "the run itself used).",
        "",
        f"Options: scene `{r['options']['scene']}`, {r['options']['probe']} probe, seed "
        f"{r['options']['seed']}, {r['options']['protocol']} alignment protocol, "
        f"{r['options']['length'] * 1e3:g} mm sweep at {r['options']['speed'] * 1e3:g} mm/s and "
        f"{r['options']['force']:g} N, {r['options']['spacing'] * 1e3:g} mm voxels. "
        f"Every step succeeded: {'yes' if r['ok'] else 'NO'}.",
        "",
        "| step | status | wall, s | CPU, s | result |",
        "|---|---|---|---|---|",
        f"| imports (Python, numpy, the simulator, normal_align, ...) | - | {r['imports_s']:.1f} | - | - |",
    ]
    for s in r["steps"]:
        lines.append(
            f"| {s['name']} | {s['status']} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | {s['result']} |"
        )
    lines += [
        f"| report (HTML, plots) | - | {r['report_s']:.1f} | - | - |",
        f"| **total** | | **{r['total_wall_s']:.1f}** | **{r['total_cpu_s']:.1f}** | |",
        "",
        f"Target: the whole job within {r['target_s']:.0f} s on 2 cores. Wall time "
        f"{r['total_wall_s']:.0f} s: {'met' if r['target_met_wall'] else 'NOT met'} on this run; "
        f"CPU time {r['total_cpu_s']:.0f} s (the job runs on one core at a time, so on an "
        "idle machine of this speed the wall time is about the CPU time).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
