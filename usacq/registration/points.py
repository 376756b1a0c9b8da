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

__all__ = ["BonePoints", "bone_points_from_sweep", "bone_points_from_volume", "points_from_rows"]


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
    beams : (n, 3) float64, optional
        Each point's beam direction (its frame's image depth axis) in the reference
        frame: what :func:`usacq.registration.register` needs to estimate the incidence
        bias; ``None`` when not known.
    """

    points: NDArray[np.float64]
    frame_index: NDArray[np.int64]
    frames: int
    used: int
    skipped: Mapping[str, int]
    detector: str
    seconds: float = 0.0
    beams: NDArray[np.float64] | None = None


def points_from_rows(
    rows: ArrayLike,
    image2reference: ArrayLike,
    spacing: tuple[float, float],
    column_step: int = 4,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One frame's surface rows as points in the reference frame, with their beams.

    Parameters
    ----------
    rows : (W,) float
        Fractional surface row per image column (pixel-centre convention), ``nan``
        where there is none: a detector's output, or a ground truth's rows.
    image2reference : (4, 4) float
        The frame's pose (image pixels scaled by ``spacing`` -> reference, m).
    spacing : (float, float), m
        Column and row spacing of the image.
    column_step : int
        Keep every ``column_step``-th column.

    Returns
    -------
    points, beams : (n, 3) float64
        The points (m) and each one's beam direction (the image's depth axis, unit).
    """
    r = np.asarray(rows, dtype=np.float64)
    m = np.asarray(image2reference, dtype=np.float64)
    sx, sy = spacing
    cols = np.arange(0, r.size, column_step)
    rr = r[cols]
    ok = np.isfinite(rr)
    c = cols[ok].astype(np.float64)
    local = np.stack([c * sx, rr[ok] * sy, np.zeros_like(c), np.ones_like(c)])
    depth = m[:3, 1] / np.linalg.norm(m[:3, 1])
    return (m @ local)[:3].T, np.broadcast_to(depth, (c.size, 3))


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
    beams: list[NDArray[np.float64]] = []
    t0 = time.perf_counter()
    for start in range(0, len(placed), batch):
        chunk = placed[start : start + batch]
        images = np.stack([np.asarray(seq.images[i]) for i, _ in chunk])
        rows = detect_frames(det, images, (sx, sy))
        for (i, m), r in zip(chunk, rows, strict=True):
            fp, fb = points_from_rows(r, m, (sx, sy), column_step)
            if fp.shape[0] == 0:
                continue
            pts.append(fp)
            fidx.append(np.full(fp.shape[0], i, dtype=np.int64))
            beams.append(fb)
        if progress is not None:
            progress(len(chunk))
    seconds = time.perf_counter() - t0
    p = np.concatenate(pts) if pts else np.zeros((0, 3))
    f = np.concatenate(fidx) if fidx else np.zeros(0, dtype=np.int64)
    b = np.concatenate(beams) if beams else np.zeros((0, 3))
    return BonePoints(
        p, f, len(seq), len(placed), dict(reasons), str(getattr(det, "name", det)), seconds, b
    )


def bone_points_from_volume(
    volume: CompoundedVolume,
    beam_direction: ArrayLike,
    *,
    threshold: float | None = None,
    step: float | None = None,
    criterion: str = "peak",
    shadow: float = 6e-3,
    contrast: float = 0.5,
) -> BonePoints:
    """The bone surface of a compounded volume: per beam line, the bone echo or shadow onset.

    Lines run along ``beam_direction`` (the image rows' direction in the reference frame:
    the depth), one per ``step`` x ``step`` cell of the plane across them, over the
    measured part of the volume; each is sampled (trilinear) every half voxel.
    ``criterion="peak"``: the brightest measured sample, kept if it reaches ``threshold``
    (a visible bone echo). ``criterion="shadow"``: the sample that reaches ``threshold``
    and best separates bright tissue above from a dark
    shadow below (``mean above + value - 2 mean below``, means over ``shadow`` metres
    below and half that above: bone casts an acoustic shadow, bright soft tissue does
    not) is kept if the shadow is darker than ``1 - contrast`` of its value.

    Parameters
    ----------
    volume : CompoundedVolume
    beam_direction : (3,) float
        Direction of the image rows (depth) in the reference frame.
    threshold : float, optional
        Minimum value of a surface sample; default the 99th ("peak") or 50th
        ("shadow") percentile of the measured voxels.
    criterion : {"peak", "shadow"}
    step : float, m, optional
        Spacing of the lines (default one voxel).
    shadow : float, m
        Depth below a candidate over which the shadow is measured.
    contrast : float
        Required drop from the candidate to its shadow, as a share of its value.
    """
    from scipy import ndimage

    d = np.asarray(beam_direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    grid = volume.grid
    known = volume.alpha > 0
    empty = BonePoints(
        np.zeros((0, 3)), np.zeros(0, np.int64), 0, 0, {}, "volume", beams=np.zeros((0, 3))
    )
    if not known.any():
        return empty
    v = volume.values.astype(np.float64)
    if criterion not in ("peak", "shadow"):
        raise ValueError(f"criterion: expected 'peak' or 'shadow', got {criterion!r}")
    pct = 99.0 if criterion == "peak" else 50.0
    thr = float(np.percentile(v[known], pct)) if threshold is None else float(threshold)
    h = grid.spacing if step is None else float(step)
    # A frame (u, w, d) across and along the beam.
    u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    pts = grid.to_reference(np.argwhere(known))
    c = pts.mean(axis=0)
    rel = pts - c
    pu, pw, pd = rel @ u, rel @ w, rel @ d
    us = np.arange(pu.min(), pu.max() + h, h)
    ws = np.arange(pw.min(), pw.max() + h, h)
    ts = np.arange(pd.min(), pd.max() + grid.spacing / 2, grid.spacing / 2)
    # Only the cells that hold measured voxels.
    cell = np.unique(
        np.stack([np.round((pu - us[0]) / h), np.round((pw - ws[0]) / h)], axis=1).astype(int),
        axis=0,
    )
    out: list[NDArray[np.float64]] = []
    for chunk in np.array_split(cell, max(1, cell.shape[0] // 2000)):
        base = c + us[chunk[:, 0], None] * u + ws[chunk[:, 1], None] * w  # (m, 3)
        line = base[:, None, :] + ts[None, :, None] * d  # (m, t, 3)
        ijk = grid.to_index(line.reshape(-1, 3)).T
        val = ndimage.map_coordinates(v, ijk, order=1, mode="constant", cval=0.0)
        kn = ndimage.map_coordinates(known.astype(np.float32), ijk, order=0, mode="constant")
        val = val.reshape(line.shape[:2])
        kn = kn.reshape(line.shape[:2]) > 0.5
        # Bone: bright tissue above, an acoustic shadow below (means over the ``shadow``
        # metres on either side of the candidate).
        k = max(1, int(round(shadow / (grid.spacing / 2))))
        z = np.where(kn, val, 0.0)
        cs = np.concatenate([np.zeros((z.shape[0], 1)), np.cumsum(z, axis=1)], axis=1)
        cn = np.concatenate([np.zeros((z.shape[0], 1)), np.cumsum(kn, axis=1)], axis=1)
        n_t = z.shape[1]
        t = np.arange(n_t)
        b1, b2 = np.minimum(t + 1, n_t), np.minimum(t + 1 + k, n_t)
        a1, a2 = np.maximum(t - k // 2, 0), t
        below_n = cn[:, b2] - cn[:, b1]
        below = (cs[:, b2] - cs[:, b1]) / np.maximum(below_n, 1)
        above = (cs[:, a2] - cs[:, a1]) / np.maximum(cn[:, a2] - cn[:, a1], 1)
        rows = np.arange(z.shape[0])
        if criterion == "peak":
            score = np.where(kn & (val >= thr), val, -np.inf)
            best = np.argmax(score, axis=1)
            ok = np.isfinite(score[rows, best])
        else:
            score = np.where(
                kn & (val >= thr) & (below_n >= k // 2), above + val - 2.0 * below, -np.inf
            )
            best = np.argmax(score, axis=1)
            ok = np.isfinite(score[rows, best]) & (
                below[rows, best] <= (1.0 - contrast) * val[rows, best]
            )
        out.append(line[np.nonzero(ok)[0], best[ok]])
    p = np.concatenate(out) if out else np.zeros((0, 3))
    return BonePoints(
        p,
        np.full(p.shape[0], -1, np.int64),
        0,
        0,
        {},
        "volume",
        beams=np.broadcast_to(d, p.shape).copy(),
    )
