"""B-mode simulator benchmark: frames/s on one core, stage times, bone brightness vs tilt.

Run::

    python benchmarks/bmode.py [--frames 60] [--out docs/results/bmode.md]
                               [--montage docs/results/bmode_tilt.png]

Prints JSON to stdout; with ``--out`` also writes the markdown report, with
``--montage`` a PNG of the forearm frames at 0/5/10/15/20 deg tilt.  The process is
pinned to one CPU core (``os.sched_setaffinity``) so every library thread shares it.
Throughput is given in frames/s and as ratios to two baselines timed in the same
process on the same frames: the ray casting alone (the simulator's own rays), and a
plain ``scipy.signal.fftconvolve`` of a complex map of the beam-grid size with the
PSF at the focus (what a single shift-invariant convolution costs).

Tilt curves: the linear probe on the forearm over the radius crest
(``bone_facing_point``), held at 5 N (indentation solved with the simulator's contact
model at every tilt), tilted about the contact point out of plane (about ``x_tcp``)
and in plane (about ``y_tcp``); and a flat bone plate 20 mm deep in a gel block (the
angular law without the curvature of the radius).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import scipy.signal
import trimesh

from usacq.rig import ProbeGeometry
from usacq.sim.scenes import Scene, load_scene, scene_from_dict
from usacq.sim.ultrasound import (
    BModeConfig,
    BModeFrame,
    UltrasoundSimulator,
    bone_facing_point,
    contact_pose,
)

TILTS = (0.0, 5.0, 10.0, 15.0, 20.0)


def pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def sweep_poses(pose: np.ndarray, n: int, step: float = 2e-4) -> list[np.ndarray]:
    """A sweep along the probe's elevation axis (``y_tcp``), ``step`` per frame."""
    out = []
    for i in range(n):
        q = pose.copy()
        q[:3, 3] += (i - n // 2) * step * pose[:3, 1]
        out.append(q)
    return out


def throughput(scene: Scene, probe: str, frames: int, engine: str) -> dict[str, object]:
    cfg = BModeConfig(engine=engine)
    sim = UltrasoundSimulator(scene, probe, cfg, seed=0)
    poses = sweep_poses(contact_pose(scene, 0.003, point=bone_facing_point(scene)), frames)
    for q in poses[:3]:
        sim.frame(q, 0.0)
    t0 = time.perf_counter()
    for i, q in enumerate(poses):
        sim.frame(q, 0.04 * i)
    total = time.perf_counter() - t0
    # stages (private methods, timed one by one on the same poses)
    stages = {"trace": 0.0, "echo_map": 0.0, "envelope": 0.0, "display": 0.0, "ground_truth": 0.0}
    for i, q in enumerate(poses):
        t = 0.04 * i
        s0 = time.perf_counter()
        geo = sim._trace(q, t)
        s1 = time.perf_counter()
        cmap = sim._echo_map(geo)
        s2 = time.perf_counter()
        env = sim._envelope(cmap, t)
        s3 = time.perf_counter()
        sim._display(env)
        s4 = time.perf_counter()
        sim._ground_truth(geo)
        s5 = time.perf_counter()
        for k, dt in zip(stages, (s1 - s0, s2 - s1, s3 - s2, s4 - s3, s5 - s4), strict=True):
            stages[k] += dt
    # baselines in the same process
    t0 = time.perf_counter()
    for i, q in enumerate(poses):
        sim._trace(q, 0.04 * i)
    rays = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    n, lines = sim.samples, sim.beams.lines
    field = (rng.standard_normal((n, lines)) + 1j * rng.standard_normal((n, lines))).astype(
        np.complex64
    )
    i_f = int(sim.transmit_focus / sim.spacing)
    psf = np.outer(sim._axial, sim._lateral[i_f]).astype(np.float32)
    t0 = time.perf_counter()
    for _ in poses:
        scipy.signal.fftconvolve(field, psf, mode="same")
    conv = time.perf_counter() - t0
    per = total / frames
    return {
        "scene": scene.name,
        "probe": probe,
        "engine": sim._skin.engine
        + ("+embree" if sim._skin.engine == "trimesh" and trimesh.ray.has_embree else ""),
        "image": [cfg.height, cfg.width],
        "beam_grid": [n, lines],
        "elevation_rays": cfg.elevation_rays,
        "frames": frames,
        "ms_per_frame": 1e3 * per,
        "frames_per_s": 1.0 / per,
        "stage_ms": {k: 1e3 * v / frames for k, v in stages.items()},
        "baseline_ms": {"ray_casting": 1e3 * rays / frames, "fftconvolve": 1e3 * conv / frames},
        "ratio_to_ray_casting": total / rays,
        "ratio_to_fftconvolve": total / conv,
    }


# ---------------------------------------------------------------- tilt curves


def bone_metrics(frame: BModeFrame, dr: float) -> dict[str, float]:
    """Brightness of the bone line in one frame (full-bone band, coupled columns)."""
    m = frame.full_bone_mask & frame.coupled[None, :]
    cols = np.flatnonzero(m.any(axis=0))
    if cols.size == 0:
        return {"grey_contrast": 0.0, "display_intensity": 0.0, "echo_intensity": 0.0, "columns": 0}
    dy = frame.pixel_spacing[1]
    lo, hi = int(round(4e-3 / dy)), int(round(1e-3 / dy))
    img = frame.image.astype(np.float64)
    lin = 10.0 ** ((img * dr / 255.0 - dr) / 10.0)  # display grey back to intensity
    grey, disp, tissue = [], [], []
    for c in cols:
        r = int(frame.full_bone_rows[c])
        band = m[:, c]
        above = slice(max(0, r - lo), max(1, r - hi))
        grey.append(img[band, c].max() - img[above, c].mean())
        disp.append(lin[band, c].mean())
        tissue.append(lin[above, c].mean())
    con = frame.bone_contrast_db[cols]
    echo = 10.0 ** (np.nan_to_num(con, nan=-60.0) / 10.0)  # bone echo / tissue speckle
    return {
        "grey_contrast": float(np.mean(grey)),
        "display_intensity": float(np.mean(disp) / np.mean(tissue)),
        "echo_intensity": float(np.mean(echo)),
        "columns": int(cols.size),
        "visible_columns": int(np.isfinite(frame.bone_rows).sum()),
    }


def indentation_at(scene: Scene, pose_fn, force: float) -> float:  # type: ignore[no-untyped-def]
    """Push along the probe axis that gives ``force`` (N) with the simulator's contact model."""
    from usacq.sim.contact import ContactModel, ContactParams, sample_probe_face

    face = sample_probe_face(ProbeGeometry.linear_l14_5())
    model = ContactModel(face, scene.grid, ContactParams(stiffening=scene.tissue.stiffening))

    def f(d: float) -> float:
        model.reset()
        t2s = scene.base2scene @ pose_fn(d)
        res = model.evaluate(t2s, commit=True)
        for _ in range(3):  # converge the feet of the normals (quasi-static)
            res = model.evaluate(t2s, commit=True)
        return res.normal_force

    lo, hi = -0.02, 0.02  # a tilted face can touch with its edge before the TCP does
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if f(mid) < force:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def plate_scene() -> Scene:
    top, depth = 0.05, 0.02
    return scene_from_dict(
        {
            "name": "bone_plate",
            "kind": "phantom",
            "placement": {"origin": [0.55, 0.0, 0.10], "yaw_deg": 90.0},
            "surface": {
                "type": "tilted_plane",
                "top": top,
                "tilt_deg": 0.0,
                "size": [0.15, 0.10, 0.05],
            },
            "grid": {"x": [-0.07, 0.07], "y": [-0.045, 0.045], "spacing": 0.001},
            "tissue": {
                "max_depth": 0.06,
                "layers": [{"name": "gel_wax", "thickness": math.inf, "youngs_modulus": 150e3}],
            },
            "bones": [
                {
                    "name": "plate",
                    "type": "box",
                    "center": [0.0, 0.0, top - depth - 0.005],
                    "extents": [0.12, 0.08, 0.01],
                }
            ],
            "contact": {"xy": [0.0, 0.0]},
        }
    )


def tilt_curves(
    scene: Scene,
    point: np.ndarray | None,
    force: float | None,
    indentation: float = 0.003,
    heading: float | None = None,
    modes: tuple[str, ...] = ("out_of_plane", "in_plane"),
) -> tuple[dict[str, object], dict[str, list]]:
    sim = UltrasoundSimulator(scene, "linear", BModeConfig(), seed=1)
    dr = sim.config.dynamic_range_db
    out: dict[str, object] = {"scene": scene.name, "force_N": force}
    images: dict[str, list] = {}
    for mode in modes:
        rows = []
        images[mode] = []
        for a in TILTS:

            def pose_fn(d: float, a: float = a, mode: str = mode) -> np.ndarray:
                tilt = {mode: math.radians(a)}
                return contact_pose(scene, d, point=point, heading=heading, **tilt)

            d = indentation_at(scene, pose_fn, force) if force is not None else indentation
            fr = sim.frame(pose_fn(d), 0.0)
            met = bone_metrics(fr, dr)
            met.update({"tilt_deg": a, "indentation_mm": 1e3 * d})
            rows.append(met)
            images[mode].append(fr.image)
        ref = rows[0]
        for r in rows:
            for key in ("grey_contrast", "display_intensity", "echo_intensity"):
                r[f"{key}_rel"] = r[key] / ref[key] if ref[key] else float("nan")
            r["cos_law"] = math.cos(math.radians(r["tilt_deg"]))
        out[mode] = rows
    return out, images


def montage(rows: list[tuple[str, list]], path: Path, spacing: tuple[float, float]) -> None:
    """One row of frames per (label, images); columns 0/5/10/15/20 deg; true aspect ratio."""
    tiles = []
    for name, images in rows:
        row = []
        for a, img in zip(TILTS, images, strict=True):
            h, w = img.shape
            scale = spacing[1] / spacing[0]
            size = (w // 2, int(round(h * scale / 2)))
            tile = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            tile = cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR)
            cv2.putText(
                tile,
                f"{name} {a:.0f} deg",
                (6, tile.shape[0] - 8),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.42,
                (80, 220, 255),
                1,
                cv2.LINE_AA,
            )
            row.append(tile)
            row.append(np.full((tile.shape[0], 3, 3), 255, np.uint8))
        tiles.append(np.hstack(row[:-1]))
        tiles.append(np.full((3, tiles[-1].shape[1], 3), 255, np.uint8))
    cv2.imwrite(str(path), np.vstack(tiles[:-1]))


# ---------------------------------------------------------------- report


def markdown(res: dict[str, object], argv: list[str]) -> str:
    lines = [
        "# B-mode simulator benchmark",
        "",
        f"Run on {res['date']} with `python {' '.join(argv)}` ({res['machine']}, Python "
        f"{res['python']}, {res['cpu']} of {res['cores']}; shared machine, 1-min load average "
        f"{res['load_average_start']:.1f} at the start and {res['load_average_end']:.1f} at the "
        f"end). Embree (`embreex`) available: {res['embree']}.",
        "",
        "## Throughput at 256 x 512 on one core",
        "",
        "Frames of an elevational sweep (0.2 mm per frame) over the radius; default `BModeConfig` (256 lines, 5 "
        "elevation sub-rays). Baselines are timed in the same process on the same frames.",
        "",
        "| scene | probe | engine | beam grid | ms/frame | frames/s | target | x ray casting |"
        " x fftconvolve |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in res["throughput"]:  # type: ignore[attr-defined]
        ok = "met" if t["frames_per_s"] >= 20 else "NOT met"
        lines.append(
            f"| {t['scene']} | {t['probe']} | {t['engine']} | {t['beam_grid'][0]} x "
            f"{t['beam_grid'][1]} | {t['ms_per_frame']:.1f} | {t['frames_per_s']:.1f} | "
            f">= 20 ({ok}) | {t['ratio_to_ray_casting']:.2f} | {t['ratio_to_fftconvolve']:.2f} |"
        )
    lines += [
        "",
        "Stage times (ms per frame) and baselines:",
        "",
        "| scene | engine | trace | echo map | envelope | display | ground truth |"
        " ray casting alone | fftconvolve |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in res["throughput"]:  # type: ignore[attr-defined]
        s, b = t["stage_ms"], t["baseline_ms"]
        lines.append(
            f"| {t['scene']} | {t['engine']} | {s['trace']:.1f} | {s['echo_map']:.1f} | "
            f"{s['envelope']:.1f} | {s['display']:.1f} | {s['ground_truth']:.1f} | "
            f"{b['ray_casting']:.1f} | {b['fftconvolve']:.1f} |"
        )
    for key, title in (
        ("forearm", "Forearm, longitudinal view of the radius, linear probe, 5 N"),
        ("forearm_transverse", "Forearm, transverse view of the radius (tilt along the bone), 5 N"),
        ("plate", "Flat bone plate 20 mm deep in gel, 3 mm push"),
    ):
        cur = res["tilt"][key]  # type: ignore[index]
        lines += [
            "",
            f"## Bone line vs tilt: {title}",
            "",
            "`grey` = peak grey in the bone band minus the tissue 1-4 mm above; "
            "`display` = mean display intensity in the band over the tissue above; "
            "`echo` = returned bone echo over the tissue speckle (model, before the image). "
            "All relative to 0 deg; `cos` is the n = 1 law.",
            "",
            "| tilt (deg) | push (mm) | out: grey | out: display | out: echo | "
            "in: grey | in: display | in: echo | cos |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for ro, ri in zip(
            cur["out_of_plane"], cur.get("in_plane", cur["out_of_plane"]), strict=True
        ):
            lines.append(
                f"| {ro['tilt_deg']:.0f} | {ro['indentation_mm']:.1f} / {ri['indentation_mm']:.1f}"
                f" | {ro['grey_contrast_rel']:.2f} | {ro['display_intensity_rel']:.3f} | "
                f"{ro['echo_intensity_rel']:.3f} | {ri['grey_contrast_rel']:.2f} | "
                f"{ri['display_intensity_rel']:.3f} | {ri['echo_intensity_rel']:.3f} | "
                f"{ro['cos_law']:.3f} |"
            )
    lines += [
        "",
        "The transverse table repeats the out-of-plane columns in the in-plane ones (only the "
        "tilt along the bone is run there).",
        "",
        "Montage `docs/results/bmode_tilt.png` (forearm at 5 N; rows: longitudinal view tilted "
        "out of plane, longitudinal in plane, transverse view tilted out of plane, i.e. along "
        "the radius; columns 0, 5, 10, 15, 20 deg).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", type=Path, default=None, help="markdown report")
    ap.add_argument("--montage", type=Path, default=None, help="PNG of the tilted frames")
    args = ap.parse_args(argv)
    cpu = pin_one_core()
    res: dict[str, object] = {
        "date": date.today().isoformat(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "cpu": cpu,
        "embree": bool(trimesh.ray.has_embree),
        "load_average_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "cores": os.cpu_count(),
    }
    forearm = load_scene("forearm")
    lower_back = load_scene("lower_back")
    runs = [(forearm, "linear", "numpy"), (lower_back, "convex", "numpy")]
    if trimesh.ray.has_embree:
        runs.append((forearm, "linear", "trimesh"))
    res["throughput"] = [throughput(s, p, args.frames, e) for s, p, e in runs]
    point = bone_facing_point(forearm)
    fore, images = tilt_curves(forearm, point, force=5.0)
    trans, t_images = tilt_curves(
        forearm,
        point,
        force=5.0,
        heading=forearm.probe_heading + math.pi / 2,
        modes=("out_of_plane",),
    )
    plate, _ = tilt_curves(plate_scene(), None, force=None)
    res["tilt"] = {"forearm": fore, "forearm_transverse": trans, "plate": plate}
    if args.montage is not None:
        sim = UltrasoundSimulator(forearm, "linear", BModeConfig())
        rows = [
            ("long. out-of-plane", images["out_of_plane"]),
            ("long. in-plane", images["in_plane"]),
            ("transverse out-of-plane", t_images["out_of_plane"]),
        ]
        montage(rows, args.montage, (sim.grid.dx, sim.grid.dy))
    res["load_average_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    if args.out is not None:
        args.out.write_text(markdown(res, ["benchmarks/bmode.py", *(argv or sys.argv[1:])]))
    json.dump(res, sys.stdout, indent=1, default=float)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
