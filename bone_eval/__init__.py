"""bone_eval: bone surface detection and the lambda_c tilt study on recorded sweeps.

Works on recorded files only (``.igs.mha`` sweeps with their ground truth: the simulator's
``.gt.npz``, or annotations, :mod:`bone_eval.annotations`; without any, what needs none,
:mod:`bone_eval.surface_stats`); see ``docs/bone_eval.md``.

* :mod:`bone_eval.metrics`: lambda_c (Jiang et al. 2021, eq. 1), precision / recall / F1
  and mean surface distance;
* :mod:`bone_eval.detectors`: the :class:`Detector` protocol, :class:`ClassicalDetector`
  (intensity, shadow and phase symmetry, dynamic programming), :func:`get_detector`;
* :mod:`bone_eval.annotations`: :func:`load_annotations`, ground truth of real sweeps
  from Slicer segmentations, labelmaps and markups, or per-frame surface points;
* :mod:`bone_eval.surface_stats`: what needs no annotation (not lambda_c);
* :mod:`bone_eval.tilt_study`: :func:`tilt_study` (Sec. II-B, Fig. 3);
* :mod:`bone_eval.report`, :mod:`bone_eval.cli` (``bone-eval tilt-study``).
"""

from bone_eval.annotations import AnnotationError, load_annotations
from bone_eval.detectors import (
    ClassicalDetector,
    Detector,
    DetectorUnavailableError,
    MissingWeightsError,
    available_detectors,
    detect_frames,
    extract_surface,
    get_detector,
    register_detector,
)
from bone_eval.ground_truth import GroundTruth, GroundTruthError, load_ground_truth
from bone_eval.metrics import (
    LAMBDA_BIN_EDGES,
    LAMBDA_BIN_LABELS,
    SurfaceScores,
    lambda_c,
    lambda_histogram,
    mean_surface_distance,
    surface_scores,
)
from bone_eval.tilt_study import (
    FrameResult,
    SweepSummary,
    TiltStudyError,
    TiltStudyResult,
    TiltSummary,
    tilt_study,
)

__all__ = [
    "LAMBDA_BIN_EDGES",
    "LAMBDA_BIN_LABELS",
    "AnnotationError",
    "ClassicalDetector",
    "Detector",
    "DetectorUnavailableError",
    "FrameResult",
    "GroundTruth",
    "GroundTruthError",
    "MissingWeightsError",
    "SurfaceScores",
    "SweepSummary",
    "TiltStudyError",
    "TiltStudyResult",
    "TiltSummary",
    "available_detectors",
    "detect_frames",
    "extract_surface",
    "get_detector",
    "lambda_c",
    "lambda_histogram",
    "load_annotations",
    "load_ground_truth",
    "mean_surface_distance",
    "register_detector",
    "surface_scores",
    "tilt_study",
]
