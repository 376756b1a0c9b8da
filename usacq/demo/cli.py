"""``usacq demo``: the main job on the simulator, with a report (see :mod:`usacq.demo`)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from typing import Any

__all__ = ["add_parser", "run"]

EXIT_USAGE = 2
EXIT_FAILED = 1
#: Runs the demo's steps in the GUI: ``gui(options, args) -> exit status``.
GuiLauncher = Callable[[Any, argparse.Namespace], int]


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``usacq demo`` on the subparsers of the ``usacq`` command."""
    d = sub.add_parser(
        "demo",
        help="the main job on the simulator: calibrate, align, sweep, compound, evaluate, "
        "register, report",
        description="On a simulated scene (default: the forearm): calibrate the F/T sensor's "
        "mounting from static poses and the probe load in free air, align the probe with the "
        "surface normal (normal_align), sweep and record under force control, compound the "
        "sweep into a volume, evaluate bone visibility "
        "(lambda_c, classical detector), register the bone, and write an HTML report. Every "
        "file goes into a new folder OUT/run_NNN. Progress on stderr; exit 0 only if every "
        "step succeeded (1: a step failed, the report says which; 2: bad options).",
    )
    d.add_argument(
        "--out",
        default="usacq-demo",
        metavar="DIR",
        help="parent folder; each run writes into a new DIR/run_NNN (default %(default)s)",
    )
    d.add_argument(
        "--scene",
        default="forearm",
        help="simulated scene (default %(default)s; phantom_0/5/10/15, forearm, upper_arm, "
        "leg, lower_back)",
    )
    d.add_argument(
        "--probe", choices=["linear", "convex"], default="linear", help="probe (default linear)"
    )
    d.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    d.add_argument(
        "--protocol",
        choices=["fast", "precise", "thorough", "paper"],
        default=None,
        help="alignment protocol (default precise; fast with --quick)",
    )
    d.add_argument(
        "--tilt",
        type=float,
        default=0.0,
        help="tilt from the normal after the alignment, out of the image plane, deg",
    )
    d.add_argument("--length", type=float, default=None, help="sweep length, mm (default 50)")
    d.add_argument("--speed", type=float, default=None, help="sweep speed, mm/s (default 5)")
    d.add_argument("--force", type=float, default=5.0, help="contact force setpoint, N")
    d.add_argument(
        "--spacing", type=float, default=None, help="voxel size of the volume, mm (default 0.3)"
    )
    d.add_argument(
        "--quick",
        action="store_true",
        help="the short variant: 15 mm at 10 mm/s, fast protocol, 0.5 mm voxels",
    )
    d.add_argument(
        "--nominal-mounting",
        action="store_true",
        help="skip the sensor calibration: read the F/T sensor through its nominal mounting, "
        "as an uncalibrated rig does (the alignment's verdict then says why it is not ok)",
    )
    d.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    d.add_argument("--quiet", action="store_true", help="no progress on stderr")
    d.add_argument(
        "--gui",
        action="store_true",
        help="run the same steps visibly in the web GUI (usacq gui)",
    )
    d.add_argument(
        "--port", type=int, default=8080, help="with --gui: the page's port on 127.0.0.1"
    )
    d.add_argument(
        "--no-browser", action="store_true", help="with --gui: do not open a browser"
    )
    d.set_defaults(func=run)
    return d


def _options(args: argparse.Namespace) -> Any:
    from usacq.demo.steps import DemoOptions

    changes: dict[str, Any] = {
        "scene": args.scene,
        "probe": args.probe,
        "seed": args.seed,
        "tilt_deg": args.tilt,
        "force": args.force,
        "sensor_calibration": not args.nominal_mounting,
    }
    if args.protocol:
        changes["protocol"] = args.protocol
    for name, scale in (("length", 1e-3), ("speed", 1e-3), ("spacing", 1e-3)):
        v = getattr(args, name)
        if v is not None:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{name}: expected a positive number, got {v:g}")
            changes[name] = v * scale
    opts = DemoOptions.quick_variant(**changes) if args.quick else DemoOptions(**changes)
    # checked now, before a folder is made or anything moves
    from usacq.acquisition.config import MIN_SWEEP_LENGTH, MIN_SWEEP_SPEED

    if not MIN_SWEEP_LENGTH <= opts.length <= 0.3:
        raise ValueError(
            f"--length: expected {MIN_SWEEP_LENGTH * 1e3:g} <= length <= 300 mm, got "
            f"{opts.length * 1e3:g} (the unit is mm)"
        )
    if not MIN_SWEEP_SPEED <= opts.speed <= 0.05:
        raise ValueError(
            f"--speed: expected {MIN_SWEEP_SPEED * 1e3:g} <= speed <= 50 mm/s, got "
            f"{opts.speed * 1e3:g} (the unit is mm/s)"
        )
    from usacq.acquisition import SweepConfig

    try:
        SweepConfig(opts.length, opts.speed, opts.force)
    except ValueError as exc:
        raise ValueError(str(exc).replace("SweepConfig.force", "--force")) from None
    if not math.isfinite(opts.tilt_deg) or abs(opts.tilt_deg) > 30:
        raise ValueError(f"--tilt: expected -30 <= tilt <= 30 deg, got {opts.tilt_deg:g}")
    return opts


def run(args: argparse.Namespace, gui: GuiLauncher | None = None) -> int:
    """``usacq demo``; ``gui(options, args)`` runs it in the GUI (``--gui``), given by the
    ``usacq`` command line (the GUI sits above the demo's steps)."""
    from usacq.progress import Progress

    progress = Progress(enabled=not args.quiet)
    progress("usacq demo: loading the simulator, normal_align, compounding and bone_eval")
    from usacq.sim.scenes import SceneError, check_scenes

    try:
        check_scenes(args.scene)
    except SceneError as exc:
        print(f"usacq demo: --scene: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        opts = _options(args)
    except ValueError as exc:
        print(f"usacq demo: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.gui:
        if not 0 < args.port < 65536:
            print(f"usacq demo: --port: expected 1..65535, got {args.port}", file=sys.stderr)
            return EXIT_USAGE
        if gui is None:
            print(
                "usacq demo: --gui: the GUI is not available in this installation; run "
                "'usacq demo' without --gui",
                file=sys.stderr,
            )
            return EXIT_USAGE
        return int(gui(opts, args))
    from usacq.demo.steps import new_run_dir, run_demo, summary_dict

    try:
        out = new_run_dir(args.out)
    except OSError as exc:
        print(f"usacq demo: --out {args.out}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    progress(f"writing into {out}")
    t0 = time.perf_counter()
    result = run_demo(opts, out, progress)
    seconds = time.perf_counter() - t0
    if args.json:
        d = summary_dict(result)
        d["seconds"] = seconds
        print(json.dumps(d, indent=2, default=str))
    else:
        good = sum(s.status == "ok" for s in result.steps)
        verdict = "every step succeeded" if result.ok else "NOT every step succeeded"
        print(f"usacq demo: {verdict} ({good}/{len(result.steps)} steps ok) in {seconds:.0f} s")
        for s in result.steps:
            text = s.error if s.status == "failed" else s.summary
            print(f"  {s.name:<10} {s.status:<7} {s.seconds:5.1f} s  {text}")
        print(f"report     {result.files['report']}")
        print(f"reproduce  {opts.command(args.out)}")
    if not result.ok:
        failed = [s for s in result.steps if s.status != "ok"]
        first = next((s for s in failed if s.status == "failed"), failed[0])
        print(
            f"usacq demo: step {first.name} {first.status}: {first.error or first.summary} "
            f"(report: {result.files['report']})",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0
