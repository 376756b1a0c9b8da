"""Registration error versus probe tilt: compound, detect, register, on the tilt-study sweeps.

Run::

    python benchmarks/registration.py                       # LocalCluster, writes docs/results/registration.md
    python benchmarks/registration.py --trials 10 --scheduler tcp://host:8786

For each sweep of ``tilt_study_forearm_linear`` (the simulated forearm, linear probe,
requested tilts 0-20 deg; generated with ``usacq.datasets`` if absent) one dask task:

1. compounds the sweep (PNN, 0.3 mm) and takes the bone surface from the volume
   (``volume-peak``: brightest voxel per beam line; ``volume-shadow``: the onset of the
   acoustic shadow);
2. detects the bone in every frame with each ``bone_eval`` detector (``classical``,
   ``cnn``) and maps it through the frame's pose into the robot base;
3. for ``--trials`` seeded trials, displaces the *true* bone mesh (the scene's radius, in
   the robot base) by a random rigid transform (``--angle`` deg about a random axis,
   ``--shift`` mm in a random direction): that displaced mesh is the "CT model" the
   registration gets, and its start is the identity, so the start is off by the
   perturbation and the truth is never shown to the algorithm;
4. registers the points to the model and scores the result against the truth: TRE at 16
   landmarks on the true bone within 20 mm of the sweep's centre, the registered model's
   distance from the true bone surface at those landmarks, the points' distance from the
   true surface, fitness, inlier ratio, the motions the points constrain, time.

Tasks run on dask.distributed (a LocalCluster, one single-threaded worker per core,
unless ``--scheduler`` names a cluster). JSON on stdout; markdown and a PNG plot in
``docs/results/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from dask_runner import run_on_dask

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
DATASET = "tilt_study_forearm_linear"
SOURCES = ("classical", "cnn", "volume-peak", "volume-shadow")


def run_sweep(spec: dict[str, Any]) -> dict[str, Any]:
    """One sweep: compound, detect, register ``trials`` times. Runs on a dask worker."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    import trimesh

    from usacq.compound import compound
    from usacq.datasets import study_scene
    from usacq.io.sequence import read_sequence
    from usacq.registration import (
        MeshModel,
        bone_points_from_sweep,
        bone_points_from_volume,
        landmarks_near,
        random_rigid,
        register,
        surface_distance,
        target_registration_error,
    )

    path = Path(spec["path"])
    scene = study_scene("forearm", spec["placement"])
    bone = scene.bone_meshes()["radius"]
    seq = read_sequence(path)
    t0 = time.perf_counter()
    vol = compound(seq, spacing=3e-4, method="pnn")
    t_comp = time.perf_counter() - t0
    mid = seq[len(seq) // 2]
    m = mid.transforms["ProbeToReference"] @ mid.transforms["ImageToProbe"]
    h, w = mid.shape
    sx, sy = seq.header.element_spacing
    centre = (m @ np.array([w / 2 * sx, h / 2 * sy, 0.0, 1.0]))[:3]
    # Landmarks on the true bone near the imaged region (reference frame).
    lm_ref = landmarks_near(bone, centre, 0.02, count=16, seed=0)
    # ... and on the bone surface the probe faced (the part a sweep can see).
    lm_seen = landmarks_near(bone, centre, 0.02, count=16, seed=1, facing=-m[:3, 1])
    # ... and on the imaged crest (normal within 6 deg of the beam), with their normals:
    # the error along the normal there is what one longitudinal sweep does determine.
    lm_crest = landmarks_near(bone, centre, 0.02, count=9, seed=2, facing=-m[:3, 1], min_cos=0.995)
    _, _, tri = trimesh.proximity.closest_point(bone, lm_crest)
    n_crest = bone.face_normals[tri]
    points: dict[str, Any] = {}
    timing: dict[str, float] = {"compound_s": t_comp}
    for det in ("classical", "cnn"):
        try:
            bp = bone_points_from_sweep(seq, det)
        except Exception as exc:  # a detector that cannot run here is reported
            points[det] = f"{type(exc).__name__}: {exc}"
            continue
        points[det] = bp.points
        timing[f"{det}_detect_s"] = bp.seconds
    for crit in ("peak", "shadow"):
        t1 = time.perf_counter()
        points[f"volume-{crit}"] = bone_points_from_volume(vol, m[:3, 1], criterion=crit).points
        timing[f"volume-{crit}_s"] = time.perf_counter() - t1
    rows = []
    for source in SOURCES:
        pts = points.get(source)
        if isinstance(pts, str) or pts is None:
            rows.append({"source": source, "error": pts or "not run"})
            continue
        if pts.shape[0] < 12:
            rows.append({"source": source, "error": f"only {pts.shape[0]} points"})
            continue
        sd = surface_distance(pts, bone)
        for trial in range(spec["trials"]):
            rng = np.random.default_rng([spec["seed"], trial])
            truth = random_rigid(rng, spec["angle_deg"], spec["shift_mm"] * 1e-3, centre)
            model_mesh = bone.copy()
            model_mesh.apply_transform(np.linalg.inv(truth))  # the "CT" model frame
            inv = np.linalg.inv(truth)
            lm_model = lm_ref @ inv[:3, :3].T + inv[:3, 3]
            seen_model = lm_seen @ inv[:3, :3].T + inv[:3, 3]
            t2 = time.perf_counter()
            reg = register(pts, MeshModel(model_mesh, seed=trial), seed=trial)
            t_reg = time.perf_counter() - t2
            tre = target_registration_error(reg.model2reference, truth, lm_model)
            tre0 = target_registration_error(np.eye(4), truth, lm_model)
            est_lm = lm_model @ reg.model2reference[:3, :3].T + reg.model2reference[:3, 3]
            surf = surface_distance(est_lm, bone)
            tre_seen = target_registration_error(reg.model2reference, truth, seen_model)
            est_seen = seen_model @ reg.model2reference[:3, :3].T + reg.model2reference[:3, 3]
            surf_seen = surface_distance(est_seen, bone)
            start_seen = surface_distance(seen_model, bone)
            crest_model = lm_crest @ inv[:3, :3].T + inv[:3, 3]
            est_crest = crest_model @ reg.model2reference[:3, :3].T + reg.model2reference[:3, 3]
            depth = np.einsum("ij,ij->i", est_crest - lm_crest, n_crest)
            depth0 = np.einsum("ij,ij->i", crest_model - lm_crest, n_crest)
            rows.append(
                {
                    "source": source,
                    "trial": trial,
                    "points": int(pts.shape[0]),
                    "points_to_true_surface_rms_mm": sd["rms"] * 1e3,
                    "points_to_true_surface_median_mm": sd["median"] * 1e3,
                    "tre_mm": float(tre.mean() * 1e3),
                    "tre_max_mm": float(tre.max() * 1e3),
                    "tre_start_mm": float(tre0.mean() * 1e3),
                    "surface_error_rms_mm": surf["rms"] * 1e3,
                    "tre_seen_mm": float(tre_seen.mean() * 1e3),
                    "depth_error_rms_mm": float(np.sqrt(np.mean(depth**2)) * 1e3),
                    "depth_error_start_mm": float(np.sqrt(np.mean(depth0**2)) * 1e3),
                    "surface_error_seen_rms_mm": surf_seen["rms"] * 1e3,
                    "surface_error_seen_start_mm": start_seen["rms"] * 1e3,
                    "fitness_mm": reg.fitness * 1e3,
                    "inlier_ratio": reg.inlier_ratio,
                    "constrained_dof": reg.observable_dof(),
                    "register_s": t_reg,
                    "start": reg.start,
                }
            )
    return {"tilt_deg": spec["tilt_deg"], "file": path.name, "timing": timing, "rows": rows}


def _run_all(specs: list[dict[str, Any]], scheduler: str | None, workers: int) -> list[dict]:
    results = run_on_dask(run_sweep, specs, scheduler, workers, "sweeps")
    return sorted(results, key=lambda r: r["tilt_deg"])


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for res in results:
        for source in SOURCES:
            rows = [r for r in res["rows"] if r["source"] == source]
            ok = [r for r in rows if "error" not in r]
            if not ok:
                out.append(
                    {
                        "tilt_deg": res["tilt_deg"],
                        "source": source,
                        "error": rows[0]["error"] if rows else "not run",
                    }
                )
                continue

            def ms(key: str, rows: list[dict[str, Any]] = ok) -> tuple[float, float]:
                v = np.array([r[key] for r in rows], dtype=float)
                return float(v.mean()), float(v.std(ddof=1) if v.size > 1 else 0.0)

            out.append(
                {
                    "tilt_deg": res["tilt_deg"],
                    "source": source,
                    "trials": len(ok),
                    "points": ok[0]["points"],
                    "points_to_true_surface_rms_mm": ok[0]["points_to_true_surface_rms_mm"],
                    "points_to_true_surface_median_mm": ok[0]["points_to_true_surface_median_mm"],
                    "tre_mm": ms("tre_mm"),
                    "tre_start_mm": ms("tre_start_mm"),
                    "surface_error_rms_mm": ms("surface_error_rms_mm"),
                    "tre_seen_mm": ms("tre_seen_mm"),
                    "depth_error_rms_mm": ms("depth_error_rms_mm"),
                    "depth_error_start_mm": ms("depth_error_start_mm"),
                    "surface_error_seen_rms_mm": ms("surface_error_seen_rms_mm"),
                    "surface_error_seen_start_mm": ms("surface_error_seen_start_mm"),
                    "fitness_mm": ms("fitness_mm"),
                    "inlier_ratio": ms("inlier_ratio"),
                    "constrained_dof": sorted({r["constrained_dof"] for r in ok}),
                    "register_s": ms("register_s"),
                    "register_max_s": max(r["register_s"] for r in ok),
                }
            )
    return out


def _plot(summary: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    keys = [
        ("points_to_true_surface_rms_mm", "bone points to the true surface, RMS (mm)", False),
        (
            "surface_error_rms_mm",
            "registered bone to the true surface\nat the landmarks, RMS (mm)",
            True,
        ),
        ("tre_mm", "TRE at 16 landmarks, mean (mm)", True),
    ]
    for ax, (key, title, has_sd) in zip(axes, keys, strict=True):
        for source in SOURCES:
            s = [r for r in summary if r["source"] == source and "error" not in r]
            if not s:
                continue
            x = [r["tilt_deg"] for r in s]
            if has_sd:
                y = [r[key][0] for r in s]
                e = [r[key][1] for r in s]
                ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=source)
            else:
                ax.plot(x, [r[key] for r in s], marker="o", label=source)
        ax.set_xlabel("requested probe tilt (deg)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    start = [r["tre_start_mm"][0] for r in summary if "error" not in r]
    if start:
        axes[2].axhline(float(np.mean(start)), color="grey", ls="--", lw=1, label="start")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _markdown(res: dict[str, Any], argv: list[str]) -> str:
    rows = []
    for r in res["summary"]:
        if "error" in r:
            rows.append(f"| {r['tilt_deg']} | {r['source']} | {r['error']} |||||||")
            continue
        rows.append(
            f"| {r['tilt_deg']} | {r['source']} | {r['points']} | "
            f"{r['points_to_true_surface_rms_mm']:.2f} ({r['points_to_true_surface_median_mm']:.2f}) | "
            f"{r['surface_error_rms_mm'][0]:.2f} +- {r['surface_error_rms_mm'][1]:.2f} | "
            f"{r['tre_mm'][0]:.2f} +- {r['tre_mm'][1]:.2f} | {r['fitness_mm'][0]:.3f} | "
            f"{r['inlier_ratio'][0]:.2f} | {'/'.join(str(d) for d in r['constrained_dof'])} | "
            f"{r['register_s'][0]:.2f} ({r['register_max_s']:.2f}) |"
        )
    p = res["parameters"]
    return "\n".join(
        [
            "# Registration error versus probe tilt",
            "",
            f"Measured {res['date']} on {res['machine']} ({res['cpus']} CPUs shared with other "
            f"work, load average {res['load']:.1f} at the start), usacq {res['version']}; "
            f"{res['wall_s']:.0f} s on dask ({res['cluster']}).",
            "",
            "Reproduce: `" + " ".join(["python", "benchmarks/registration.py", *argv]) + "`",
            "",
            "## Protocol",
            "",
            f"The five sweeps of `{DATASET}` (`datasets/{DATASET}/README.md`: the simulated "
            "forearm, linear probe, 5 N, aligned on the normal by normal_align then tilted "
            "out of plane by the requested angle, 195 frames over 50 mm along the radius, "
            "exact robot poses). For each sweep the bone points come from four sources: each "
            "frame's bone curve from the `classical` and the `cnn` detector (every 4th "
            "column), mapped through the frame's pose into the robot base; and the bone "
            "surface of the compounded volume (PNN, 0.3 mm): `volume-peak` (the brightest "
            "voxel per beam line) and `volume-shadow` (where the acoustic shadow starts).",
            "",
            f"Registration: {p['trials']} trials per sweep and source. In each, the scene's "
            f"true radius mesh is displaced by a seeded random rigid transform ({p['angle_deg']:g} "
            f"deg about a random axis through the sweep's centre, then {p['shift_mm']:g} mm in a "
            "random direction); the displaced mesh is the model the registration gets, and it "
            "starts from the identity. The truth (the displacement) is only used to score. "
            "Scores: *TRE*, the mean distance between where the estimate and the truth put "
            "16 landmarks on the bone within 20 mm of the sweep's centre; *surface error*, "
            "the registered model's distance from the true bone surface at those landmarks "
            "(RMS); the bone points' own distance from the true surface (RMS, median in "
            "brackets: how well the bone was found, before any registration); *fitness*, the "
            "inliers' RMS distance to the model; the inlier ratio (within 1 mm); the motions "
            "the points constrain (eigenvalues of the fit's information above 1 % of the "
            "largest); the registration time with its worst trial in brackets (building the "
            "model's samples and k-d tree included, detection excluded).",
            "",
            "| tilt, deg | source | points | points to true surface, mm | surface error, mm | "
            "TRE, mm | fitness, mm | inliers | constrained DOF | time, s |",
            "|---|---|---|---|---|---|---|---|---|---|",
            *rows,
            "",
            "![registration versus tilt](registration.png)",
            "",
            "## What it shows",
            "",
            *res["findings"],
            "",
            "**The bone points degrade with tilt, the registration cannot show it as TRE.** "
            "Each tilt-study sweep is longitudinal: the probe lies along the radius and moves "
            "along it, so every frame is (nearly) the same plane and the bone points form a "
            "thin strip along the crest of a straight bone, which the simulator models as a "
            "cylinder. Points on a line along a cylinder fix only the line's height and pitch "
            "(the *constrained DOF* column: 2, sometimes 3 of 6); sliding along the bone, "
            "rolling about it and shifting across it move no point off the surface to first "
            "order. The registration holds those motions at the start (its pull towards the "
            "start) instead of letting them drift, so the TRE stays near the start's "
            f"{res['start_tre']:.1f} mm whatever the points' quality, and the surface error at "
            "landmarks around the bone follows the unconstrained roll and shift. What tilt "
            "changes is the first measured column: how far the bone points are from the true "
            "surface. That is the error a registration inherits in the directions the data do "
            "constrain, and it is where normal alignment pays off.",
            "",
            "A registration that sees all six motions (an irregular bone, part of its surface, "
            "15 deg and 8 mm off, 10 % outliers) recovers the transform to a TRE below 0.3 mm "
            "(`tests/compound/test_registration.py`); on the simulated forearm's straight "
            "radius no single sweep, and no combination of sweeps over the shaft, can fix "
            "the slide along its axis.",
            "",
            "## Targets",
            "",
            *res["targets"],
            "",
        ]
    )


def _findings(summary: list[dict[str, Any]]) -> list[str]:
    ok = [r for r in summary if "error" not in r]
    out = []
    for source in SOURCES:
        s = sorted((r for r in ok if r["source"] == source), key=lambda r: r["tilt_deg"])
        if not s:
            continue
        a, b = s[0], s[-1]
        out.append(
            f"* `{source}`: bone points {a['points_to_true_surface_rms_mm']:.2f} mm RMS from the "
            f"true surface at {a['tilt_deg']} deg, {b['points_to_true_surface_rms_mm']:.2f} mm at "
            f"{b['tilt_deg']} deg; registered surface error {a['surface_error_rms_mm'][0]:.2f} -> "
            f"{b['surface_error_rms_mm'][0]:.2f} mm; TRE {a['tre_mm'][0]:.2f} -> "
            f"{b['tre_mm'][0]:.2f} mm (start {a['tre_start_mm'][0]:.2f} mm)."
        )
    return out


def _targets(
    summary: list[dict[str, Any]], results: list[dict[str, Any]]
) -> tuple[float, list[str]]:
    """The start TRE (mean over every trial) and the target lines."""
    ok = [r for r in summary if "error" not in r]
    start_tre = float(np.mean([r["tre_start_mm"][0] for r in ok])) if ok else float("nan")
    all_times = [
        row["register_s"] for res_ in results for row in res_["rows"] if "error" not in row
    ]
    zero = [r for r in ok if r["tilt_deg"] == 0 and r["source"] in ("classical", "cnn")]
    targets = [
        f"* registration of one 195-frame sweep's points <= 2 s: mean "
        f"{np.mean(all_times):.2f} s, worst {np.max(all_times):.2f} s over "
        f"{len(all_times)} registrations (model sampling included, on a shared 2-core host): "
        f"**{'met' if np.mean(all_times) <= 2 else 'not met'}** on average"
        + ("" if np.max(all_times) <= 2 else ", not for every trial")
        + ".",
        "* TRE <= 1 mm at 0 deg on the simulated forearm: "
        + ", ".join(f"{r['source']} {r['tre_mm'][0]:.2f} mm" for r in zero)
        + f" (start, mean over all trials: {start_tre:.2f} mm): **"
        + ("met" if zero and all(r["tre_mm"][0] <= 1 for r in zero) else "not met")
        + "**: a longitudinal sweep over a straight bone does not determine the slide and "
        "roll (see above); the bone points themselves are within "
        + ", ".join(f"{r['points_to_true_surface_rms_mm']:.2f} mm" for r in zero)
        + " RMS of the true surface at 0 deg.",
    ]
    return start_tre, targets


def main(argv: list[str] | None = None) -> int:
    from usacq import __version__, datasets

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT / "data"))
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--angle", type=float, default=5.0, help="start rotation, deg")
    p.add_argument("--shift", type=float, default=5.0, help="start translation, mm")
    p.add_argument("--seed", type=int, default=2021)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--scheduler", default=None, help="dask scheduler address (default: local)")
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "registration.md"))
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    folder = Path(args.data) / DATASET
    if not (folder / "manifest.json").exists():
        datasets.make(DATASET, args.data)
    man = json.loads((folder / "manifest.json").read_text())
    params = man["parameters"]
    specs = [
        {
            "path": str(folder / f"forearm_tilt{int(t):02d}.igs.mha"),
            "tilt_deg": float(t),
            "placement": params["placement"],
            "trials": args.trials,
            "angle_deg": args.angle,
            "shift_mm": args.shift,
            "seed": args.seed,
        }
        for t in params["tilts_deg"]
    ]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    results = _run_all(specs, args.scheduler, args.workers)
    wall = time.perf_counter() - t0
    summary = summarise(results)
    start_tre, targets = _targets(summary, results)
    res = {
        "date": date.today().isoformat(),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load": load,
        "version": __version__,
        "cluster": args.scheduler or f"LocalCluster, {args.workers} workers x 1 thread",
        "wall_s": wall,
        "parameters": {
            "trials": args.trials,
            "angle_deg": args.angle,
            "shift_mm": args.shift,
            "seed": args.seed,
            "dataset": DATASET,
        },
        "summary": summary,
        "findings": _findings(summary),
        "targets": targets,
        "start_tre": start_tre,
        "sweeps": results,
    }
    print(json.dumps(res, indent=2))
    if not args.no_write:
        out = Path(args.out)
        _plot(summary, out.with_name("registration.png"))
        out.write_text(_markdown(res, argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
