"""Frame sets (``frames.npz``): B-mode frames with their bone masks, for training and
testing a bone segmenter; the one key list, its writer's arrays and its reader.

=============  ============  ===========================================================
key            shape         meaning
=============  ============  ===========================================================
images         (N, H, W)     uint8 B-mode frames
masks          (N, H, W)     bool, the annotated *visible* bone area
full_masks     (N, H, W)     bool, optional: all bone on the image plane
meta           (N,)          optional structured records (``usacq.datasets.META_DTYPE``);
                             ``dx_mm`` / ``dy_mm`` give each frame's pixel size
=============  ============  ===========================================================

Written by the data set generators (``usacq datasets make bone_training``), read by
``usacq.train_cnn`` and by anyone with ``np.load``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["FRAME_SET_KEYS", "FrameSet", "FrameSetError", "frame_set_arrays", "read_frame_set"]

#: Keys of a ``frames.npz``; the first two are required.
FRAME_SET_KEYS = ("images", "masks", "full_masks", "meta")


class FrameSetError(ValueError):
    """A frame set is malformed (names the file and the key)."""


@dataclass(frozen=True, eq=False)
class FrameSet:
    """Frames and masks of a ``frames.npz``.

    Attributes
    ----------
    images : (N, H, W) uint8
    masks : (N, H, W) bool
    full_masks : (N, H, W) bool or None
    meta : (N,) structured array or None
    """

    images: NDArray[np.uint8]
    masks: NDArray[np.bool_]
    full_masks: NDArray[np.bool_] | None = None
    meta: NDArray[Any] | None = None

    def __post_init__(self) -> None:
        img = np.asarray(self.images)
        if img.dtype != np.uint8 or img.ndim != 3:
            raise FrameSetError(f"images: expected (N, H, W) uint8, got {img.shape} {img.dtype}")
        for key in ("masks", "full_masks"):
            m = getattr(self, key)
            if m is not None and np.shape(m) != img.shape:
                raise FrameSetError(f"{key}: shape {np.shape(m)} differs from images {img.shape}")
        if self.meta is not None and np.shape(self.meta) != (img.shape[0],):
            raise FrameSetError(
                f"meta: expected one record per frame ({img.shape[0]}), got {np.shape(self.meta)}"
            )

    def __len__(self) -> int:
        return int(np.shape(self.images)[0])

    @property
    def spacing(self) -> NDArray[np.float64]:
        """(N, 2) pixel size ``(dx, dy)`` per frame, m (``nan`` without it in ``meta``)."""
        names = self.meta.dtype.names if self.meta is not None else None
        if names and "dx_mm" in names and "dy_mm" in names:
            assert self.meta is not None
            return np.column_stack([self.meta["dx_mm"], self.meta["dy_mm"]]).astype(float) * 1e-3
        return np.full((len(self), 2), np.nan)


def frame_set_arrays(frames: FrameSet) -> dict[str, NDArray[Any]]:
    """The arrays a ``frames.npz`` stores, by key (the writer passes them to ``np.savez``)."""
    out: dict[str, NDArray[Any]] = {
        "images": np.asarray(frames.images, dtype=np.uint8),
        "masks": np.asarray(frames.masks, dtype=bool),
    }
    if frames.full_masks is not None:
        out["full_masks"] = np.asarray(frames.full_masks, dtype=bool)
    if frames.meta is not None:
        out["meta"] = np.asarray(frames.meta)
    return out


def read_frame_set(path: str | os.PathLike[str]) -> FrameSet:
    """Read a ``frames.npz`` (or the one in a folder).

    Raises
    ------
    FileNotFoundError
        No such file.
    FrameSetError
        Not an npz, a missing key, inconsistent shapes.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "frames.npz"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no frame set (expected a frames.npz file)")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files if k in FRAME_SET_KEYS}
    except (OSError, ValueError) as exc:
        raise FrameSetError(f"{p}: not a readable .npz file ({exc})") from None
    missing = [k for k in FRAME_SET_KEYS[:2] if k not in data]
    if missing:
        raise FrameSetError(f"{p}: missing key(s) {missing} (has {sorted(data)})")
    try:
        return FrameSet(
            data["images"],
            data["masks"].astype(bool),
            data["full_masks"].astype(bool) if "full_masks" in data else None,
            data.get("meta"),
        )
    except FrameSetError as exc:
        raise FrameSetError(f"{p}: {exc}") from None
