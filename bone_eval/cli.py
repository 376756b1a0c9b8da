"""``bone-eval``: the command line of bone_eval (a face: parses, calls, reports).

::

    bone-eval tilt-study SWEEPS... [--detector classical|cnn] [--tilts 0,5,10,15,20]
                                   [--annotations FILE,-,...] [--segment NAME]
                                   [--out DIR] [--middle 1.0] [--ground-truth full|visible]
                                   [--tolerance-mm 1.0] [--no-confidence] [--quiet]

A sweep without ground truth (no ``.gt.npz``, no annotation) is evaluated on what needs
none: detected length, echo along the surface, the detector's confidence, printed and
reported apart from lambda_c.

Exit status: 0 on success, 2 for a usage error or an input that cannot be evaluated
(missing sweep or annotation file, malformed file, unknown tilt, unavailable detector, a
sweep given twice, an ``--out`` that is a file: checked before computing),
with one ``bone-eval: error: ...`` line on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["build_parser", "main"]


def build_parser(prog: str = "bone-eval") -> argparse.ArgumentParser:
    """The argument parser."""
    parser = argparse.ArgumentParser(
        prog=prog, description="Bone detection evaluation on recorded sweeps."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ts = sub.add_parser(
        "tilt-study",
        help="lambda_c histogram per probe tilt (Jiang et al. 2021, Fig. 3)",
        description="Detect the bone in each sweep (or its middle part), compute lambda_c "
        "(eq. 1) per frame and tabulate it per tilt beside the paper's numbers.",
    )
    ts.add_argument(
        "sweeps",
        nargs="+",
        metavar="SWEEP",
        help=".igs.mha files (ground truth: a .gt.npz or an annotation file beside each, "
        "or --annotations; without, only what needs no annotation)",
    )
    ts.add_argument("--detector", default="classical", help="classical (default) or cnn")
    ts.add_argument(
        "--tilts",
        default=None,
        help="tilt per sweep in deg, comma-separated (default: from each sweep's "
        "TiltSetpoint field, its .gt.npz, or its name, e.g. forearm_tilt05)",
    )
    ts.add_argument(
        "--annotations",
        default=None,
        help="annotation file per sweep, comma-separated, '-' to look beside the sweep: "
        "Slicer .seg.nrrd / labelmap .nrrd, .mrk.json, or surface points .csv / .json",
    )
    ts.add_argument("--segment", default=None, help="the bone's segment name in a .seg.nrrd")
    ts.add_argument(
        "--no-confidence",
        action="store_true",
        help="skip the detector's confidence (saves a second pass of its probability)",
    )
    ts.add_argument("--out", default="bone_eval_out", help="output folder (default %(default)s)")
    ts.add_argument(
        "--middle",
        type=float,
        default=1.0,
        help="central fraction of each sweep evaluated (default 1: the whole sweep, frames "
        "without contact counted; 0.5: the paper's middle part)",
    )
    ts.add_argument(
        "--ground-truth",
        choices=("full", "visible"),
        default="full",
        help="GT of eq. 1: all bone (default) or only visible bone",
    )
    ts.add_argument(
        "--tolerance-mm", type=float, default=1.0, help="precision/recall tolerance (mm)"
    )
    ts.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _pct(v: float) -> str:
    return f"{100 * v:5.1f} %" if math.isfinite(v) else "    – "


def _num(v: float) -> str:
    return f"{v:.2f}" if math.isfinite(v) else "–"


def _error(msg: str) -> int:
    print(f"bone-eval: error: {msg}", file=sys.stderr)
    return 2


def _tilt_study(args: argparse.Namespace) -> int:
    from bone_eval.detectors import DetectorUnavailableError
    from bone_eval.ground_truth import GroundTruthError
    from bone_eval.tilt_study import TiltStudyError, tilt_study
    from usacq.io.sequence import SequenceError

    seen: dict[Path, str] = {}
    for sweep in args.sweeps:
        resolved = Path(sweep).resolve()
        if resolved in seen:
            return _error(f"{sweep}: given twice (as {seen[resolved]}): each sweep is pooled once")
        seen[resolved] = sweep
    out = Path(args.out)
    blocked = next((p for p in (out, *out.parents) if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        return _error(f"{args.out}: --out: {blocked} exists and is not a folder")
    notes = None
    if args.annotations is not None:
        notes = [None if a.strip() in ("", "-") else a.strip() for a in args.annotations.split(",")]
    try:
        result = tilt_study(
            args.sweeps,
            detector=args.detector,
            tilts=args.tilts,
            out_dir=args.out,
            middle=args.middle,
            ground_truth=args.ground_truth,
            tolerance_mm=args.tolerance_mm,
            progress=not args.quiet,
            annotations=notes,
            segment=args.segment,
            confidence=not args.no_confidence,
        )
    except (
        FileNotFoundError,
        GroundTruthError,
        SequenceError,
        TiltStudyError,
        DetectorUnavailableError,
    ) as exc:
        return _error(str(exc))
    except ValueError as exc:  # settings out of range (middle, tolerance)
        return _error(str(exc))
    for s in result.sweeps:
        if s.annotated == 0:
            print(
                f"{s.name}: no ground truth (no .gt.npz, no annotation): no lambda_c, only "
                "what needs no annotation"
            )
    for t in result.tilts:
        if t.annotated:
            print(
                f"tilt {t.tilt_deg:>5g} deg: {t.with_bone:4d} frames (+{t.no_bone} no bone)  "
                f"lambda_c < 0.25: {_pct(t.below_025)}   >= 0.75: {_pct(t.at_least_075)}   "
                f"precision {_num(t.precision)}  recall {_num(t.recall)}"
            )
        print(
            f"tilt {t.tilt_deg:>5g} deg, without annotation (not lambda_c): detection in "
            f"{_pct(t.detection_rate)} of {t.evaluated} frames, length "
            f"{_num(t.mean_detected_length_mm)} mm, echo {_num(t.mean_echo)}, confidence "
            f"{_num(t.mean_confidence)}"
        )
    for key, path in result.outputs.items():
        print(f"{key}: {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code) if isinstance(exc.code, int) else 2
    if args.command == "tilt-study":
        return _tilt_study(args)
    return _error(f"unknown command {args.command!r}")  # pragma: no cover - argparse guards


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
