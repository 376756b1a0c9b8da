"""Estimator benchmark: speed per rotation, LSQ vs PSO calibration, accuracy vs noise.

Run::

    python benchmarks/estimator.py [--seeds 8] [--out docs/results/estimator.md]

Prints JSON to stdout and writes a markdown table. Logs are synthesised from the
paper's force model (``usacq.sim.analytic``), seeded, so the run is reproducible;
timings are medians over repeats and are also given as ratios to the paper's chain
measured in the same process (the machines are shared and noisy).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from datetime import date
from pathlib import Path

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
)
from usacq.geometry import angle_between
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

DEG = math.pi / 180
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
    return out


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
        f"{sp['samples_per_rotation']} force samples per rotation; median of repeats.",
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
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8, help="theta_in values x 2 seeds per noise level")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--out", default="docs/results/estimator.md")
    args = p.parse_args(argv)
    result = {
        "benchmark": "estimator",
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "seeds": args.seeds,
        "speed": speed(args.repeats),
        "accuracy": accuracy(args.seeds),
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
