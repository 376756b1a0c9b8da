"""What limits the Fig. 10 rotations: the sensor, or the contact itself?

Run::

    python benchmarks/fig10_limits.py            # the alignment benchmark's Fig. 10 trials
    python benchmarks/fig10_limits.py --workers 2

The alignment benchmark's Fig. 10 experiment (``benchmarks/alignment.py``: the paper's
protocol, one rotation per trial, one way, phantoms alpha_t 0-15 deg, both probes, the
same starts and seeds) is run here three times, and each log estimated by the paper's
chain and by the improved estimator (``usacq.sim.trials.run_trial``'s offline re-estimates,
identical data for both):

* ``nominal``: every effect at its default, the sensor read through its nominal mounting
  (``docs/results/alignment.md``);
* ``calibrated``: the same, the sensor's mounting and coupling identified first
  (``docs/results/alignment_calibrated.md``);
* ``perfect sensor``: every effect of the sensor off (noise, vibration, quantisation,
  saturation, offset and drift, jitter, clock rate, latency, mounting error, axis
  coupling), the contact, the arm and the poses as in the others.

With a perfect sensor what is left of each estimator's error is the contact's (friction,
the shear a touch stores, the tissue's damping and the sweep's speed) and the estimator's
model of it: no treatment of the sensor's errors can take an estimator below that.  Mean
|error| in the rotation's plane, deg, per row, and the ratio improved / paper (the issue's
target: at most 0.5 on every row).  JSON on stdout and ``docs/results/fig10_limits.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from dask_runner import add_cluster_arguments, run_header, run_timed, write_results

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]
CONDITIONS = ("nominal", "calibrated", "perfect sensor")
METHODS = ("paper", "improved")
ROWS = (("convex", "out"), ("convex", "in"), ("linear", "out"), ("linear", "in"))
#: Every effect of the F/T sensor, switched off for ``perfect sensor``.
SENSOR_OFF = {
    "ft_noise_force": 0.0,
    "ft_noise_torque": 0.0,
    "ft_quantisation": False,
    "ft_saturation": False,
    "ft_offset": False,
    "ft_drift": 0.0,
    "ft_vibration": 0.0,
    "ft_jitter": 0.0,
    "ft_rate_error": 0.0,
    "latency": 0.0,
    "ft_mount_error": 0.0,
    "ft_crosstalk": 0.0,
}


def _specs(reps: int) -> list[dict[str, Any]]:
    from alignment import _specs as alignment_specs

    # every experiment's specs, so that the Fig. 10 trials get the seeds they have there
    every = ["table1", "fig10", "velocity", "invivo", "ours"]
    base = [d for d in alignment_specs(every, reps, False) if d["exp"] == "fig10"]
    return [{**d, "condition": c} for c in CONDITIONS for d in base]


def run_one(d: dict[str, Any]) -> dict[str, Any]:
    """Worker: one Fig. 10 trial under its condition, estimated offline by both methods."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from normal_align.procedure import PROTOCOLS
    from usacq.sim.effects import SimEffects
    from usacq.sim.trials import TrialSpec, run_trial

    changes: dict[str, Any] = {"rotations": tuple(d["rotations"])}
    if "out_range" in d:
        changes["out_of_plane_range"] = tuple(a * DEG for a in d["out_range"])
    if "in_range" in d:
        changes["in_plane_range"] = tuple(a * DEG for a in d["in_range"])
    effects = replace(SimEffects(), **SENSOR_OFF) if d["condition"] == "perfect sensor" else None
    spec = TrialSpec(
        sensor_calibration=d["condition"] == "calibrated",
        scene=d["scene"], probe=d["probe"], seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG, tilt_out=d["tilt_out"] * DEG,
        protocol=PROTOCOLS[d["protocol"]](**changes), effects=effects,
        offline_methods=METHODS, tags={},
    )
    try:
        result, _ = run_trial(spec)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return {**d, "error": f"{type(exc).__name__}: {exc}"}
    key = "e_out" if d["tags"]["part"] == "out" else "e_in"
    return {**d, "errors": {m: result.offline[m][key] for m in METHODS}}


def summarise(trials: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for cond in CONDITIONS:
        for probe, part in ROWS:
            sel = [t for t in trials if "error" not in t and t["condition"] == cond
                   and t["probe"] == probe and t["tags"]["part"] == part]
            if not sel:
                continue
            means = {m: float(np.mean([abs(t["errors"][m]) for t in sel])) for m in METHODS}
            out[f"{cond}|{probe} {part}"] = {
                "trials": len(sel),
                **{f"{m}_mean_abs_deg": v for m, v in means.items()},
                "ratio": means["improved"] / means["paper"] if means["paper"] > 0 else None,
            }
    return out


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [
        "# Fig. 10 rotations: the sensor's share of the error and the contact's",
        "",
        f"Run on {res['date']} with `{res['command'].strip()}` ({res['machine']}; "
        f"{res['trials']} trials, {res['failed']} failed, {res['wall_time_s']:.0f} s wall "
        f"time on {res['workers']} workers). The alignment benchmark's Fig. 10 trials (the "
        "paper's protocol, one rotation one way per trial, phantoms alpha_t 0-15 deg, the "
        "same starts and seeds), each log estimated by both methods (identical data); "
        "`perfect sensor`: every effect of the F/T sensor off (noise, vibration, "
        "quantisation, offset, drift, jitter, latency, mounting error, coupling), the "
        "contact and the arm as simulated (`benchmarks/fig10_limits.py`).",
        "",
        "Mean |error| in the rotation's plane (deg) and improved / paper (target: at most "
        "0.5 on every row).",
        "",
        "| row | " + " | ".join(f"{c}: paper / improved (ratio)" for c in CONDITIONS) + " |",
        "|---|" + "---|" * len(CONDITIONS),
    ]
    for probe, part in ROWS:
        cells = []
        for cond in CONDITIONS:
            r = s.get(f"{cond}|{probe} {part}")
            cells.append("-" if r is None else
                         f"{r['paper_mean_abs_deg']:.2f} / {r['improved_mean_abs_deg']:.2f} "
                         f"({r['ratio']:.2f})")
        lines.append(f"| {probe} {part} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=1, help="repetitions per cell (as alignment.py)")
    add_cluster_arguments(p)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "fig10_limits.md"))
    args = p.parse_args(argv)
    specs = _specs(args.reps)
    trials, wall = run_timed(run_one, specs, args)
    res = {
        **run_header("fig10_limits", argv, args.workers, args.scheduler, wall),
        "trials": len(trials),
        "failed": sum(1 for t in trials if "error" in t),
        "summary": summarise(trials),
    }
    write_results(args.out, res, trials, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
