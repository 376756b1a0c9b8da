"""Volume reconstruction ("compounding") of tracked ultrasound sweeps.

A sweep in PLUS's sequence format (ours, or one written by PLUS or 3D Slicer) becomes a
3D volume on a grid aligned with its reference frame: :func:`compound`, with pixel
nearest neighbour or trilinear splatting, MEAN / MAXIMUM / LATEST compounding, hole
filling, a clip rectangle and a fan mask taken from the images, an alpha (coverage)
channel, and two engines that give the same volume (numba-compiled loops on the CPU;
torch, on CUDA when present).  :func:`write_volume` writes ``.nrrd`` / ``.mha`` files that
3D Slicer shows exactly where the sweep was.  See ``docs/compound.md``.
"""

from usacq.compound.grid import VolumeGrid, grid_from_bounds
from usacq.compound.holes import HoleFilling, fill_holes
from usacq.compound.masks import ClipRect, Fan, fan_from_images, pixel_mask
from usacq.compound.poses import ChainError, TransformChain, frame_pose, resolve_chain
from usacq.compound.reconstruct import (
    ALPHA_FILLED,
    ALPHA_MEASURED,
    CompoundedVolume,
    CompoundReport,
    compound,
)
from usacq.compound.volume_io import alpha_path, read_volume, write_volume

__all__ = [
    "ALPHA_FILLED",
    "ALPHA_MEASURED",
    "ChainError",
    "ClipRect",
    "CompoundReport",
    "CompoundedVolume",
    "Fan",
    "HoleFilling",
    "TransformChain",
    "VolumeGrid",
    "alpha_path",
    "compound",
    "fan_from_images",
    "fill_holes",
    "frame_pose",
    "grid_from_bounds",
    "pixel_mask",
    "read_volume",
    "resolve_chain",
    "write_volume",
]
