"""Image geometry on the OpenIGTLink wire: a 2-D frame's rigid pose and pixel spacing
(SI) <-> an IMAGE message's ``ijk2world`` matrix (mm), owned once for every end that
sends or receives B-mode frames: the image source (:mod:`usacq.devices.igtl_images`),
the live output to 3D Slicer (:mod:`usacq.acquisition.live`) and the simulated
ultrasound machine (:mod:`usacq.sim.ultrasound_peer`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.geometry import as_pixel_spacing

__all__ = ["ijk2world_to_pose", "pose_to_ijk2world"]

#: Largest ``|cos|`` of the angle between the image's i and j axes accepted as
#: perpendicular (about 0.6 degrees off): calibrations with a little shear pass.
_MAX_SKEW = 1e-2
#: Largest deviation from orthonormal of a rotation given to :func:`pose_to_ijk2world`.
_RIGID_TOL = 1e-4


def _rigid(pose: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.array(pose, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected a finite (4, 4) matrix, got shape {arr.shape}")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    rot = arr[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=_RIGID_TOL) or np.linalg.det(rot) < 0:
        raise ValueError(
            f"{name}: rotation part is not a rotation (scaling belongs in the spacing, "
            "metres in the translation)"
        )
    return arr


def _spacing(spacing: ArrayLike) -> tuple[float, float]:
    return as_pixel_spacing(spacing, "spacing")


def pose_to_ijk2world(
    image2frame: ArrayLike, spacing: ArrayLike, slice_thickness: float = 1e-3
) -> NDArray[np.float64]:
    """The IMAGE matrix of a 2-D frame: direction columns scaled by spacing, mm.

    Parameters
    ----------
    image2frame : (4, 4) float, m
        Rigid pose of the image in the frame; its origin is the centre of pixel
        ``(0, 0)``, x along the columns, y along the rows.
    spacing : (dx, dy) float, m
        Pixel size along columns and rows.
    slice_thickness : float, m
        Length given to the third column (the k axis of a one-slice image); 1 mm as
        PLUS does.  It only sets how thick Slicer draws the slice.

    Returns
    -------
    (4, 4) float64, mm
        ``ijk2world`` for :class:`usacq.igtl.Image` (column 3 = pixel ``(0, 0)``).

    Raises
    ------
    ValueError
        ``image2frame`` is not rigid, or a spacing is not positive.
    """
    pose = _rigid(image2frame, "image2frame")
    dx, dy = _spacing(spacing)
    if not (math.isfinite(slice_thickness) and slice_thickness > 0):
        raise ValueError(f"slice_thickness: expected > 0 m, got {slice_thickness!r}")
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3] * (np.array([dx, dy, slice_thickness]) * 1000.0)
    out[:3, 3] = pose[:3, 3] * 1000.0
    return out


def ijk2world_to_pose(
    ijk2world: ArrayLike,
) -> tuple[NDArray[np.float64], tuple[float, float]]:
    """Split an IMAGE matrix (mm) into a rigid pose (m) and the pixel spacing (m).

    Parameters
    ----------
    ijk2world : (4, 4) float, mm
        As :attr:`usacq.igtl.Image.ijk2world` (column 3 = voxel ``(0, 0, 0)``).

    Returns
    -------
    image2frame : (4, 4) float64, m
        Rotation from the normalised i and j columns and ``i x j`` (made exactly
        orthonormal: the nearest rotation), translation = voxel ``(0, 0, 0)``.  The
        k column's length and sign are ignored (one slice).
    spacing : (dx, dy) float, m
        Lengths of the i and j columns.

    Raises
    ------
    ValueError
        A column has zero length, or i and j are not perpendicular within about
        0.6 degrees.
    """
    m = np.asarray(ijk2world, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"ijk2world: expected a finite (4, 4) matrix, got shape {m.shape}")
    si, sj = float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1]))
    if si == 0.0 or sj == 0.0:
        raise ValueError("ijk2world: the i or j column has zero length (spacing 0)")
    ui, uj = m[:3, 0] / si, m[:3, 1] / sj
    skew = float(abs(ui @ uj))
    if skew > _MAX_SKEW:
        raise ValueError(
            f"ijk2world: i and j axes are {math.degrees(math.acos(min(skew, 1.0))):.2f} "
            "degrees apart, not perpendicular"
        )
    u, _, vt = np.linalg.svd(np.column_stack([ui, uj, np.cross(ui, uj)]))
    pose = np.eye(4)
    pose[:3, :3] = u @ vt
    pose[:3, 3] = m[:3, 3] / 1000.0
    return pose, (si / 1000.0, sj / 1000.0)
