"""Estimator benchmark: speed per rotation, LSQ vs PSO calibration, accuracy vs noise,
and accuracy on an independent contact simulator.

Run::

    python benchmarks/estimator.py [--seeds 8] [--out docs/results/estimator.md]
    python benchmarks/estimator.py --independent 8   # only the independent section

Prints JSON to stdout and writes a markdown table. Logs are synthesised from the
paper's force model (``usacq.sim.analytic``), seeded, so the run is reproducible;
timings are medians over repeats and are also given as ratios to the paper's chain
measured in the same process (the machines are shared and noisy).

``--independent N`` runs N seeded cases of each case type (plane / limb x linear /
convex face) on ``benchmarks/independent_contact.py``, a distributed-contact simulator
that shares no code and no force model with the estimators or ``usacq.sim``, and
rewrites only that section of the results file (the other sections are kept, and a
run without it keeps that section).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from normal_align.calibration import calibration_data, identify_load_lstsq, identify_load_pso
from normal_align.estimate import (
    METHODS,
    Calibration,
    calibrate,
    compose_normal,
    estimate_rotation,
    partial_normal_error,
    pso_stalled,
)
from normal_align.result import NormalEstimate
from usacq.geometry import angle_between
from usacq.io.alignment_log import AlignmentLog
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

DEG = math.pi / 180
#: Heading of the section ``--independent`` writes into the same file.
INDEPENDENT_MARK = "## Independent ground truth"
#: Half range of the refinement passes the independent benchmark replays (the precise and
#: thorough protocols' ``refine_range``), deg.
REFINE_RANGE_DEG = 3.0

#: The verdict's error bound (rad): "ok" should mean an error below it.
VERDICT_BOUND = 1.0 * DEG
NOISE_LEVELS = (0.02, 0.05, 0.1, 0.2)
THETA_IN = (-10, -5, 0, 5, 10)


def _timeit(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def speed(repeats: int) -> dict[str, object]:
    log = synthesize_log(SyntheticLogConfig(latency=0.05), seed=0)
    rec = log.rotation("out_of_plane")
    out: dict[str, object] = {"samples_per_rotation": int(rec.wrench.shape[0])}
    cals = {m: calibrate(log, "improved" if m == "improved" else "lstsq") for m in METHODS}
    per_method = {}
    for m in METHODS:
        per_method[m] = _timeit(
            lambda m=m: estimate_rotation(rec, cals[m], log.sensor2tcp, log.sensor_clock_offset, m),
            repeats,
        )
    out["seconds_per_rotation"] = per_method
    out["ratio_to_paper"] = {m: per_method[m] / per_method["paper"] for m in METHODS}
    out["targets_s"] = {"improved": 0.020, "paper": 0.200}
    # Calibration: least squares vs PSO on the same free-air data.
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    data = calibration_data(free, log.sensor_clock_offset)
    t0 = time.perf_counter()
    lsq = identify_load_lstsq(data.tcp2base, data.forces_sensor, log.sensor2tcp)
    t_lsq = time.perf_counter() - t0
    t0 = time.perf_counter()
    pso = identify_load_pso(data.tcp2base, data.forces_sensor, log.sensor2tcp, seed=0)
    t_pso = time.perf_counter() - t0
    out["calibration"] = {
        "samples": int(data.forces_sensor.shape[0]),
        "lstsq": {"seconds": t_lsq, "fitness_N": lsq.fitness, "rms_N": lsq.rms},
        "pso": {
            "seconds": t_pso,
            "fitness_N": pso.fitness,
            "rms_N": pso.rms,
            "iterations": pso.iterations,
        },
        "time_ratio_pso_to_lstsq": t_pso / t_lsq,
        "weight_error_N": {
            "lstsq": float(np.linalg.norm(lsq.load.weight_base - np.array([0, 0, -3.05]))),
            "pso": float(np.linalg.norm(pso.load.weight_base - np.array([0, 0, -3.05]))),
        },
    }
    out["pso_stalls"] = pso_stalls()
    return out


def pso_stalls(seeds: int = 20) -> dict[str, object]:
    """The paper's PSO from ``seeds`` seeds on one simulated free-air calibration (the
    alignment benchmark's trial whose swarm stalled): runs that end above the stall
    limit of ``normal_align.estimate.pso_stalled``, and
    calibrations (``calibrate``, which reruns a stalled swarm from the next seed) that
    still fail."""
    from normal_align.procedure import calibrate_in_free_air
    from usacq.sim.world import SimWorld

    world = SimWorld.create(
        "phantom_5",
        "linear",
        seed=234,
        tilt_in=-7.4737 * DEG,
        tilt_out=3.7849 * DEG,
        clearance=0.03,
    )
    _, records = calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange, 0.0
    )
    log = AlignmentLog(world.probe, world.sensor2tcp, world.tcp2flange, tuple(records), 0.0)
    data = calibration_data(list(records))
    lsq = identify_load_lstsq(data.tcp2base, data.forces_sensor, log.sensor2tcp)
    fits, failed = [], 0
    for k in tqdm(range(seeds), desc="PSO seeds", file=sys.stderr):
        fits.append(
            identify_load_pso(data.tcp2base, data.forces_sensor, log.sensor2tcp, seed=k).fitness
        )
        try:
            calibrate(log, "paper", seed=k, load_identification="pso")
        except ValueError:
            failed += 1
    return {
        "seeds": seeds,
        "lstsq_fitness_N": lsq.fitness,
        "stalled_runs": int(sum(pso_stalled(f, lsq.fitness) for f in fits)),
        "worst_fitness_N": float(max(fits)),
        "calibrations_failed": failed,
    }


def accuracy(seeds: int) -> dict[str, object]:
    cases = [
        (noise, th, s)
        for noise in NOISE_LEVELS
        for th in THETA_IN[: max(1, seeds // 2)]
        for s in range(2)
    ]
    errors: dict[str, dict[float, dict[str, list[float]]]] = {
        m: {n: {"out": [], "in": [], "total": [], "repeat": []} for n in NOISE_LEVELS}
        for m in METHODS
    }
    for k, (noise, theta_in, s) in enumerate(tqdm(cases, desc="accuracy", file=sys.stderr)):
        cfg = SyntheticLogConfig(
            noise_std=noise,
            theta_in=theta_in * DEG,
            latency=0.05,
            theta_out_residual=(s - 0.5) * 2 * DEG,
        )
        log = synthesize_log(cfg, seed=1000 + k)
        cal_improved = calibrate(log, "improved")
        cal_paper = calibrate(log, "paper", seed=k)
        cal_lsq = calibrate(log, "lstsq")
        for m in METHODS:
            cal: Calibration = {
                "improved": cal_improved,
                "paper": cal_paper,
                "paper-phase": cal_paper,
            }.get(m, cal_lsq)
            e_o, e_i = (
                estimate_rotation(log.rotation(k), cal, log.sensor2tcp, log.sensor_clock_offset, m)
                for k in ("out_of_plane", "in_plane")
            )
            n = compose_normal(e_o, e_i, m)
            assert log.true_normal_base is not None
            bucket = errors[m][noise]
            bucket["out"].append(partial_normal_error(e_o, log.true_normal_base) / DEG)
            bucket["in"].append(partial_normal_error(e_i, log.true_normal_base) / DEG)
            bucket["total"].append(float(angle_between(n, log.true_normal_base)) / DEG)
            bucket["repeat"].append(
                float(e_o.quality.verdict == "repeat" or e_i.quality.verdict == "repeat")
            )
    summary: dict[str, object] = {}
    for m in METHODS:
        summary[m] = {
            str(n): {
                key: {"mean": float(np.mean(v)), "sd": float(np.std(v)), "max": float(np.max(v))}
                for key, v in errors[m][n].items()
                if key != "repeat"
            }
            | {
                "repeat_fraction": float(np.mean(errors[m][n]["repeat"])),
                "runs": len(errors[m][n]["out"]),
            }
            for n in NOISE_LEVELS
        }
    return summary


def _calibration_row(name: str, r: dict, weight_error: float) -> str:
    return (
        f"| {name} | {r['seconds']:.4f} | {r['fitness_N']:.5f} | {r['rms_N']:.5f} | "
        f"{weight_error:.4f} |"
    )


def _stat(row: dict, key: str) -> str:
    s = row[key]
    return f"{s['mean']:.2f} +- {s['sd']:.2f} ({s['max']:.2f})"


def markdown(result: dict) -> str:
    sp = result["speed"]
    lines = [
        "# Estimator benchmark",
        "",
        f"Run on {result['date']} with `python benchmarks/estimator.py --seeds {result['seeds']}` "
        f"({result['machine']}). Synthetic logs from the paper's force model "
        "(`usacq.sim.analytic`): 5 deg phantom, linear probe, 5 N, 0.025 rad/s, out-of-plane "
        "[-15, 10] deg at theta_in in {-10, -5, ...} deg, in-plane [-13, 8] deg starting "
        "+-1 deg off N_o, force stream 50 ms behind the poses.",
        "",
        "## Speed per rotation",
        "",
        f"{sp['samples_per_rotation']} force samples per rotation; median of repeats (wall "
        f"time, one BLAS thread); load average {result.get('load_at_speed', '?')} when it "
        "started.",
        "",
        "| method | ms per rotation | ratio to paper | target |",
        "|---|---|---|---|",
    ]
    for m in METHODS:
        tgt = sp["targets_s"].get(m)
        lines.append(
            f"| {m} | {sp['seconds_per_rotation'][m] * 1e3:.2f} | {sp['ratio_to_paper'][m]:.3f} | "
            + (f"<= {tgt * 1e3:.0f} ms" if tgt else "")
            + " |"
        )
    c = sp["calibration"]
    lines += [
        "",
        "## Load identification: least squares vs PSO (eq. 16/17)",
        "",
        f"{c['samples']} free-air samples.",
        "",
        "| method | seconds | eq. 17 fitness (N) | RMS residual (N) | weight error (N) |",
        "|---|---|---|---|---|",
        _calibration_row("least squares", c["lstsq"], c["weight_error_N"]["lstsq"]),
        _calibration_row(
            f"PSO ({c['pso']['iterations']} iterations)", c["pso"], c["weight_error_N"]["pso"]
        ),
        "",
        f"PSO takes {c['time_ratio_pso_to_lstsq']:.0f}x the time of least squares.",
        "",
    ]
    st = sp["pso_stalls"]
    lines += [
        f"PSO from {st['seeds']} seeds on one simulated free-air calibration (phantom_5, "
        "linear probe, seed 234: the alignment benchmark's trial whose swarm stalled): "
        f"{st['stalled_runs']} of {st['seeds']} runs stall (fitness up to "
        f"{st['worst_fitness_N']:.2f} N where least squares reaches "
        f"{st['lstsq_fitness_N']:.3f} N); `calibrate` reruns a stalled swarm from the next "
        f"seed (up to 3 runs): {st['calibrations_failed']} of {st['seeds']} calibrations "
        "still fail, with an error.",
        "",
        "## Accuracy (deg, mean +- sd, max) by force noise level",
        "",
        "| method | noise (N) | e_out | e_in | normal | runs | repeat verdicts |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        for n, row in result["accuracy"][m].items():
            lines.append(
                f"| {m} | {n} | {_stat(row, 'out')} | {_stat(row, 'in')} | "
                f"{_stat(row, 'total')} | {row['runs']} | {row['repeat_fraction'] * 100:.0f} % |"
            )
    lines += [
        "",
        "The paper reports 2.5 +- 1.3 deg (e_out) and 1.0 +- 0.7 deg (e_in) for the linear "
        "probe on its phantom with real hardware; these synthetic logs contain only the "
        "measurement effects of the force model, so they bound what each estimator can do. "
        "The physical simulator's results are in `alignment.md`.",
        "",
        "'repeat verdicts': share of runs with a rotation not called \"ok\". These "
        "rotations go one way and the logs have no torques, so the improved estimator's "
        "verdict counts one-way friction (`force_bias`, 0.05 of the axial force), which no "
        "one-way rotation can tell from a tilt, and the lateral error of a sensor read "
        "through its nominal mounting: every such fit is \"not certain to 1 deg\" "
        "(`docs/normal_align.md`, the verdict), although these logs have neither. "
        "Before 2026-12-25 it counted nothing there.",
        "",
    ]
    return "\n".join(lines)


def _independent_one(case_type: str, seed: int) -> dict[str, Any]:
    """One independent-simulator log, every estimator on its identical rotations."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from independent_contact import random_case, simulate_log

    case = random_case(case_type, seed)
    t0 = time.perf_counter()
    log = simulate_log(case)
    t_sim = time.perf_counter() - t0
    out: dict[str, Any] = {
        "case_type": case_type,
        "seed": seed,
        "sim_s": t_sim,
        "case": repr(case),
    }
    out["methods"] = _methods_on(
        log, ("paper", "improved", "improved-force-only", "reaction-force")
    )
    # The same case swept forth and back (the fast and precise protocols' rotations):
    # the direction term is fitted, and the verdict counts the stored shear (M8).
    out["forth_and_back"] = _methods_on(
        simulate_log(case, back_and_forth=True), ("paper", "improved")
    )
    # ... and as the last pass of the precise and thorough protocols, with the sensor
    # calibrated (what is left of its mounting and coupling:
    # independent_contact.CALIBRATION_RESIDUAL_*): a re-contact within a degree of the
    # normal, +-3 deg forth and back; the verdict counts SENSOR_LATERAL_CALIBRATED.
    rng = np.random.default_rng([seed, 13])
    near = replace(
        case,
        tilt_in=float(rng.uniform(-1.0, 1.0)) * DEG,
        tilt_out=float(rng.uniform(-1.0, 1.0)) * DEG,
        residual_out=float(rng.uniform(-0.5, 0.5)) * DEG,
    )
    refine = (-REFINE_RANGE_DEG * DEG, REFINE_RANGE_DEG * DEG)
    out["calibrated"] = _methods_on(
        simulate_log(
            near, out_range=refine, in_range=refine, back_and_forth=True, calibrated=True
        ),
        ("paper", "improved"),
    )
    return out


def _methods_on(log: AlignmentLog, names: tuple[str, ...]) -> dict[str, object]:
    """Every named estimator on the identical rotations of one log."""
    from normal_align.improved import ImprovedConfig, estimate_rotation_improved

    truth = log.true_normal_base
    assert truth is not None
    methods: dict[str, object] = {}
    for m in names:
        cal = calibrate(log, "improved" if m.startswith("improved") else m)
        rots = {}
        ests = {}
        for kind in ("out_of_plane", "in_plane"):
            rec = log.rotation(kind)
            t1 = time.perf_counter()
            if m == "improved-force-only":
                est = estimate_rotation_improved(
                    rec,
                    cal.load,
                    cal.sensor2tcp if cal.sensor2tcp is not None else log.sensor2tcp,
                    log.sensor_clock_offset,
                    cal.latency,
                    ImprovedConfig(use_moments=False),
                )
            else:
                est = estimate_rotation(
                    rec,
                    cal,
                    log.sensor2tcp,
                    log.sensor_clock_offset,
                    m,
                    sensor_calibrated=log.attributes.get("sensor_calibrated") == "true",
                )
            dt = time.perf_counter() - t1
            ests[kind] = est
            rots[kind] = {
                "error_deg": math.degrees(partial_normal_error(est, truth)),
                "verdict": est.quality.verdict,
                "std_deg": math.degrees(est.quality.zero_crossing_std),
                "decided_by": est.details.get("decided_by"),
                "reasons": list(est.quality.reasons),
                "seconds": dt,
            }
        family = m if not m.startswith("improved") else "improved"
        normal = compose_normal(ests["out_of_plane"], ests["in_plane"], family)
        whole = NormalEstimate(normal, family, (ests["out_of_plane"], ests["in_plane"]), np.eye(4))
        methods[m] = {
            "rotations": rots,
            "normal_error_deg": math.degrees(angle_between(normal, truth)),
            "normal_verdict": whole.verdict,
        }
    return methods


def independent(n: int, first_seed: int = 0) -> dict[str, Any]:
    """``n`` seeded cases per case type on the independent simulator (seeds
    ``1000 * type + first_seed + k``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import independent_contact as ic
    from independent_contact import CASE_TYPES

    trials = []
    for ct in CASE_TYPES:
        for seed in tqdm(range(first_seed, first_seed + n), desc=ct, file=sys.stderr):
            trials.append(_independent_one(ct, 1000 * CASE_TYPES.index(ct) + seed))
    methods = list(trials[0]["methods"])
    summary: dict[str, dict[str, Any]] = {}
    for ct in (*CASE_TYPES, "all"):
        sel = [t for t in trials if ct in ("all", t["case_type"])]
        row: dict[str, object] = {}
        for m in methods:
            rot_err = [r["error_deg"] for t in sel for r in t["methods"][m]["rotations"].values()]
            normal = [t["methods"][m]["normal_error_deg"] for t in sel]
            row[m] = {
                "rotation_mean_deg": float(np.mean(rot_err)),
                "rotation_max_deg": float(np.max(rot_err)),
                "normal_mean_deg": float(np.mean(normal)),
                "normal_max_deg": float(np.max(normal)),
                "rotations": len(rot_err),
            }
        summary[ct] = row
    # The verdict: per rotation, "ok" against the error bound.
    bound = math.degrees(VERDICT_BOUND)
    verdict = _verdicts(trials, "methods", methods, bound)
    verdict_fb = _verdicts(trials, "forth_and_back", ("paper", "improved"), bound)
    normal_verdict = {
        "one way": _verdicts(trials, "methods", methods, bound, whole=True),
        "forth and back": _verdicts(trials, "forth_and_back", ("paper", "improved"), bound, True),
        "last pass, sensor calibrated": _verdicts(
            trials, "calibrated", ("paper", "improved"), bound, True
        ),
    }
    verdict_cal = _verdicts(trials, "calibrated", ("paper", "improved"), bound)
    ms = [r["seconds"] for t in trials for r in t["methods"]["improved"]["rotations"].values()]
    return {
        "cases_per_type": n,
        "first_seed": first_seed,
        "trials": trials,
        "summary": summary,
        "verdict_bound_deg": bound,
        "calibration_residual_mount_rad": ic.CALIBRATION_RESIDUAL_MOUNT,
        "calibration_residual_coupling": ic.CALIBRATION_RESIDUAL_COUPLING,
        "verdict": verdict,
        "verdict_forth_and_back": verdict_fb,
        "normal_verdict": normal_verdict,
        "verdict_calibrated": verdict_cal,
        "improved_ms_per_rotation_median": 1e3 * statistics.median(ms),
    }


def _verdicts(
    trials: list[dict[str, Any]], key: str, methods: Any, bound: float, whole: bool = False
) -> dict[str, object]:
    """Per method: how many rotations (``whole``: normals, both rotations composed) were
    called "ok", and how right that was."""
    verdict: dict[str, object] = {}
    for m in methods:
        if whole:
            rows = [
                {"verdict": t[key][m]["normal_verdict"], "error_deg": t[key][m]["normal_error_deg"]}
                for t in trials
            ]
        else:
            rows = [r for t in trials for r in t[key][m]["rotations"].values()]
        ok = [r for r in rows if r["verdict"] == "ok"]
        good = [r for r in rows if r["error_deg"] < bound]
        tp = [r for r in ok if r["error_deg"] < bound]
        verdict[m] = {
            "rotations": len(rows),
            "ok": len(ok),
            "precision": len(tp) / len(ok) if ok else None,
            "recall": len(tp) / len(good) if good else None,
            "worst_ok_deg": max((r["error_deg"] for r in ok), default=None),
        }
    return verdict


VERDICT_HEADER = "| method | rotations | ok | precision | recall | worst error called ok (deg) |"


def _cell(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _verdict_table(table: dict[str, Any], prefix: str = "") -> list[str]:
    """Rows of a verdict table (``_verdicts``): method, count, ok, precision, recall,
    worst error called ok; ``prefix`` adds leading cells."""
    return [
        f"| {prefix}{m} | {v['rotations']} | {v['ok']} | {_cell(v['precision'])} | "
        f"{_cell(v['recall'])} | {_cell(v['worst_ok_deg'])} |"
        for m, v in table.items()
    ]


def independent_markdown(res: dict[str, Any], command: str, load: str) -> str:
    n = res["cases_per_type"]
    summary = res["summary"]
    assert isinstance(summary, dict)
    methods = list(summary["all"])
    lines = [
        INDEPENDENT_MARK,
        "",
        f"Run on {date.today().isoformat()} with `{command}` ({platform.machine()}, "
        f"Python {platform.python_version()}, load {load}): {n} seeded cases per case type "
        f"({4 * n} logs, {8 * n} rotations) from `benchmarks/independent_contact.py`, a "
        "distributed-contact simulator that shares no code or force model with the "
        "estimators or `usacq.sim`: an elastic body with non-local (Boussinesq-kernel) "
        "surface compliance, a soft layer of 5-15 mm over bone in half the cases, the "
        "contact solved as a complementarity problem over the face sampled at 2 mm, Dahl "
        "friction (mu 0.02-0.12), admittance force control at 5 N, limbs of 30-60 mm "
        "(elliptic sections 0.7-1, any azimuth), planes tilted 0-15 deg, latency 0-40 ms, "
        "the TCP 0.3 mm (sd) off the face centre, eq. (16) for forces and moments with "
        "noise (0.03 N, 0.002 N m), the sensor mounted up to 1 deg per axis off the "
        "nominal mounting the log declares and its axes coupled by up to 0.7 % (a real "
        "sensor's holder and calibration matrix; before 2026-12-24 the sensor was "
        "ideal, and moments read through the 0.2 m lever looked better than they are). "
        "The paper's one-way rotations at 0.05 rad/s, "
        "out-of-plane [-15, 10] deg and in-plane [-13, 8] deg from a first pose 2-5 deg "
        "off the normal on each axis. `improved-force-only` is the improved estimator "
        "without the moments; every method sees the identical rotations.",
        "",
        "Mean (max) error in the rotation plane per rotation (e_out and e_in pooled), deg:",
        "",
        "| case type | " + " | ".join(methods) + " | improved / paper |",
        "|---" * (len(methods) + 2) + "|",
    ]
    for ct, row in summary.items():
        cells = [
            f"{row[m]['rotation_mean_deg']:.2f} ({row[m]['rotation_max_deg']:.2f})" for m in methods
        ]
        ratio = row["improved"]["rotation_mean_deg"] / row["paper"]["rotation_mean_deg"]
        lines.append(f"| {ct} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    lines += [
        "",
        "Normal error (both rotations composed), mean (max), deg:",
        "",
        "| case type | " + " | ".join(methods) + " |",
        "|---" * (len(methods) + 1) + "|",
    ]
    for ct, row in summary.items():
        cells = [
            f"{row[m]['normal_mean_deg']:.2f} ({row[m]['normal_max_deg']:.2f})" for m in methods
        ]
        lines.append(f"| {ct} | " + " | ".join(cells) + " |")
    verdict = res["verdict"]
    assert isinstance(verdict, dict)
    lines += [
        "",
        f"Verdicts per rotation against a {res['verdict_bound_deg']:.1f} deg bound: "
        'precision = share of "ok" rotations with an error below the bound, recall = share '
        'of rotations below the bound called "ok".',
        "",
        VERDICT_HEADER,
        "|---|---|---|---|---|---|",
    ]
    lines += _verdict_table(verdict)
    lines += [
        "",
        "The same cases swept forth and back over the same ranges (the fast and precise "
        "protocols' rotations; the direction term is fitted, and the improved verdict "
        "counts the shear stored where the rotation started, M8 in `docs/normal_align.md`):",
        "",
        VERDICT_HEADER,
        "|---|---|---|---|---|---|",
    ]
    lines += _verdict_table(res["verdict_forth_and_back"])
    lines += [
        "",
        "As the precise and thorough protocols' last pass: the same cases re-contacted "
        f"within 1 deg of the normal (per axis) and swept +-{REFINE_RANGE_DEG:g} deg forth "
        "and back, with the sensor calibrated (the log declares the "
        "measured mounting and the readings are decoupled, leaving up to "
        f"{math.degrees(res['calibration_residual_mount_rad']):.2f} deg of mounting and "
        f"{res['calibration_residual_coupling'] * 100:.2f} % of coupling per term (an "
        "assumption of this simulator, about twice what `usacq calibrate-sensor` leaves on "
        "ours); the verdict counts a calibrated sensor's lateral error):",
        "",
        VERDICT_HEADER,
        "|---|---|---|---|---|---|",
    ]
    lines += _verdict_table(res["verdict_calibrated"])
    lines += [
        "",
        'Verdicts of whole normals (both rotations; "ok" when both are and, for the '
        "improved estimator, twice their composed uncertainty is within the bound, "
        "`normal_align.result.NormalEstimate.verdict`) against the normal error:",
        "",
        "| rotations | method | normals | ok | precision | recall | worst error called ok (deg) |",
        "|---|---|---|---|---|---|---|",
    ]
    for way, table in res["normal_verdict"].items():
        lines += _verdict_table(table, f"{way} | ")
    lines += [
        "",
        f"improved: {res['improved_ms_per_rotation_median']:.1f} ms per rotation (median wall "
        "time, moments included, this run's load).",
        "",
        "Targets (issue 12):",
        "",
    ]
    for ct, row in summary.items():
        ratio = row["improved"]["rotation_mean_deg"] / row["paper"]["rotation_mean_deg"]
        met = "met" if ratio <= 0.5 else "**not met**"
        lines.append(f"- {ct}: improved / paper {ratio:.2f} (target <= 0.5: {met})")
    for label, table in (
        ("one way", verdict),
        ("forth and back", res["verdict_forth_and_back"]),
        ("last pass, sensor calibrated", res["verdict_calibrated"]),
    ):
        v = table["improved"]
        if v["ok"]:
            met = "met" if v["precision"] >= 0.95 else "**not met**"
            lines.append(
                f'- improved "ok" within {res["verdict_bound_deg"]:.1f} deg, {label}: precision '
                f"{_cell(v['precision'])} on {v['ok']} rotations called ok (target >= 0.95: "
                f"{met}); recall {_cell(v['recall'])}"
            )
        elif "calibrated" in label:
            lines.append(f'- improved, {label}: no rotation called "ok"')
        else:
            lines.append(
                f'- improved, {label}: no rotation called "ok" (no false "ok"; this '
                "simulator's sensor is read through its nominal mounting, and the verdict "
                "vouches for 1 deg only with a calibrated sensor: `docs/normal_align.md`, "
                '"The verdict")'
            )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8, help="theta_in values x 2 seeds per noise level")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--out", default="docs/results/estimator.md")
    p.add_argument(
        "--independent",
        type=int,
        default=0,
        metavar="N",
        help="only the independent-simulator section, N cases per case type",
    )
    p.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="first case seed of --independent (e.g. 500: cases apart from the benchmark's own)",
    )
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.independent:
        load = os.getloadavg()
        res = independent(args.independent, args.first_seed)
        print(json.dumps(res, indent=2))
        text = out.read_text() if out.is_file() else "# Estimator benchmark\n"
        head = text[: text.index(INDEPENDENT_MARK)] if INDEPENDENT_MARK in text else text
        cmd = f"python benchmarks/estimator.py --independent {args.independent}"
        if args.first_seed:
            cmd += f" --first-seed {args.first_seed}"
        section = independent_markdown(res, cmd, f"{load[0]:.1f} / {load[1]:.1f} (1 / 5 min)")
        out.write_text(head.rstrip("\n") + "\n\n" + section)
        return 0
    result = {
        "benchmark": "estimator",
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "seeds": args.seeds,
        "load_at_speed": "{:.1f} / {:.1f} (1 / 5 min)".format(*os.getloadavg()[:2]),
        "speed": speed(args.repeats),
        "accuracy": accuracy(args.seeds),
    }
    print(json.dumps(result, indent=2))
    out.parent.mkdir(parents=True, exist_ok=True)
    # The independent-simulator section (--independent) is kept.
    kept = ""
    if out.is_file() and INDEPENDENT_MARK in out.read_text():
        kept = out.read_text()[out.read_text().index(INDEPENDENT_MARK) :]
    out.write_text(markdown(result) + ("\n" + kept if kept else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
