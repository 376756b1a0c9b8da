"""What a detection says without any annotation: its length, the echo along it and the
detector's confidence in it.

None of these is lambda_c (eq. 1 needs an annotated ``GT``): a detector that follows
speckle has a length and a confidence too. They tell, per tilt, how much surface a
detector finds and how bright and how certain it is, on sweeps nobody annotated (a real
recording), beside lambda_c where there is ground truth.

* :func:`detected_length_mm`: the length of the detected surface, the polyline through
  the detected column centres (gaps are not bridged), mm;
* :func:`echo_along`: the mean grey level on the surface (each detected column's
  brightest pixel within one row of the surface), as a fraction of the image type's
  full scale;
* :func:`detector_confidence`: the detector's own bone probability on the surface (mean
  over the detected columns): the CNN's ``predict_proba``, the classical detector's
  ``features(...).probability``; ``nan`` for a detector that has neither.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bone_eval.image_input import to_canonical
from bone_eval.metrics import as_spacing

__all__ = ["detected_length_mm", "detector_confidence", "echo_along", "sample_along"]


def detected_length_mm(rows: ArrayLike, spacing: ArrayLike) -> float:
    """Length of the detected surface (mm).

    Parameters
    ----------
    rows : (W,) float
        Fractional rows, ``nan`` = no bone in that column.
    spacing : (dx, dy), m

    Returns
    -------
    float
        Sum over adjacent detected columns of ``hypot(dx, d_row * dy)``; 0 without two
        adjacent detected columns.
    """
    r = np.asarray(rows, dtype=np.float64)
    if r.ndim != 1:
        raise ValueError(f"rows: expected (W,), got shape {r.shape}")
    dx, dy = as_spacing(spacing)
    d = np.diff(r)
    d = d[np.isfinite(d)]
    return float(np.hypot(dx, d * dy).sum() * 1e3)


def sample_along(values: NDArray[Any], rows: ArrayLike, reach: int = 1) -> NDArray[np.float64]:
    """The largest of ``values`` within ``reach`` rows of the surface, per column.

    Parameters
    ----------
    values : (H, W) array
    rows : (W,) float, ``nan`` = none
    reach : int
        Rows either side of the surface's pixel (``floor(row + 0.5)``) considered.

    Returns
    -------
    (W,) float, ``nan`` where there is no surface.
    """
    v = np.asarray(values)
    r = np.asarray(rows, dtype=np.float64)
    if v.ndim != 2 or r.shape != (v.shape[1],):
        raise ValueError(f"values (H, W) and rows (W,): got shapes {v.shape} and {r.shape}")
    out = np.full(r.shape, np.nan)
    cols = np.flatnonzero(np.isfinite(r))
    if cols.size == 0:
        return out
    centre = np.floor(r[cols] + 0.5).astype(np.int64)
    h = v.shape[0]
    best = np.full(cols.size, -np.inf)
    for k in range(-reach, reach + 1):
        rr = centre + k
        ok = (rr >= 0) & (rr < h)
        best[ok] = np.maximum(best[ok], v[rr[ok], cols[ok]].astype(np.float64))
    best[~np.isfinite(best)] = np.nan
    out[cols] = best
    return out


def _full_scale(dtype: np.dtype[Any]) -> float:
    return float(np.iinfo(dtype).max) if dtype.kind in "ui" else 1.0


def echo_along(image: NDArray[Any], rows: ArrayLike) -> float:
    """Mean grey level on the detected surface, fraction of full scale (``nan``: none)."""
    img = np.asarray(image)
    s = sample_along(img, rows)
    s = s[np.isfinite(s)]
    return float(s.mean() / _full_scale(img.dtype)) if s.size else math.nan


def _probability(
    detector: Any, images: NDArray[Any], spacing: tuple[float, float], orientation: str
) -> NDArray[np.float64] | None:
    """(N, H, W) bone probability of the stored frames, or None for a detector without one."""
    proba = getattr(detector, "predict_proba", None)
    if callable(proba):
        return np.asarray(proba(images, spacing, orientation=orientation), dtype=np.float64)
    features = getattr(detector, "features", None)
    if callable(features):
        canon = to_canonical(images, orientation)
        maps = np.stack([np.asarray(features(f, spacing).probability) for f in canon])
        return np.asarray(to_canonical(maps, orientation), dtype=np.float64)  # flips undo
    return None


def detector_confidence(
    detector: Any,
    images: ArrayLike,
    spacing: ArrayLike,
    rows: ArrayLike,
    orientation: str = "MF",
) -> NDArray[np.float64]:
    """The detector's mean bone probability on its own surface, per frame.

    Parameters
    ----------
    detector : Detector
        With ``predict_proba(images, spacing, orientation=)`` (the CNN) or
        ``features(image, spacing).probability`` (the classical detector).
    images : (N, H, W) array
        As stored.
    spacing : (dx, dy), m
    rows : (N, W) float
        The detector's surface on the stored frames.
    orientation : str
        The frames' PLUS ``UltrasoundImageOrientation``.

    Returns
    -------
    (N,) float in [0, 1]; ``nan`` for frames without a detection, and for every frame
    when the detector exposes no probability.
    """
    imgs = np.asarray(images)
    r = np.asarray(rows, dtype=np.float64)
    if imgs.ndim != 3 or r.shape != (imgs.shape[0], imgs.shape[2]):
        raise ValueError(f"images (N, H, W) and rows (N, W): got shapes {imgs.shape} and {r.shape}")
    out = np.full(imgs.shape[0], np.nan)
    if imgs.shape[0] == 0:
        return out
    prob = _probability(detector, imgs, as_spacing(spacing), orientation)
    if prob is None:
        return out
    for i in range(imgs.shape[0]):
        s = sample_along(prob[i], r[i], reach=0)
        s = s[np.isfinite(s)]
        if s.size:
            out[i] = float(s.mean())
    return out
