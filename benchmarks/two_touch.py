"""Probe: how much of the touch's offset a pass keeps, on both contact simulators, and
whether two touches can measure it.

Run::

    python benchmarks/two_touch.py                      # 16 phantom, 4 per region, 8 per case type
    python benchmarks/two_touch.py --starts 32 --cases 12 --workers 2

The precise protocol touches twice: the first pass starts where the probe first touched
(``A0`` away from the normal), the refinement re-contacts on the first pass's estimate
(``A1``).  The shear the tissue stores at a touch pulls a pass's crossing towards the
orientation it touched at (``docs/normal_align.md``, "Why the second pass"): on our
simulator a pass's error is about ``c = k A``.  Where ``k`` is the same at both touches,
the two touches identify it, ``k = (c0 - c1) / (A0 - A1)``, and the normal with it,
``(c1 - k A1) / (1 - k)`` (all angles about the rotation's axis, from the truth).  That
is an extrapolation from the tissue's own data, not from a constant of our simulator;
this probe measures whether its premise holds before anything is built on it:

* ``usacq.sim``: the precise protocol as shipped, the sensor calibrated first; every
  contact rotation re-estimated from the trial's log (the improved estimator, the
  calibration in force when it was recorded), a pass's estimate its last of each kind;
  the truth the normal at the first contact (on the limbs the pressure may act beside
  the TCP, so the region rows mix the stored shear with the normal at the centre of
  pressure, ``docs/normal_align.md``, "Centring on the pressure").
* ``independent``: ``benchmarks/independent_contact.py``'s distributed contact (another
  physics: non-local compliance, Dahl friction), the same two touches: +-6 deg forth and
  back at 0.15 rad/s from the case's start (2-5 deg off on each axis), then a re-contact
  on that pass's composed normal and +-3 deg forth and back at 0.1 rad/s, the sensor
  calibrated (what is left of its mounting and coupling).

Per source: ``k0`` and ``k1`` (median ``c / A`` of each pass, where the touch was more
than 1 deg / 0.5 deg off), the refinement's mean |error| as shipped, and the two-touch
extrapolation's (``k`` clipped to [0, 0.8], applied where the touches lie 1 deg or more
apart).  JSON on stdout and ``docs/results/two_touch.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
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
from independent_contact import random_case, recontact, simulate_log  # noqa: E402
from starts import random_starts  # noqa: E402

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]
REGIONS = ("forearm", "upper_arm", "leg", "lower_back")
CASE_TYPES = ("plane x linear", "plane x convex", "limb x linear", "limb x convex")
#: The extrapolation's k is clipped to this range, and applied only where the two
#: touches lie at least MIN_SPREAD apart (below it c0 - c1 is the crossings' noise).
K_RANGE = (0.0, 0.8)
MIN_SPREAD = 1.0 * DEG


def _specs(starts: int, per_region: int, cases: int) -> list[dict[str, Any]]:
    groups = [("phantoms", starts)] + [(r, per_region) for r in REGIONS]
    out = [{"source": "usacq.sim", **start} for start in random_starts(groups, 1812, 9000)]
    for case_type in CASE_TYPES:
        for s in range(cases):
            out.append({"source": "independent", "group": case_type, "seed": 300 + s})
    return out


def relative(rec: Any, est: Any, truth: np.ndarray) -> tuple[float, float]:
    """The touch and the estimate of one rotation, rad about its axis, from the truth.

    The commanded pose (where the pass touched, or where its rotation was issued) lies
    ``-start_angle`` from a record that starts at one end of its range, at its first
    pose for one centred on it (``normal_align.procedure.record_rotation``).
    """
    from usacq.io.alignment_log import rotation_angle

    c = rec.command
    angle = rotation_angle(rec.tcp2base, c.axis)
    tol = 0.5 * DEG
    one_sided = float(np.min(angle)) > -tol or float(np.max(angle)) < tol
    first_from_command = c.start_angle if one_sided else 0.0
    nt = rec.tcp2base[0][:3, :3].T @ truth
    # The angle about the axis that turns -z_tcp onto the truth.
    t = math.atan2(nt[1], -nt[2]) if c.axis == "x" else math.atan2(-nt[0], -nt[2])
    return -first_from_command - t, est.angle - t


def _passes(log: Any, truth: np.ndarray) -> list[dict[str, tuple[float, float]]]:
    """Per pass (a new one after each offset reading in the air, i.e. each touch), the
    touch and the last estimate of each rotation kind, from the truth."""
    from normal_align.estimate import calibrate, estimate_rotation, refresh_offset

    cal = calibrate(log, "improved", 0)
    calibrated = log.attributes.get("sensor_calibrated") == "true"
    passes: list[dict[str, tuple[float, float]]] = []
    touch: dict[str, float] = {}
    for rec in log.rotations:
        kind = rec.command.kind
        if kind == "static_free_air":
            cal, _ = refresh_offset(cal, rec, log.sensor2tcp)
            passes.append({})
            touch = {}
        elif kind in ("out_of_plane", "in_plane"):
            if not passes:
                passes.append({})
            est = estimate_rotation(rec, cal, log.sensor2tcp, log.sensor_clock_offset,
                                    "improved", calibrated)
            a, c = relative(rec, est, truth)
            touch.setdefault(kind, a)  # a repeat starts from the estimate, not a touch
            passes[-1][kind] = (touch[kind], c)
    return [p for p in passes if p]


def _run_sim(d: dict[str, Any]) -> dict[str, Any]:
    from normal_align.procedure import PROTOCOLS
    from usacq.sim.trials import TrialSpec, run_trial

    spec = TrialSpec(
        sensor_calibration=True, scene=d["scene"], probe=d["probe"], seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG, tilt_out=d["tilt_out"] * DEG,
        protocol=PROTOCOLS["precise"](), offline_methods=(), tags={},
    )
    _, outcome = run_trial(spec, keep_log=True)
    assert outcome is not None
    log = outcome.log
    return {**d, "passes": _passes(log, np.asarray(log.true_normal_base))}


def _run_independent(d: dict[str, Any]) -> dict[str, Any]:
    first, truth, normal = first_pass_independent(d["group"], d["seed"])
    near = recontact_independent(first, normal, d["seed"])
    second = simulate_log(near, omega=0.1, out_range=(-3 * DEG, 3 * DEG),
                          in_range=(-3 * DEG, 3 * DEG), back_and_forth=True, calibrated=True)
    return {**d, "passes": [_passes(log, truth)[-1] for log in (first.log, second)]}


@dataclass(frozen=True)
class FirstPass:
    """The independent case and its first pass's log (+-6 deg forth and back at
    0.15 rad/s from the case's start, the sensor calibrated)."""

    case: Any
    log: Any


def first_pass_independent(case_type: str, seed: int) -> tuple[FirstPass, np.ndarray, np.ndarray]:
    """The first pass on the independent contact, its truth and its composed normal."""
    from normal_align.estimate import compose_normal, estimate_normal

    case = random_case(case_type, seed)
    wide = (-6 * DEG, 6 * DEG)
    log = simulate_log(case, omega=0.15, out_range=wide, in_range=wide, back_and_forth=True,
                       calibrated=True)
    est = estimate_normal(log, "improved")
    by_kind = {r.kind: r for r in est.rotations}
    normal = compose_normal(by_kind.get("out_of_plane"), by_kind.get("in_plane"), "improved")
    return FirstPass(case, log), np.asarray(log.true_normal_base), normal


def recontact_independent(first: FirstPass, normal: np.ndarray, seed: int) -> Any:
    """The case touched again on the first pass's normal; the in-plane rotation starts
    up to 0.5 deg off the out-of-plane crossing (that pass's own error)."""
    rng = np.random.default_rng([seed, 29])
    return recontact(first.case, normal, float(rng.uniform(-0.5, 0.5)) * DEG)


def run_one(d: dict[str, Any]) -> dict[str, Any]:
    """Worker: one trial (usacq.sim) or one case (independent), its two touches."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return _run_sim(d) if d["source"] == "usacq.sim" else _run_independent(d)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return {**d, "error": f"{type(exc).__name__}: {exc}"}


def extrapolate(a0: float, c0: float, a1: float, c1: float) -> float:
    """The two-touch estimate's error (rad from the truth): ``k`` from the two touches,
    clipped to :data:`K_RANGE`, applied where they lie :data:`MIN_SPREAD` apart."""
    if abs(a0 - a1) < MIN_SPREAD:
        return c1
    k = float(np.clip((c0 - c1) / (a0 - a1), *K_RANGE))
    return (c1 - k * a1) / (1.0 - k)


def summarise(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for source, group in source_groups(trials):
        ok = [t for t in trials if (t["source"], t["group"]) == (source, group)
              and "error" not in t and len(t["passes"]) >= 2]
        k0, k1, shipped, two = [], [], [], []
        for t in ok:
            p0, p1 = t["passes"][0], t["passes"][-1]
            for kind in ("out_of_plane", "in_plane"):
                if kind not in p0 or kind not in p1:
                    continue
                a0, c0 = p0[kind]
                a1, c1 = p1[kind]
                if abs(a0) > 1.0 * DEG:
                    k0.append(c0 / a0)
                if abs(a1) > 0.5 * DEG:
                    k1.append(c1 / a1)
                shipped.append(abs(c1))
                two.append(abs(extrapolate(a0, c0, a1, c1)))
        sh, tw = np.degrees(shipped), np.degrees(two)
        rows.append({
            "source": source, "group": group, "trials": len(ok),
            "failed": sum(1 for t in trials
                          if (t["source"], t["group"]) == (source, group) and "error" in t),
            "rotations": len(shipped),
            "k0_median": float(np.median(k0)) if k0 else None, "k0_n": len(k0),
            "k1_median": float(np.median(k1)) if k1 else None, "k1_n": len(k1),
            "refinement_mean_abs_deg": float(np.mean(sh)) if len(sh) else None,
            "two_touch_mean_abs_deg": float(np.mean(tw)) if len(tw) else None,
            "two_touch_worse": int(np.sum(tw > sh + 0.05)),
        })
    return rows


def fmt(v: Any, nd: int = 2) -> str:
    """A table cell: ``v`` to ``nd`` decimals, ``-`` for None."""
    return "-" if v is None else f"{v:.{nd}f}"


def source_groups(rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The (source, group) pairs of ``rows`` in table order: usacq.sim first, its
    phantoms first, then by name."""
    return sorted({(r["source"], r["group"]) for r in rows},
                  key=lambda k: (k[0] != "usacq.sim", k[1] != "phantoms", k[1]))


def add_start_arguments(p: argparse.ArgumentParser, cases: int) -> None:
    """``--starts``, ``--per-region`` and ``--cases`` (``cases`` their default)."""
    p.add_argument("--starts", type=int, default=16, help="phantom starts (usacq.sim)")
    p.add_argument("--per-region", type=int, default=4, help="starts per limb region")
    p.add_argument("--cases", type=int, default=cases, help="independent cases per case type")


def check_start_arguments(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse a negative count (``p.error``: usage and exit 2)."""
    for name in ("starts", "per_region", "cases"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')}: expected >= 0, got {getattr(args, name)}")


def markdown(res: dict[str, Any]) -> str:
    lines = [
        "# Two touches: how much of the touch's offset a pass keeps",
        "",
        run_sentence(res, f"{res['trials']} trials and cases, {res['failed']} failed")
        + " "
        "A probe, not a method: nothing shipped uses it (`benchmarks/two_touch.py`, "
        "module docstring). Angles about each rotation's axis from the truth: `A` where "
        "the pass touched, `c` its estimate; `k0`, `k1`: median `c / A` of the first pass "
        "and of the refinement (touch more than 1 / 0.5 deg off; n in brackets); "
        "`refinement`: the refinement's mean |c| as shipped; `two touches`: "
        "`(c1 - k A1) / (1 - k)` with `k = (c0 - c1) / (A0 - A1)` clipped to "
        f"[{K_RANGE[0]}, {K_RANGE[1]}] where the touches lie {math.degrees(MIN_SPREAD):.0f} deg "
        "or more apart; `worse`: rotations where it is more than 0.05 deg worse.",
        "",
        "| source | group | trials | rotations | k0 | k1 | refinement (deg) | two touches (deg) | worse |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["summary"]:
        lines.append(
            f"| {r['source']} | {r['group']} | {r['trials']} | {r['rotations']} | "
            f"{fmt(r['k0_median'])} ({r['k0_n']}) | {fmt(r['k1_median'])} ({r['k1_n']}) | "
            f"{fmt(r['refinement_mean_abs_deg'])} | {fmt(r['two_touch_mean_abs_deg'])} | "
            f"{r['two_touch_worse']} |"
        )
    lines += ["", res["reading"], ""]
    return "\n".join(lines)


def reading(rows: list[dict[str, Any]]) -> str:
    """One paragraph that says what the numbers say (computed, not written by hand)."""
    def get(source: str, group: str) -> dict[str, Any] | None:
        return next((r for r in rows if (r["source"], r["group"]) == (source, group)), None)

    ph = get("usacq.sim", "phantoms")
    ind = [r for r in rows if r["source"] == "independent" and r["k1_median"] is not None]
    parts = []
    if ph and ph["k0_median"] is not None and ph["k1_median"] is not None:
        parts.append(
            f"On our phantoms a pass keeps k0 = {ph['k0_median']:.2f} of the first touch's "
            f"offset and k1 = {ph['k1_median']:.2f} of the re-contact's: "
            + ("the same k at both touches, the premise holds"
               if abs(ph["k0_median"] - ph["k1_median"]) < 0.05
               else "not the same k at both touches, so two touches under-measure the "
               "refinement's")
            + f"; the extrapolation moves the refinement's mean |error| from "
            f"{ph['refinement_mean_abs_deg']:.2f} to {ph['two_touch_mean_abs_deg']:.2f} deg."
        )
    if ind:
        k1s = ", ".join(f"{r['group']} {r['k1_median']:.2f}" for r in ind)
        moved = ", ".join(
            f"{r['group']} {r['refinement_mean_abs_deg']:.2f} -> {r['two_touch_mean_abs_deg']:.2f}"
            for r in ind
        )
        parts.append(f"On the independent contact k1 is {k1s}; the extrapolation moves the "
                     f"refinement's mean |error| (deg): {moved}.")
    return " ".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_start_arguments(p, cases=8)
    add_cluster_arguments(p)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "two_touch.md"))
    args = p.parse_args(argv)
    check_start_arguments(p, args)
    trials, wall = run_timed(run_one, _specs(args.starts, args.per_region, args.cases), args)
    rows = summarise(trials)
    res = {
        **run_header("two_touch", argv, args.workers, args.scheduler, wall),
        "trials": len(trials),
        "failed": sum(1 for t in trials if "error" in t),
        "summary": rows,
        "reading": reading(rows),
    }
    write_results(args.out, res, trials, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
