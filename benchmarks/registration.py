"""Registration error versus probe tilt: compound, detect, register, on the tilt-study sweeps.

Run::

    python benchmarks/registration.py                       # LocalCluster, writes docs/results/registration.md
    python benchmarks/registration.py --trials 10 --scheduler tcp://host:8786

The bone is the radius of the ``forearm_radius`` scene (oval, tapering, bowed, with its
crest and distal flare: a shape that fixes all six rigid motions, unlike a cylinder). For
each requested tilt (0-20 deg) two sweeps over the same middle point, each 195 frames over
50 mm along the bone: the longitudinal one of ``tilt_study_forearm_radius`` (probe along
the bone, tilted out of plane) and the transverse one of
``tilt_study_forearm_radius_transverse`` (probe across it, tilted in plane); both are
generated with ``usacq.datasets`` if absent. One dask task per tilt:

1. compounds each sweep (PNN, 0.3 mm) and takes the bone surface from the volume
   (``volume-peak``: brightest voxel per beam line; ``volume-shadow``: the onset of the
   acoustic shadow);
2. detects the bone in every frame with each ``bone_eval`` detector (``classical``,
   ``cnn``) and maps it through the frame's pose into the robot base;
3. for ``--trials`` seeded trials, displaces the *true* bone mesh (the scene's radius, in
   the robot base) by a random rigid transform (``--angle`` deg about a random axis,
   ``--shift`` mm in a random direction): that displaced mesh is the "CT model" the
   registration gets, and its start is the identity, so the start is off by the
   perturbation and the truth is never shown to the algorithm;
4. registers the points of each view (longitudinal, transverse, and both sweeps together)
   to the model and scores the result against the truth: TRE at 16 landmarks on the true
   bone within 20 mm of the sweeps' middle, the registered model's distance from the true
   bone surface at those landmarks, the points' distance from the true surface, fitness,
   inlier ratio, the motions the points constrain, time.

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
DATASETS = {
    "longitudinal": "tilt_study_forearm_radius",
    "transverse": "tilt_study_forearm_radius_transverse",
}
VIEWS = ("longitudinal", "transverse", "both")
SOURCES = ("classical", "cnn", "volume-peak", "volume-shadow")


def _sweep_points(
    path: Path, bone: Any, sources: tuple[str, ...], frame_step: int
) -> tuple[dict[str, Any], dict[str, float], Any]:
    """Bone points of one sweep from each source; (points, timing, image2reference mid)."""
    from usacq.compound import compound
    from usacq.io.sequence import read_sequence
    from usacq.registration import bone_points_from_sweep, bone_points_from_volume

    seq = read_sequence(path)
    timing: dict[str, float] = {}
    mid = seq[len(seq) // 2]
    m = mid.transforms["ProbeToReference"] @ mid.transforms["ImageToProbe"]
    h, w = mid.shape
    sx, sy = seq.header.element_spacing
    points: dict[str, Any] = {}
    for det in ("classical", "cnn"):
        if det not in sources:
            continue
        try:
            bp = bone_points_from_sweep(seq, det, frames=slice(None, None, frame_step))
        except Exception as exc:  # a detector that cannot run here is reported
            points[det] = f"{type(exc).__name__}: {exc}"
            continue
        points[det] = (bp.points, bp.beams)
        timing[f"{det}_detect_s"] = bp.seconds
    crits = [c for c in ("peak", "shadow") if f"volume-{c}" in sources]
    if crits:
        t0 = time.perf_counter()
        vol = compound(seq, spacing=3e-4, method="pnn")
        timing["compound_s"] = time.perf_counter() - t0
    for crit in crits:
        t1 = time.perf_counter()
        vp = bone_points_from_volume(vol, m[:3, 1], criterion=crit)
        points[f"volume-{crit}"] = (vp.points, vp.beams)
        timing[f"volume-{crit}_s"] = time.perf_counter() - t1
    centre = (m @ np.array([w / 2 * sx, h / 2 * sy, 0.0, 1.0]))[:3]
    return points, timing, (m, centre)


def run_tilt(spec: dict[str, Any]) -> dict[str, Any]:
    """One tilt: both sweeps' points, registered ``trials`` times per view. On a dask worker."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    from usacq.datasets import study_scene
    from usacq.registration import (
        MeshModel,
        landmarks_near,
        random_rigid,
        register,
        surface_distance,
        target_registration_error,
    )

    scene = study_scene(spec["region"], spec["placement"])
    bone = scene.bone_meshes()["radius"]
    per_view: dict[str, dict[str, Any]] = {}
    timing: dict[str, dict[str, float]] = {}
    frames: dict[str, Any] = {}
    for view in ("longitudinal", "transverse"):
        per_view[view], timing[view], frames[view] = _sweep_points(
            Path(spec["paths"][view]), bone, tuple(spec["sources"]), spec["frame_step"]
        )
    per_view["both"] = {
        src: (
            tuple(
                np.vstack([per_view["longitudinal"][src][k], per_view["transverse"][src][k]])
                for k in (0, 1)
            )
            if all(not isinstance(per_view[v][src], str) for v in ("longitudinal", "transverse"))
            else per_view["longitudinal"][src]
        )
        for src in spec["sources"]
    }
    m, centre = frames["longitudinal"]
    # Landmarks on the true bone within 20 mm of the sweeps' common middle (reference frame).
    lm_ref = landmarks_near(bone, centre, 0.02, count=16, seed=0)
    rows: list[dict[str, Any]] = []
    for view in VIEWS:
        for source in spec["sources"]:
            got = per_view[view].get(source)
            if isinstance(got, str) or got is None:
                rows.append({"view": view, "source": source, "error": got or "not run"})
                continue
            pts, beams = got
            if pts.shape[0] < 12:
                rows.append(
                    {"view": view, "source": source, "error": f"only {pts.shape[0]} points"}
                )
                continue
            sd = surface_distance(pts, bone)
            for trial in range(spec["trials"]):
                rng = np.random.default_rng([spec["seed"], trial])
                truth = random_rigid(rng, spec["angle_deg"], spec["shift_mm"] * 1e-3, centre)
                inv = np.linalg.inv(truth)
                model_mesh = bone.copy()
                model_mesh.apply_transform(inv)  # the "CT" model frame
                lm_model = lm_ref @ inv[:3, :3].T + inv[:3, 3]
                t2, c2 = time.perf_counter(), time.thread_time()
                model = MeshModel(model_mesh, seed=trial)
                reg = register(
                    pts,
                    model,
                    beams=beams if spec["incidence_bias"] else None,
                    seed=trial,
                    prior=spec["prior"],
                )
                t_reg, c_reg = time.perf_counter() - t2, time.thread_time() - c2
                tre = target_registration_error(reg.model2reference, truth, lm_model)
                # The same points taken as exact (no incidence bias), for comparison.
                plain = (
                    target_registration_error(
                        register(pts, model, seed=trial, prior=spec["prior"]).model2reference,
                        truth,
                        lm_model,
                    )
                    if spec["incidence_bias"]
                    else None
                )
                tre0 = target_registration_error(np.eye(4), truth, lm_model)
                est_lm = lm_model @ reg.model2reference[:3, :3].T + reg.model2reference[:3, 3]
                surf = surface_distance(est_lm, bone)
                rows.append(
                    {
                        "view": view,
                        "source": source,
                        "tilt": spec["tilt_deg"],
                        "trial": trial,
                        "points": int(pts.shape[0]),
                        "points_to_true_surface_rms_mm": sd["rms"] * 1e3,
                        "points_to_true_surface_median_mm": sd["median"] * 1e3,
                        "tre_mm": float(tre.mean() * 1e3),
                        "tre_max_mm": float(tre.max() * 1e3),
                        "tre_exact_points_mm": (
                            float(plain.mean() * 1e3) if plain is not None else None
                        ),
                        "tre_start_mm": float(tre0.mean() * 1e3),
                        "surface_error_rms_mm": surf["rms"] * 1e3,
                        "fitness_mm": reg.fitness * 1e3,
                        "inlier_ratio": reg.inlier_ratio,
                        "incidence_bias_mm": (
                            reg.incidence_bias * 1e3 if spec["incidence_bias"] else None
                        ),
                        "constrained_dof": reg.observable_dof(),
                        "register_s": t_reg,
                        "register_cpu_s": c_reg,
                        "start": reg.start,
                    }
                )
    return {
        "tilt_deg": spec["tilt_deg"],
        "true_tilt_deg": spec["true_tilt_deg"],
        "files": {v: Path(p).name for v, p in spec["paths"].items()},
        "timing": timing,
        "rows": rows,
    }


def _run_all(specs: list[dict[str, Any]], scheduler: str | None, workers: int) -> list[dict]:
    results = run_on_dask(run_tilt, specs, scheduler, workers, "tilts")
    return sorted(results, key=lambda r: r["tilt_deg"])


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for res in results:
        for view in VIEWS:
            for source in SOURCES:
                rows = [r for r in res["rows"] if r["source"] == source and r["view"] == view]
                ok = [r for r in rows if "error" not in r]
                head = {"tilt_deg": res["tilt_deg"], "view": view, "source": source}
                if not rows:
                    continue  # a source left out of this run
                if not ok:
                    out.append({**head, "error": rows[0]["error"]})
                    continue

                def ms(key: str, rows: list[dict[str, Any]] = ok) -> tuple[float, float]:
                    v = np.array([r[key] for r in rows], dtype=float)
                    return float(v.mean()), float(v.std(ddof=1) if v.size > 1 else 0.0)

                out.append(
                    {
                        **head,
                        "true_tilt_deg": res["true_tilt_deg"].get(view),
                        "trials": len(ok),
                        "points": ok[0]["points"],
                        "points_to_true_surface_rms_mm": ok[0]["points_to_true_surface_rms_mm"],
                        "points_to_true_surface_median_mm": ok[0][
                            "points_to_true_surface_median_mm"
                        ],
                        "tre_mm": ms("tre_mm"),
                        "tre_max_mm": max(r["tre_max_mm"] for r in ok),
                        "tre_exact_points_mm": (
                            ms("tre_exact_points_mm")
                            if ok[0].get("tre_exact_points_mm") is not None
                            else None
                        ),
                        "incidence_bias_mm": (
                            ms("incidence_bias_mm")
                            if ok[0].get("incidence_bias_mm") is not None
                            else None
                        ),
                        "tre_start_mm": ms("tre_start_mm"),
                        "surface_error_rms_mm": ms("surface_error_rms_mm"),
                        "fitness_mm": ms("fitness_mm"),
                        "inlier_ratio": ms("inlier_ratio"),
                        "constrained_dof": sorted({r["constrained_dof"] for r in ok}),
                        "register_s": ms("register_s"),
                        "register_max_s": max(r["register_s"] for r in ok),
                        "register_cpu_s": ms("register_cpu_s")
                        if "register_cpu_s" in ok[0]
                        else None,
                        "register_cpu_max_s": max(r.get("register_cpu_s", np.nan) for r in ok),
                    }
                )
    return out


def _plot(summary: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0), sharey=True)
    styles = {"classical": "o-", "cnn": "s-", "volume-peak": "^--", "volume-shadow": "v--"}
    for ax, view in zip(axes, VIEWS, strict=True):
        for source in SOURCES:
            s = [
                r
                for r in summary
                if r["source"] == source and r["view"] == view and "error" not in r
            ]
            if not s:
                continue
            ax.errorbar(
                [r["tilt_deg"] for r in s],
                [r["tre_mm"][0] for r in s],
                yerr=[r["tre_mm"][1] for r in s],
                fmt=styles[source],
                capsize=3,
                label=source,
            )
        start = [r["tre_start_mm"][0] for r in summary if "error" not in r]
        if start:
            ax.axhline(float(np.mean(start)), color="grey", ls=":", lw=1, label="start")
        ax.axhline(1.0, color="k", ls="-", lw=0.6, label="1 mm target")
        ax.set_yscale("log")
        ax.set_xlabel("requested probe tilt (deg)")
        ax.set_title({"both": "both sweeps together"}.get(view, f"{view} sweep"), fontsize=10)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("TRE at 16 landmarks, mean over trials (mm)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _f(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _markdown(res: dict[str, Any], argv: list[str]) -> str:
    ok = [r for r in res["summary"] if "error" not in r]
    rows = []
    for r in res["summary"]:
        if "error" in r:
            rows.append(
                f"| {r['tilt_deg']} | {r['view']} | {r['source']} | {r['error']} ||||||||||"
            )
            continue
        rows.append(
            f"| {r['tilt_deg']} | {r['view']} | {r['source']} | {r['points']} | "
            f"{r['points_to_true_surface_rms_mm']:.2f} ({r['points_to_true_surface_median_mm']:.2f}) | "
            f"{r['surface_error_rms_mm'][0]:.2f} | "
            f"{r['tre_mm'][0]:.2f} +- {r['tre_mm'][1]:.2f} ({r['tre_max_mm']:.2f}) | "
            f"{r['fitness_mm'][0]:.3f} | {r['inlier_ratio'][0]:.2f} | "
            + (f"{r['incidence_bias_mm'][0]:.2f} | " if r.get("incidence_bias_mm") else "- | ")
            + f"{'/'.join(str(d) for d in r['constrained_dof'])} | "
            f"{r['register_s'][0]:.2f} ({r['register_max_s']:.2f}) | "
            + (
                f"{r['register_cpu_s'][0]:.2f} ({r['register_cpu_max_s']:.2f})"
                if r.get("register_cpu_s")
                else "-"
            )
            + " |"
        )
    # TRE per tilt and detector, one line per tilt
    cols = [(v, s) for v in VIEWS for s in ("classical", "cnn")]
    compact = []
    for t in sorted({r["tilt_deg"] for r in res["summary"]}):
        cells = []
        for v, src in cols:
            hit = [r for r in ok if r["tilt_deg"] == t and r["view"] == v and r["source"] == src]
            ex = hit[0].get("tre_exact_points_mm") if hit else None
            cells.append(
                (f"{hit[0]['tre_mm'][0]:.2f}" + (f" ({ex[0]:.2f})" if ex else "")) if hit else "-"
            )
        tt = [r for r in ok if r["tilt_deg"] == t]
        true_l = next((r["true_tilt_deg"] for r in tt if r["view"] == "longitudinal"), None)
        true_t = next((r["true_tilt_deg"] for r in tt if r["view"] == "transverse"), None)
        compact.append(f"| {t:g} | {_f(true_l)} / {_f(true_t)} | " + " | ".join(cells) + " |")
    p = res["parameters"]
    steps = []
    for view in ("longitudinal", "transverse"):
        keys = sorted({k for t in res["tilts"] for k in t["timing"].get(view, {})})
        steps.append(
            f"{view}: "
            + ", ".join(
                f"{k.removesuffix('_s').replace('_', ' ')} "
                f"{np.mean([t['timing'][view][k] for t in res['tilts'] if k in t['timing'][view]]):.1f} s"
                for k in keys
            )
        )
    return "\n".join(
        [
            "# Registration error versus probe tilt",
            "",
            f"Measured {res['date']} on {res['machine']} ({res['cpus']} CPUs shared with other "
            f"work, load average {res['load']:.1f} at the start, {res.get('load_end', float('nan')):.1f} "
            f"at the end), usacq {res['version']}; "
            f"{res['wall_s']:.0f} s on dask ({res['cluster']}).",
            "",
            "Reproduce: `" + " ".join(["python", "benchmarks/registration.py", *argv]) + "`",
            "",
            "## Protocol",
            "",
            "The bone is the radius of the simulated `forearm_radius` scene "
            "(`usacq/sim/scenes/forearm_radius.toml`: the forearm scene's limb and tissue "
            "over a radius with an oval, tapering, bowed shaft, its interosseous crest and "
            "the start of its distal flare). A straight cylinder, the `forearm` scene's "
            "radius, slides along and rolls about its axis without moving a point of its "
            "surface, so no sweep of it can fix a rigid registration; the featured radius "
            "can. For each requested tilt two sweeps over the same middle point (where the "
            "skin's inward normal meets the radius most nearly head-on), each aligned on "
            "the normal by normal_align, tilted, then 195 frames over 50 mm along the bone "
            "at 5 N under force control, exact robot poses, linear probe: the "
            f"*longitudinal* one of `{DATASETS['longitudinal']}` (probe along the bone, tilt "
            f"out of plane) and the *transverse* one of `{DATASETS['transverse']}` (probe "
            "across the bone, tilt in plane); see their cards in `datasets/`. The true "
            "tilts differ from the requested ones by the alignment's residual "
            "(longitudinal / transverse in the first table). Views: each sweep alone, and "
            "*both* (the two sweeps' points together, what a lab would acquire for a "
            "registration). Bone point sources: "
            + "; ".join(
                {
                    "classical": "`classical`",
                    "cnn": "`cnn`",
                    "volume-peak": "`volume-peak` (the compounded volume's brightest voxel "
                    "per beam line, PNN at 0.3 mm)",
                    "volume-shadow": "`volume-shadow` (where the volume's acoustic shadow starts)",
                }[src]
                for src in p.get("sources", SOURCES)
            )
            + "; a detector's points are each frame's bone curve (every 4th column), "
            "mapped through the frame's pose into the robot base"
            + (
                f", in one frame in {p['frame_step']} of the sweep ({(194 // p['frame_step']) + 1} "
                "of 195)"
                if p.get("frame_step", 1) > 1
                else ""
            )
            + ".",
            "",
            *(
                [
                    "**Reduced run.** The host (2 cores) was shared with other work at a load "
                    f"average of {res['load']:.0f}-{res.get('load_end', res['load']):.0f} "
                    "while this ran; to finish, the run was cut to "
                    + ", ".join(
                        x
                        for x in (
                            "tilts " + ", ".join(f"{t:g}" for t in p["tilts"]) + " deg of the "
                            "data sets' 0, 5, 10, 15, 20"
                            if p.get("tilts")
                            else "",
                            "the detectors' points only (no volume sources)"
                            if set(p.get("sources", SOURCES)) != set(SOURCES)
                            else "",
                            f"one frame in {p['frame_step']}" if p.get("frame_step", 1) > 1 else "",
                            f"{p['trials']} trials",
                        )
                        if x
                    )
                    + ". `python benchmarks/registration.py` with no options runs all of it.",
                    "",
                ]
                if p.get("tilts")
                or p.get("frame_step", 1) > 1
                or set(p.get("sources", SOURCES)) != set(SOURCES)
                else []
            ),
            f"Registration: {p['trials']} trials per tilt, view and source. In each, the "
            f"scene's true radius mesh is displaced by a seeded random rigid transform "
            f"({p['angle_deg']:g} deg about a random axis through the sweeps' middle, then "
            f"{p['shift_mm']:g} mm in a random direction); the displaced mesh is the model "
            "the registration gets, and it starts from the identity. The truth (the "
            "displacement) is only used to score. `register(..., prior="
            f"{p['prior']:g})`: the pull towards the start acts only on motions whose "
            f"information is below {p['prior']:g} of the mean (see *What it shows*). "
            + (
                "Each point carries its frame's beam direction, and the registration "
                "estimates the *incidence bias* with the motion (`register(..., beams=...)`: "
                "ultrasound places a surface the beam meets obliquely too near the probe, by "
                "`beta sin(incidence)` along its normal; `beta` is estimated per "
                "registration, never given); the same points registered as exact (no "
                "beams) are scored too, in brackets in the first table. "
                if p.get("incidence_bias", False)
                else "The points are registered as exact (`--no-incidence-bias`). "
            )
            + "Scores: "
            "*TRE*, the mean distance between where the estimate and the truth put 16 "
            "landmarks on the bone within 20 mm of the sweeps' middle (mean +- SD over "
            "trials, worst landmark of any trial in brackets); *surface error*, the "
            "registered model's distance from the true bone surface at those landmarks "
            "(RMS); the bone points' own distance from the true surface (RMS, median in "
            "brackets: how well the bone was found, before any registration); *fitness*, "
            "the inliers' RMS distance to the model; the inlier ratio (within 1 mm); the "
            "motions the points constrain (eigenvalues of the fit's information above 1 % "
            "of the largest); the registration's wall and CPU time (the CPU time of its "
            "thread: what it costs, whatever else the host runs) with the worst trial in "
            "brackets (building the model's samples and k-d tree included, detection "
            "excluded).",
            "",
            "Time per sweep before any registration (mean over the tilts, on a dask worker "
            "sharing the loaded host): " + "; ".join(steps) + ".",
            "",
            "### TRE (mm) per tilt and detector",
            "",
            *(
                [
                    "The incidence bias estimated; in brackets the same points registered "
                    "as exact.",
                    "",
                ]
                if p.get("incidence_bias", False)
                else []
            ),
            "| requested tilt, deg | true tilt, deg (long. / trans.) | "
            + " | ".join(f"{v} {s}" for v, s in cols)
            + " |",
            "|---|---|" + "---|" * len(cols),
            *compact,
            "",
            "![registration versus tilt](registration.png)",
            "",
            "### All sources",
            "",
            "| tilt, deg | view | source | points | points to true surface, mm | "
            "surface error, mm | TRE, mm | fitness, mm | inliers | incidence bias, mm | "
            "constrained DOF | time, s | CPU time, s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
            *rows,
            "",
            "## What it shows",
            "",
            *res["findings"],
            "",
            *_discussion(res["summary"]),
            "",
            "## Targets",
            "",
            *res["targets"],
            "",
        ]
    )


def _discussion(summary: list[dict[str, Any]]) -> list[str]:
    """The study's reading, its numbers taken from the summary."""
    ok = [r for r in summary if "error" not in r]

    def tre(view: str, src: str) -> str:
        s = sorted(
            (r for r in ok if r["view"] == view and r["source"] == src), key=lambda r: r["tilt_deg"]
        )
        return ", ".join(f"{r['tre_mm'][0]:.2f}" for r in s) + " mm"

    def dof(view: str) -> str:
        v = sorted({d for r in ok if r["view"] == view for d in r["constrained_dof"]})
        return "-".join(str(d) for d in (v[0], v[-1])) if len(v) > 1 else str(v[0]) if v else "-"

    tilts = ", ".join(f"{t:g}" for t in sorted({r["tilt_deg"] for r in ok}))
    dets = [d for d in ("classical", "cnn") if any(r["source"] == d for r in ok)]
    if not dets or not any(r["view"] == "both" for r in ok):
        return []

    def exact(view: str, src: str) -> str:
        s = sorted(
            (
                r
                for r in ok
                if r["view"] == view and r["source"] == src and r.get("tre_exact_points_mm")
            ),
            key=lambda r: r["tilt_deg"],
        )
        return ", ".join(f"{r['tre_exact_points_mm'][0]:.2f}" for r in s) + " mm"

    beta = [
        r["incidence_bias_mm"][0]
        for r in ok
        if r["view"] == "transverse" and r["source"] == "cnn" and r.get("incidence_bias_mm")
    ]
    bias = (
        [
            "",
            "**The incidence bias.** A transverse sweep's weak motions are held so weakly "
            "that the detectors' own error moved it: both place the bone too near the "
            "probe where the beam meets it obliquely (the beam's width; docs/compound.md, "
            "*Incidence bias*), a pattern of a tenth of a millimetre that a slide along the "
            "flaring shaft absorbs. Registered as exact, the transverse points gave "
            + "; ".join(f"`{d}` {exact('transverse', d)}" for d in dets)
            + " over the tilts; with the bias estimated with the motion, "
            + "; ".join(f"`{d}` {tre('transverse', d)}" for d in dets)
            + (
                f" (`cnn`: beta {min(beta):.2f}-{max(beta):.2f} mm, estimated per registration)"
                if beta
                else ""
            )
            + ". Points with gross outliers (`classical` beyond 10 deg, the *points to "
            "true surface* RMS of several mm) can do worse with one more unknown.",
        ]
        if any(r.get("tre_exact_points_mm") for r in ok)
        else []
    )
    return [
        "**Views.** A longitudinal sweep images nearly one "
        "line along the bone's top, which fixes that line's height and pitch (constrained "
        f"DOF {dof('longitudinal')}); the rest is held only through the bone's shape along "
        "the line (taper, bow, flare), weakly, and no estimate of it is sound alone. A "
        f"transverse sweep images a strip of the bone's curved top over 50 mm ({dof('transverse')}), "
        "which fixes the shift across the bone and the roll; its slide along the bone only "
        "the taper and the flare hold. "
        "Together the two views hold more than either alone (constrained DOF "
        f"{dof('both')} by the 1 % criterion: some motions stay weakly held, by the bone's "
        "shape rather than by the view). TRE over the tilts ("
        + tilts
        + " deg), both sweeps: "
        + "; ".join(f"`{d}` {tre('both', d)}" for d in dets)
        + "; longitudinal alone: "
        + "; ".join(f"`{d}` {tre('longitudinal', d)}" for d in dets)
        + "; transverse alone: "
        + "; ".join(f"`{d}` {tre('transverse', d)}" for d in dets)
        + ".",
        *bias,
        "",
        "**Tilt.** The bone points' distance from the true surface (the *points to true "
        "surface* column) is what tilt changes first, and it differs by detector; the "
        "registration inherits it, and a tilted longitudinal sweep's line moves from the "
        "bone's top towards its side, where the visible bone also shrinks (the data set "
        "cards give the visible share of each frame). A registration whose TRE exceeds the "
        "start's has moved along motions its points do not hold: the weak pull towards the "
        "start (`prior`) is no substitute for data. " + " ".join(_within(ok, d) for d in dets),
    ]


def _within(ok: list[dict[str, Any]], det: str) -> str:
    """How far the tilt may go before both sweeps' TRE passes 1 mm, for one detector."""
    s = sorted(
        (r for r in ok if r["view"] == "both" and r["source"] == det), key=lambda r: r["tilt_deg"]
    )
    good = [r["tilt_deg"] for r in s if r["tre_mm"][0] <= 1.0]
    first_bad = next((r for r in s if r["tre_mm"][0] > 1.0), None)
    head = f"With the `{det}` detector's points both sweeps register "
    if not good:
        return head + "to more than 1 mm TRE at every tilt."
    if first_bad is None:
        return head + f"within 1 mm TRE at every tilt up to {s[-1]['tilt_deg']:g} deg."
    return (
        head + f"within 1 mm TRE up to {max(good):g} deg of requested tilt and to "
        f"{first_bad['tre_mm'][0]:.2f} mm at {first_bad['tilt_deg']:g} deg "
        f"({s[-1]['tre_mm'][0]:.2f} mm at {s[-1]['tilt_deg']:g} deg)."
    )


def _findings(summary: list[dict[str, Any]]) -> list[str]:
    ok = [r for r in summary if "error" not in r]
    out = []
    for view in VIEWS:
        for source in SOURCES:
            s = sorted(
                (r for r in ok if r["source"] == source and r["view"] == view),
                key=lambda r: r["tilt_deg"],
            )
            if not s:
                continue
            a, b = s[0], s[-1]
            out.append(
                f"* {view}, `{source}`: bone points {a['points_to_true_surface_rms_mm']:.2f} mm "
                f"RMS from the true surface at {a['tilt_deg']:g} deg, "
                f"{b['points_to_true_surface_rms_mm']:.2f} mm at {b['tilt_deg']:g} deg; TRE "
                + " -> ".join(f"{r['tre_mm'][0]:.2f}" for r in s)
                + f" mm over the tilts (start {a['tre_start_mm'][0]:.2f} mm); constrained DOF "
                + ", ".join("/".join(str(d) for d in r["constrained_dof"]) for r in s)
                + "."
            )
    return out


def _targets(summary: list[dict[str, Any]], results: list[dict[str, Any]]) -> list[str]:
    ok = [r for r in summary if "error" not in r]
    single = [
        row
        for res_ in results
        for row in res_["rows"]
        if "error" not in row and row["view"] != "both"
    ]
    det = [r for r in single if r["source"] in ("classical", "cnn")]
    wall = np.array([r["register_s"] for r in det])
    cpu = np.array([r.get("register_cpu_s", np.nan) for r in det])
    slow = max(det, key=lambda r: r.get("register_cpu_s", r["register_s"]))
    if np.all(np.isfinite(cpu)):
        speed = (
            "* registration of one 195-frame sweep's points <= 2 s (building the model's "
            f"samples included): CPU time mean {cpu.mean():.2f} s, worst {cpu.max():.2f} s "
            f"({slow['view']} {slow['source']} at {slow['tilt']:g} deg) over {cpu.size} "
            f"single-sweep registrations of the detectors' points; wall time (the host's load above) mean "
            f"{wall.mean():.2f} s, worst {wall.max():.2f} s: "
            f"**{'met' if cpu.max() <= 2 else ('met on average' if cpu.mean() <= 2 else 'not met')}"
            " in CPU time**" + ("" if wall.max() <= 2 else ", not in wall time on this host") + "."
        )
    else:
        speed = (
            "* registration of one 195-frame sweep's points <= 2 s: wall time mean "
            f"{wall.mean():.2f} s, worst {wall.max():.2f} s over {wall.size} registrations: "
            f"**{'met' if wall.max() <= 2 else 'not met'}**."
        )
    zero = [
        r
        for r in ok
        if r["tilt_deg"] == 0 and r["source"] in ("classical", "cnn") and r["view"] != "both"
    ]
    met = [r for r in zero if r["tre_mm"][0] <= 1.0]
    both0 = [
        r
        for r in ok
        if r["tilt_deg"] == 0 and r["source"] in ("classical", "cnn") and r["view"] == "both"
    ]
    both_met = [r for r in both0 if r["tre_mm"][0] <= 1.0]
    return [
        speed,
        "* TRE <= 1 mm at 0 deg on the simulated forearm, one sweep (mean over trials): "
        + ", ".join(f"{r['view']} {r['source']} {r['tre_mm'][0]:.2f} mm" for r in zero)
        + ": **"
        + ("met by " + ", ".join(f"{r['view']} {r['source']}" for r in met) if met else "not met")
        + "**"
        + (
            "; both sweeps together: "
            + ", ".join(
                f"{r['source']} {r['tre_mm'][0]:.2f} mm (worst landmark of any trial "
                f"{r['tre_max_mm']:.2f} mm)"
                for r in both0
            )
            + f": **{'met' if both_met else 'not met'}"
            + (" by " + ", ".join(r["source"] for r in both_met) if both_met else "")
            + "**"
            if both0
            else ""
        )
        + ".",
    ]


def _true_tilt(man: dict[str, Any], tilt: float) -> float | None:
    for sw in man["details"]["sweeps"]:
        if float(sw["tilt_deg"]) == tilt and sw.get("true_offsets_at_start_deg"):
            o = sw["true_offsets_at_start_deg"]
            return float(o["out_of_plane"] if sw["tilt_axis"] == "x" else o["in_plane"])
    return None


def main(argv: list[str] | None = None) -> int:
    from usacq import __version__, datasets

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT / "data"))
    p.add_argument("--trials", type=int, default=5)
    p.add_argument(
        "--sources", nargs="+", choices=SOURCES, default=list(SOURCES), help="bone point sources"
    )
    p.add_argument("--frame-step", type=int, default=1, help="detect the bone in every N-th frame")
    p.add_argument(
        "--tilts", type=float, nargs="+", default=None, help="tilts to run, deg (default: all)"
    )
    p.add_argument("--angle", type=float, default=5.0, help="start rotation, deg")
    p.add_argument("--shift", type=float, default=5.0, help="start translation, mm")
    p.add_argument("--prior", type=float, default=1e-4, help="register(prior=...)")
    p.add_argument(
        "--no-incidence-bias",
        action="store_true",
        help="register the points as exact (no beams: the incidence bias not estimated)",
    )
    p.add_argument("--seed", type=int, default=2021)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--scheduler", default=None, help="dask scheduler address (default: local)")
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "registration.md"))
    p.add_argument("--no-write", action="store_true")
    p.add_argument(
        "--render", metavar="JSON", help="write the markdown and plot of a previous run's JSON"
    )
    args = p.parse_args(argv)
    if args.render:
        res = json.loads(Path(args.render).read_text())
        res["findings"] = _findings(res["summary"])
        res["targets"] = _targets(res["summary"], res["tilts"])
        out = Path(args.out)
        _plot(res["summary"], out.with_name("registration.png"))
        out.write_text(_markdown(res, [a for a in res.get("argv", []) if a != "--no-write"]))
        return 0
    mans = {}
    for view, name in DATASETS.items():
        folder = Path(args.data) / name
        if not (folder / "manifest.json").exists():
            datasets.make(name, args.data)
        mans[view] = json.loads((folder / "manifest.json").read_text())
    params = mans["longitudinal"]["parameters"]
    specs = []
    for t in params["tilts_deg"]:
        if args.tilts is not None and float(t) not in args.tilts:
            continue
        paths, true = {}, {}
        for view, man in mans.items():
            sw = next(s for s in man["details"]["sweeps"] if float(s["tilt_deg"]) == float(t))
            paths[view] = str(Path(args.data) / DATASETS[view] / sw["files"]["sequence"])
            true[view] = _true_tilt(man, float(t))
        specs.append(
            {
                "paths": paths,
                "tilt_deg": float(t),
                "true_tilt_deg": true,
                "region": params["region"],
                "placement": params["placement"],
                "trials": args.trials,
                "angle_deg": args.angle,
                "shift_mm": args.shift,
                "prior": args.prior,
                "incidence_bias": not args.no_incidence_bias,
                "seed": args.seed,
                "sources": list(args.sources),
                "frame_step": args.frame_step,
            }
        )
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    results = _run_all(specs, args.scheduler, args.workers)
    wall = time.perf_counter() - t0
    summary = summarise(results)
    res = {
        "date": date.today().isoformat(),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load": load,
        "load_end": os.getloadavg()[0],
        "version": __version__,
        "cluster": args.scheduler or f"LocalCluster, {args.workers} workers x 1 thread",
        "wall_s": wall,
        "parameters": {
            "trials": args.trials,
            "angle_deg": args.angle,
            "shift_mm": args.shift,
            "prior": args.prior,
            "incidence_bias": not args.no_incidence_bias,
            "seed": args.seed,
            "datasets": DATASETS,
            "sources": list(args.sources),
            "frame_step": args.frame_step,
            "tilts": args.tilts,
        },
        "summary": summary,
        "findings": _findings(summary),
        "targets": _targets(summary, results),
        "tilts": results,
        "argv": [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--no-write"],
    }
    print(json.dumps(res, indent=2))
    if not args.no_write:
        out = Path(args.out)
        _plot(summary, out.with_name("registration.png"))
        out.write_text(_markdown(res, argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
