"""The paper's experiments reproduced on the simulator, and our method against them.

Run::

    python benchmarks/alignment.py                      # every experiment, quick repetitions
    python benchmarks/alignment.py --full               # the paper's repetition counts
    python benchmarks/alignment.py --experiments table1,velocity --reps 2
    python benchmarks/alignment.py --scheduler tcp://host:8786   # on a dask cluster
    python benchmarks/alignment.py --sensor-calibration \
        --out docs/results/alignment_calibrated.md          # the rig's sensor calibrated

Trials run on dask.distributed (a LocalCluster with one single-threaded worker per
core unless ``--scheduler`` names a cluster), seeded, with a progress bar; the
results are printed as JSON and written to ``docs/results/alignment.md`` with
plots under ``docs/results/``.

Experiments (Jiang et al. 2021):

``table1``    Table I: 12 rotation ranges x 5 initial in-plane offsets, 5 deg phantom,
              linear probe, out-of-plane rotation, the paper's protocol.
``fig10``     Fig. 10: alpha_t in {0, 5, 10, 15} x both probes; out-of-plane range
              [-15, 10] deg with theta_in in {-10, -5, 0, 5, 10}; in-plane range
              [-13, 8] deg with theta_out in {-5, 0, 5}.
``velocity``  the velocity study, 0.015 .. 0.075 rad/s.
``invivo``    forearm, upper arm, leg, lower back: random starts, full alignment,
              the paper's protocol, our precise one, and our thorough one from the
              precise trials' starts and seeds.
``ours``      our fast, precise and thorough protocols and the paper's full protocol
              on the phantoms, 40 random starts: accuracy against total alignment time
              (thorough from the precise trials' starts and seeds).

Every recorded rotation is re-estimated offline with every method (Table II on
identical data).

``--sensor-calibration``: each trial first identifies its sensor's mounting and axis
coupling from static poses (``normal_align.sensor_calibration``, what a lab does once per
mounting) and runs with them, for every method alike; the plots and the JSON are named
after ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections import defaultdict
from dataclasses import asdict
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from dask_runner import run_on_dask

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]
#: Our protocols in the tables, in order.
OURS = ("fast", "precise", "thorough")
METHODS = ("paper", "paper-phase", "improved", "reaction-force", "min-force")
#: The error an "ok" vouches for (the improved estimator's ``max_total_std`` is half of it).
VERDICT_BOUND_DEG = 1.0

TABLE1_RANGES = [(-15, 10), (-10, 10), (-5, 10), (-15, 5), (-10, 5), (-5, 5)]
OFFSETS = (-10, -5, 0, 5, 10)
VELOCITIES = (0.015, 0.025, 0.05, 0.075)
REGIONS = ("forearm", "upper_arm", "leg", "lower_back")

PAPER = {
    "table1_out": (2.1, 1.5),
    "fig10": {
        "convex": {"out": (2.7, 1.9), "in": (1.7, 0.9)},
        "linear": {"out": (2.5, 1.3), "in": (1.0, 0.7)},
    },
    "velocity": {0.015: 0.38, 0.025: 0.41, 0.05: 0.94, 0.075: 1.40},
    "invivo": {
        "forearm": (3.7, 2.3),
        "upper_arm": (3.1, 3.2),
        "leg": (2.5, 2.5),
        "lower_back": (2.0, 2.3),
    },
    "table2": {
        "reaction-force": {"convex": (5.8, 7.7), "linear": (11.2, 15.8)},
        "paper": {"convex": (2.7, 1.7), "linear": (2.5, 1.0)},
    },
}


# ----------------------------------------------------------------------------- specs


def _specs(experiments: list[str], reps: int, full: bool) -> list[dict[str, Any]]:
    """Plain-dict trial descriptions (cheap to ship to workers)."""
    out: list[dict[str, Any]] = []
    seed = 0

    def add(same_seed_as: int | None = None, **kw: Any) -> int:
        """Append a trial; ``same_seed_as`` reuses an earlier trial's seed (the same
        simulated sensor and tissue) without moving the seeds of the trials after it."""
        nonlocal seed
        if same_seed_as is not None:
            out.append({"seed": same_seed_as, **kw})
            return same_seed_as
        seed += 1
        out.append({"seed": seed, **kw})
        return seed

    if "table1" in experiments:
        for lo, hi in TABLE1_RANGES:
            for direction in ("forward", "backward"):
                rng = (lo, hi) if direction == "forward" else (hi, lo)
                for th in OFFSETS:
                    add(
                        exp="table1",
                        scene="phantom_5",
                        probe="linear",
                        tilt_in=th,
                        tilt_out=0,
                        protocol="paper",
                        out_range=rng,
                        rotations=["out_of_plane"],
                        tags={"range": f"[{lo}, {hi}]", "direction": direction, "theta_in": th},
                    )
    if "fig10" in experiments:
        n_out, n_in = (6, 5) if full else (max(1, reps), max(1, reps))
        for alpha in (0, 5, 10, 15):
            for probe in ("convex", "linear"):
                for th in OFFSETS:
                    for _ in range(n_out):
                        add(
                            exp="fig10",
                            scene=f"phantom_{alpha}",
                            probe=probe,
                            tilt_in=th,
                            tilt_out=0,
                            protocol="paper",
                            out_range=(-15, 10),
                            rotations=["out_of_plane"],
                            tags={"alpha": alpha, "probe": probe, "part": "out", "theta": th},
                        )
                for th in (-5, 0, 5):
                    for _ in range(n_in):
                        add(
                            exp="fig10",
                            scene=f"phantom_{alpha}",
                            probe=probe,
                            tilt_in=0,
                            tilt_out=th,
                            protocol="paper",
                            in_range=(-13, 8),
                            rotations=["in_plane"],
                            tags={"alpha": alpha, "probe": probe, "part": "in", "theta": th},
                        )
    if "velocity" in experiments:
        for v in VELOCITIES:
            for k in range(max(3, reps * 2)):
                add(
                    exp="velocity",
                    scene="phantom_5",
                    probe="linear",
                    tilt_in=OFFSETS[k % 5],
                    tilt_out=0,
                    protocol="paper",
                    velocity=v,
                    out_range=(-15, 10),
                    rotations=["out_of_plane"],
                    tags={"velocity": v},
                )
    rng = np.random.default_rng(2021)
    if "invivo" in experiments:
        n = 10  # the paper's ten starts per region, in quick mode too (Sec. V-E)
        later: list[dict[str, Any]] = []
        for region in REGIONS:
            for _ in range(n):
                ti, to = rng.uniform(-8, 8, 2)
                for proto in ("paper", "precise"):
                    trial = {
                        "exp": "invivo",
                        "scene": region,
                        "probe": "linear",
                        "tilt_in": float(ti),
                        "tilt_out": float(to),
                        "protocol": proto,
                        "tags": {"region": region},
                    }
                    last = add(**trial)
                later.append({**trial, "protocol": "thorough", "same_seed_as": last})
        # thorough: the precise trials' starts and seeds (a paired comparison), added
        # last so that the seeds of the other trials stay what they were
        for trial in later:
            add(**trial)
    if "ours" in experiments:
        # 40 starts in quick mode too: with 16 (two per phantom and probe) the fast
        # protocol's mean e_out moved by 0.3 deg from one sample of starts to another
        n = max(5, reps)
        ours_later: list[dict[str, Any]] = []
        for alpha in (0, 5, 10, 15):
            for probe in ("linear", "convex"):
                for _ in range(n):
                    ti, to = rng.uniform(-8, 8, 2)
                    for proto in ("paper", "fast", "precise"):
                        trial = {
                            "exp": "ours",
                            "scene": f"phantom_{alpha}",
                            "probe": probe,
                            "tilt_in": float(ti),
                            "tilt_out": float(to),
                            "protocol": proto,
                            "tags": {"alpha": alpha, "probe": probe},
                        }
                        last = add(**trial)
                    ours_later.append({**trial, "protocol": "thorough", "same_seed_as": last})
        for trial in ours_later:
            add(**trial)
    return out


def run_one(d: dict[str, Any]) -> dict[str, Any]:
    """Worker: build the TrialSpec and run it (imports inside: runs in a dask worker)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from normal_align.procedure import PROTOCOLS
    from usacq.sim.trials import TrialSpec, run_trial

    changes: dict[str, Any] = {}
    if "out_range" in d:
        changes["out_of_plane_range"] = tuple(a * DEG for a in d["out_range"])
    if "in_range" in d:
        changes["in_plane_range"] = tuple(a * DEG for a in d["in_range"])
    if "velocity" in d:
        changes["angular_velocity"] = d["velocity"]
    if "rotations" in d:
        changes["rotations"] = tuple(d["rotations"])
    spec = TrialSpec(
        sensor_calibration=bool(d.get("sensor_calibration", False)),
        scene=d["scene"],
        probe=d["probe"],
        seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG,
        tilt_out=d["tilt_out"] * DEG,
        protocol=PROTOCOLS[d["protocol"]](**changes),
        offline_methods=METHODS,
        tags={"exp": d["exp"], "protocol": d["protocol"], **d.get("tags", {})},
    )
    try:
        result, _ = run_trial(spec)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return {"spec": {**d, **spec.tags}, "error": f"{type(exc).__name__}: {exc}"}
    return asdict(result)


def _run_all(specs: list[dict[str, Any]], scheduler: str | None, workers: int) -> list[dict]:
    results = run_on_dask(run_one, specs, scheduler, workers, "trials")
    return results


# ----------------------------------------------------------------------------- summaries


def _ms(values: list[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"mean": float("nan"), "sd": float("nan"), "max": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "sd": float(v.std(ddof=1) if v.size > 1 else 0.0),
        "max": float(v.max()),
        "n": int(v.size),
    }


def _fmt(s: dict[str, float]) -> str:
    if not s or s.get("n", 0) == 0:
        return "-"
    return f"{s['mean']:.2f} +- {s['sd']:.2f}"


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in results if "error" not in r]
    failed = [r for r in results if "error" in r]
    by_exp: dict[str, list[dict]] = defaultdict(list)
    for r in ok:
        by_exp[r["spec"]["exp"]].append(r)
    summary: dict[str, Any] = {
        "trials": len(results),
        "failed": len(failed),
        "failures": [{"spec": f["spec"], "error": f["error"]} for f in failed[:20]],
    }

    def off(rs: list[dict], method: str, key: str) -> dict[str, float]:
        return _ms([r["offline"][method][key] for r in rs])

    if by_exp.get("table1"):
        rs = by_exp["table1"]
        cells: dict[str, Any] = {}
        for rngs in {r["spec"]["range"] for r in rs}:
            for direction in ("forward", "backward"):
                sel = [
                    r
                    for r in rs
                    if r["spec"]["range"] == rngs and r["spec"]["direction"] == direction
                ]
                cells[f"{rngs} {direction}"] = {m: off(sel, m, "e_out") for m in METHODS}
        by_offset = {
            th: {
                m: off([r for r in rs if r["spec"]["theta_in"] == th], m, "e_out") for m in METHODS
            }
            for th in OFFSETS
        }
        summary["table1"] = {
            "cells": cells,
            "by_offset": by_offset,
            "all": {m: off(rs, m, "e_out") for m in METHODS},
        }
    if by_exp.get("fig10"):
        rs = by_exp["fig10"]
        f10: dict[str, Any] = {}
        for probe in ("convex", "linear"):
            for part, key in (("out", "e_out"), ("in", "e_in")):
                sel = [r for r in rs if r["spec"]["probe"] == probe and r["spec"]["part"] == part]
                f10[f"{probe} {part}"] = {
                    "all": {m: off(sel, m, key) for m in METHODS},
                    "by_alpha": {
                        a: {
                            m: off([r for r in sel if r["spec"]["alpha"] == a], m, key)
                            for m in METHODS
                        }
                        for a in (0, 5, 10, 15)
                    },
                }
        summary["fig10"] = f10
    if by_exp.get("velocity"):
        rs = by_exp["velocity"]
        summary["velocity"] = {
            v: {m: off([r for r in rs if r["spec"]["velocity"] == v], m, "e_out") for m in METHODS}
            for v in VELOCITIES
        }
    if by_exp.get("invivo"):
        rs = by_exp["invivo"]
        iv: dict[str, Any] = {}
        for region in REGIONS:
            for proto in ("paper", "precise", "thorough"):
                sel = [
                    r
                    for r in rs
                    if r["spec"]["region"] == region and r["spec"]["protocol"] == proto
                ]
                iv[f"{region} {proto}"] = {
                    "online_out": _ms([r["online"]["e_out"] for r in sel]),
                    "online_in": _ms([r["online"]["e_in"] for r in sel]),
                    "online_normal": _ms([r["online"]["e_normal"] for r in sel]),
                    "duration": _ms([r["online"]["duration"] for r in sel]),
                }
        summary["invivo"] = iv
    if by_exp.get("ours"):
        rs = by_exp["ours"]
        ours: dict[str, Any] = {}
        for proto in ("paper", *OURS):
            for probe in ("linear", "convex", "both"):
                sel = [
                    r
                    for r in rs
                    if r["spec"]["protocol"] == proto
                    and (probe == "both" or r["spec"]["probe"] == probe)
                ]
                ours[f"{proto} {probe}"] = {
                    "online_out": _ms([r["online"]["e_out"] for r in sel]),
                    "online_in": _ms([r["online"]["e_in"] for r in sel]),
                    "online_normal": _ms([r["online"]["e_normal"] for r in sel]),
                    "duration": _ms([r["online"]["duration"] for r in sel]),
                    "repeats": _ms([r["online"]["repeats"] for r in sel]),
                }
        summary["ours"] = ours
    full = [r for r in ok if r["spec"]["exp"] in ("invivo", "ours")]
    if full:
        summary["verdicts"] = {
            proto: _verdicts([r for r in full if r["spec"]["protocol"] == proto])
            for proto in ("paper", *OURS)
        }
    summary["realtime_factor"] = _ms([r["realtime_factor"] for r in ok])
    return summary


def _verdicts(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The final online verdict of whole alignments against their normal error:
    precision = share of "ok" below :data:`VERDICT_BOUND_DEG`, recall = share of the
    alignments below it that were called "ok"."""
    good = [r["online"]["e_normal"] < VERDICT_BOUND_DEG for r in rs]
    called = [r["online"]["verdict"] == "ok" for r in rs]
    tp = sum(g and c for g, c in zip(good, called, strict=True))
    ok_errors = [r["online"]["e_normal"] for r, c in zip(rs, called, strict=True) if c]
    return {
        "trials": len(rs),
        "ok": sum(called),
        "below_bound": sum(good),
        "precision": tp / sum(called) if any(called) else None,
        "recall": tp / sum(good) if any(good) else None,
        "worst_ok_deg": max(ok_errors) if ok_errors else None,
    }


# ----------------------------------------------------------------------------- report


def _plots(results: list[dict[str, Any]], outdir: Path, stem: str = "alignment") -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    ok = [r for r in results if "error" not in r]
    f10 = [r for r in ok if r["spec"]["exp"] == "fig10"]
    if f10:
        fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey=True)
        for i, part in enumerate(("out", "in")):
            for j, probe in enumerate(("convex", "linear")):
                ax = axes[i, j]
                key = "e_out" if part == "out" else "e_in"
                for k, m in enumerate(("paper", "improved", "reaction-force")):
                    for a_i, a in enumerate((0, 5, 10, 15)):
                        v = [
                            r["offline"][m][key]
                            for r in f10
                            if r["spec"]["probe"] == probe
                            and r["spec"]["part"] == part
                            and r["spec"]["alpha"] == a
                        ]
                        x = (
                            a_i
                            + (k - 1) * 0.25
                            + np.random.default_rng(a_i).uniform(-0.05, 0.05, len(v))
                        )
                        ax.plot(
                            x, v, "o", ms=3, alpha=0.6, color=f"C{k}", label=m if a_i == 0 else None
                        )
                        if v:
                            ax.hlines(
                                np.mean(v),
                                a_i + (k - 1) * 0.25 - 0.1,
                                a_i + (k - 1) * 0.25 + 0.1,
                                color=f"C{k}",
                            )
                ax.set_xticks(range(4), [f"alpha_t={a}" for a in (0, 5, 10, 15)])
                ax.set_title(f"{probe} probe, {'out-of-plane' if part == 'out' else 'in-plane'}")
                ax.set_ylabel("error (deg)")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=8)
        fig.suptitle("Fig. 10 on the simulator: per-rotation error, identical data for each method")
        fig.tight_layout()
        p = outdir / f"{stem}_fig10.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p.name)
    vel = [r for r in ok if r["spec"]["exp"] == "velocity"]
    ours = [r for r in ok if r["spec"]["exp"] == "ours"]
    if vel or ours:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        if vel:
            ax = axes[0]
            for k, m in enumerate(("paper", "improved")):
                means = [
                    np.mean([r["offline"][m]["e_out"] for r in vel if r["spec"]["velocity"] == v])
                    for v in VELOCITIES
                ]
                ax.plot(VELOCITIES, means, "o-", color=f"C{k}", label=f"{m} (simulated)")
            ax.plot(
                VELOCITIES,
                [PAPER["velocity"][v] for v in VELOCITIES],
                "k--",
                label="paper (hardware)",
            )
            ax.set_xlabel("angular velocity (rad/s)")
            ax.set_ylabel("out-of-plane error (deg)")
            ax.set_title("velocity study")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        if ours:
            ax = axes[1]
            for k, proto in enumerate(("paper", *OURS)):
                sel = [r for r in ours if r["spec"]["protocol"] == proto]
                ax.plot(
                    [r["online"]["duration"] for r in sel],
                    [r["online"]["e_normal"] for r in sel],
                    "o",
                    ms=4,
                    alpha=0.6,
                    color=f"C{k}",
                    label=f"{proto} protocol",
                )
            ax.axvline(12, color="k", lw=0.8, ls=":")
            ax.set_xlabel("total alignment time, simulated (s)")
            ax.set_ylabel("normal error (deg)")
            ax.set_title("accuracy against time (phantoms, both probes)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = outdir / f"{stem}_speed.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p.name)
    return files


def _opt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    L = [
        "# Alignment on the simulator: the paper's experiments reproduced",
        "",
        f"Run on {result['date']} with `{result['command']}` ({result['machine']}); "
        f"{s['trials']} trials, {s['failed']} failed, {result['wall_time_s']:.0f} s wall time on "
        f"{result['workers']} dask workers. "
        + ("Every trial starts with the sensor calibration (`--sensor-calibration`: the "
           "mounting and axis coupling identified from static poses, "
           "`normal_align.sensor_calibration`), used by every method. "
           if result.get("sensor_calibration") else "")
        + "Simulator with every effect at its default "
        "(docs/simulator.md): distributed elastic-foundation contact with shear stiffness and "
        "friction, F/T noise, vibration, quantisation, offset and drift, 83 Hz sensor with "
        "jitter and 30 ms latency, 100 Hz noisy poses, servo lag. Errors in degrees, mean +- SD. "
        "'paper' is the faithful chain with t_f at the zero of the fitted curve, 'paper-phase' "
        "the literal eq. 14 (phase zero); see docs/normal_align.md.",
        "",
    ]
    if "table1" in s:
        t = s["table1"]
        L += [
            "## Table I: out-of-plane error on the 5 deg phantom (linear probe, paper protocol)",
            "",
            "| range (deg) | direction | paper | improved | reaction-force | min-force |",
            "|---|---|---|---|---|---|",
        ]
        for key in sorted(t["cells"]):
            rngs, direction = key.rsplit(" ", 1)
            c = t["cells"][key]
            L.append(
                f"| {rngs} | {direction} | {_fmt(c['paper'])} | {_fmt(c['improved'])} | "
                f"{_fmt(c['reaction-force'])} | {_fmt(c['min-force'])} |"
            )
        a = t["all"]
        L += [
            f"| all | | **{_fmt(a['paper'])}** | **{_fmt(a['improved'])}** | {_fmt(a['reaction-force'])} | "
            f"{_fmt(a['min-force'])} |",
            "",
            f"Paper (hardware): {PAPER['table1_out'][0]} +- {PAPER['table1_out'][1]} over all 60 runs. "
            f"Literal phase reading on the same data: {_fmt(a['paper-phase'])}.",
            "",
            "By initial in-plane offset theta_in:",
            "",
            "| theta_in (deg) | paper | improved |",
            "|---|---|---|",
        ]
        for th, row in t["by_offset"].items():
            L.append(f"| {th} | {_fmt(row['paper'])} | {_fmt(row['improved'])} |")
        L.append("")
    if "fig10" in s:
        L += [
            "## Fig. 10 and Table II: per-rotation error on the phantoms (paper protocol)",
            "",
            "Each method on identical recorded rotations. Paper's numbers (hardware) beside.",
            "",
            "| probe | rotation | paper (ours) | paper (published) | improved | reaction-force (ours) | reaction-force (published) | min-force |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for key, row in s["fig10"].items():
            probe, part = key.split()
            a = row["all"]
            pub = PAPER["fig10"][probe][part]
            rf = PAPER["table2"]["reaction-force"][probe][0 if part == "out" else 1]
            L.append(
                f"| {probe} | {'out-of-plane' if part == 'out' else 'in-plane'} | {_fmt(a['paper'])} | "
                f"{pub[0]} +- {pub[1]} | {_fmt(a['improved'])} | {_fmt(a['reaction-force'])} | {rf} | "
                f"{_fmt(a['min-force'])} |"
            )
        L += [
            "",
            "By phantom tilt alpha_t (paper / improved):",
            "",
            "| probe | rotation | alpha_t = 0 | 5 | 10 | 15 |",
            "|---|---|---|---|---|---|",
        ]
        for key, row in s["fig10"].items():
            probe, part = key.split()
            cells = [
                f"{_fmt(row['by_alpha'][a]['paper'])} / {_fmt(row['by_alpha'][a]['improved'])}"
                for a in (0, 5, 10, 15)
            ]
            L.append(f"| {probe} | {part} | " + " | ".join(cells) + " |")
        L.append("")
    if "velocity" in s:
        L += [
            "## Velocity study (out-of-plane, 5 deg phantom, linear probe)",
            "",
            "| rad/s | paper (ours) | paper (published) | improved |",
            "|---|---|---|---|",
        ]
        for v, row in s["velocity"].items():
            L.append(
                f"| {v} | {_fmt(row['paper'])} | {PAPER['velocity'][float(v)]} | {_fmt(row['improved'])} |"
            )
        L.append("")
    if "invivo" in s:
        L += [
            "## In-vivo-like regions (linear probe, random starts within +-8 deg, full alignment)",
            "",
            "| region | protocol | e_out | e_in | normal | time (s) | published e_out / e_in |",
            "|---|---|---|---|---|---|---|",
        ]
        for key, row in s["invivo"].items():
            region, proto = key.split()
            pub = PAPER["invivo"][region]
            L.append(
                f"| {region} | {proto} | {_fmt(row['online_out'])} | {_fmt(row['online_in'])} | "
                f"{_fmt(row['online_normal'])} | {_fmt(row['duration'])} | {pub[0]} / {pub[1]} |"
            )
        L.append("")
    if "ours" in s:
        L += [
            "## Our protocols against the paper's (phantoms alpha_t 0..15, random starts within +-8 deg)",
            "",
            "| protocol | probe | e_out | e_in | normal | total time (s) | repeats |",
            "|---|---|---|---|---|---|---|",
        ]
        for key, row in s["ours"].items():
            proto, probe = key.split()
            L.append(
                f"| {proto} | {probe} | {_fmt(row['online_out'])} | {_fmt(row['online_in'])} | "
                f"{_fmt(row['online_normal'])} | {_fmt(row['duration'])} | {_fmt(row['repeats'])} |"
            )
        L.append("")
    if "verdicts" in s:
        L += [
            "## Verdicts of whole alignments (in-vivo-like regions and phantoms above)",
            "",
            f"The final online verdict against the trial's normal error: precision = share of "
            f'"ok" below {VERDICT_BOUND_DEG:g} deg, recall = share of the alignments below '
            f'{VERDICT_BOUND_DEG:g} deg that were called "ok". The paper protocol\'s verdict '
            "is the paper chain's (`normal_align.paper`), ours the improved estimator's: "
            "both rotations \"ok\" and twice their composed uncertainty within 1 deg, "
            "each rotation's error model with the rig's sensor error (nominal mounting or "
            "calibrated), `docs/normal_align.md`, \"The verdict\".",
            "",
            "| protocol | alignments | called ok | below the bound | precision | recall | "
            "worst error called ok (deg) |",
            "|---|---|---|---|---|---|---|",
        ]
        for proto, v in s["verdicts"].items():
            L.append(
                f"| {proto} | {v['trials']} | {v['ok']} | {v['below_bound']} | "
                f"{_opt(v['precision'])} | {_opt(v['recall'])} | {_opt(v['worst_ok_deg'])} |"
            )
        L.append("")
    L += ["## Targets", ""]
    for line in result["targets"]:
        L.append(f"- {line}")
    L += [
        "",
        f"Whole trials (calibration, alignment and online estimation): "
        f"{_fmt(s['realtime_factor'])} x real time per worker.",
        "",
    ]
    for f in result.get("plots", []):
        L += [f"![{f}]({f})", ""]
    if s["failed"]:
        L += (
            ["## Failed trials", ""]
            + [f"- {f['spec']}: {f['error']}" for f in s["failures"]]
            + [""]
        )
    return "\n".join(L)


def targets(s: dict[str, Any], speed: dict[str, float]) -> list[str]:
    out = []

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    if "ours" in s:
        for proto in OURS:
            r = s["ours"][f"{proto} both"]
            eo, ei, d = r["online_out"]["mean"], r["online_in"]["mean"], r["duration"]["mean"]
            # the time target is the fast protocol's (issue 12); the others report it
            timing = (
                f"total time {d:.1f} s (target <= 12: {verdict(d <= 12)})"
                if proto == "fast"
                else f"total time {d:.1f} s"
            )
            out.append(
                f"{proto} protocol on the phantoms: e_out {eo:.2f} deg (target <= 1.0: "
                f"{verdict(eo <= 1.0)}), e_in {ei:.2f} deg (target <= 0.7: {verdict(ei <= 0.7)}), "
                + timing
            )
        p = s["ours"]["paper both"]["online_normal"]["mean"]
        for proto in ("precise", "thorough"):
            q = s["ours"][f"{proto} both"]["online_normal"]["mean"]
            out.append(
                f"{proto} vs paper protocol, normal error {q:.2f} vs {p:.2f} deg "
                f"(target at most half: {verdict(q <= p / 2)})"
            )
    if "fig10" in s:
        for key, row in s["fig10"].items():
            pa, im = row["all"]["paper"]["mean"], row["all"]["improved"]["mean"]
            out.append(
                f"identical data, {key}: improved {im:.2f} vs paper {pa:.2f} deg "
                f"(at most half: {verdict(im <= pa / 2)})"
            )
    if "invivo" in s:
        for proto in ("precise", "thorough"):
            worst = max(s["invivo"][f"{r} {proto}"]["online_normal"]["mean"] for r in REGIONS)
            out.append(
                f"in-vivo-like regions, {proto} protocol: worst mean normal error {worst:.2f} "
                f"deg (target <= 1.5: {verdict(worst <= 1.5)})"
            )
    if "verdicts" in s:
        for proto in OURS:
            v = s["verdicts"].get(proto)
            if v and v["ok"]:
                out.append(
                    f'{proto} protocol, "ok" within {VERDICT_BOUND_DEG:g} deg: precision '
                    f"{v['precision']:.2f} on {v['ok']} alignments called ok (target >= 0.95: "
                    f"{verdict(v['precision'] >= 0.95)}), recall {v['recall']:.2f}"
                )
            elif v:
                out.append(f'{proto} protocol: no alignment called "ok" (of {v["trials"]})')
    rt = speed["realtime_factor"]
    out.append(
        f"simulation speed of the paper's two rotations ({speed['sim_time_s']:.0f} s simulated): "
        f"{rt:.0f}x real time on one core (target >= 20: {verdict(rt >= 20)})"
    )
    return out


def sim_speed() -> dict[str, float]:
    """Simulated / wall time of the paper's two rotations alone (no estimation), one core."""
    from usacq.sim.world import SimWorld

    world = SimWorld.create("phantom_5", "linear", seed=0, tilt_in=-10 * DEG, clearance=0.002)
    t0 = time.perf_counter()
    s0 = world.now()
    world.robot.enter_force_mode(5.0)
    for axis, lo, hi in (("x", -15, 10), ("y", -13, 8)):
        world.robot.rotate(axis, lo * DEG, 0.1)
        world.robot.rotate(axis, (hi - lo) * DEG, 0.025)
        world.robot.rotate(axis, -hi * DEG, 0.1)
        world.robot.drain_poses()
        world.sensor.drain()
    wall = time.perf_counter() - t0
    sim = world.now() - s0
    return {"sim_time_s": sim, "wall_time_s": wall, "realtime_factor": sim / wall}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experiments", default="table1,fig10,velocity,invivo,ours")
    p.add_argument("--reps", type=int, default=1, help="repetitions per cell (quick mode)")
    p.add_argument("--full", action="store_true", help="the paper's repetition counts")
    p.add_argument("--scheduler", default=None, help="dask scheduler address (default: local)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "alignment.md"))
    p.add_argument("--sensor-calibration", action="store_true",
                   help="identify each trial's sensor mounting and coupling first")
    args = p.parse_args(argv)
    experiments = [e.strip() for e in args.experiments.split(",") if e.strip()]
    speed = sim_speed()
    specs = _specs(experiments, args.reps, args.full)
    if args.sensor_calibration:
        specs = [{**d, "sensor_calibration": True} for d in specs]
    t0 = time.perf_counter()
    results = _run_all(specs, args.scheduler, args.workers)
    wall = time.perf_counter() - t0
    summary = summarise(results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "alignment",
        "date": date.today().isoformat(),
        "command": "python benchmarks/alignment.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "workers": args.workers if not args.scheduler else args.scheduler,
        "wall_time_s": wall,
        "sim_speed": speed,
        "summary": summary,
        "targets": targets(summary, speed),
        "sensor_calibration": args.sensor_calibration,
        "plots": _plots(results, out.parent, out.stem),
    }
    out.with_suffix(".json").write_text(
        json.dumps({**result, "trials": results}, indent=1, default=str)
    )
    out.write_text(markdown(result))
    print(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
