"""The tilt study of Jiang et al. 2021, Sec. II-B and Fig. 3, on recorded sweeps.

For each sweep (a ``.igs.mha`` sequence): take the whole sweep (or, as the paper did,
its middle part), detect the bone in every frame, and tabulate per tilt angle

* where the sweep has ground truth, lambda_c (eq. 1, :func:`bone_eval.metrics.lambda_c`)
  and the surface scores per frame, the fraction of frames in the four lambda_c bins
  beside the paper's numbers;
* for every frame, annotated or not, what needs no annotation
  (:mod:`bone_eval.surface_stats`, never lambda_c): the detected length, the echo along
  the detected surface and the detector's confidence.

Ground truth of a sweep, first that applies: the annotation file given for it
(``annotations``; :mod:`bone_eval.annotations`: a Slicer segmentation or labelmap,
markups curves, per-frame surface points), the simulator's ``<name>.gt.npz`` beside it,
an annotation file beside it named after it (:func:`bone_eval.annotations.find_annotation`);
otherwise none: the sweep is evaluated without annotation.

Tilt of a sweep, first that applies:

1. ``tilts`` given explicitly (one per sweep, deg);
2. the per-frame field ``TiltSetpoint`` of the sequence (rad, SI like ``ForceSetpoint``;
   the median over frames), which a session with normal_align records;
3. the key ``tilt_deg`` of the ground-truth sidecar;
4. the file name: ``tilt`` followed by a number, e.g. ``forearm_tilt05.igs.mha`` -> 5 deg,
   ``tilt7.5`` or ``tilt7p5`` -> 7.5 deg.

Otherwise :class:`TiltStudyError`, as for a tilt beyond :data:`MAX_TILT_DEG` (60 deg
either way). When a lower-priority source disagrees with the one
used by more than 0.5 deg, a :class:`TiltMismatchWarning` says so. As checks of the
recording, each sweep's summary also carries

* ``measured_tilt_deg``: the mean angle between the probe axis (``z`` of
  ``ProbeToReference``) of the evaluated frames and the inward true surface normal of the
  alignment log beside the sweep (``<name>.alignment.h5``, as the dataset generator writes
  it; simulated logs carry the true normal), ``nan`` without one;
* ``axis_angle_deg``: the angle between its mean probe axis and that of the sweep with the
  smallest tilt (on one contact point, the tilt difference actually recorded);
* ``estimated_tilt_deg``: the mean angle between the probe axis and the inward normal the
  alignment estimated (the recorded field ``AlignmentNormal``), with the alignment's
  verdict (``AlignmentVerdict``): the tilt as the rig knew it, on a real recording too.

Middle part: frames whose probe position, projected on the sweep's direction of travel,
lies in the central ``middle`` fraction of the distance travelled (default 1: all of it;
the paper used the middle part, 0.5); by frame
index when the sequence lacks valid poses or the probe did not move.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bone_eval.annotations import find_annotation, load_annotations
from bone_eval.detectors import Detector, detect_frames, get_detector
from bone_eval.ground_truth import (
    GroundTruth,
    GroundTruthError,
    GroundTruthKind,
    ground_truth_path,
    load_ground_truth,
)
from bone_eval.metrics import lambda_c, lambda_histogram, surface_scores
from bone_eval.results import FrameResult, SweepSummary, TiltStudyResult, TiltSummary
from bone_eval.surface_stats import detected_length_mm, detector_confidence, echo_along
from usacq.io.sequence import read_sequence
from usacq.io.tracked_frame import TrackedSequence, frames_transform

__all__ = [
    "MAX_TILT_DEG",
    "NO_CONTACT_LEVEL",
    "PAPER_FRACTION_AT_LEAST_050",
    "PAPER_FRACTION_AT_LEAST_075",
    "PAPER_FRACTION_BELOW_025",
    "FrameResult",
    "SweepSummary",
    "TiltMismatchWarning",
    "TiltStudyError",
    "TiltStudyResult",
    "TiltSummary",
    "alignment_fields",
    "alignment_log_path",
    "count_no_contact",
    "measured_tilt",
    "resolve_tilt",
    "select_middle",
    "tilt_from_name",
    "tilt_study",
]

#: Largest tilt (deg, either way) a sweep may have: beyond it a number is a typo or in
#: another unit (rad for deg), not a tilt the study could image a bone surface at.
MAX_TILT_DEG = 60.0

#: Jiang et al. 2021, Sec. II-B (Fig. 3): fraction of frames with lambda_c < 0.25 per tilt (deg).
PAPER_FRACTION_BELOW_025: dict[float, float] = {0: 0.06, 5: 0.03, 10: 0.18, 15: 0.34, 20: 0.29}
#: ... with lambda_c >= 0.75 (given for 0 deg only).
PAPER_FRACTION_AT_LEAST_075: dict[float, float] = {0: 0.70}
#: ... with lambda_c >= 0.5 (given for 5 and 10 deg).
PAPER_FRACTION_AT_LEAST_050: dict[float, float] = {5: 0.73, 10: 0.66}

_TILT_RE = re.compile(r"tilt[_-]?(\d+(?:[.p]\d+)?)", re.IGNORECASE)
_MISMATCH_DEG = 0.5


class TiltStudyError(ValueError):
    """A sweep cannot be evaluated (no tilt, wrong inputs); the message names the file."""


class TiltMismatchWarning(UserWarning):
    """Two sources of a sweep's tilt disagree (the one used is the higher priority)."""


def _nanmean(values: Sequence[float] | NDArray[np.float64]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def tilt_from_name(path: str | os.PathLike[str]) -> float | None:
    """Tilt (deg) from a file name such as ``forearm_tilt05.igs.mha``; ``None`` if none."""
    matches = _TILT_RE.findall(Path(path).name)
    if not matches:
        return None
    return float(matches[-1].replace("p", ".").replace("P", "."))


def _tilt_from_field(seq: TrackedSequence) -> float | None:
    vals = []
    for f in seq.frames:
        v = f.fields.get("TiltSetpoint")
        if v is None:
            continue
        if isinstance(v, str) or np.size(v) != 1 or not np.all(np.isfinite(v)):
            raise TiltStudyError(
                f"{seq.path}: frame {f.frame_number}: TiltSetpoint: expected one finite "
                f"angle in rad, got {v!r}"
            )
        vals.append(float(np.asarray(v).ravel()[0]))
    return math.degrees(float(np.median(vals))) if vals else None


def alignment_fields(
    sequence: TrackedSequence,
) -> tuple[NDArray[np.float64] | None, str, str]:
    """The alignment a sweep recorded: its normal, verdict and tilt axis.

    Returns
    -------
    normal : (3,) float or None
        ``AlignmentNormal``, unit outward normal in Reference (``None``: not recorded).
    verdict : str
        ``AlignmentVerdict`` (``"ok"``, ``"repeat"``; several joined by ``/``), ``""``
        when not recorded.
    axis : str
        ``TiltAxis`` (``"x"``, ``"y"``), ``""`` when not recorded.

    Raises
    ------
    TiltStudyError
        An ``AlignmentNormal`` that is not three finite numbers of about unit length.
    """
    normal = None
    verdicts: list[str] = []
    axes: list[str] = []
    for f in sequence.frames:
        v = f.fields.get("AlignmentNormal")
        if v is not None and normal is None:
            n = np.asarray(v, dtype=np.float64) if not isinstance(v, str) else np.zeros(0)
            norm = float(np.linalg.norm(n)) if n.shape == (3,) else math.nan
            if not (n.shape == (3,) and np.all(np.isfinite(n)) and 0.5 < norm < 1.5):
                raise TiltStudyError(
                    f"{sequence.path}: frame {f.frame_number}: AlignmentNormal: expected a "
                    f"unit vector of 3 numbers, got {v!r}"
                )
            normal = n / norm
        for key, seen in (("AlignmentVerdict", verdicts), ("TiltAxis", axes)):
            text = f.fields.get(key)
            if isinstance(text, str) and text not in seen:
                seen.append(text)
    return normal, "/".join(verdicts), "/".join(axes)


def resolve_tilt(
    path: str | os.PathLike[str],
    sequence: TrackedSequence | None = None,
    ground_truth: GroundTruth | None = None,
    explicit: float | None = None,
) -> tuple[float, str]:
    """A sweep's tilt (deg) and where it came from (priority in the module docstring).

    Raises
    ------
    TiltStudyError
        When no source gives a tilt, or the tilt is beyond :data:`MAX_TILT_DEG`.
    """
    found: list[tuple[str, float]] = []
    if explicit is not None:
        if not math.isfinite(float(explicit)):
            raise TiltStudyError(f"{path}: tilt: expected a finite angle in deg, got {explicit}")
        found.append(("explicit", float(explicit)))
    if sequence is not None:
        t = _tilt_from_field(sequence)
        if t is not None:
            found.append(("field TiltSetpoint", t))
    if ground_truth is not None and ground_truth.tilt_deg is not None:
        found.append(("sidecar tilt_deg", ground_truth.tilt_deg))
    t_name = tilt_from_name(path)
    if t_name is not None:
        found.append(("file name", t_name))
    if not found:
        raise TiltStudyError(
            f"{path}: cannot tell the tilt of this sweep: no TiltSetpoint field (a session "
            "with normal_align records one), no tilt_deg in its .gt.npz, no 'tiltNN' in its "
            "name; pass the tilts explicitly (--tilts 0,5,10,15,20)"
        )
    source, value = found[0]
    if abs(value) > MAX_TILT_DEG:
        raise TiltStudyError(
            f"{path}: tilt {value:g} deg ({source}) is beyond +-{MAX_TILT_DEG:g} deg"
        )
    for other, v in found[1:]:
        if abs(v - value) > _MISMATCH_DEG:
            warnings.warn(
                f"{path}: tilt {value:g} deg ({source}) but {v:g} deg from the {other}; "
                f"using {value:g} deg",
                TiltMismatchWarning,
                stacklevel=2,
            )
    return value, source


# --------------------------------------------------------------------------- middle part
#: Mean grey level, as a fraction of the image type's full scale, below which a frame
#: counts as recorded without contact (no echo at all).
NO_CONTACT_LEVEL = 0.01


def count_no_contact(sequence: TrackedSequence, indices: NDArray[np.int64]) -> int:
    """Frames among ``indices`` whose image has no echo (see :data:`NO_CONTACT_LEVEL`)."""
    if indices.size == 0:
        return 0
    images = sequence.images
    full = float(np.iinfo(images.dtype).max) if images.dtype.kind in "ui" else 1.0
    means = np.array([float(np.mean(images[int(i)])) for i in indices])
    return int(np.sum(means < NO_CONTACT_LEVEL * full))


def select_middle(sequence: TrackedSequence, middle: float = 0.5) -> tuple[NDArray[np.int64], str]:
    """Indices of the frames in the middle part of a sweep (module docstring).

    Parameters
    ----------
    sequence : TrackedSequence
    middle : float
        Fraction of the sweep kept, centred, in (0, 1].

    Returns
    -------
    indices : (K,) int
        Increasing; at least one frame for a non-empty sequence.
    selection : {"position", "index"}
    """
    m = float(middle)
    if not (0 < m <= 1):
        raise ValueError(f"middle: expected a fraction in (0, 1], got {middle!r}")
    n = len(sequence)
    if n == 0:
        return np.zeros(0, dtype=np.int64), "index"
    lo, hi = 0.5 * (1 - m), 0.5 * (1 + m)
    s: NDArray[np.float64] | None = None
    selection = "index"
    try:
        poses = frames_transform(sequence, "ProbeToReference")
    except KeyError:
        poses = None
    if poses is not None and np.all(np.isfinite(poses)) and n >= 2:
        pos = poses[:, :3, 3]
        centred = pos - pos.mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt[0]
        if sv[0] > 0 and np.ptp(proj) > 1e-4:  # moved more than 0.1 mm
            s = (proj - proj.min()) / np.ptp(proj)
            if s[-1] < s[0]:  # orient start -> end
                s = 1.0 - s
            selection = "position"
    if s is None:
        s = (np.arange(n) + 0.5) / n
    tol = 1e-9
    idx = np.flatnonzero((s >= lo - tol) & (s <= hi + tol))
    if idx.size == 0:
        idx = np.array([int(np.argmin(np.abs(s - 0.5)))])
    return idx.astype(np.int64), selection


def alignment_log_path(sequence_path: str | os.PathLike[str]) -> Path:
    """``<name>.alignment.h5`` beside ``<name>.igs.mha``."""
    gt = ground_truth_path(sequence_path)
    return gt.with_name(gt.name[: -len(".gt.npz")] + ".alignment.h5")


def measured_tilt(
    sequence: TrackedSequence, normal_base: NDArray[np.float64], frames: NDArray[np.int64]
) -> float:
    """Mean angle (deg) between the probe axis of ``frames`` and the inward ``-normal``."""
    try:
        poses = frames_transform(sequence, "ProbeToReference")[frames]
    except KeyError:
        return math.nan
    z = poses[:, :3, 2]
    z = z[np.all(np.isfinite(z), axis=1)]
    if z.size == 0:
        return math.nan
    n = np.asarray(normal_base, dtype=np.float64)
    n = n / np.linalg.norm(n)
    cos = np.clip(-(z @ n) / np.linalg.norm(z, axis=1), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).mean())


def _true_normal(path: Path) -> NDArray[np.float64] | None:
    log = alignment_log_path(path)
    if not log.is_file():
        return None
    from usacq.io.alignment_log import AlignmentLogError, read_alignment_log

    try:
        normal = read_alignment_log(log).true_normal_base
    except AlignmentLogError as exc:
        warnings.warn(f"{log}: unreadable alignment log, no measured tilt ({exc})", stacklevel=3)
        return None
    return None if normal is None else np.asarray(normal, dtype=np.float64)


def _mean_axis(sequence: TrackedSequence) -> NDArray[np.float64] | None:
    try:
        poses = frames_transform(sequence, "ProbeToReference")
    except KeyError:
        return None
    z = poses[:, :3, 2]
    z = z[np.all(np.isfinite(z), axis=1)]
    if z.size == 0:
        return None
    m = z.mean(axis=0)
    norm = float(np.linalg.norm(m))
    return m / norm if norm > 0 else None


# --------------------------------------------------------------------------- the study


@dataclass
class _Sweep:
    path: Path
    name: str
    seq: TrackedSequence
    gt: GroundTruth | None
    gt_source: str
    tilt: float
    source: str
    idx: NDArray[np.int64]
    selection: str
    normal: NDArray[np.float64] | None = None


def _ground_truth(
    path: Path,
    seq: TrackedSequence,
    annotation: str | os.PathLike[str] | None,
    segment: str | None,
) -> tuple[GroundTruth | None, str]:
    """The sweep's ground truth and where it came from (module docstring)."""
    if annotation is not None:
        gt = load_annotations(annotation, seq, segment=segment)
        return gt, f"annotation {Path(annotation).name}"
    gt_path = ground_truth_path(path)
    if gt_path.is_file():
        gt = load_ground_truth(gt_path, expected_shape=tuple(seq.images.shape))  # type: ignore[arg-type]
        ts = seq.timestamps
        both = np.isfinite(ts) & np.isfinite(gt.timestamp)
        if np.any(np.abs(ts[both] - gt.timestamp[both]) > 1e-3):
            k = int(np.flatnonzero(np.abs(ts - gt.timestamp) > 1e-3)[0])
            raise GroundTruthError(
                f"{gt_path}: frame {k} is at {gt.timestamp[k]:.4f} s but the sweep's frame {k} "
                f"at {ts[k]:.4f} s: the ground truth belongs to another recording"
            )
        return gt, "sidecar .gt.npz"
    found = find_annotation(path)
    if found is not None:
        return load_annotations(found, seq, segment=segment), f"annotation {found.name}"
    return None, "none"


def _load(
    path: Path,
    explicit: float | None,
    annotation: str | os.PathLike[str] | None,
    segment: str | None = None,
) -> tuple[TrackedSequence, GroundTruth | None, str, float, str]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such sweep file")
    seq = read_sequence(path)
    alignment_fields(seq)  # a malformed field is named before any detection
    gt, gt_source = _ground_truth(path, seq, annotation, segment)
    tilt, source = resolve_tilt(path, seq, gt, explicit)
    return seq, gt, gt_source, tilt, source


def _names(paths: Sequence[Path]) -> list[str]:
    base = [ground_truth_path(p).name[: -len(".gt.npz")] for p in paths]
    return [str(p) if base.count(b) > 1 else b for p, b in zip(paths, base, strict=True)]


def _parse_tilts(tilts: Sequence[float] | str | None, n: int) -> list[float | None]:
    if tilts is None:
        return [None] * n
    if isinstance(tilts, str):
        try:
            values = [float(t) for t in tilts.replace(" ", "").split(",") if t]
        except ValueError:
            raise TiltStudyError(
                f"tilts: expected comma-separated angles in deg, got {tilts!r}"
            ) from None
    else:
        values = [float(t) for t in tilts]
    if len(values) != n:
        raise TiltStudyError(f"tilts: {len(values)} angle(s) given for {n} sweep(s)")
    if not all(math.isfinite(v) for v in values):
        raise TiltStudyError(f"tilts: expected finite angles in deg, got {values}")
    if any(abs(v) > MAX_TILT_DEG for v in values):
        raise TiltStudyError(
            f"tilts: expected angles within +-{MAX_TILT_DEG:g} deg, got {values} deg"
        )
    return list(values)


def tilt_study(
    paths: Sequence[str | os.PathLike[str]],
    detector: str | Detector = "classical",
    tilts: Sequence[float] | str | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    middle: float = 1.0,
    *,
    ground_truth: GroundTruthKind = "full",
    tolerance_mm: float = 1.0,
    progress: bool = True,
    annotations: Sequence[str | os.PathLike[str] | None] | None = None,
    segment: str | None = None,
    confidence: bool = True,
) -> TiltStudyResult:
    """Evaluate bone detection against probe tilt over recorded sweeps.

    Parameters
    ----------
    paths : sequence of path-like
        ``.igs.mha`` sweeps; their ground truth as in the module docstring (a sweep
        without any is evaluated without annotation).
    detector : str or Detector
        ``"classical"``, ``"cnn"``, a registered name, or an instance.
    tilts : sequence of float or str, optional
        One tilt (deg) per sweep, or ``"0,5,10,15,20"``; default: from each sweep (module
        docstring).
    out_dir : path-like, optional
        Write ``tilt_study.md``, ``tilt_study.png`` and ``tilt_study_frames.csv`` here.
    middle : float
        Central fraction of each sweep evaluated: 1 (default) the whole sweep, so frames
        that lost contact are scored and counted (``SweepSummary.no_contact``); 0.5 the
        paper's "middle part".
    ground_truth : {"full", "visible"}
        Which annotation is ``GT`` (``docs/bone_eval.md``): ``"full"`` (default) all
        bone on the image plane, so a bone that the tilt made invisible still counts as
        missed; ``"visible"`` only bone with a visible echo (frames without it are
        "no bone").
    tolerance_mm : float
        Of the precision / recall matching.
    progress : bool
        Show a tqdm bar (stderr).
    annotations : sequence of path-like or None, optional
        One annotation file per sweep (``None``: look for it as without), read by
        :func:`bone_eval.annotations.load_annotations`.
    segment : str, optional
        The bone's segment in Slicer segmentations with several.
    confidence : bool
        Compute the detector's confidence on its surface (another pass of its
        probability; ``nan`` when off).

    Raises
    ------
    FileNotFoundError
        A sweep or an annotation file given is missing.
    GroundTruthError, usacq.io.sequence.SequenceError
        Malformed or mismatched files (annotations included).
    TiltStudyError
        No sweeps, or a sweep whose tilt cannot be determined.
    bone_eval.detectors.DetectorUnavailableError
        The detector cannot be made.
    """
    if not paths:
        raise TiltStudyError("no sweeps given")
    if ground_truth not in ("full", "visible"):
        raise ValueError(f"ground_truth: expected 'full' or 'visible', got {ground_truth!r}")
    if not (0 < float(middle) <= 1):
        raise ValueError(f"middle: expected a fraction in (0, 1], got {middle!r}")
    plist = [Path(p) for p in paths]
    explicit = _parse_tilts(tilts, len(plist))
    notes = list(annotations) if annotations is not None else [None] * len(plist)
    if len(notes) != len(plist):
        raise TiltStudyError(f"annotations: {len(notes)} file(s) given for {len(plist)} sweep(s)")
    det = get_detector(detector)
    det_name = str(getattr(det, "name", type(det).__name__))
    names = _names(plist)
    sweeps: list[_Sweep] = []
    for p, name, t, note in zip(plist, names, explicit, notes, strict=True):
        seq, gt, gt_source, tilt, source = _load(p, t, note, segment)
        idx, selection = select_middle(seq, middle)
        sweeps.append(
            _Sweep(p, name, seq, gt, gt_source, tilt, source, idx, selection, _true_normal(p))
        )

    from tqdm import tqdm

    total = sum(int(s.idx.size) for s in sweeps)
    frames: list[FrameResult] = []
    summaries: list[SweepSummary] = []
    ref = min(sweeps, key=lambda s: s.tilt)
    ref_axis = _mean_axis(ref.seq)
    with tqdm(
        total=total, desc=f"tilt study ({det_name})", unit="frame", disable=not progress
    ) as bar:
        for s in sweeps:
            bar.set_postfix_str(f"{s.name} ({s.tilt:g} deg)")
            spacing = s.seq.header.element_spacing
            images = s.seq.images[s.idx]
            orientation = s.seq.header.image_orientation
            try:
                rows = detect_frames(
                    det, images, spacing, progress=bar.update, orientation=orientation
                )
                conf = (
                    detector_confidence(det, images, spacing, rows, orientation)
                    if confidence
                    else np.full(len(s.idx), math.nan)
                )
            except ValueError as exc:
                raise TiltStudyError(f"{s.path}: {exc}") from None
            res = [
                _evaluate(s, int(i), rows[k], float(conf[k]), det_name, ground_truth, tolerance_mm)
                for k, i in enumerate(s.idx)
            ]
            frames.extend(res)
            summaries.append(_summarise(s, res, ref_axis))
    tilt_rows = _by_tilt(summaries, frames)
    result = TiltStudyResult(
        tuple(frames),
        tuple(summaries),
        tuple(tilt_rows),
        det_name,
        ground_truth,
        float(middle),
        float(tolerance_mm),
    )
    if out_dir is not None:
        from bone_eval.report import write_report

        result = replace(result, outputs=write_report(result, out_dir))
    return result


def _evaluate(
    s: _Sweep,
    i: int,
    rows: NDArray[np.float64],
    conf: float,
    det: str,
    kind: GroundTruthKind,
    tol: float,
) -> FrameResult:
    spacing = s.seq.header.element_spacing
    f = s.seq.frames[i]
    annotated = s.gt is not None and bool(s.gt.annotated[i])
    lam = precision = recall = f1 = dist = math.nan
    gt_columns = 0
    if s.gt is not None and annotated:
        mask = s.gt.mask(kind, i)
        lam = lambda_c(rows, mask)
        sc = surface_scores(rows, s.gt.surface(kind, i), spacing, tol)
        precision, recall, f1, dist = sc.precision, sc.recall, sc.f1, sc.mean_distance_mm
        cols = np.flatnonzero(mask.any(axis=0))
        gt_columns = int(cols[-1] - cols[0] + 1) if cols.size else 0
    return FrameResult(
        sweep=s.name,
        frame=i,
        frame_number=int(f.frame_number),
        timestamp=float(f.timestamp),
        tilt_deg=s.tilt,
        lambda_c=lam,
        detector=det,
        precision=precision,
        recall=recall,
        f1=f1,
        mean_distance_mm=dist,
        gt_columns=gt_columns,
        detected_columns=int(np.isfinite(rows).sum()),
        annotated=annotated,
        detected_length_mm=detected_length_mm(rows, spacing),
        echo=echo_along(f.image, rows),
        confidence=conf,
    )


def _scores(all_res: Sequence[FrameResult]) -> dict[str, Any]:
    res = [r for r in all_res if r.annotated]
    lam = np.array([r.lambda_c for r in res])
    frac, with_bone, no_bone = lambda_histogram(lam)
    found = [r for r in all_res if r.detected_columns > 0]
    return {
        "annotated": len(res),
        "detection_rate": len(found) / len(all_res) if all_res else math.nan,
        "mean_detected_length_mm": _nanmean([r.detected_length_mm for r in all_res]),
        "mean_echo": _nanmean([r.echo for r in all_res]),
        "mean_confidence": _nanmean([r.confidence for r in all_res]),
        "fractions": tuple(float(x) for x in frac),
        "with_bone": with_bone,
        "no_bone": no_bone,
        "mean_lambda_c": _nanmean(lam),
        "precision": _nanmean([r.precision for r in res]),
        "recall": _nanmean([r.recall for r in res]),
        "f1": _nanmean([r.f1 for r in res]),
        "mean_distance_mm": _nanmean([r.mean_distance_mm for r in res]),
    }


def _summarise(
    s: _Sweep, res: Sequence[FrameResult], ref_axis: NDArray[np.float64] | None
) -> SweepSummary:
    axis = _mean_axis(s.seq)
    angle = math.nan
    if axis is not None and ref_axis is not None:
        angle = math.degrees(math.acos(float(np.clip(axis @ ref_axis, -1.0, 1.0))))
    normal, verdict, axis_name = alignment_fields(s.seq)
    return SweepSummary(
        name=s.name,
        path=s.path,
        tilt_deg=s.tilt,
        tilt_source=s.source,
        ground_truth_source=s.gt_source,
        tilt_axis=axis_name,
        alignment_verdict=verdict,
        estimated_tilt_deg=math.nan if normal is None else measured_tilt(s.seq, normal, s.idx),
        frames=len(s.seq),
        evaluated=int(s.idx.size),
        selection=s.selection,
        axis_angle_deg=angle,
        measured_tilt_deg=math.nan if s.normal is None else measured_tilt(s.seq, s.normal, s.idx),
        no_contact=count_no_contact(s.seq, s.idx),
        **_scores(res),
    )


def _by_tilt(sweeps: Sequence[SweepSummary], frames: Sequence[FrameResult]) -> list[TiltSummary]:
    out = []
    for t in sorted({s.tilt_deg for s in sweeps}):
        res = [f for f in frames if f.tilt_deg == t]

        def paper(table: dict[float, float], t: float = t) -> float:
            return next((v for k, v in table.items() if abs(k - t) < 1e-9), math.nan)

        out.append(
            TiltSummary(
                tilt_deg=t,
                sweeps=sum(1 for s in sweeps if s.tilt_deg == t),
                paper_below_025=paper(PAPER_FRACTION_BELOW_025),
                paper_at_least_050=paper(PAPER_FRACTION_AT_LEAST_050),
                paper_at_least_075=paper(PAPER_FRACTION_AT_LEAST_075),
                evaluated=len(res),
                **_scores(res),
            )
        )
    return out
