"""How well the centring reads the centre of pressure, and what the gate does with it.

Run::

    python benchmarks/centring_reading.py                  # 12 starts per group
    python benchmarks/centring_reading.py --starts 20 --workers 2

The precise and thorough protocols end on the estimated normal by holding still in
contact, reading the centre of pressure from the moments (``normal_align.moments``, M2/M3:
``y_c = M_x / F_z``, ``x_c = -M_y / F_z`` about the TCP) and moving the TCP onto it when it
lies farther than ``min_centre_shift`` (0.8 mm) from the TCP (M7).  This benchmark runs
both protocols as shipped (the sensor calibrated first, as a lab runs them) and replays
that reading from the trial's own log with the public functions
(``normal_align.estimate.calibrate``, ``refresh_offset`` on the last offset reading in
the air before it, ``normal_align.moments.centre_of_pressure``), against the simulator's
true centre of pressure (``usacq.sim.trials.final_contact``).  The truth at the reading
is known where the TCP stayed (the final pose has the reading's orientation and place);
where the TCP moved, the pressure does not stay where the skin was touched (on the
forearm it stays about as far off the moved TCP), so those readings are not scored and
the table gives the move and the final offset instead.  Per group:

* the reading's error per face axis (rms and mean, where the TCP stayed) and what it
  means as a lateral force error at the sensor: the moment about the TCP takes the
  lateral force through the lever ``t_z`` (the sensor origin 0.2 m behind the TCP, M2),
  so ``e * F_z / t_z``;
* the true offset of the pressure from the TCP where it stayed, and ``missed``: a true
  offset beyond the gate read within it (the TCP stays off the pressure);
* where the TCP moved: the move and the offset of the pressure from the moved TCP;
* the trial's final normal error and verdict, by the gate's decision.

Groups: ``phantoms`` (phantom_0/5/10/15, linear and convex probes), ``forearm``,
``upper_arm``, ``leg``, ``lower_back`` (linear probe).  JSON on stdout and
``docs/results/centring_reading.md``.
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
GROUPS = ("phantoms", "forearm", "upper_arm", "leg", "lower_back")
PROTOCOLS = ("precise", "thorough")
#: The normal error a trial is judged by (the verdict's bound, deg).
BOUND_DEG = 1.0


def _specs(starts: int) -> list[dict[str, Any]]:
    return [
        {**start, "protocol": proto}
        for start in random_starts([(g, starts) for g in GROUPS], 2512, 7000)
        for proto in PROTOCOLS
    ]


def run_one(d: dict[str, Any]) -> dict[str, Any]:
    """Worker: one trial; the centring's reading replayed from its log."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from normal_align.estimate import calibrate, refresh_offset
    from normal_align.moments import centre_of_pressure
    from normal_align.procedure import PROTOCOLS as NAMED
    from usacq.sim.trials import TrialSpec, run_trial

    proto = NAMED[d["protocol"]]()
    spec = TrialSpec(
        sensor_calibration=True, scene=d["scene"], probe=d["probe"], seed=d["seed"],
        tilt_in=d["tilt_in"] * DEG, tilt_out=d["tilt_out"] * DEG, protocol=proto,
        offline_methods=(), tags={},
    )
    lines: list[str] = []
    try:
        result, outcome = run_trial(spec, on_progress=lines.append, keep_log=True)
    except Exception as exc:  # noqa: BLE001 - a failed trial is data, reported in the table
        return {**d, "error": f"{type(exc).__name__}: {exc}"}
    assert outcome is not None
    log = outcome.log
    cal = calibrate(log, "improved", seed=d["seed"])
    s2t = cal.sensor2tcp if cal.sensor2tcp is not None else np.asarray(log.sensor2tcp)
    reading = None
    fz = None
    for rec in log.rotations:
        if rec.command.kind == "static_free_air":
            cal, _ = refresh_offset(cal, rec, s2t)
        elif rec.command.kind == "static_contact":
            reading = centre_of_pressure(rec, cal.load, cal.torque_load, s2t)
            pose = rec.tcp2base[rec.tcp2base.shape[0] // 2]
            fz = float(cal.load.compensate(rec.wrench[None, :, :3].mean(axis=1), pose[None],
                                           s2t)[0][2])
    moved = [0.0, 0.0]
    for line in lines:
        if "centring on the pressure: TCP moved" in line:
            moved = [float(v) * 1e-3 for v in re.findall(r"[+-]\d+\.\d+", line)[:2]]
    final = np.asarray(result.final_contact["cop_tcp_mm"], dtype=np.float64) * 1e-3
    return {
        **d,
        "reading_m": None if reading is None else [float(v) for v in reading],
        "final_m": [float(v) for v in final],
        "moved_m": moved,
        "fz_n": fz,
        "lever_m": float(-np.asarray(s2t)[2, 3]),
        "gate_m": proto.min_centre_shift,
        "online": result.online,
        "wall_time": result.wall_time,
    }


def _rms(a: np.ndarray) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean(a**2, axis=0))]


def summarise(trials: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for proto in PROTOCOLS:
        for group in GROUPS:
            sel = [t for t in trials if t["protocol"] == proto and t["group"] == group
                   and "error" not in t and t["reading_m"] is not None]
            if not sel:
                continue
            read = np.array([t["reading_m"] for t in sel])
            final = np.array([t["final_m"] for t in sel])
            move = np.array([t["moved_m"] for t in sel])
            follow = np.hypot(move[:, 0], move[:, 1]) > 0
            stay = ~follow
            err = read[stay] - final[stay]  # the truth at the reading where the TCP stayed
            fz = np.array([abs(t["fz_n"]) for t in sel])[stay]
            lever = np.array([t["lever_m"] for t in sel])[stay]
            gate = sel[0]["gate_m"]
            r_true = np.hypot(final[stay, 0], final[stay, 1])
            r_left = np.hypot(final[follow, 0], final[follow, 1])
            r_move = np.hypot(move[follow, 0], move[follow, 1])
            e = np.array([t["online"]["e_normal"] for t in sel])
            ok = np.array([t["online"]["verdict"] == "ok" for t in sel])

            def rows(mask: np.ndarray, e: np.ndarray = e, ok: np.ndarray = ok) -> dict[str, Any]:
                n = int(mask.sum())
                return {
                    "trials": n,
                    "mean_error_deg": float(e[mask].mean()) if n else None,
                    "over_bound": int((e[mask] >= BOUND_DEG).sum()),
                    "called_ok": int(ok[mask].sum()),
                    "false_ok": int((ok[mask] & (e[mask] >= BOUND_DEG)).sum()),
                }

            n_stay = int(stay.sum())
            out[f"{proto} {group}"] = {
                "trials": len(sel),
                "stayed_trials": n_stay,
                "error_rms_mm": [1e3 * v for v in _rms(err)] if n_stay else None,
                "error_mean_mm": [1e3 * float(v) for v in err.mean(axis=0)] if n_stay else None,
                # the lateral force error that the lever turns into this reading error
                "lateral_force_rms_mn": [1e3 * v for v in _rms(err * (fz / lever)[:, None])]
                if n_stay else None,
                "true_offset_mean_mm": 1e3 * float(r_true.mean()) if n_stay else None,
                "true_offset_max_mm": 1e3 * float(r_true.max()) if n_stay else None,
                "missed": int((r_true >= gate).sum()),
                "moved_mean_mm": 1e3 * float(r_move.mean()) if follow.any() else None,
                "left_after_move_mean_mm": 1e3 * float(r_left.mean()) if follow.any() else None,
                "followed": rows(follow),
                "stayed": rows(stay),
            }
    return out


def _f(v: Any, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [
        "# The centring's reading of the centre of pressure, and its gate",
        "",
        f"Run on {res['date']} with `{res['command'].strip()}` ({res['machine']}; "
        f"{res['trials']} trials, {res['failed']} failed, {res['wall_time_s']:.0f} s wall "
        f"time on {res['workers']} workers). Every trial starts with the sensor calibration "
        "(as a lab runs these protocols); the centring's reading is replayed from the "
        "trial's log with the public functions and compared with the simulator's true centre "
        "of pressure (`benchmarks/centring_reading.py`, module docstring).",
        "",
        "Where the TCP stayed (the truth at the reading is the final one): `error`, reading "
        "minus truth on the face, x (along the face) / y (across it), mm; `lateral force`, "
        "the lateral force error at the sensor that gives this reading error through the "
        "0.2 m lever (`e F_z / t_z`); `true offset`, the pressure's distance from the TCP; "
        "`missed`, a pressure beyond the gate (0.8 mm) read within it. Where it moved: the "
        "move, and how far the pressure then lies from the moved TCP.",
        "",
        "| protocol | group | trials (TCP stayed) | error rms x / y (mm) | mean x / y (mm) | "
        "lateral force rms x / y (mN) | true offset mean / max (mm) | missed | moved (mm) | "
        "left after the move (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pair(v: Any, nd: int, sign: bool = False) -> str:
        if v is None:
            return "-"
        fmt = f"{{:{'+' if sign else ''}.{nd}f}}"
        return f"{fmt.format(v[0])} / {fmt.format(v[1])}"

    for key, r in s.items():
        proto, group = key.split(" ", 1)
        lines.append(
            f"| {proto} | {group} | {r['trials']} ({r['stayed_trials']}) | "
            f"{pair(r['error_rms_mm'], 2)} | {pair(r['error_mean_mm'], 2, True)} | "
            f"{pair(r['lateral_force_rms_mn'], 1)} | {_f(r['true_offset_mean_mm'])} / "
            f"{_f(r['true_offset_max_mm'])} | {r['missed']} | {_f(r['moved_mean_mm'])} | "
            f"{_f(r['left_after_move_mean_mm'])} |"
        )
    lines += [
        "",
        f"## The final normal by the gate's decision (bound {BOUND_DEG:g} deg)",
        "",
        "| protocol | group | followed: trials, mean error (deg), over the bound, called ok, "
        "false ok | stayed: trials, mean error, over, ok, false ok |",
        "|---|---|---|---|",
    ]
    for key, r in s.items():
        proto, group = key.split(" ", 1)
        cells = []
        for part in ("followed", "stayed"):
            p = r[part]
            cells.append(f"{p['trials']}, {_f(p['mean_error_deg'])}, {p['over_bound']}, "
                         f"{p['called_ok']}, {p['false_ok']}")
        lines.append(f"| {proto} | {group} | {cells[0]} | {cells[1]} |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=12, help="random starts per group")
    add_cluster_arguments(p)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "centring_reading.md"))
    args = p.parse_args(argv)
    if args.starts < 2:
        p.error(f"--starts: expected at least 2, got {args.starts}")
    specs = _specs(args.starts)
    trials, wall = run_timed(run_one, specs, args)
    trials.sort(key=lambda t: (t["group"], t["seed"], t["protocol"]))
    res = {
        **run_header("centring_reading", argv, args.workers, args.scheduler, wall),
        "trials": len(trials),
        "failed": sum(1 for t in trials if "error" in t),
        "summary": summarise(trials),
    }
    write_results(args.out, res, trials, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
