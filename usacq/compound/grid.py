"""The output grid of a compounded volume: axis-aligned with the reference frame.

A :class:`VolumeGrid` is a regular grid in the sweep's reference frame (for usacq's
own sweeps, the robot base): voxel ``(i, j, k)`` has its centre at
``origin + spacing * (i, j, k)`` (metres), its axes along the reference frame's
x, y and z.  ``docs/compound.md`` and ``docs/formats.md`` ("Volumes") say how the
grid is written to files that 3D Slicer places at the same spot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MAX_VOXELS", "VolumeGrid", "grid_from_bounds"]

#: Refuse grids larger than this (a typo in the spacing, not a volume): 2**31 voxels.
MAX_VOXELS = 2**31 - 1


@dataclass(frozen=True)
class VolumeGrid:
    """A regular, reference-aligned voxel grid.

    Attributes
    ----------
    origin : (3,) float, m
        Centre of voxel ``(0, 0, 0)`` in the reference frame.
    spacing : float, m
        Voxel size (isotropic).
    shape : (3,) int
        ``(nx, ny, nz)``: voxels along the reference x, y and z.
    """

    origin: tuple[float, float, float]
    spacing: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        o = tuple(float(v) for v in self.origin)
        if len(o) != 3 or not all(math.isfinite(v) for v in o):
            raise ValueError(f"origin: expected 3 finite numbers (m), got {self.origin!r}")
        s = float(self.spacing)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"spacing: expected a finite size > 0 m, got {self.spacing!r}")
        sh = tuple(int(v) for v in self.shape)
        if len(sh) != 3 or min(sh) < 1:
            raise ValueError(f"shape: expected 3 sizes >= 1, got {self.shape!r}")
        if math.prod(sh) > MAX_VOXELS:
            raise ValueError(
                f"grid of {sh[0]} x {sh[1]} x {sh[2]} voxels is too large "
                f"(spacing {s * 1e3:g} mm; at most {MAX_VOXELS} voxels)"
            )
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "spacing", s)
        object.__setattr__(self, "shape", sh)

    @property
    def n_voxels(self) -> int:
        return math.prod(self.shape)

    @property
    def ijk2reference(self) -> NDArray[np.float64]:
        """(4, 4) float64, m: voxel index ``(i, j, k, 1)`` to the reference frame."""
        m = np.eye(4)
        m[:3, :3] *= self.spacing
        m[:3, 3] = self.origin
        return m

    def to_index(self, points: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) reference points (m) to fractional voxel indices (..., 3)."""
        p = np.asarray(points, dtype=np.float64)
        return np.asarray((p - np.asarray(self.origin)) / self.spacing, dtype=np.float64)

    def to_reference(self, ijk: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) voxel indices (fractional allowed) to reference points (m)."""
        q = np.asarray(ijk, dtype=np.float64)
        return np.asarray(np.asarray(self.origin) + q * self.spacing, dtype=np.float64)

    def centres(self, axis: int) -> NDArray[np.float64]:
        """(n,) voxel-centre coordinates along one axis, m."""
        return np.asarray(
            self.origin[axis] + self.spacing * np.arange(self.shape[axis]), dtype=np.float64
        )


def grid_from_bounds(lo: ArrayLike, hi: ArrayLike, spacing: float, margin: int = 1) -> VolumeGrid:
    """The grid of ``spacing`` that covers the box ``[lo, hi]`` (m) plus ``margin`` voxels.

    Parameters
    ----------
    lo, hi : (3,) float, m
        Corners of the box in the reference frame.
    spacing : float, m
    margin : int
        Voxels added on every side.
    """
    s = float(spacing)
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"spacing: expected a finite size > 0 m, got {spacing!r}")
    a = np.asarray(lo, dtype=np.float64)
    b = np.asarray(hi, dtype=np.float64)
    if a.shape != (3,) or b.shape != (3,) or not np.all(np.isfinite(a) & np.isfinite(b)):
        raise ValueError(f"bounds: expected two finite (3,) corners, got {lo!r}, {hi!r}")
    if np.any(b < a):
        raise ValueError(f"bounds: hi {b.tolist()} is below lo {a.tolist()}")
    origin = a - margin * s
    n = np.floor((b - a) / s + 1e-9).astype(np.int64) + 1 + 2 * margin
    return VolumeGrid(
        (float(origin[0]), float(origin[1]), float(origin[2])),
        s,
        (int(n[0]), int(n[1]), int(n[2])),
    )
