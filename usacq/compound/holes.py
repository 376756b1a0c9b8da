"""Hole filling: empty voxels inside the sweep take the mean of their known neighbours.

Like PLUS's ``vtkFillHolesInVolume`` with its kernel elements: a sequence of cubic kernels
of growing size, each filling an empty voxel only where at least ``min_ratio`` of the
kernel's voxels are known (measured, or filled by an earlier kernel), so gaps between
frames are closed while the space around the sweep stays empty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

__all__ = ["HoleFilling", "fill_holes"]


@dataclass(frozen=True)
class HoleFilling:
    """Kernels applied in order: ``(size in voxels, odd; minimum ratio of known voxels)``."""

    kernels: tuple[tuple[int, float], ...] = ((3, 0.5), (5, 0.25))

    def __post_init__(self) -> None:
        ks = tuple((int(s), float(r)) for s, r in self.kernels)
        if not ks:
            raise ValueError("hole filling: at least one kernel")
        for s, r in ks:
            if s < 3 or s % 2 == 0:
                raise ValueError(f"hole filling: kernel size must be odd and >= 3, got {s}")
            if not 0.0 < r <= 1.0:
                raise ValueError(f"hole filling: min ratio must be in (0, 1], got {r}")
        object.__setattr__(self, "kernels", ks)


def fill_holes(
    values: NDArray[np.floating], known: NDArray[np.bool_], filling: HoleFilling
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Fill empty voxels; returns ``(values, filled)``, ``filled`` the voxels it set.

    Parameters
    ----------
    values : (nx, ny, nz) float
    known : (nx, ny, nz) bool
        Measured voxels.
    filling : HoleFilling
    """
    val = np.where(known, values, 0.0).astype(np.float64)
    have = known.copy()
    filled = np.zeros_like(known)
    for size, ratio in filling.kernels:
        k = have.astype(np.float64)
        den = ndimage.uniform_filter(k, size=size, mode="constant")
        num = ndimage.uniform_filter(val * k, size=size, mode="constant")
        new = (~have) & (den >= ratio - 1e-9)
        val[new] = num[new] / den[new]
        have |= new
        filled |= new
    return val, filled
