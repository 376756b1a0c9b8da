"""Sweeps that keep contact: the force control of a recorded sweep on every scene.

Run::

    python benchmarks/sweeps.py                     # every case, 2 worker processes
    python benchmarks/sweeps.py --scenes forearm,leg --workers 1
    python benchmarks/sweeps.py --quick             # 20 mm sweeps, three scenes

Each case is the real acquisition path on the in-process simulator:
``Session.simulated`` aligns the probe with normal_align (precise protocol, from the
simulator's default start 6 deg / 4 deg off the normal), then records a 50 mm sweep
at 5 mm/s and 5 N, centred on the aligned point, along the scene's sweep direction
(along the limb on limbs), with each force control:

``spring``    the paper's eq. (15): a 500 N/m spring about the position where the
              force settled;
``tracking``  force tracking (the default): the z reference follows the surface;
``normal``    force tracking plus normal tracking.

Stress cases beyond the targets: sweeps *across* the limbs (the surface falls away
and turns by tens of degrees within 50 mm) and the back (the face crosses the shoulder
of the midline groove), and sweeps with a 15 deg in-plane tilt (the path is inclined to
the surface by 15 deg).

Every recorded frame is scored against the simulator's ground truth at the frame's
time: the true contact force (the normal force of the distributed contact), whether
the probe touches at all, and the angle between the probe axis and the local skin
normal under the TCP (for tilted sweeps: its deviation from the requested tilt).
Frames whose image is black (mean < 1 grey level) are counted from the file itself.

Targets (issue "Sweeps that keep contact"): on every scene with force tracking, the
force within +-0.5 N of the setpoint on >= 99 % of frames and 0 frames without contact;
with normal tracking, the probe within 2 deg of the local normal on >= 95 % of frames.

Prints JSON; writes ``docs/results/sweeps.md`` and ``docs/results/sweeps.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = (
    "phantom_0",
    "phantom_5",
    "phantom_10",
    "phantom_15",
    "forearm",
    "upper_arm",
    "leg",
    "lower_back",
)
ACROSS = ("forearm", "upper_arm", "leg", "lower_back")
MODES = ("spring", "tracking", "normal")
FORCE_TOL = 0.5  # N
NORMAL_TOL = 2.0  # deg
TARGET_FORCE_SHARE = 0.99
TARGET_NORMAL_SHARE = 0.95


def cases(scenes: tuple[str, ...], length: float, stress: bool) -> list[dict[str, Any]]:
    """The sweeps to record: every scene x mode, then the stress cases."""
    from usacq.sim.scenes import load_scene

    out = []
    for scene in scenes:
        direction = load_scene(scene).sweep_direction
        for mode in MODES:
            out.append(
                dict(scene=scene, direction=direction, mode=mode, tilt_deg=0.0, tilt_axis="x",
                     length=length, kind="target")
            )
    if stress:
        for scene in (s for s in scenes if s in ACROSS):
            for mode in MODES:
                out.append(
                    dict(scene=scene, direction="y", mode=mode, tilt_deg=0.0, tilt_axis="x",
                         length=length, kind="across the limb or back")
                )
        for scene in (s for s in ("phantom_5", "forearm") if s in scenes):
            for mode in MODES:
                out.append(
                    dict(scene=scene, direction="x", mode=mode, tilt_deg=15.0, tilt_axis="y",
                         length=length, kind="15 deg in-plane tilt")
                )
    return out


def run_case(case: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """Align, record one sweep and score its frames against the ground truth."""
    from usacq.acquisition import Session, SweepConfig
    from usacq.devices.base import DeviceError
    from usacq.io.sequence import read_sequence
    from usacq.sim.history import StateHistory as H

    t_wall = time.perf_counter()
    plan = SweepConfig(
        length=case["length"],
        speed=0.005,
        force=5.0,
        direction=case["direction"],
        force_control="spring" if case["mode"] == "spring" else "tracking",
        normal_tracking=case["mode"] == "normal",
        start="centered",
    )
    error = None
    with tempfile.TemporaryDirectory() as tmp, Session.simulated(
        case["scene"], seed=seed, output_dir=tmp
    ) as s:
        world = s.extras["world"]
        world.history.register(0.0)  # keep the whole ground truth of this run
        s.config.plugin_settings["normal_align"] = {
            "protocol": "precise",
            "tilt_deg": case["tilt_deg"],
            "tilt_axis": case["tilt_axis"],
        }
        path = Path(tmp) / "sweep.igs.mha"
        try:
            s.sweep(plan, output=path)
        except DeviceError as exc:
            error = str(exc)
        expected = int(round(plan.length / plan.speed * s.config.image_source.frame_rate))
        if path.exists():
            seq = read_sequence(path, mmap=False)
            times = np.array([f.timestamp for f in seq.frames])
            black = int(np.sum(seq.images.reshape(len(seq.frames), -1).mean(axis=1) < 1.0))
        else:
            times, black = np.zeros(0), 0
        hist = world.history
        htimes = np.asarray(hist.times)
        steps = np.clip(np.searchsorted(htimes, times), 0, len(htimes) - 1) + hist.first_step
        rows = hist.rows(steps) if times.size else np.zeros((0, 19))
        force = -rows[:, H.WRENCH][:, 2] if times.size else np.zeros(0)
        angle = np.full(times.size, np.nan)
        for i, row in enumerate(rows):
            rot = row[H.ROTATION].reshape(3, 3)
            try:
                n = world.scene.closest_point(
                    row[H.POSITION], row[H.TIME], world.environment.breathing
                )[1]
            except ValueError:  # beyond the modelled skin
                continue
            angle[i] = math.degrees(math.acos(max(-1.0, min(1.0, float(-rot[:, 2] @ n)))))
        normal_err = np.abs(angle - case["tilt_deg"])
        align = s.extras.get("true_normal_base")
    del align
    n = int(times.size)
    lost = max(expected - n, 0)  # frames the sweep should have had but did not record
    in_contact = force > 0.05
    ok_force = np.abs(force - plan.force) <= FORCE_TOL
    ok_normal = normal_err <= NORMAL_TOL
    progress = (times - times[0]) / max(times[-1] - times[0], 1e-9) if n else times
    return {
        **case,
        "frames": n,
        "frames_expected": expected,
        "frames_not_recorded": lost,
        "frames_without_contact": int(np.sum(~in_contact)) + lost,
        "black_frames": black,
        "force_ok_share": float(np.sum(ok_force) / max(n + lost, 1)),
        "force_mean_n": float(np.mean(force)) if n else None,
        "force_min_n": float(np.min(force)) if n else None,
        "force_max_n": float(np.max(force)) if n else None,
        "normal_ok_share": float(np.sum(ok_normal) / max(n + lost, 1)),
        "normal_err_mean_deg": float(np.nanmean(normal_err)) if n else None,
        "normal_err_max_deg": float(np.nanmax(normal_err)) if n else None,
        "error": error,
        "wall_s": time.perf_counter() - t_wall,
        "trace": {
            "progress": progress[::4].round(4).tolist(),
            "force": force[::4].round(3).tolist(),
            "normal_err": np.nan_to_num(normal_err[::4], nan=-1.0).round(3).tolist(),
        },
    }


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _fault(message: str | None) -> str:
    """The reason of a fault, without the pose dump."""
    if not message:
        return ""
    if "surface lost" in message:
        return "surface lost: force tracking's travel limit"
    if "unreachable" in message:
        where = message.rsplit("(at ", 1)
        at = f" at {where[1].split(' ')[0]} of the path" if len(where) == 2 else ""
        return f"path unreachable (joint limits){at}, refused before moving"
    return message[:80]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    target = [r for r in results if r["kind"] == "target"]
    track = [r for r in target if r["mode"] == "tracking"]
    normal = [r for r in target if r["mode"] == "normal"]
    met_force = all(
        r["force_ok_share"] >= TARGET_FORCE_SHARE and r["frames_without_contact"] == 0
        for r in track + normal
    )
    met_normal = all(r["normal_ok_share"] >= TARGET_NORMAL_SHARE for r in normal)
    return {
        "force_target_met": bool(track) and met_force,
        "normal_target_met": bool(normal) and met_normal,
        "worst_force_share_tracking": min((r["force_ok_share"] for r in track), default=None),
        "worst_normal_share_normal": min((r["normal_ok_share"] for r in normal), default=None),
    }


def write_report(results: list[dict[str, Any]], summary: dict[str, Any], argv: list[str],
                 wall: float, out: Path) -> None:
    lines = [
        "# Sweeps that keep contact",
        "",
        f"`python benchmarks/sweeps.py {' '.join(argv)}`".replace(" `", "`"),
        "",
        f"{date.today().isoformat()}, {platform.python_version()}, {wall:.0f} s wall. "
        "Each row: align (normal_align, precise, from 6 / 4 deg off the normal), then a "
        f"{results[0]['length'] * 1000:.0f} mm sweep at 5 mm/s and 5 N centred on the aligned "
        "point, recorded through the session (20 Hz frames), scored at every frame against "
        "the simulator's truth: force = true contact normal force, normal error = angle "
        "between the probe axis and the local skin normal (tilted rows: minus the tilt).",
        "",
        f"Targets (force tracking, every scene): force within +-{FORCE_TOL} N on >= "
        f"{TARGET_FORCE_SHARE:.0%} of frames and 0 frames without contact: "
        f"**{'met' if summary['force_target_met'] else 'NOT met'}** (worst share "
        f"{_fmt(summary['worst_force_share_tracking'], 3)}); with normal tracking, within "
        f"{NORMAL_TOL} deg of the local normal on >= {TARGET_NORMAL_SHARE:.0%} of frames: "
        f"**{'met' if summary['normal_target_met'] else 'NOT met'}** (worst share "
        f"{_fmt(summary['worst_normal_share_normal'], 3)}).",
        "",
    ]
    kinds = []
    for r in results:
        if r["kind"] not in kinds:
            kinds.append(r["kind"])
    for kind in kinds:
        rows = [r for r in results if r["kind"] == kind]
        title = "Along each scene's sweep direction" if kind == "target" else f"Stress: {kind}"
        lines += [
            f"## {title}",
            "",
            "| scene | dir | control | frames | no contact | black | force ok | force min / mean / max (N) "
            f"| normal ok (<= {NORMAL_TOL} deg) | normal err mean / max (deg) | fault |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            fault = _fault(r["error"])
            lines.append(
                f"| {r['scene']} | {r['direction']} | {r['mode']} | {r['frames']} / "
                f"{r['frames_expected']} | {r['frames_without_contact']} | {r['black_frames']} | "
                f"{r['force_ok_share']:.1%} | {_fmt(r['force_min_n'])} / {_fmt(r['force_mean_n'])}"
                f" / {_fmt(r['force_max_n'])} | {r['normal_ok_share']:.1%} | "
                f"{_fmt(r['normal_err_mean_deg'])} / {_fmt(r['normal_err_max_deg'])} | {fault} |"
            )
        lines.append("")
    lines += [
        "![force and normal error along the sweeps](sweeps.png)",
        "",
        "Reading the tables:",
        "",
        "* `spring` is the paper's eq. (15), kept as the alignment's force mode; along a",
        "  surface that stays level it holds the force too, but where the surface falls away",
        "  (across a limb, an inclined path) 10 mm of surface lost removes the whole 5 N.",
        "* The scenes' sweep direction runs along the limb (the spine, the block): a 50 mm",
        "  straight sweep *across* a 70 mm forearm leaves the limb whatever the force control,",
        "  and across the back the 13 mm face crosses the shoulder of the midline groove,",
        "  where the skin normal under the TCP turns faster than a face can follow (stress",
        "  rows). Force tracking follows the surface down until its travel limit (30 mm)",
        "  stops the robot; the frames recorded before a stop are kept.",
        "* Normal tracking corrects the orientation from the lateral force and the centre of",
        "  pressure; its error includes the alignment's own error at the start of the sweep.",
        "",
    ]
    out.write_text("\n".join(lines))


def plot(results: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: list[tuple[str, str]] = []
    for r in results:
        key = (r["scene"], r["kind"])
        if key not in groups:
            groups.append(key)
    fig, axes = plt.subplots(len(groups), 2, figsize=(10, 1.9 * len(groups)), squeeze=False)
    colours = {"spring": "tab:red", "tracking": "tab:blue", "normal": "tab:green"}
    for i, (scene, kind) in enumerate(groups):
        for r in results:
            if (r["scene"], r["kind"]) != (scene, kind):
                continue
            tr = r["trace"]
            x = np.asarray(tr["progress"]) * r["length"] * 1000
            axes[i, 0].plot(x, tr["force"], color=colours[r["mode"]], label=r["mode"], lw=1)
            ne = np.asarray(tr["normal_err"], dtype=float)
            ne[ne < 0] = np.nan
            axes[i, 1].plot(x, ne, color=colours[r["mode"]], lw=1)
        axes[i, 0].axhspan(5 - FORCE_TOL, 5 + FORCE_TOL, color="0.9")
        axes[i, 1].axhspan(0, NORMAL_TOL, color="0.9")
        axes[i, 0].set_ylabel(f"{scene}\n{'' if kind == 'target' else kind}", fontsize=7)
        axes[i, 0].set_ylim(0, 8)
        axes[i, 1].set_ylim(0, max(6.0, axes[i, 1].get_ylim()[1]))
    axes[0, 0].set_title("contact force (N)")
    axes[0, 1].set_title("angle to the local normal (deg)")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    axes[-1, 0].set_xlabel("along the sweep (mm)")
    axes[-1, 1].set_xlabel("along the sweep (mm)")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--quick", action="store_true", help="20 mm sweeps on three scenes")
    ap.add_argument("--no-stress", action="store_true", help="only the target cases")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "sweeps.md"))
    args = ap.parse_args(argv)
    scenes = tuple(s for s in args.scenes.split(",") if s)
    unknown = sorted(set(scenes) - set(SCENES))
    if unknown:
        print(f"sweeps.py: --scenes: unknown {unknown}; known: {', '.join(SCENES)}",
              file=sys.stderr)
        return 2
    length = 0.05
    if args.quick:
        scenes, length = tuple(s for s in ("phantom_5", "forearm", "lower_back")
                               if s in scenes), 0.02
    todo = cases(scenes, length, stress=not args.no_stress)
    from tqdm import tqdm

    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futures = [pool.submit(run_case, c) for c in todo]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="sweeps",
                        file=sys.stderr):
            results.append(fut.result())
    order = {id(c): i for i, c in enumerate(todo)}
    del order
    key = [(c["kind"], c["scene"], c["mode"]) for c in todo]
    results.sort(key=lambda r: key.index((r["kind"], r["scene"], r["mode"])))
    wall = time.perf_counter() - t0
    summary = summarise(results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_report(results, summary, list(argv if argv is not None else sys.argv[1:]), wall, out)
    plot(results, out.with_suffix(".png"))
    public = [{k: v for k, v in r.items() if k != "trace"} for r in results]
    print(json.dumps({"summary": summary, "wall_s": wall, "results": public}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
