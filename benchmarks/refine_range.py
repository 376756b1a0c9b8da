"""Probe: the refinement's range and speed, on both contact simulators.

Run::

    python benchmarks/refine_range.py                   # 16 phantom, 4 per region, 10 per case type
    python benchmarks/refine_range.py --variants 3@0.1,12@0.2 --workers 2

The precise and thorough protocols re-contact on the first pass's estimate and sweep
``+-refine_range`` forth and back at ``refine_velocity`` (shipped: +-3 deg at 0.1 rad/s).
Each variant ``R@V`` (deg, rad/s) is run on:

* ``usacq.sim``: the precise protocol as shipped but for its refinement, closed loop
  (repeats, centring), the sensor calibrated first; the same starts and seeds for every
  variant; the truth the normal under the final TCP;
* ``independent``: ``benchmarks/independent_contact.py``'s distributed contact (another
  physics), open loop: the first pass of ``benchmarks/two_touch.py`` (+-6 deg at
  0.15 rad/s from the case's start), then one re-contact on its normal swept with the
  variant; the improved estimator's normal of that pass against the truth, and its
  verdict (no repeats: the closed loop would repeat a "repeat" wider).

Per source, group and variant: mean and max normal error, the share of "ok" verdicts and
how many of them were more than 1 deg off, and (usacq.sim) the alignment time.  JSON on
stdout and ``docs/results/refine_range.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its siblings, run from anywhere
from dask_runner import (  # noqa: E402
    add_cluster_arguments,
    run_header,
    run_sentence,
    run_timed,
    write_results,
)
from independent_contact import CASE_TYPES, simulate_log  # noqa: E402
from starts import random_starts  # noqa: E402
from two_touch import (  # noqa: E402
    REGIONS,
    add_start_arguments,
    check_start_arguments,
    first_pass_independent,
    fmt,
    recontact_independent,
    source_groups,
)

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]
SHIPPED = "3@0.1"
DEFAULT_VARIANTS = "3@0.1,6@0.15,12@0.2,15@0.25"
#: The error an "ok" vouches for (deg).
BOUND_DEG = 1.0


def parse_variant(text: str) -> tuple[float, float]:
    """``"R@V"`` -> (half-range deg, rad/s), checked."""
    try:
        r, v = (float(x) for x in text.split("@"))
    except ValueError:
        raise ValueError(f"variant {text!r}: expected RANGE_DEG@RAD_PER_S, e.g. 3@0.1") from None
    if not (0 < r <= 20 and 0 < v <= 0.5):
        raise ValueError(f"variant {text!r}: range in (0, 20] deg and speed in (0, 0.5] rad/s")
    return r, v


def _specs(starts: int, per_region: int, cases: int, variants: list[str]) -> list[dict[str, Any]]:
    groups = [("phantoms", starts)] + [(r, per_region) for r in REGIONS]
    out = [
        {"source": "usacq.sim", **start, "variant": v}
        for start in random_starts(groups, 1912, 12000)
        for v in variants
    ]
    # One independent case runs every variant (its first pass once).
    out += [
        {"source": "independent", "group": ct, "seed": 400 + s, "variants": variants}
        for ct in CASE_TYPES
        for s in range(cases)
    ]
    return out


def _run_sim(d: dict[str, Any]) -> list[dict[str, Any]]:
    from normal_align.procedure import PROTOCOLS
    from usacq.sim.trials import TrialSpec, run_trial

    r, v = parse_variant(d["variant"])
    spec = TrialSpec(
        sensor_calibration=True, scene=d["scene"], probe=d["probe"], seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG, tilt_out=d["tilt_out"] * DEG,
        protocol=PROTOCOLS["precise"](refine_range=r * DEG, refine_velocity=v),
        offline_methods=(), tags={},
    )
    result, _ = run_trial(spec)
    o = result.online
    return [{**d, "error_deg": o["e_normal"], "verdict": o["verdict"], "time_s": o["duration"]}]


def _run_independent(d: dict[str, Any]) -> list[dict[str, Any]]:
    from normal_align.estimate import estimate_normal

    first, _, normal = first_pass_independent(d["group"], d["seed"])
    near = recontact_independent(first, normal, d["seed"])
    rows = []
    for variant in d["variants"]:
        r, v = parse_variant(variant)
        log = simulate_log(near, omega=v, out_range=(-r * DEG, r * DEG),
                           in_range=(-r * DEG, r * DEG), back_and_forth=True, calibrated=True)
        est = estimate_normal(log, "improved")
        rows.append({"source": "independent", "group": d["group"], "seed": d["seed"],
                     "variant": variant, "error_deg": math.degrees(float(est.error)),
                     "verdict": est.verdict, "time_s": None})
    return rows


def run_one(d: dict[str, Any]) -> list[dict[str, Any]]:
    """Worker: one usacq.sim trial, or one independent case with every variant."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return _run_sim(d) if d["source"] == "usacq.sim" else _run_independent(d)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return [{**d, "error": f"{type(exc).__name__}: {exc}"}]


def summarise(rows: list[dict[str, Any]], variants: list[str]) -> list[dict[str, Any]]:
    out = []
    for source, group in source_groups(rows):
        for variant in variants:
            sel = [r for r in rows if (r["source"], r["group"]) == (source, group)
                   and r.get("variant") == variant]
            good = [r for r in sel if "error" not in r]
            e = np.array([r["error_deg"] for r in good])
            ok = np.array([r["verdict"] == "ok" for r in good], dtype=bool)
            times = [r["time_s"] for r in good if r["time_s"] is not None]
            out.append({
                "source": source, "group": group, "variant": variant, "trials": len(good),
                "failed": len(sel) - len(good),
                "mean_deg": float(e.mean()) if e.size else None,
                "max_deg": float(e.max()) if e.size else None,
                "ok": int(ok.sum()),
                "false_ok": int(np.sum(ok & (e >= BOUND_DEG))) if e.size else 0,
                "time_s": float(np.mean(times)) if times else None,
            })
    return out


def markdown(res: dict[str, Any]) -> str:
    lines = [
        "# The refinement's range and speed, on both contact simulators",
        "",
        run_sentence(res, f"{res['trials']} trials and cases, {res['failed']} failed")
        + " A probe: the "
        f"shipped refinement is `{SHIPPED}` (+-3 deg at 0.1 rad/s); `R@V` sweeps +-R deg "
        "forth and back at V rad/s (`benchmarks/refine_range.py`, module docstring: "
        "`usacq.sim` closed loop with the precise protocol, `independent` one re-contact, "
        f"open loop). Normal error in deg; `ok`: alignments called \"ok\" (more than "
        f"{BOUND_DEG:g} deg off in brackets); `time`: the alignment's (simulated) duration.",
        "",
        "| source | group | variant | trials | mean | max | ok (wrong) | time (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["summary"]:
        lines.append(
            f"| {r['source']} | {r['group']} | {r['variant']} | {r['trials']} | "
            f"{fmt(r['mean_deg'])} | {fmt(r['max_deg'])} | {r['ok']} ({r['false_ok']}) | "
            f"{fmt(r['time_s'], 1)} |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_start_arguments(p, cases=10)
    p.add_argument("--variants", default=DEFAULT_VARIANTS,
                   help="comma-separated RANGE_DEG@RAD_PER_S (default %(default)s)")
    add_cluster_arguments(p)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "refine_range.md"))
    args = p.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    try:
        for v in variants:
            parse_variant(v)
    except ValueError as exc:
        p.error(f"--variants: {exc}")
    check_start_arguments(p, args)
    specs = _specs(args.starts, args.per_region, args.cases, variants)
    batches, wall = run_timed(run_one, specs, args)
    rows = [r for batch in batches for r in batch]
    res = {
        **run_header("refine_range", argv, args.workers, args.scheduler, wall),
        "trials": len(specs),
        "failed": sum(1 for r in rows if "error" in r),
        "summary": summarise(rows, variants),
    }
    write_results(args.out, res, rows, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
