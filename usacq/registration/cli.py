"""``usacq register``: bone points of a sweep registered to a bone mesh (the command's face)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_parser", "run"]

EXIT_USAGE = 2
EXIT_FAILED = 1


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``register`` to the ``usacq`` subcommands."""
    r = sub.add_parser(
        "register",
        help="register a sweep's bone surface to a bone mesh (CT/MRI or simulated)",
        description=(
            "Detect the bone in every frame of a tracked sweep (bone_eval), map it into the "
            "reference frame, and register those points rigidly to a bone mesh (several "
            "starts, robust point-to-plane ICP). Writes an ITK transform file that 3D "
            "Slicer loads (model -> reference; docs/compound.md) and prints fitness and "
            "inlier ratio."
        ),
    )
    r.add_argument("sweep", help="sequence file (.igs.mha)")
    r.add_argument("--mesh", required=True, help="bone mesh (.stl, .obj, .ply), model frame")
    r.add_argument(
        "--mesh-units",
        choices=["mm", "m"],
        default="mm",
        help="units of the mesh file (default mm, as CT/MRI exports)",
    )
    r.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="TRANSFORM",
        help="transform file (.h5, .tfm, .txt): model -> reference, for 3D Slicer",
    )
    r.add_argument("--points", metavar="FILE", help="write the bone points (.csv or .fcsv, mm)")
    r.add_argument("--detector", default="classical", help="bone_eval detector: classical or cnn")
    r.add_argument(
        "--initial",
        metavar="TRANSFORM",
        help="initial model -> reference guess (a transform file); default identity",
    )
    r.add_argument("--column-step", type=int, default=4, help="keep every n-th column's point")
    r.add_argument(
        "--inlier-distance", type=float, default=1.0, help="inlier distance, mm (default 1)"
    )
    r.add_argument(
        "--exact-points",
        action="store_true",
        help="take the bone points as exact (do not estimate the incidence bias: the "
        "shift towards the probe of surfaces the beam meets obliquely)",
    )
    r.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    r.add_argument("--json", action="store_true", help="print the report as JSON")
    r.set_defaults(func=run)
    return r


def _fail(msg: str) -> int:
    print(f"usacq register: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _units_hint(mesh_size: float, points_size: float, units: str) -> str:
    """A hint when the mesh is about 1000 times off the points' size (mm taken for m)."""
    r = mesh_size / points_size if points_size > 0 else math.nan
    if units == "mm" and r < 0.03:
        return (
            f"; the mesh is {1 / r:.0f} times smaller than the bone points: "
            "if its file is in metres, give --mesh-units m"
        )
    if units == "m" and r > 300:
        return (
            f"; the mesh is {r:.0f} times larger than the bone points: "
            "if its file is in mm, give --mesh-units mm"
        )
    return "; do the mesh and the sweep overlap? (an --initial guess brings them together)"


def run(args: argparse.Namespace) -> int:
    """Run ``usacq register``; 0 on success, 2 on bad input, 1 when the registration
    fails (no point near the mesh: nothing written); one line on stderr."""
    import trimesh

    from bone_eval.detectors import DetectorUnavailableError
    from usacq.compound.files import about, input_problem, output_problem, same_file
    from usacq.io.sequence import SequenceError
    from usacq.registration import (
        bone_points_from_sweep,
        read_transform,
        register,
        write_points,
        write_transform,
    )

    sweep, mesh_path, out = Path(args.sweep), Path(args.mesh), Path(args.output)
    for p in (sweep, mesh_path):
        if (problem := input_problem(p)) is not None:
            return _fail(problem)
    if out.suffix.lower() not in (".h5", ".hdf5", ".tfm", ".txt", ".mat"):
        return _fail(f"{out}: expected a .h5, .tfm or .txt transform file")
    outputs = [out, *([Path(args.points)] if args.points else [])]
    if len(outputs) == 2 and same_file(*outputs):
        return _fail(f"{out}: given as both -o and --points")
    for q in outputs:
        if (problem := output_problem(q)) is not None:
            return _fail(problem)
        for given, what in ((sweep, "sweep"), (mesh_path, "mesh")):
            if same_file(q, given):
                return _fail(
                    f"{q}: is the input {what}; give another output "
                    "(--overwrite never replaces an input)"
                )
        if q.exists() and not args.overwrite:
            return _fail(f"{q}: exists (use --overwrite)")
    if args.column_step < 1 or not args.inlier_distance > 0:
        return _fail("--column-step must be >= 1 and --inlier-distance > 0")
    try:
        mesh = trimesh.load_mesh(str(mesh_path), force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        return _fail(f"{mesh_path}: cannot read a mesh ({exc})")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return _fail(f"{mesh_path}: no triangles")
    if args.mesh_units == "mm":
        mesh.apply_scale(1e-3)
    initial = None
    if args.initial:
        try:
            initial = read_transform(args.initial)
        except (RuntimeError, OSError, ValueError) as exc:
            return _fail(about(args.initial, exc))
    try:
        bp = bone_points_from_sweep(sweep, args.detector, column_step=args.column_step)
    except (SequenceError, ValueError, KeyError, OSError, DetectorUnavailableError) as exc:
        return _fail(about(sweep, exc))
    if bp.points.shape[0] < 12:
        return _fail(f"{sweep}: only {bp.points.shape[0]} bone points detected")
    reg = register(
        bp.points,
        mesh,
        initial,
        beams=None if args.exact_points else bp.beams,
        inlier_distance=args.inlier_distance / 1000.0,
    )
    if not (math.isfinite(reg.fitness) and reg.inlier_ratio > 0):
        size = float(np.linalg.norm(np.ptp(bp.points, axis=0)))
        hint = _units_hint(float(np.linalg.norm(mesh.extents)), size, args.mesh_units)
        print(
            f"usacq register: registration failed: none of the {bp.points.shape[0]} bone "
            f"points lies within {args.inlier_distance:g} mm of the mesh{hint}; "
            "nothing written",
            file=sys.stderr,
        )
        return EXIT_FAILED
    try:
        write_transform(out, reg.model2reference, overwrite=args.overwrite)
        if args.points:
            write_points(args.points, bp.points, overwrite=args.overwrite)
    except (OSError, ValueError) as exc:
        return _fail(str(exc))
    d = {
        "sweep": str(sweep),
        "mesh": str(mesh_path),
        "transform": str(out),
        "detector": bp.detector,
        "frames": bp.frames,
        "frames_used": bp.used,
        "skipped": dict(bp.skipped),
        "points": int(bp.points.shape[0]),
        "points_registered": reg.n_points,
        "fitness_mm": reg.fitness * 1000.0,
        "inlier_ratio": reg.inlier_ratio,
        "constrained_dof": reg.observable_dof(),
        "incidence_bias_mm": None if args.exact_points else reg.incidence_bias * 1000.0,
        "start": reg.start,
        "starts": reg.starts,
        "detect_s": bp.seconds,
        "register_s": reg.seconds,
        "model2reference_mm": (
            np.diag([1000.0, 1000.0, 1000.0, 1.0])
            @ reg.model2reference
            @ np.diag([1e-3, 1e-3, 1e-3, 1.0])
        ).tolist(),
    }
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(
            f"{bp.points.shape[0]} bone points from {bp.used}/{bp.frames} frames "
            f"({bp.detector}, {bp.seconds:.1f} s); registered in {reg.seconds:.2f} s: "
            f"fitness {reg.fitness * 1e3:.3f} mm, inliers {reg.inlier_ratio:.0%}, "
            f"{reg.observable_dof()}/6 motions constrained"
            + ("" if args.exact_points else f", incidence bias {reg.incidence_bias * 1e3:.2f} mm")
        )
        print(f"{out}: model -> reference")
    return 0
