"""The ground-truth sidecar of a recorded sweep (``<name>.gt.npz``), both directions.

A simulated session writes it next to ``<name>.igs.mha`` (the simulator's per-frame
truth, ``docs/ultrasound_sim.md`` "Ground truth"); ``bone_eval`` reads it as the
annotation of eq. 1. One key list, one writer, one reader:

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
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GROUND_TRUTH_KEYS",
    "GroundTruthError",
    "GroundTruthFrames",
    "ground_truth_path",
    "read_ground_truth",
    "select_ground_truth",
    "write_ground_truth",
]

#: The keys every sidecar has (``tilt_deg`` is optional).
GROUND_TRUTH_KEYS = (
    "bone_mask",
    "full_bone_mask",
    "shape",
    "bone_rows",
    "g_left",
    "g_right",
    "timestamp",
)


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


@dataclass(frozen=True, eq=False)
class GroundTruthFrames:
    """The sidecar's contents, unpacked.

    Attributes
    ----------
    bone_mask, full_bone_mask : (N, H, W) bool
    bone_rows : (N, W) float
    g_left, g_right : (N,) int
        -1 = no bone.
    timestamp : (N,) float, s
    tilt_deg : float or None
    """

    bone_mask: NDArray[np.bool_]
    full_bone_mask: NDArray[np.bool_]
    bone_rows: NDArray[np.float64]
    g_left: NDArray[np.int64]
    g_right: NDArray[np.int64]
    timestamp: NDArray[np.float64]
    tilt_deg: float | None = None

    def __post_init__(self) -> None:
        n, h, w = np.shape(self.bone_mask)
        if np.shape(self.full_bone_mask) != (n, h, w):
            raise GroundTruthError(
                f"full_bone_mask: expected shape {(n, h, w)}, got {np.shape(self.full_bone_mask)}"
            )
        if np.shape(self.bone_rows) != (n, w):
            raise GroundTruthError(
                f"bone_rows: expected shape {(n, w)}, got {np.shape(self.bone_rows)}"
            )
        for key in ("g_left", "g_right", "timestamp"):
            if np.shape(getattr(self, key)) != (n,):
                raise GroundTruthError(
                    f"{key}: expected shape {(n,)}, got {np.shape(getattr(self, key))}"
                )

    def __len__(self) -> int:
        return int(np.shape(self.bone_mask)[0])


def write_ground_truth(path: str | os.PathLike[str], truth: GroundTruthFrames) -> Path:
    """Write a sidecar atomically (a temporary file renamed into place); returns the path."""
    p = Path(path)
    data = {
        "bone_mask": np.packbits(np.asarray(truth.bone_mask, dtype=bool), axis=-1),
        "full_bone_mask": np.packbits(np.asarray(truth.full_bone_mask, dtype=bool), axis=-1),
        "shape": np.array(np.shape(truth.bone_mask)),
        "bone_rows": np.asarray(truth.bone_rows, dtype=np.float64),
        "g_left": np.asarray(truth.g_left, dtype=np.int64),
        "g_right": np.asarray(truth.g_right, dtype=np.int64),
        "timestamp": np.asarray(truth.timestamp, dtype=np.float64),
    }
    if truth.tilt_deg is not None:
        data["tilt_deg"] = np.array(float(truth.tilt_deg))
    tmp = p.with_name(p.name + ".tmp.npz")
    np.savez_compressed(tmp, **data)  # type: ignore[arg-type]
    os.replace(tmp, p)
    return p


def select_ground_truth(truth: GroundTruthFrames, indices: ArrayLike) -> GroundTruthFrames:
    """The sidecar of a subset of the frames (in the order of ``indices``)."""
    idx = np.asarray(indices, dtype=np.intp)
    return GroundTruthFrames(
        truth.bone_mask[idx],
        truth.full_bone_mask[idx],
        truth.bone_rows[idx],
        truth.g_left[idx],
        truth.g_right[idx],
        truth.timestamp[idx],
        truth.tilt_deg,
    )


def _check_npz(p: Path) -> None:
    """Refuse what is no whole ``.npz`` (zip) archive, saying which it is.

    numpy would raise ``EOFError`` for an empty file, ``BadZipFile`` for a truncated
    one and, for any other file, take it for pickled data.
    """
    if p.stat().st_size == 0:
        raise GroundTruthError(f"{p}: empty file, not an npz archive")
    if not zipfile.is_zipfile(p):
        with p.open("rb") as f:
            magic = f.read(4)
        if magic == b"PK\x03\x04":
            raise GroundTruthError(f"{p}: truncated npz archive (it ends before the zip directory)")
        raise GroundTruthError(f"{p}: not an npz archive (no zip signature)")


def read_ground_truth(
    path: str | os.PathLike[str], expected_shape: tuple[int, int, int] | None = None
) -> GroundTruthFrames:
    """Read and check a sidecar.

    Raises
    ------
    FileNotFoundError
        No such file.
    GroundTruthError
        Empty, truncated, damaged or no npz archive; missing keys, inconsistent shapes, a
        shape other than ``expected_shape`` (N, H, W).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no ground-truth sidecar (expected a .gt.npz file)")
    _check_npz(p)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except (EOFError, zipfile.BadZipFile, zlib.error) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        why = why if len(why) <= 80 else why[:77] + "..."
        raise GroundTruthError(f"{p}: damaged npz archive ({why})") from None
    except (OSError, ValueError) as exc:
        raise GroundTruthError(f"{p}: not a readable .npz file ({exc})") from None
    missing = [k for k in GROUND_TRUTH_KEYS if k not in data]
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
    try:
        return GroundTruthFrames(
            masks["bone_mask"],
            masks["full_bone_mask"],
            np.asarray(data["bone_rows"], dtype=np.float64),
            np.asarray(data["g_left"]).astype(np.int64),
            np.asarray(data["g_right"]).astype(np.int64),
            np.asarray(data["timestamp"]).astype(np.float64),
            tilt,
        )
    except GroundTruthError as exc:
        raise GroundTruthError(f"{p}: {exc}") from None
