"""Bone detection quality: lambda_c (Jiang et al. 2021, eq. 1) and surface scores.

Conventions (the same as the simulator's ground truth, ``docs/ultrasound_sim.md``):

* a **surface** is one fractional row per image column, ``(W,)`` float, ``nan`` where
  there is no bone; the centre of pixel ``(r, c)`` is at row ``r``, column ``c``, so a
  surface row ``y`` falls in pixel row ``floor(y + 0.5)``;
* a **mask** is ``(H, W)`` bool;
* **spacing** is ``(dx, dy)`` in metres per column / per row, as
  ``SequenceHeader.element_spacing`` (x lateral, y depth); distances are reported in mm.

lambda_c, exactly as eq. (1)::

    lambda_c = |Omega| / (G_r - G_l),   Omega = DET ∩ GT

``DET`` is the set of pixels of the detected surface (a one-pixel-wide line), ``GT``
the annotated bone area (a band, not a line), ``G_l`` / ``G_r`` the leftmost and
rightmost columns holding a ``GT`` pixel. Edge cases, decided here and tested:

* no ``GT`` pixel at all: ``nan`` (reported as "no bone"; the frame has nothing to
  detect and is counted apart from the histogram);
* ``G_r == G_l`` (bone in one column only): the denominator is taken as 1, so the
  value is 0 or 1 (the equation would divide by zero);
* empty detection (with bone present): 0;
* detected pixels outside ``GT`` do not count (false positives lower precision, not
  lambda_c);
* the equation is kept as printed: the denominator is the column *difference*, so a
  perfect one-pixel line over ``n`` contiguous annotated columns scores
  ``n / (n - 1)``, slightly above 1. Histograms put values above 1 in the top bin
  ``[0.75, 1]``. Gaps in ``GT`` between ``G_l`` and ``G_r`` stay in the denominator;
* ``|Omega|`` is counted per column (a column counts once when ``DET`` has a pixel in
  ``GT`` there): ``DET`` is meant to be a curve, and a detection given as a mask
  several pixels thick (a segmentation network's) would otherwise count its thickness
  (a band mask against itself scored 12.8). The detection is passed either as rows or
  as ``mask=``, never guessed from its shape.

Precision / recall of a surface against the ground-truth surface use a distance
tolerance (default 1 mm, the ground-truth band is 1.5 mm thick): a detected point is a
true positive when a ground-truth surface point lies within the tolerance of it
(Euclidean, in mm, with the pixel spacing), a ground-truth point is recovered when a
detected point lies within the tolerance of it (the usual tolerance-based scoring of a
detected curve; the tolerance makes it independent of the one-pixel line width).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

__all__ = [
    "LAMBDA_BIN_EDGES",
    "LAMBDA_BIN_LABELS",
    "SurfaceScores",
    "as_spacing",
    "column_extent",
    "detection_mask",
    "lambda_c",
    "lambda_histogram",
    "mean_surface_distance",
    "shadow_detections",
    "surface_distances",
    "surface_from_mask",
    "surface_points_mm",
    "surface_scores",
]

#: The four bins of Fig. 3 of Jiang et al. 2021: [0, 0.25), [0.25, 0.5), [0.5, 0.75),
#: [0.75, 1] (values above 1, possible with eq. 1 as printed, go in the last bin).
LAMBDA_BIN_EDGES: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
LAMBDA_BIN_LABELS: tuple[str, ...] = ("[0, 0.25)", "[0.25, 0.5)", "[0.5, 0.75)", "[0.75, 1]")


# --------------------------------------------------------------------------- validation


def as_spacing(value: ArrayLike, name: str = "spacing") -> tuple[float, float]:
    """Validate a pixel spacing ``(dx, dy)`` in metres (finite, > 0).

    Raises
    ------
    ValueError
        Naming ``name`` and what was wrong.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected (dx, dy) in m, got {value!r}") from exc
    if arr.shape != (2,):
        raise ValueError(f"{name}: expected (dx, dy) in m, shape (2,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: expected finite positive (dx, dy) in m, got {arr.tolist()}")
    if np.any(arr > 0.01):
        raise ValueError(
            f"{name}: {arr.tolist()} m per pixel is over 1 cm: spacing is in metres, not mm"
        )
    return float(arr[0]), float(arr[1])


def _mask(value: ArrayLike, name: str, shape: tuple[int, int] | None = None) -> NDArray[np.bool_]:
    arr = np.asarray(value)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) mask, got shape {arr.shape}")
    if arr.dtype != np.bool_:
        if not np.issubdtype(arr.dtype, np.integer) or np.any((arr != 0) & (arr != 1)):
            raise ValueError(f"{name}: expected a boolean (or 0/1) mask, got dtype {arr.dtype}")
        arr = arr.astype(bool)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: shape {arr.shape} does not match the image {shape}")
    return arr


def _rows(value: ArrayLike, name: str, width: int | None = None) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected (W,) rows, got {type(value).__name__}") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected (W,) rows (nan = no bone), got shape {arr.shape}")
    if np.any(np.isinf(arr)):
        raise ValueError(f"{name}: infinite row(s) at column(s) {np.flatnonzero(np.isinf(arr))}")
    if width is not None and arr.shape[0] != width:
        raise ValueError(f"{name}: {arr.shape[0]} columns, expected {width}")
    return arr


# --------------------------------------------------------------------------- conversions


def detection_mask(rows: ArrayLike, shape: tuple[int, int]) -> NDArray[np.bool_]:
    """Rasterise a surface into its one-pixel-per-column set ``DET``.

    Parameters
    ----------
    rows : (W,) float
        Fractional row per column, ``nan`` for none; row ``y`` lands in pixel row
        ``floor(y + 0.5)``. Rows outside the image are dropped.
    shape : (H, W)

    Returns
    -------
    (H, W) bool
    """
    return _rasterise(_rows(rows, "rows", int(shape[1])), shape)


def _rasterise(r: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.bool_]:
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), dtype=bool)
    ok = np.isfinite(r)
    ri = np.floor(np.where(ok, r, -1.0) + 0.5).astype(np.int64)
    ok &= (ri >= 0) & (ri < h)
    out[ri[ok], np.flatnonzero(ok)] = True
    return out


def surface_from_mask(mask: ArrayLike) -> NDArray[np.float64]:
    """Surface of an annotated band: the middle row of the first run of each column.

    The simulator's band is centred on the surface (``usacq.sim.bmode.ground_truth``),
    so this recovers the curve to half a row (exactly, except where the band is cut by
    the image border).

    Parameters
    ----------
    mask : (H, W) bool

    Returns
    -------
    (W,) float, ``nan`` in columns without a pixel.
    """
    m = _mask(mask, "mask")
    h, w = m.shape
    out = np.full(w, np.nan)
    has = m.any(axis=0)
    if not has.any():
        return out
    first = np.argmax(m, axis=0)
    # end of the first run: first False at or after `first`
    rr = np.arange(h)[:, None]
    after = (~m) & (rr > first[None, :])
    end = np.where(after.any(axis=0), np.argmax(after, axis=0), h) - 1
    out[has] = 0.5 * (first[has] + end[has])
    return out


def column_extent(mask: ArrayLike) -> tuple[int | None, int | None]:
    """``(G_l, G_r)``: first and last column of a mask holding a pixel (``None`` if empty)."""
    cols = np.flatnonzero(_mask(mask, "mask").any(axis=0))
    if cols.size == 0:
        return None, None
    return int(cols[0]), int(cols[-1])


def surface_points_mm(rows: ArrayLike, spacing: ArrayLike) -> NDArray[np.float64]:
    """``(K, 2)`` points ``(x, y)`` in mm of the finite entries of a surface."""
    r = _rows(rows, "rows")
    dx, dy = as_spacing(spacing)
    c = np.flatnonzero(np.isfinite(r))
    return np.column_stack([c * dx * 1e3, r[c] * dy * 1e3])


# --------------------------------------------------------------------------- lambda_c


def lambda_c(
    rows: ArrayLike | None = None,
    gt_mask: ArrayLike | None = None,
    *,
    mask: ArrayLike | None = None,
) -> float:
    """Detected bone feature coefficient, eq. (1) of Jiang et al. 2021.

    ``|DET ∩ GT| / (G_r - G_l)`` counted per column: a column counts once when the
    detection has a pixel inside ``GT`` there (see the module docstring for the edge
    cases). The detection is given in exactly one form::

        lambda_c(rows, gt_mask)            # (W,) surface rows, nan = none
        lambda_c(mask=det, gt_mask=gt)     # (H, W) detected pixels (e.g. a CNN's mask)

    Parameters
    ----------
    rows : (W,) float, optional
        The detected surface, one fractional row per column (``nan``: none).
    gt_mask : (H, W) bool
        The annotated bone area ``GT``.
    mask : (H, W) bool, keyword only, optional
        The detected pixels instead of ``rows``; a mask several pixels thick counts each
        column once (so the thresholded mask of a segmentation network scores like the
        surface read off it, not its pixel count).

    Returns
    -------
    float
        ``nan`` when ``GT`` is empty ("no bone"); otherwise in ``[0, n / (n - 1)]``
        for ``n`` annotated columns.

    Raises
    ------
    ValueError
        An ambiguous call (an (H, W) array given as ``rows``; both or neither of
        ``rows`` and ``mask``), shapes that do not match, a non-boolean mask, infinite
        rows.
    """
    if gt_mask is None:
        raise ValueError("lambda_c: gt_mask (the (H, W) annotated bone area) is required")
    gt = _mask(gt_mask, "gt_mask")
    if (rows is None) == (mask is None):
        raise ValueError(
            "lambda_c: give the detection exactly once, as rows ((W,) surface) or "
            "mask= ((H, W) detected pixels)"
        )
    if rows is not None:
        r = np.asarray(rows)
        if r.ndim == 2:
            raise ValueError(
                f"rows: got an array of shape {r.shape}; rows are (W,) (one per column): "
                "pass a detection mask as lambda_c(mask=..., gt_mask=...)"
            )
        det = _rasterise(_rows(r, "rows", gt.shape[1]), gt.shape)
    else:
        det = _mask(np.asarray(mask), "mask", gt.shape)
    g_l, g_r = column_extent(gt)
    if g_l is None or g_r is None:
        return math.nan
    denom = max(g_r - g_l, 1)
    return int(np.count_nonzero((det & gt).any(axis=0))) / denom


def lambda_histogram(values: ArrayLike) -> tuple[NDArray[np.float64], int, int]:
    """Fractions of frames in the four bins of Fig. 3.

    Parameters
    ----------
    values : (N,) float
        lambda_c per frame; ``nan`` = no bone (left out of the fractions).

    Returns
    -------
    fractions : (4,) float
        Of the frames with bone, per bin of :data:`LAMBDA_BIN_LABELS` (sum 1; all
        ``nan`` when no frame has bone).
    with_bone : int
        Frames counted.
    no_bone : int
        Frames left out (``nan``).
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if np.any(v < 0):
        raise ValueError(f"values: lambda_c is >= 0, got {v[v < 0][:3].tolist()}...")
    ok = np.isfinite(v)
    vv = v[ok]
    n = int(vv.size)
    if n == 0:
        return np.full(4, np.nan), 0, int(v.size)
    idx = np.clip(np.searchsorted(np.asarray(LAMBDA_BIN_EDGES[1:4]), vv, side="right"), 0, 3)
    counts = np.bincount(idx, minlength=4).astype(np.float64)
    return counts / n, n, int(v.size - n)


# --------------------------------------------------------------------------- surface scores


@dataclass(frozen=True)
class SurfaceScores:
    """Agreement of a detected surface with the ground-truth surface of one frame.

    Attributes
    ----------
    precision : float
        Detected points within the tolerance of the truth / detected points;
        ``nan`` when nothing was detected.
    recall : float
        Truth points within the tolerance of a detection / truth points; ``nan`` when
        the truth is empty.
    f1 : float
        Harmonic mean of the two; 0 when one of them is 0 or when exactly one of the
        two surfaces is empty (every point is an error); ``nan`` when both are empty.
    mean_distance_mm : float
        Symmetric mean surface distance: mean over all detected and all truth points of
        the distance to the nearest point of the other surface, mm; ``nan`` when either
        is empty.
    detected : int
        Columns with a detection.
    truth : int
        Columns with a ground-truth surface.
    tolerance_mm : float
    """

    precision: float
    recall: float
    f1: float
    mean_distance_mm: float
    detected: int
    truth: int
    tolerance_mm: float


def surface_distances(
    source_rows: ArrayLike, target_rows: ArrayLike, spacing: ArrayLike
) -> NDArray[np.float64]:
    """Distance (mm) from each point of one surface to the nearest point of another.

    Parameters
    ----------
    source_rows, target_rows : (W,) float
        Surfaces (``nan``: none); same width.
    spacing : (dx, dy), m

    Returns
    -------
    (K,) float
        One distance per finite source column, in column order; all ``nan`` when the
        target is empty, empty when the source is.
    """
    src = _rows(source_rows, "source_rows")
    tgt = _rows(target_rows, "target_rows", src.shape[0])
    ps, pt = surface_points_mm(src, spacing), surface_points_mm(tgt, spacing)
    if ps.shape[0] == 0:
        return np.zeros(0)
    if pt.shape[0] == 0:
        return np.full(ps.shape[0], np.nan)
    d, _ = cKDTree(pt).query(ps, k=1)
    return np.asarray(d, dtype=np.float64)


def mean_surface_distance(
    detected_rows: ArrayLike, truth_rows: ArrayLike, spacing: ArrayLike, symmetric: bool = True
) -> float:
    """Mean surface distance in mm (symmetric by default; else detected -> truth only).

    ``nan`` when either surface is empty.
    """
    d1 = surface_distances(detected_rows, truth_rows, spacing)
    if d1.size == 0 or np.isnan(d1).any():
        return math.nan
    if not symmetric:
        return float(d1.mean())
    d2 = surface_distances(truth_rows, detected_rows, spacing)
    return float(np.concatenate([d1, d2]).mean())


def surface_scores(
    detected_rows: ArrayLike,
    truth_rows: ArrayLike,
    spacing: ArrayLike,
    tolerance_mm: float = 1.0,
) -> SurfaceScores:
    """Precision, recall, F1 and mean distance of a detected surface (see the module doc).

    Parameters
    ----------
    detected_rows, truth_rows : (W,) float
        One row per column, ``nan`` for none.
    spacing : (dx, dy), m
    tolerance_mm : float
        A point within this distance (mm) of the other surface counts as matched.

    Returns
    -------
    SurfaceScores
    """
    tol = float(tolerance_mm)
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tolerance_mm: expected a finite distance >= 0 in mm, got {tol!r}")
    det = _rows(detected_rows, "detected_rows")
    tru = _rows(truth_rows, "truth_rows", det.shape[0])
    as_spacing(spacing)
    n_det, n_tru = int(np.isfinite(det).sum()), int(np.isfinite(tru).sum())
    if n_det == 0 and n_tru == 0:
        return SurfaceScores(math.nan, math.nan, math.nan, math.nan, 0, 0, tol)
    if n_det == 0 or n_tru == 0:
        p = math.nan if n_det == 0 else 0.0
        r = math.nan if n_tru == 0 else 0.0
        return SurfaceScores(p, r, 0.0, math.nan, n_det, n_tru, tol)
    d_det = surface_distances(det, tru, spacing)
    d_tru = surface_distances(tru, det, spacing)
    p = float(np.mean(d_det <= tol))
    r = float(np.mean(d_tru <= tol))
    f1 = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    msd = float(np.concatenate([d_det, d_tru]).mean())
    return SurfaceScores(p, r, f1, msd, n_det, n_tru, tol)


def shadow_detections(
    detected_rows: ArrayLike,
    truth_rows: ArrayLike,
    spacing: ArrayLike,
    tolerance_mm: float = 1.0,
) -> int:
    """Columns where the detected surface lies inside the acoustic shadow of the bone.

    A detection more than ``tolerance_mm`` below the true bone surface of its column is
    in the shadow: nothing there can be bone (the cortex reflects almost everything), so
    each such column is a false detection however the rest of the frame is scored.

    Parameters
    ----------
    detected_rows, truth_rows : (W,) float
        One row per column, ``nan`` for none (``truth_rows``: every bone surface on the
        image plane, visible or not, where known).
    spacing : (dx, dy), m
    tolerance_mm : float

    Returns
    -------
    int
        Number of such columns.
    """
    tol = float(tolerance_mm)
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tolerance_mm: expected a finite distance >= 0 in mm, got {tol!r}")
    det = _rows(detected_rows, "detected_rows")
    tru = _rows(truth_rows, "truth_rows", det.shape[0])
    _, dy = as_spacing(spacing)
    both = np.isfinite(det) & np.isfinite(tru)
    return int(np.sum((det[both] - tru[both]) * dy * 1e3 > tol))
