"""The ground-truth sidecar of a recorded sweep (``<name>.gt.npz``).

A simulated session writes it next to ``<name>.igs.mha`` (``usacq.acquisition.session``;
the fields are the simulator's, ``docs/ultrasound_sim.md`` "Ground truth"):

================  ============  ==========================================================
key               shape         meaning
================  ============  ==========================================================
bone_mask         (N, H, W/8)   annotated *visible* bone area (``GT`` of eq. 1), packed
                                with ``np.packbits(axis=-1)``
full_bone_mask    (N, H, W/8)   the same band around all bone on the image plane, visible
                                or not, packed
shape             (3,)          ``(N, H, W)``
bone_rows         (N, W)        visible bone surface, fractional rows, ``nan`` = none
g_left, g_right   (N,)          ``G_l`` / ``G_r`` of ``bone_mask``, -1 = no bone
timestamp         (N,)          frame times, s (the sequence's ``Timestamp``)
tilt_deg          ()            optional: the requested probe tilt of the sweep, deg
================  ============  ==========================================================
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from bone_eval.metrics import surface_from_mask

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

_REQUIRED = ("bone_mask", "full_bone_mask", "shape", "bone_rows", "g_left", "g_right", "timestamp")


class GroundTruthError(ValueError):
    """A ground-truth sidecar is malformed or does not belong to its sweep (names the file)."""


def ground_truth_path(sequence_path: str | os.PathLike[str]) -> Path:
    """``<name>.gt.npz`` beside ``<name>.igs.mha`` (or ``<stem>.gt.npz`` for other names)."""
    p = Path(sequence_path)
    name = p.name
    for suffix in (".igs.mha", ".seq.mha", ".mha", ".mhd"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".gt.npz")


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
    """

    path: Path
    bone_mask: NDArray[np.bool_]
    full_bone_mask: NDArray[np.bool_]
    bone_rows: NDArray[np.float64]
    g_left: NDArray[np.int64]
    g_right: NDArray[np.int64]
    timestamp: NDArray[np.float64]
    tilt_deg: float | None = None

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
    """Read and check a ``.gt.npz`` sidecar.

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
        Missing keys, inconsistent shapes, a shape other than ``expected_shape``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no ground-truth sidecar (expected a .gt.npz file)")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as exc:
        raise GroundTruthError(f"{p}: not a readable .npz file ({exc})") from None
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise GroundTruthError(f"{p}: missing key(s) {missing} (has {sorted(data)})")
    shape = tuple(int(v) for v in data["shape"].ravel())
    if len(shape) != 3 or min(shape) < 1:
        raise GroundTruthError(f"{p}: shape: expected (N, H, W), got {shape}")
    n, h, w = shape
    masks = {}
    for key in ("bone_mask", "full_bone_mask"):
        packed = data[key]
        if packed.dtype != np.uint8 or packed.shape != (n, h, (w + 7) // 8):
            raise GroundTruthError(
                f"{p}: {key}: expected uint8 packed bits of shape {(n, h, (w + 7) // 8)}, "
                f"got {packed.dtype} {packed.shape}"
            )
        masks[key] = np.unpackbits(packed, axis=-1, count=w).astype(bool)
    rows = np.asarray(data["bone_rows"], dtype=np.float64)
    if rows.shape != (n, w):
        raise GroundTruthError(f"{p}: bone_rows: expected shape {(n, w)}, got {rows.shape}")
    per_frame = {}
    for key in ("g_left", "g_right", "timestamp"):
        v = data[key]
        if v.shape != (n,):
            raise GroundTruthError(f"{p}: {key}: expected shape {(n,)}, got {v.shape}")
        per_frame[key] = v
    if expected_shape is not None and tuple(expected_shape) != shape:
        raise GroundTruthError(
            f"{p}: ground truth is for frames of shape {shape} (N, H, W) but the sweep has "
            f"{tuple(expected_shape)}: it belongs to another recording"
        )
    tilt = None
    if "tilt_deg" in data:
        t = data["tilt_deg"]
        if t.size != 1 or not math.isfinite(float(t.ravel()[0])):
            raise GroundTruthError(f"{p}: tilt_deg: expected one finite angle in deg, got {t}")
        tilt = float(t.ravel()[0])
    return GroundTruth(
        path=p,
        bone_mask=masks["bone_mask"],
        full_bone_mask=masks["full_bone_mask"],
        bone_rows=rows,
        g_left=per_frame["g_left"].astype(np.int64),
        g_right=per_frame["g_right"].astype(np.int64),
        timestamp=per_frame["timestamp"].astype(np.float64),
        tilt_deg=tilt,
    )
