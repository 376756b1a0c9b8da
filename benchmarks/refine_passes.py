"""What each pass of the precise and thorough protocols leaves, and the centring on the pressure.

Run::

    python benchmarks/refine_passes.py                   # 12 starts per group
    python benchmarks/refine_passes.py --starts 20 --workers 2

Both protocols touch, sweep (the first pass, repeats included), then lift, turn onto the
estimate, read the sensor offset in the air, touch again and sweep +-3 deg (a
refinement; ``thorough`` does it twice), and last move the TCP onto the centre of
pressure (``centre_on_pressure``, ``normal_align.moments`` M7), ``precise`` after a
10 mm lift before its refinement (``centring_lift``).  This benchmark runs them as
shipped and with the centring switched off (``precise, not centred``: the 3 mm lift, the
precise protocol before 2026-12-24; ``thorough, not centred``), after the 3 mm lift
(``precise, centred after 3 mm``) or ungated (``no gate``), from the same random starts
and seeds (sensor calibrated, as a lab runs them), and re-estimates every contact rotation
from the log up to it (``normal_align.estimate.estimate_normal``, the online estimate),
so that each pass's own result is seen, not only the last one:

* the signed error of each pass in its rotation plane (out of plane about ``x_tcp``,
  in plane about ``y_tcp``; positive about the rotation axis), against the ground truth
  at the first contact (the passes pivot about it; the centring moves the TCP after
  them);
* where the passes converge without the centring: the skin normal at the centre of
  pressure at the final pose (the simulator's truth, ``usacq.sim.trials.final_contact``)
  beside the last pass's error against the final truth;
* the normal error at the end (the trial's own: the truth under the final TCP);
* the ratio of a refinement's error to the error of the orientation it touched at
  (the previous pass's): how much of the error a lift-and-touch leaves;
* the force left on the sensor during each offset reading in the air, as the change of
  the compensated force in ``{tcp}`` since the first reading before contact (contact
  that the lift did not break, plus the sensor's drift).

Groups: ``phantoms`` (phantom_0/5/10/15, linear and convex probes), ``forearm`` and
``upper_arm`` (linear probe). ``no gate``: the centring follows every centre of pressure
(``min_centre_shift = 0``), which shows what the gate keeps out: the reading's own error
where the pressure is centred.  Results as JSON on stdout and in ``docs/results/refine_passes.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
from dask_runner import add_cluster_arguments, run_header, run_timed, write_results
from starts import random_starts

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]
#: (row name, protocol, changes): each protocol as shipped and without the centring.
VARIANTS = (
    ("precise", "precise", {}),
    ("precise, not centred", "precise", {"centre_on_pressure": False}),
    ("precise, centred after 3 mm", "precise",
     {"centring_lift": 0.003, "centring_refresh_time": 0.3}),
    ("thorough", "thorough", {}),
    ("thorough, not centred", "thorough", {"centre_on_pressure": False}),
    ("thorough, no gate", "thorough", {"min_centre_shift": 0.0}),
)
PROTOCOL_NAMES = tuple(v[0] for v in VARIANTS)
#: The variants whose passes differ (the others only change what follows the last pass).
PASS_ROWS = ("precise", "precise, not centred", "thorough")
GROUPS = ("phantoms", "forearm", "upper_arm")


def _specs(starts: int) -> list[dict[str, Any]]:
    return [
        {**start, "protocol": name}
        for start in random_starts([(g, starts) for g in GROUPS], 2412, 5000)
        for name, _, _ in VARIANTS
    ]


def _signed(estimate: Any, truth: np.ndarray, n: np.ndarray | None = None) -> float:
    """Signed angle (deg) from the truth to ``n`` (default the estimate's normal) in the
    estimate's rotation plane, positive about its rotation axis."""
    col = 0 if estimate.kind == "out_of_plane" else 1
    axis = estimate.tcp2base[:3, col]
    proj = truth - (truth @ axis) * axis
    proj = proj / np.linalg.norm(proj)
    n = estimate.normal_base if n is None else np.asarray(n, dtype=np.float64)
    return math.degrees(math.atan2(float(np.cross(proj, n) @ axis), float(proj @ n)))


def run_one(d: dict[str, Any]) -> dict[str, Any]:
    """Worker: one trial, every contact rotation re-estimated from the log up to it."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from dataclasses import replace

    from normal_align.estimate import calibrate, estimate_normal
    from normal_align.procedure import PROTOCOLS
    from usacq.sim.trials import TrialSpec, run_trial

    _, proto, changes = next(v for v in VARIANTS if v[0] == d["protocol"])
    spec = TrialSpec(
        sensor_calibration=True,
        scene=d["scene"],
        probe=d["probe"],
        seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG,
        tilt_out=d["tilt_out"] * DEG,
        protocol=PROTOCOLS[proto](**changes),
        offline_methods=(),
        tags={},
    )
    lines: list[str] = []
    try:
        result, outcome = run_trial(spec, on_progress=lines.append, keep_log=True)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return {**d, "error": f"{type(exc).__name__}: {exc}"}
    assert outcome is not None
    log = outcome.log
    truth = np.asarray(log.true_normal_base, dtype=np.float64)
    first = np.array([float(v) for v in log.attributes["true_normal_at_first_contact"].split()])
    cal = calibrate(log, "improved", seed=d["seed"])
    r_s2t = np.asarray(log.sensor2tcp)[:3, :3]
    cop_normal = result.final_contact.get("normal_at_cop_base")
    rotations: list[dict[str, Any]] = []
    readings: list[list[float]] = []
    passes = -1
    for k, rec in enumerate(log.rotations):
        kind = rec.command.kind
        if kind == "static_free_air":
            passes += 1
            r_mat = rec.tcp2base[len(rec.tcp2base) // 2][:3, :3]
            f = (rec.wrench[:, :3].mean(axis=0) - cal.load.offset_sensor) @ r_s2t.T
            readings.append((f - cal.load.weight_base @ r_mat).tolist())
        if kind not in ("out_of_plane", "in_plane"):
            continue
        est = estimate_normal(replace(log, rotations=log.rotations[: k + 1]), "improved",
                              calibration=cal, seed=d["seed"])
        rot = {r.kind: r for r in est.rotations}[kind]
        rotations.append({"kind": kind, "pass": max(passes, 0), "error": _signed(rot, first),
                          "error_final": _signed(rot, truth),
                          "verdict": rot.quality.verdict,
                          "cop_normal": _signed(rot, truth, cop_normal) if cop_normal is not None
                          else None})
    left = [float(np.linalg.norm(np.subtract(r, readings[0]))) for r in readings[1:]]
    centred = None  # the centring's move, from its progress line (0: the TCP stayed)
    for line in lines:
        if "centring on the pressure: TCP moved" in line:
            x, y = (float(v) for v in re.findall(r"[+-]\d+\.\d+", line)[:2])
            centred = math.hypot(x, y)
        elif "centre of pressure" in line and "the TCP stays" in line:
            centred = 0.0
    return {**d, "online": result.online, "rotations": rotations, "readings_tcp": readings,
            "contact_left": left, "final_contact": result.final_contact, "centred_mm": centred,
            "wall_time": result.wall_time}


def _pass_errors(trial: dict[str, Any]) -> dict[tuple[str, int], float]:
    """The last estimate of each kind in each pass (what the pass handed on), deg."""
    out: dict[tuple[str, int], float] = {}
    for r in trial["rotations"]:
        out[(r["kind"], r["pass"])] = r["error"]
    return out


def _mean_or_none(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if len(v) == len(values) and v else None


def summarise(trials: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [t for t in trials if "error" not in t]
    out: dict[str, Any] = {"trials": len(trials), "failed": len(trials) - len(ok), "cells": []}
    for group in GROUPS:
        for proto in PROTOCOL_NAMES:
            sel = [t for t in ok if t["group"] == group and t["protocol"] == proto]
            if not sel:
                continue
            n_pass = 1 + max(max(p for _, p in _pass_errors(t)) for t in sel)
            for kind in ("out_of_plane", "in_plane"):
                for p in range(n_pass):
                    e = [_pass_errors(t).get((kind, p)) for t in sel]
                    prev = [_pass_errors(t).get((kind, p - 1)) for t in sel] if p else e
                    pairs = [(a, b) for a, b in zip(e, prev, strict=True)
                             if a is not None and b is not None]
                    vals = np.array([a for a, _ in pairs])
                    kept = [abs(a) / abs(b) for a, b in pairs if p and abs(b) > 0.2]
                    out["cells"].append({
                        "group": group, "protocol": proto, "kind": kind, "pass": p,
                        "n": len(pairs),
                        "mean_signed": float(vals.mean()) if vals.size else None,
                        "mean_abs": float(np.abs(vals).mean()) if vals.size else None,
                        "sd": float(vals.std(ddof=1)) if vals.size > 1 else None,
                        "left_of_previous_median": float(np.median(kept)) if kept else None,
                        "left_pairs": len(kept),
                    })
            for kind in ("out_of_plane", "in_plane"):
                last = [[r for r in t["rotations"] if r["kind"] == kind][-1] for t in sel]
                pairs = [(r["error_final"], r["cop_normal"]) for r in last
                         if r["cop_normal"] is not None]
                if pairs and all(t["centred_mm"] is None for t in sel):  # no centring
                    e, c = np.array(pairs).T
                    out.setdefault("cop", []).append({
                        "group": group, "protocol": proto, "kind": kind, "n": len(pairs),
                        "final_signed": float(e.mean()), "cop_normal_signed": float(c.mean()),
                        "rms_difference": float(np.sqrt(np.mean((e - c) ** 2))),
                        "cop_mm": float(np.mean([t["final_contact"]["cop_tcp_mm"][
                            1 if kind == "out_of_plane" else 0] for t in sel])),
                        # the skin's radius across the rotation axis (None: flat)
                        "radius_mm": _mean_or_none([t["final_contact"]["skin_radius_mm"][
                            1 if kind == "out_of_plane" else 0] for t in sel]),
                    })
            left = [v for t in sel for v in t["contact_left"]]
            out.setdefault("contact_left", []).append({
                "group": group, "protocol": proto, "readings": len(left),
                "median_n": float(np.median(left)) if left else None,
                "max_n": float(np.max(left)) if left else None,
            })
            shifts = [t["centred_mm"] for t in sel if t["centred_mm"] is not None]
            out.setdefault("normal_error", []).append({
                "group": group, "protocol": proto, "n": len(sel),
                "mean": float(np.mean([t["online"]["e_normal"] for t in sel])),
                "max": float(np.max([t["online"]["e_normal"] for t in sel])),
                "centred_mm": float(np.mean(shifts)) if shifts else None,
                "moved": sum(1 for v in shifts if v > 0),
                "duration": float(np.mean([t["online"]["duration"] for t in sel])),
            })
    return out


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _cen(c: dict[str, Any]) -> str:
    return "-" if c["centred_mm"] is None else f"{c['centred_mm']:.2f}, {c['moved']} of {c['n']}"


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [
        "# Refinement passes and the centring on the pressure (precise, thorough)",
        "",
        f"Run on {res['date']} with `{res['command']}` ({res['machine']}; wall time "
        f"{res['wall_time_s']:.0f} s, {res['workers']} workers). {s['trials']} trials "
        f"({s['failed']} failed): the same random starts (in-plane and out-of-plane offsets "
        "uniform in +-8 deg) and seeds for every variant, the sensor calibrated first. "
        "Every contact rotation is re-estimated from the log up to it; a pass's error is the "
        "last estimate of each rotation kind it handed on (pass 0: the first pass, repeats "
        "included; 1, 2: the refinements), signed about the rotation axis, against the "
        "truth at the first contact (the passes pivot about it).",
        "",
        "`left`: the median over trials of |error of this pass| / |error of the pass before| "
        "(only where the pass before was more than 0.2 deg off: the orientation the probe "
        "touched at), i.e. how much of the error a lift-and-touch leaves. The other variants "
        "only change what follows the last pass (`precise, centred after 3 mm` has the "
        "passes of `precise, not centred`): they are left out here.",
        "",
        "| group | protocol | rotation | pass | trials | mean signed (deg) | sd | mean abs | left |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in s["cells"]:
        if c["protocol"] not in PASS_ROWS:
            continue
        left = "-" if c["left_of_previous_median"] is None else (
            f"{c['left_of_previous_median']:.2f} ({c['left_pairs']})")
        lines.append(
            f"| {c['group']} | {c['protocol']} | {c['kind'].replace('_', '-')} | {c['pass']} | "
            f"{c['n']} | {c['mean_signed']:+.2f} | {_f(c['sd'])} | {_f(c['mean_abs'])} | {left} |"
        )
    lines += [
        "",
        "Normal error at the end (online, deg: the probe axis against the truth under the "
        "final TCP; `centred`: the move onto the centre of pressure, mean |x, y| in mm over "
        "all trials, and in how many the TCP moved):",
        "",
        "| group | protocol | trials | mean | max | centred (mm), moved | time (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in s["normal_error"]:
        lines.append(f"| {c['group']} | {c['protocol']} | {c['n']} | {c['mean']:.2f} | "
                     f"{c['max']:.2f} | {_cen(c)} | {c['duration']:.1f} |")
    lines += [
        "",
        "Where the passes converge without the centring (the variants that do not centre): "
        "the skin normal at the centre of "
        "pressure (the simulator's truth at the final pose: "
        "`usacq.sim.trials.final_contact`) beside the last pass's error, both signed like "
        "the errors and against the truth under the final TCP (deg). `cop`: the centre of "
        "pressure's mean offset on the face across the rotation axis (y for out-of-plane, "
        "x for in-plane), mm; `radius`: the skin's mean radius across that axis under the "
        "TCP (`-`: flat).",
        "",
        "| group | protocol | rotation | trials | last pass, mean signed | normal at the "
        "centre of pressure, mean signed | rms difference | cop (mm) | radius (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in s.get("cop", []):
        lines.append(
            f"| {c['group']} | {c['protocol']} | {c['kind'].replace('_', '-')} | {c['n']} | "
            f"{c['final_signed']:+.2f} | {c['cop_normal_signed']:+.2f} | "
            f"{c['rms_difference']:.2f} | {c['cop_mm']:+.2f} | {_f(c['radius_mm'], 0)} |"
        )
    lines += [
        "",
        "Force left on the sensor during the offset readings in the air before each "
        "refinement: |change of the compensated force in {tcp}| since the first reading "
        "(before any contact), N. Contact the lift did not break shows here (and the "
        "sensor's drift, a few mN).",
        "",
        "| group | protocol | readings | median (N) | max (N) |",
        "|---|---|---|---|---|",
    ]
    for c in s["contact_left"]:
        lines.append(f"| {c['group']} | {c['protocol']} | {c['readings']} | "
                     f"{_f(c['median_n'], 3)} | {_f(c['max_n'], 3)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=12, help="random starts per group")
    add_cluster_arguments(p)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "refine_passes.md"))
    args = p.parse_args(argv)
    if args.starts < 2:
        p.error(f"--starts: expected at least 2, got {args.starts}")
    specs = _specs(args.starts)
    trials, wall = run_timed(run_one, specs, args)
    trials.sort(key=lambda t: (t["group"], t["seed"], t["protocol"]))
    res = {
        **run_header("refine_passes", argv, args.workers, args.scheduler, wall),
        "summary": summarise(trials),
    }
    write_results(args.out, res, trials, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
