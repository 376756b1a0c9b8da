"""Result records of the tilt study: one evaluated frame, one sweep, one tilt, the study.

Their own module so that the report (:mod:`bone_eval.report`) and the study
(:mod:`bone_eval.tilt_study`) both import them without importing each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FrameResult", "SweepSummary", "TiltStudyResult", "TiltSummary"]


@dataclass(frozen=True)
class FrameResult:
    """One evaluated frame (a row of the per-frame CSV).

    Attributes
    ----------
    sweep : str
        Sweep name (file name without ``.igs.mha``).
    frame : int
        Index in the sequence.
    frame_number : int
        The sequence's ``FrameNumber``.
    timestamp : float, s
    tilt_deg : float
    lambda_c : float
        ``nan``: no bone in the ground truth, or the frame is not annotated.
    detector : str
    precision, recall, f1, mean_distance_mm : float
        :class:`bone_eval.metrics.SurfaceScores`.
    gt_columns : int
        ``G_r - G_l + 1`` (0 without bone).
    detected_columns : int
    annotated : bool
        The frame has ground truth (lambda_c and the surface scores are defined).
    detected_length_mm : float
        Length of the detected surface (:func:`bone_eval.surface_stats.detected_length_mm`;
        0 without detection). Needs no annotation; not lambda_c.
    echo : float
        Mean grey level on the detected surface, fraction of full scale (``nan``: no
        detection). Needs no annotation; not lambda_c.
    confidence : float
        The detector's mean bone probability on its surface, 0-1 (``nan``: no detection,
        or not computed). Needs no annotation; not lambda_c.
    """

    sweep: str
    frame: int
    frame_number: int
    timestamp: float
    tilt_deg: float
    lambda_c: float
    detector: str
    precision: float
    recall: float
    f1: float
    mean_distance_mm: float
    gt_columns: int
    detected_columns: int
    annotated: bool = True
    detected_length_mm: float = math.nan
    echo: float = math.nan
    confidence: float = math.nan


@dataclass(frozen=True)
class SweepSummary:
    """What one sweep gave.

    Attributes
    ----------
    name : str
    path : Path
    tilt_deg : float
    tilt_source : str
        ``"explicit"``, ``"field TiltSetpoint"``, ``"sidecar tilt_deg"``, ``"file name"``.
    ground_truth_source : str
        ``"sidecar .gt.npz"``, ``"annotation <file name>"`` or ``"none"``.
    frames : int
        In the sequence.
    evaluated : int
        In the middle part.
    selection : str
        ``"position"`` or ``"index"`` (how the middle part was chosen).
    fractions : (4,) float
        Per lambda_c bin, of the evaluated annotated frames with bone.
    with_bone, no_bone : int
        Annotated frames with / without bone.
    mean_lambda_c, precision, recall, f1, mean_distance_mm : float
        Means over the evaluated annotated frames where defined.
    annotated : int
        Evaluated frames with ground truth.
    detection_rate : float
        Fraction of the evaluated frames with any detected column (no annotation needed).
    mean_detected_length_mm, mean_echo, mean_confidence : float
        Means of :class:`FrameResult`'s ``detected_length_mm`` (over every evaluated
        frame), ``echo`` and ``confidence`` (over the frames with a detection): what
        needs no annotation, not lambda_c.
    axis_angle_deg : float
        Angle of the mean probe axis to that of the sweep with the smallest tilt (``nan``
        without poses).
    measured_tilt_deg : float
        Mean angle of the probe axis to the true normal of the alignment log beside the
        sweep (``nan`` without one).
    no_contact : int
        Evaluated frames without any echo (mean grey level below
        :data:`NO_CONTACT_LEVEL` of full scale: the probe did not couple), counted
        rather than cropped away.
    tilt_axis : str
        The recorded ``TiltAxis`` (``"x"`` out of plane, ``"y"`` in plane; ``""``: none).
    alignment_verdict : str
        The recorded ``AlignmentVerdict`` (``""``: none).
    estimated_tilt_deg : float
        Mean angle of the probe axis to the inward normal the alignment estimated
        (``AlignmentNormal``; ``nan`` without it).
    """

    name: str
    path: Path
    tilt_deg: float
    tilt_source: str
    frames: int
    evaluated: int
    selection: str
    fractions: tuple[float, float, float, float]
    with_bone: int
    no_bone: int
    mean_lambda_c: float
    precision: float
    recall: float
    f1: float
    mean_distance_mm: float
    annotated: int = 0
    detection_rate: float = math.nan
    mean_detected_length_mm: float = math.nan
    mean_echo: float = math.nan
    mean_confidence: float = math.nan
    axis_angle_deg: float = math.nan
    measured_tilt_deg: float = math.nan
    no_contact: int = 0
    ground_truth_source: str = "sidecar .gt.npz"
    tilt_axis: str = ""
    alignment_verdict: str = ""
    estimated_tilt_deg: float = math.nan


@dataclass(frozen=True)
class TiltSummary:
    """All sweeps of one tilt angle pooled (a row of the report's main table).

    Attributes
    ----------
    tilt_deg : float
    sweeps : int
    fractions : (4,) float
        Per lambda_c bin (``nan`` when no frame has bone).
    with_bone, no_bone : int
    mean_lambda_c, precision, recall, f1, mean_distance_mm : float
    paper_below_025, paper_at_least_050, paper_at_least_075 : float
        The paper's numbers for this tilt (``nan`` where it gives none).
    annotated, detection_rate, mean_detected_length_mm, mean_echo, mean_confidence
        As in :class:`SweepSummary`, pooled.
    evaluated : int
        Evaluated frames, annotated or not.
    """

    tilt_deg: float
    sweeps: int
    fractions: tuple[float, float, float, float]
    with_bone: int
    no_bone: int
    mean_lambda_c: float
    precision: float
    recall: float
    f1: float
    mean_distance_mm: float
    paper_below_025: float
    paper_at_least_050: float
    paper_at_least_075: float
    annotated: int = 0
    detection_rate: float = math.nan
    mean_detected_length_mm: float = math.nan
    mean_echo: float = math.nan
    mean_confidence: float = math.nan
    evaluated: int = 0

    @property
    def below_025(self) -> float:
        return self.fractions[0]

    @property
    def at_least_050(self) -> float:
        return self.fractions[2] + self.fractions[3]

    @property
    def at_least_075(self) -> float:
        return self.fractions[3]


@dataclass(frozen=True)
class TiltStudyResult:
    """The outcome of :func:`tilt_study`.

    Attributes
    ----------
    frames : tuple of FrameResult
    sweeps : tuple of SweepSummary
        In input order.
    tilts : tuple of TiltSummary
        By increasing tilt.
    detector : str
    ground_truth : {"full", "visible"}
    middle : float
    tolerance_mm : float
    outputs : dict of str to Path
        ``"report"`` (markdown), ``"figure"`` (PNG), ``"frames"`` (CSV) when written.
    """

    frames: tuple[FrameResult, ...]
    sweeps: tuple[SweepSummary, ...]
    tilts: tuple[TiltSummary, ...]
    detector: str
    ground_truth: str
    middle: float
    tolerance_mm: float
    outputs: dict[str, Path] = field(default_factory=dict)

    def tilt(self, tilt_deg: float) -> TiltSummary:
        """The summary of one tilt (KeyError if absent)."""
        for t in self.tilts:
            if abs(t.tilt_deg - tilt_deg) < 1e-9:
                return t
        raise KeyError(f"no sweep at {tilt_deg} deg (have {[t.tilt_deg for t in self.tilts]})")


# --------------------------------------------------------------------------- tilt
