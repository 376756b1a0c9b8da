"""normal_align: force-based probe normal alignment (Jiang et al., IEEE TIE 2021) and beyond.

Offline::

    from usacq.io import read_alignment_log
    from normal_align import estimate_normal
    est = estimate_normal(read_alignment_log("log.h5"), method="improved")

On a robot (hardware or simulator)::

    from normal_align import AlignmentProtocol, align, calibrate_in_free_air
"""

from normal_align.calibration import LoadModel, identify_load_lstsq, identify_load_pso
from normal_align.estimate import (
    METHODS,
    Calibration,
    aligned_pose,
    calibrate,
    compose_normal,
    estimate_normal,
    estimate_rotation,
    partial_normal_error,
)
from normal_align.improved import ImprovedConfig
from normal_align.paper import PaperConfig
from normal_align.procedure import AlignmentOutcome, AlignmentProtocol, align, calibrate_in_free_air
from normal_align.result import FitQuality, NormalEstimate, RotationEstimate

__all__ = [
    "METHODS",
    "AlignmentOutcome",
    "AlignmentProtocol",
    "Calibration",
    "FitQuality",
    "ImprovedConfig",
    "LoadModel",
    "NormalEstimate",
    "PaperConfig",
    "RotationEstimate",
    "align",
    "aligned_pose",
    "calibrate",
    "calibrate_in_free_air",
    "compose_normal",
    "estimate_normal",
    "estimate_rotation",
    "identify_load_lstsq",
    "identify_load_pso",
    "partial_normal_error",
]
