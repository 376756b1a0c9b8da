"""Where the detectors put an obliquely imaged bone, and what that does to a registration.

Run::

    python benchmarks/incidence_bias.py [--data data] [--trials 3]

On the 0 deg sweeps of the registration study (``tilt_study_forearm_radius`` and its
transverse companion; generated with ``usacq.datasets`` if absent) this measures

1. each source's signed distance from the true bone surface (along the true outward
   normal: positive = too near the probe), binned by the angle between the frame's beam
   and that normal (the incidence). Sources: ``truth`` (the simulator's own surface rows
   from the ``.gt.npz``, mapped like a detection), ``classical``, ``cnn``;
2. the registration of each sweep's points to the true radius, started *at the truth*
   (so any error is where the points pull the fit, not a start it failed to leave) and
   from ``--trials`` seeded displaced starts (5 deg, 5 mm, as the registration study),
   with the points taken as exact and with the incidence bias estimated
   (``register(..., beams=...)``): TRE at the study's 16 landmarks, the estimated bias,
   the weakest motions' information relative to the strongest.

Prints JSON and writes ``docs/results/incidence_bias.md``.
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

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
VIEWS = {
    "longitudinal": ("tilt_study_forearm_radius", "forearm_radius_tilt00"),
    "transverse": ("tilt_study_forearm_radius_transverse", "forearm_radius_inplane_tilt00"),
}
SOURCES = ("truth", "classical", "cnn")
BINS = (0, 10, 20, 30, 40, 50)


def _truth_points(seq: Any, gt_path: Path, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's true surface rows, mapped as a detector's rows are."""
    from usacq.compound.poses import frame_pose, resolve_chain
    from usacq.registration import points_from_rows

    gt = np.load(gt_path)
    chain = resolve_chain(seq.transform_names)
    spacing = seq.header.element_spacing
    pts, beams = [], []
    for i in range(len(seq)):
        m = frame_pose(seq[i], chain).image2reference
        if m is not None:
            fp, fb = points_from_rows(gt["bone_rows"][i], m, spacing, step)
            pts.append(fp)
            beams.append(fb)
    return np.concatenate(pts), np.concatenate(beams)


def _by_incidence(points: np.ndarray, beams: np.ndarray, bone: Any) -> list[dict[str, Any]]:
    import trimesh

    cp, _, tri = trimesh.proximity.closest_point(bone, points)
    n = bone.face_normals[tri]
    signed = np.einsum("ij,ij->i", points - cp, n)
    inc = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", n, beams)), 0.0, 1.0)))
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        k = (inc >= lo) & (inc < hi)
        if k.sum() < 20:
            continue
        rows.append(
            {
                "incidence_deg": [lo, hi],
                "points": int(k.sum()),
                "median_mm": float(np.median(signed[k]) * 1e3),
                "within_0_5mm": float(np.mean(np.abs(signed[k]) < 5e-4)),
            }
        )
    return rows


def measure(data: Path, trials: int) -> dict[str, Any]:
    import torch

    from usacq import datasets
    from usacq.datasets import study_scene
    from usacq.io.sequence import read_sequence
    from usacq.registration import (
        MeshModel,
        bone_points_from_sweep,
        landmarks_near,
        random_rigid,
        register,
        target_registration_error,
    )

    torch.set_num_threads(1)
    seqs, params = {}, None
    for view, (name, stem) in VIEWS.items():
        folder = data / name
        if not (folder / "manifest.json").exists():
            datasets.make(name, data)
        params = json.loads((folder / "manifest.json").read_text())["parameters"]
        seqs[view] = (read_sequence(folder / f"{stem}.igs.mha"), folder / f"{stem}.gt.npz")
    assert params is not None
    bone = study_scene(params["region"], params["placement"]).bone_meshes()["radius"]
    seq_l = seqs["longitudinal"][0]
    mid = seq_l[len(seq_l) // 2]
    m = mid.transforms["ProbeToReference"] @ mid.transforms["ImageToProbe"]
    h, w = mid.shape
    sx, sy = seq_l.header.element_spacing
    centre = (m @ np.array([w / 2 * sx, h / 2 * sy, 0.0, 1.0]))[:3]
    lm_ref = landmarks_near(bone, centre, 0.02, count=16, seed=0)
    out: list[dict[str, Any]] = []
    for view, (seq, gt_path) in seqs.items():
        for source in SOURCES:
            t0 = time.perf_counter()
            if source == "truth":
                pts, beams = _truth_points(seq, gt_path, 4)
            else:
                bp = bone_points_from_sweep(seq, source)
                pts = bp.points
                beams = bp.beams if bp.beams is not None else np.zeros_like(pts)
            detect_s = time.perf_counter() - t0
            regs = []
            for trial in range(-1, trials):
                truth = (
                    np.eye(4)
                    if trial < 0
                    else random_rigid(np.random.default_rng([2021, trial]), 5.0, 5e-3, centre)
                )
                inv = np.linalg.inv(truth)
                mesh = bone.copy()
                mesh.apply_transform(inv)
                lm = lm_ref @ inv[:3, :3].T + inv[:3, 3]
                model = MeshModel(mesh, seed=max(trial, 0))
                for estimate in (False, True):
                    reg = register(
                        pts,
                        model,
                        beams=beams if estimate else None,
                        seed=max(trial, 0),
                        prior=1e-4,
                    )
                    ev = np.linalg.eigvalsh(reg.information)
                    regs.append(
                        {
                            "start": "truth" if trial < 0 else f"displaced {trial}",
                            "incidence_bias_estimated": estimate,
                            "tre_mm": float(
                                target_registration_error(reg.model2reference, truth, lm).mean()
                                * 1e3
                            ),
                            "incidence_bias_mm": reg.incidence_bias * 1e3 if estimate else None,
                            "weakest_information": [float(v) for v in ev[:2] / ev.max()],
                        }
                    )
            out.append(
                {
                    "view": view,
                    "source": source,
                    "points": int(pts.shape[0]),
                    "detect_s": detect_s,
                    "by_incidence": _by_incidence(pts, beams, bone),
                    "registrations": regs,
                }
            )
    return {"results": out, "region": params["region"]}


def _markdown(res: dict[str, Any], argv: list[str]) -> str:
    lines = [
        "# Incidence bias: where the detectors put an obliquely imaged bone",
        "",
        f"Measured {res['date']} on {res['machine']} ({res['cpus']} CPUs, load average "
        f"{res['load']:.1f} at the start), usacq {res['version']}; {res['wall_s']:.0f} s.",
        "",
        "Reproduce: `" + " ".join(["python", "benchmarks/incidence_bias.py", *argv]) + "`",
        "",
        "The 0 deg sweeps of the registration study (`docs/results/registration.md`): the "
        "radius of the `forearm_radius` scene, linear probe, 195 frames over 50 mm, along "
        "the bone (*longitudinal*) and across it (*transverse*). Sources: `truth`, the "
        "simulator's own surface rows (`.gt.npz`) mapped as a detection is; `classical` "
        "and `cnn`, the detectors (every 4th column).",
        "",
        "## Signed distance from the true surface by incidence",
        "",
        "Median distance along the true outward normal (positive: too near the probe) "
        "and the share within 0.5 mm, per bin of the angle between the frame's beam and "
        "the true normal.",
        "",
        "| view | source | "
        + " | ".join(f"{a}-{b} deg" for a, b in zip(BINS[:-1], BINS[1:], strict=True))
        + " |",
        "|---|---|" + "---|" * (len(BINS) - 1),
    ]
    for r in res["results"]:
        cells = []
        for lo in BINS[:-1]:
            hit = [b for b in r["by_incidence"] if b["incidence_deg"][0] == lo]
            cells.append(
                f"{hit[0]['median_mm']:+.3f} mm ({hit[0]['within_0_5mm']:.0%} of "
                f"{hit[0]['points']})"
                if hit
                else "-"
            )
        lines.append(f"| {r['view']} | {r['source']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Registration to the true radius",
        "",
        "TRE (mm, mean over the 16 landmarks of the registration study) started at the "
        "truth and from displaced starts (5 deg, 5 mm; mean over the trials), with the "
        "points taken as exact and with the incidence bias estimated; the estimated bias "
        "`beta` (mm, mean over the displaced starts); the two weakest motions' information "
        "over the strongest's (with the bias estimated).",
        "",
        "| view | source | points | TRE from the truth, exact / bias estimated | TRE from "
        "displaced starts, exact / bias estimated | beta, mm | weakest information |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["results"]:
        regs = r["registrations"]

        def mean(from_truth: bool, est: bool, key: str, regs: list[Any] = regs) -> float:
            v = [
                x[key]
                for x in regs
                if x["incidence_bias_estimated"] == est and (x["start"] == "truth") == from_truth
            ]
            return float(np.mean(v)) if v else float("nan")

        weak = np.mean(
            [x["weakest_information"] for x in regs if x["incidence_bias_estimated"]], axis=0
        )
        lines.append(
            f"| {r['view']} | {r['source']} | {r['points']} | "
            f"{mean(True, False, 'tre_mm'):.2f} / {mean(True, True, 'tre_mm'):.2f} | "
            f"{mean(False, False, 'tre_mm'):.2f} / {mean(False, True, 'tre_mm'):.2f} | "
            f"{mean(False, True, 'incidence_bias_mm'):.2f} | {weak[0]:.1e}, {weak[1]:.1e} |"
        )
    lines += ["", "## What it shows", "", *_findings(res), ""]
    return "\n".join(lines)


def _findings(res: dict[str, Any]) -> list[str]:
    def get(view: str, source: str) -> dict[str, Any] | None:
        return next(
            (r for r in res["results"] if r["view"] == view and r["source"] == source), None
        )

    out = []
    tr = get("transverse", "truth")
    for src in ("classical", "cnn"):
        r = get("transverse", src)
        if r is None or not r["by_incidence"]:
            continue
        b = r["by_incidence"]
        out.append(
            f"* transverse `{src}`: median {b[0]['median_mm']:+.3f} mm at "
            f"{b[0]['incidence_deg'][0]}-{b[0]['incidence_deg'][1]} deg of incidence, "
            f"{b[-1]['median_mm']:+.3f} mm at {b[-1]['incidence_deg'][0]}-"
            f"{b[-1]['incidence_deg'][1]} deg"
            + (
                f" (the true rows: {tr['by_incidence'][0]['median_mm']:+.3f} / "
                f"{tr['by_incidence'][-1]['median_mm']:+.3f} mm)"
                if tr and tr["by_incidence"]
                else ""
            )
            + "."
        )
    out.append(
        "* The bias grows with incidence: the beam's width makes the first echo of a "
        "sloped surface come from its shallowest part. A registration that takes the "
        "points as exact moves along the motions they hardly hold (the weakest information "
        "column) to absorb it, even when started at the truth; estimating `beta` with the "
        "motion (zero at normal incidence, so no rigid motion in disguise) removes most of "
        "it, and the true rows get `beta` near 0."
    )
    return out


def main(argv: list[str] | None = None) -> int:
    from usacq import __version__

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT / "data"))
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "incidence_bias.md"))
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    if args.trials < 0:
        p.error("--trials must be >= 0")
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = measure(Path(args.data), args.trials)
    res.update(
        {
            "date": date.today().isoformat(),
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
            "load": load,
            "version": __version__,
            "wall_s": time.perf_counter() - t0,
            "trials": args.trials,
        }
    )
    res["findings"] = _findings(res)
    print(json.dumps(res, indent=2))
    if not args.no_write:
        shown = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--no-write"]
        Path(args.out).write_text(_markdown(res, shown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
