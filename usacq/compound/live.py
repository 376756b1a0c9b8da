"""A volume compounded while the sweep is recorded, for 3D Slicer's live view.

:class:`LiveVolume` accumulates frames as they come (the numpy engine, PNN or linear,
MEAN or MAXIMUM) into a fixed grid: a cube of ``extent`` around the first frame's centre,
unless a grid is given.  Attach one to the session's :class:`~usacq.acquisition.live.SlicerLink`
(``session.live.attach_volume(LiveVolume(...))``, with ``[live] slicer_port`` set): every
frame the session sends to Slicer is then also compounded, and every ``every`` frames the
volume goes out as a 3D IMAGE ``Volume_Reference`` (uint8, voxel ``(i, j, k)`` placed by
its matrix in robot-base mm, which Slicer reads as RAS, like the live frames), so the
volume grows in Slicer's 3D view during the sweep.  Memory and time: the grid's
accumulators; one frame's splat (milliseconds) per frame.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.compound.engine_numpy import MODE_CODES, new_accumulators, splat_frame
from usacq.compound.grid import VolumeGrid

__all__ = ["VOLUME_DEVICE", "LiveVolume"]

#: OpenIGTLink device name of the live volume (an image in frame Reference).
VOLUME_DEVICE = "Volume_Reference"


class LiveVolume:
    """Incremental compounding into a fixed grid.

    Parameters
    ----------
    spacing : float, m
        Voxel size (default 0.5 mm: a 60 mm cube is 1.7 M voxels, 1.7 MB per update).
    extent : float, m
        Edge of the cube around the first frame's centre (when ``grid`` is None).
    grid : VolumeGrid, optional
    method : {"pnn", "linear"}
    compounding : {"mean", "max"}
    every : int
        Frames between two volumes sent by a :class:`SlicerLink`.
    """

    def __init__(
        self,
        spacing: float = 5e-4,
        extent: float = 0.06,
        *,
        grid: VolumeGrid | None = None,
        method: str = "pnn",
        compounding: str = "mean",
        every: int = 10,
    ) -> None:
        if method not in ("pnn", "linear"):
            raise ValueError(f"method: expected 'pnn' or 'linear', got {method!r}")
        if compounding not in ("mean", "max"):
            raise ValueError(f"compounding: expected 'mean' or 'max', got {compounding!r}")
        if not spacing > 0 or not extent > 0 or every < 1:
            raise ValueError("spacing and extent must be > 0 m, every >= 1 frame")
        self.spacing = float(spacing)
        self.extent = float(extent)
        self.method = method
        self.mode = MODE_CODES[compounding]
        self.every = int(every)
        self.grid: VolumeGrid | None = None
        self._val: NDArray[np.float64] | None = None
        self._wgt: NDArray[np.float64] | None = None
        self._lock = threading.Lock()
        self.frames = 0
        if grid is not None:
            self._allocate(grid)

    def _allocate(self, grid: VolumeGrid) -> None:
        self.grid = grid
        self._val, self._wgt, _ = new_accumulators(grid.shape, self.method, self.mode)

    def add(
        self, image: ArrayLike, spacing: tuple[float, float], image2reference: ArrayLike
    ) -> bool:
        """Compound one frame; True when ``every`` frames have been added since the last True.

        Parameters
        ----------
        image : (H, W) array
        spacing : (dx, dy) float, m
        image2reference : (4, 4) float, m
            Pixel ``(r, c)`` is the image point ``(c dx, r dy, 0)``.
        """
        img = np.asarray(image)
        m = np.asarray(image2reference, dtype=np.float64)
        with self._lock:
            if self.grid is None:
                h, w = img.shape
                centre = (m @ np.array([w / 2 * spacing[0], h / 2 * spacing[1], 0.0, 1.0]))[:3]
                n = int(np.ceil(self.extent / self.spacing)) + 1
                origin = centre - 0.5 * (n - 1) * self.spacing
                self._allocate(
                    VolumeGrid((origin[0], origin[1], origin[2]), self.spacing, (n, n, n))
                )
            assert self.grid is not None and self._val is not None and self._wgt is not None
            ref2index = np.linalg.inv(self.grid.ijk2reference)
            pm = (ref2index @ m @ np.diag([spacing[0], spacing[1], 1.0, 1.0]))[:3]
            splat_frame(
                img, None, pm, self.method, self.mode, self.frames, self._val, self._wgt, None
            )
            self.frames += 1
            return self.frames % self.every == 0

    def snapshot(self) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """``(values, alpha)`` now: (nx, ny, nz) float32 and uint8 (255 measured, 0 empty)."""
        with self._lock:
            if self.grid is None or self._val is None or self._wgt is None:
                raise RuntimeError("live volume: no frame yet")
            known = self._wgt > 0
            out = np.zeros(self.grid.shape)
            if self.mode == 0:
                np.divide(self._val, self._wgt, out=out, where=known)
            else:
                out = np.where(known, self._val, 0.0)
            return out.astype(np.float32), np.where(known, 255, 0).astype(np.uint8)
