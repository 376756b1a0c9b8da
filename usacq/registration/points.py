"""Bone points in the reference frame, from a sweep's frames or from a compounded volume.

:func:`bone_points_from_sweep` runs a bone detector (``bone_eval``: ``"classical"`` or
``"cnn"``) on every frame that can be placed and maps each frame's detected surface row
per column through the frame's pose into the reference frame.
:func:`bone_points_from_volume` takes the bone surface from a compounded volume instead:
along the beam direction, the brightest measured voxel of each line where it stands out.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.compound.poses import frame_pose, resolve_chain
from usacq.compound.reconstruct import CompoundedVolume
from usacq.io.sequence import TrackedSequence, read_sequence

__all__ = ["BonePoints", "bone_points_from_sweep", "bone_points_from_volume"]


@dataclass(frozen=True, eq=False)
class BonePoints:
    """Bone surface points in the reference frame.

    Attributes
    ----------
    points : (n, 3) float64, m
    frame_index : (n,) int64
        The frame each point comes from (-1: from a volume).
    frames, used : int
        Frames in the sweep; frames placed and detected.
    skipped : mapping of str to int
        Frames not used, by reason.
    detector : str
    seconds : float
        Detection time.
    """

    points: NDArray[np.float64]
    frame_index: NDArray[np.int64]
    frames: int
    used: int
    skipped: Mapping[str, int]
    detector: str
    seconds: float = 0.0


def bone_points_from_sweep(
    sweep: str | os.PathLike[str] | TrackedSequence,
    detector: str | Any = "classical",
    *,
    frames: slice | Sequence[int] | None = None,
    column_step: int = 4,
    transforms: Sequence[str] | None = None,
    calibration: Mapping[str, ArrayLike] | None = None,
    batch: int = 16,
    progress: Callable[[int], None] | None = None,
) -> BonePoints:
    """Detect the bone in each placed frame and map it into the reference frame.

    Parameters
    ----------
    sweep : path or TrackedSequence
    detector : str or Detector
        A ``bone_eval`` detector name (``"classical"``, ``"cnn"``) or instance.
    frames : slice or sequence of int, optional
        Frames to use (default all).
    column_step : int
        Keep every ``column_step``-th image column's surface point.
    transforms, calibration
        As for :func:`usacq.compound.compound`.
    batch : int
        Frames per detector call.
    progress : callable, optional
        Called with the number of frames just done.
    """
    import time

    from bone_eval.detectors import detect_frames, get_detector

    seq = sweep if isinstance(sweep, TrackedSequence) else read_sequence(sweep)
    det = get_detector(detector) if isinstance(detector, str) else detector
    chain = resolve_chain(seq.transform_names, constants=calibration, explicit=transforms)
    idx = range(len(seq))
    chosen = (
        list(idx[frames])
        if isinstance(frames, slice)
        else (list(frames) if frames is not None else list(idx))
    )
    reasons: Counter[str] = Counter()
    placed: list[tuple[int, NDArray[np.float64]]] = []
    for i in chosen:
        pose = frame_pose(seq[i], chain)
        if pose.image2reference is None:
            reasons[pose.reason or "?"] += 1
        else:
            placed.append((i, pose.image2reference))
    sx, sy = seq.header.element_spacing
    pts: list[NDArray[np.float64]] = []
    fidx: list[NDArray[np.int64]] = []
    t0 = time.perf_counter()
    for start in range(0, len(placed), batch):
        chunk = placed[start : start + batch]
        images = np.stack([np.asarray(seq.images[i]) for i, _ in chunk])
        rows = detect_frames(det, images, (sx, sy))
        for (i, m), r in zip(chunk, rows, strict=True):
            cols = np.arange(0, r.size, column_step)
            rr = r[cols]
            ok = np.isfinite(rr)
            if not ok.any():
                continue
            c = cols[ok].astype(np.float64)
            local = np.stack([c * sx, rr[ok] * sy, np.zeros_like(c), np.ones_like(c)])
            pts.append((m @ local)[:3].T)
            fidx.append(np.full(c.size, i, dtype=np.int64))
        if progress is not None:
            progress(len(chunk))
    seconds = time.perf_counter() - t0
    p = np.concatenate(pts) if pts else np.zeros((0, 3))
    f = np.concatenate(fidx) if fidx else np.zeros(0, dtype=np.int64)
    return BonePoints(
        p, f, len(seq), len(placed), dict(reasons), str(getattr(det, "name", det)), seconds
    )


def bone_points_from_volume(
    volume: CompoundedVolume,
    beam_direction: ArrayLike,
    *,
    threshold: float | None = None,
) -> BonePoints:
    """The bone surface of a compounded volume: the brightest voxel of each beam line.

    Parameters
    ----------
    volume : CompoundedVolume
    beam_direction : (3,) float
        Mean direction of the image rows (depth) in the reference frame; the volume axis
        closest to it is searched.
    threshold : float, optional
        Minimum value of a surface voxel; default the 99th percentile of the measured
        voxels.
    """
    d = np.asarray(beam_direction, dtype=np.float64)
    axis = int(np.argmax(np.abs(d)))
    v = volume.values.astype(np.float64)
    known = volume.alpha > 0
    if not known.any():
        return BonePoints(np.zeros((0, 3)), np.zeros(0, np.int64), 0, 0, {}, "volume")
    thr = float(np.percentile(v[known], 99.0)) if threshold is None else float(threshold)
    vv = np.where(known, v, -np.inf)
    vv = np.moveaxis(vv, axis, -1)
    best = np.argmax(vv, axis=-1)
    peak = np.take_along_axis(vv, best[..., None], axis=-1)[..., 0]
    ok = peak >= thr
    a, b = np.nonzero(ok)
    ijk = np.zeros((a.size, 3))
    others = [k for k in range(3) if k != axis]
    ijk[:, others[0]] = a
    ijk[:, others[1]] = b
    ijk[:, axis] = best[a, b]
    pts = volume.grid.to_reference(ijk)
    return BonePoints(pts, np.full(a.size, -1, np.int64), 0, 0, {}, "volume")
