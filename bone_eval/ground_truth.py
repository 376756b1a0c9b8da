"""The ground truth of a recorded sweep for evaluation: the annotation of eq. 1, visible or
full, from the simulator's ``<name>.gt.npz`` sidecar (the format, its key list, reader and
writer: :mod:`usacq.io.ground_truth`) or from annotations made by hand
(:mod:`bone_eval.annotations`, which builds the same :class:`GroundTruth`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from bone_eval.metrics import surface_from_mask
from usacq.io.ground_truth import GroundTruthError, ground_truth_path, read_ground_truth

__all__ = [
    "GroundTruth",
    "GroundTruthError",
    "GroundTruthKind",
    "ground_truth_path",
    "load_ground_truth",
]

#: Which annotation plays ``GT``: ``"full"`` all bone on the image plane, ``"visible"``
#: only bone whose echo is visible (the simulator's annotator).
GroundTruthKind = Literal["full", "visible"]


@dataclass(frozen=True)
class GroundTruth:
    """Per-frame bone ground truth of a sweep.

    Attributes
    ----------
    path : Path
    bone_mask, full_bone_mask : (N, H, W) bool
        Visible / all bone, annotated bands.
    bone_rows : (N, W) float
        Visible bone surface (``nan``: none).
    g_left, g_right : (N,) int
        Of ``bone_mask``; -1 = no bone.
    timestamp : (N,) float, s
    tilt_deg : float or None
        The sweep's requested tilt, when the sidecar records one.
    annotated : (N,) bool
        Frames that carry an annotation (default all): an annotated frame without bone
        is "no bone", a frame nobody annotated is left out of lambda_c.
    source : str
        What the ground truth was read from (``"sidecar"``, or the annotation format).
    """

    path: Path
    bone_mask: NDArray[np.bool_]
    full_bone_mask: NDArray[np.bool_]
    bone_rows: NDArray[np.float64]
    g_left: NDArray[np.int64]
    g_right: NDArray[np.int64]
    timestamp: NDArray[np.float64]
    tilt_deg: float | None = None
    annotated: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    source: str = "sidecar"

    def __post_init__(self) -> None:
        n = int(np.shape(self.bone_mask)[0])
        a = np.asarray(self.annotated, dtype=bool)
        if a.size == 0 and n:
            a = np.ones(n, dtype=bool)
        if a.shape != (n,):
            raise GroundTruthError(f"annotated: expected shape {(n,)}, got {a.shape}")
        object.__setattr__(self, "annotated", a)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(N, H, W)``."""
        n, h, w = self.bone_mask.shape
        return int(n), int(h), int(w)

    def mask(self, kind: GroundTruthKind, i: int) -> NDArray[np.bool_]:
        """(H, W) annotated area of frame ``i``."""
        return self.full_bone_mask[i] if _kind(kind) == "full" else self.bone_mask[i]

    def surface(self, kind: GroundTruthKind, i: int) -> NDArray[np.float64]:
        """(W,) surface of frame ``i``: ``bone_rows`` (visible), the band centre (full)."""
        if _kind(kind) == "visible":
            return self.bone_rows[i]
        return surface_from_mask(self.full_bone_mask[i])


def _kind(kind: str) -> GroundTruthKind:
    if kind not in ("full", "visible"):
        raise ValueError(f"ground_truth: expected 'full' or 'visible', got {kind!r}")
    return kind  # type: ignore[return-value]


def load_ground_truth(
    path: str | os.PathLike[str], expected_shape: tuple[int, int, int] | None = None
) -> GroundTruth:
    """Read and check a ``.gt.npz`` sidecar (:func:`usacq.io.ground_truth.read_ground_truth`).

    Parameters
    ----------
    path : path-like
    expected_shape : (N, H, W), optional
        The sweep's images; a sidecar of another shape is rejected.

    Raises
    ------
    FileNotFoundError
        No such file.
    GroundTruthError
        Empty, truncated or no npz archive, missing keys, inconsistent shapes, a shape
        other than ``expected_shape``.
    """
    t = read_ground_truth(path, expected_shape)
    return GroundTruth(
        path=Path(path),
        bone_mask=t.bone_mask,
        full_bone_mask=t.full_bone_mask,
        bone_rows=t.bone_rows,
        g_left=t.g_left,
        g_right=t.g_right,
        timestamp=t.timestamp,
        tilt_deg=t.tilt_deg,
    )
