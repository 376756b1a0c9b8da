"""``usacq compound``: a sweep file to a volume file (the command's face; logic in the package)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_parser", "run"]

EXIT_USAGE = 2


def _positive_mm(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size in mm, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a size > 0 mm, got {text!r}")
    return v


#: The voxel sizes ``--spacing`` takes, mm: beyond them a typo (m for mm), not a volume.
SPACING_RANGE_MM = (0.01, 10.0)


def _spacing_mm(text: str) -> float:
    v = _positive_mm(text)
    lo, hi = SPACING_RANGE_MM
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(
            f"expected a voxel size from {lo:g} to {hi:g} mm, got {text!r} mm"
        )
    return v


def _threads(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of threads, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 thread, got {text!r}")
    return v


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``compound`` to the ``usacq`` subcommands."""
    c = sub.add_parser(
        "compound",
        help="reconstruct a 3D volume from a tracked sweep (.igs.mha)",
        description=(
            "Compound a tracked sweep in PLUS's sequence format (usacq's, PLUS's or "
            "3D Slicer's) into a volume on a grid aligned with the sweep's reference "
            "frame, written as .nrrd or .mha (LPS, placed where 3D Slicer shows the "
            "sweep; docs/compound.md). Frames whose image or transform status is not OK "
            "are skipped and counted."
        ),
    )
    c.add_argument("sweep", help="sequence file (.igs.mha, .seq.mha, .mha, .mhd)")
    c.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="VOLUME",
        help="output volume (.nrrd, .mha, .mhd, .nii.gz); its alpha (coverage) volume "
        "goes beside it as NAME.alpha.EXT",
    )
    c.add_argument(
        "--spacing",
        type=_spacing_mm,
        default=0.3,
        help="voxel size, mm, 0.01 to 10 (default 0.3)",
    )
    c.add_argument(
        "--method",
        choices=["pnn", "linear"],
        default="pnn",
        help="pixel nearest neighbour or trilinear splatting (default pnn)",
    )
    c.add_argument(
        "--compound",
        dest="compounding",
        choices=["mean", "max", "latest"],
        default="mean",
        help="how overlapping pixels combine (default mean)",
    )
    c.add_argument("--fill-holes", action="store_true", help="fill gaps between frames")
    c.add_argument(
        "--engine",
        choices=["numpy", "torch"],
        default="numpy",
        help="numpy: numba-compiled CPU loops; torch: batched, CUDA when present",
    )
    c.add_argument(
        "--device", default=None, help="torch device (default: cuda if present, else cpu)"
    )
    c.add_argument(
        "--threads",
        type=_threads,
        default=1,
        help="numpy engine threads for mean/max (default 1; each adds an accumulator set)",
    )
    c.add_argument(
        "--fan",
        choices=["auto", "none"],
        default="auto",
        help="fan mask of a convex probe, taken from the images (default auto)",
    )
    c.add_argument(
        "--clip",
        nargs=4,
        type=int,
        metavar=("X0", "Y0", "W", "H"),
        help="keep only this pixel rectangle of each frame (columns, rows)",
    )
    c.add_argument(
        "--extent",
        nargs=6,
        type=float,
        metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
        help="box to reconstruct, mm in the reference frame (default: the sweep's bounds)",
    )
    c.add_argument("--image-frame", default="Image", help="frame of the pixels (default Image)")
    c.add_argument(
        "--reference-frame", default="Reference", help="frame of the volume (default Reference)"
    )
    c.add_argument(
        "--transforms",
        nargs="+",
        metavar="NAME",
        help="the chain from the image side, e.g. ImageToProbe ProbeToTracker "
        "'inv(ReferenceToTracker)' (default: found among the recorded transforms)",
    )
    c.add_argument(
        "--image-to-probe",
        nargs=16,
        type=float,
        metavar="M",
        help="constant ImageToProbe calibration, 16 numbers row by row, translation in mm "
        "(when the file has none)",
    )
    c.add_argument("--no-alpha", action="store_true", help="do not write the alpha volume")
    c.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    c.set_defaults(func=run)
    return c


def _fail(msg: str) -> int:
    print(f"usacq compound: {msg}", file=sys.stderr)
    return EXIT_USAGE


def run(args: argparse.Namespace) -> int:
    """Run ``usacq compound``; 0 on success, 2 on bad input (one line on stderr)."""
    from usacq.compound import ClipRect, alpha_path, compound, write_volume
    from usacq.compound.files import about, input_problem, output_problem, same_file
    from usacq.compound.poses import check_transform
    from usacq.io.sequence import SequenceError

    src = Path(args.sweep)
    out = Path(args.output)
    if (problem := input_problem(src)) is not None:
        return _fail(problem)
    try:
        a_path = None if args.no_alpha else alpha_path(out)
    except ValueError as exc:
        return _fail(str(exc))
    if same_file(out, src):
        return _fail(
            f"{out}: is the input sweep; give another output (--overwrite never replaces the input)"
        )
    if a_path is not None and same_file(a_path, src):
        return _fail(
            f"{a_path} (the alpha volume of {out}): is the input sweep; "
            "give another output or --no-alpha"
        )
    for p in (out, a_path):
        if p is not None and (problem := output_problem(p)) is not None:
            return _fail(problem)
        if p is not None and p.exists() and not args.overwrite:
            return _fail(f"{p}: exists (use --overwrite)")
    calibration = None
    if args.image_to_probe:
        try:
            m = check_transform(np.reshape(args.image_to_probe, (4, 4)), "--image-to-probe")
        except ValueError as exc:
            return _fail(str(exc))
        m[:3, 3] /= 1000.0
        calibration = {f"{args.image_frame}ToProbe": m}
    bounds = None
    if args.extent:
        e = np.array(args.extent) / 1000.0
        bounds = (e[[0, 2, 4]], e[[1, 3, 5]])
        if np.any(bounds[1] < bounds[0]):
            return _fail("--extent: each max must be >= its min")
    if args.engine == "torch":
        try:
            from usacq.compound.engine_torch import torch_device

            torch_device(args.device)
        except ImportError as exc:
            return _fail(f"engine 'torch' unavailable: {exc}")
        except ValueError as exc:
            return _fail(f"--{exc}")
    logging.basicConfig(level=logging.WARNING, format="usacq compound: %(message)s")
    try:
        vol = compound(
            src,
            spacing=args.spacing / 1000.0,
            method=args.method,
            compounding=args.compounding,
            fill=bool(args.fill_holes),
            engine=args.engine,
            device=args.device,
            threads=args.threads,
            bounds=bounds,
            clip=ClipRect(*args.clip) if args.clip else None,
            fan="auto" if args.fan == "auto" else None,
            image_frame=args.image_frame,
            reference_frame=args.reference_frame,
            transforms=args.transforms,
            calibration=calibration,
            progress=not args.no_progress,
        )
    except (SequenceError, ValueError, KeyError, OSError) as exc:
        return _fail(about(src, exc))
    except ImportError as exc:
        return _fail(f"engine {args.engine!r} unavailable: {exc}")
    try:
        write_volume(out, vol.values, vol.grid, overwrite=args.overwrite)
        if a_path is not None:
            write_volume(a_path, vol.alpha, vol.grid, overwrite=args.overwrite)
    except (OSError, ValueError) as exc:
        return _fail(str(exc))
    r = vol.report
    d = {
        "sweep": str(src),
        "volume": str(out),
        "alpha": None if a_path is None else str(a_path),
        "shape": list(vol.grid.shape),
        "spacing_mm": vol.grid.spacing * 1000.0,
        "origin_reference_mm": [v * 1000.0 for v in vol.grid.origin],
        "frames": r.frames,
        "used": r.used,
        "skipped": dict(r.skipped),
        "pixel_size_changes": len(r.pixel_size_changes) - 1,
        "chain": r.chain,
        "engine": r.engine,
        "device": r.device,
        "method": r.method,
        "compounding": r.compounding,
        "fan": r.fan is not None,
        "voxels_measured": r.covered,
        "voxels_filled": r.filled,
        "frames_per_s": r.used / r.seconds if r.seconds > 0 else None,
        "seconds": r.total_seconds,
    }
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(r.summary())
        g = vol.grid
        print(
            f"{out}: {g.shape[0]} x {g.shape[1]} x {g.shape[2]} voxels of "
            f"{g.spacing * 1e3:g} mm" + ("" if a_path is None else f" (alpha: {a_path})")
        )
    return 0
