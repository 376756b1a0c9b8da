"""Bone ground truth of a B-mode frame from the scene geometry.

Per scan line the simulator knows the first bone hit on the image plane and whether
its echo is visible.  These functions turn that into what a human annotator would
draw (Jiang et al. 2021, Sec. II-A, eq. 1):

* the bone surface curve: for each image column the (fractional) row of the bone
  surface, ``nan`` where there is none; consecutive lines are joined when their hits
  are close in 3-D (the same bone), never across a gap;
* the annotated bone area: a band of given thickness centred on the curve in each
  column (``GT`` of eq. 1);
* ``G_l`` and ``G_r``: leftmost and rightmost annotated columns.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["band_mask", "column_extent", "surface_rows"]


def surface_rows(
    line_cols: NDArray[np.float64],
    line_rows: NDArray[np.float64],
    valid: NDArray[np.bool_],
    joined: NDArray[np.bool_],
    width: int,
) -> NDArray[np.float64]:
    """Rasterise per-line surface points into one row per image column.

    Parameters
    ----------
    line_cols, line_rows : (L,) float
        Fractional pixel position of each line's surface point (increasing columns).
    valid : (L,) bool
        The line has a surface point.
    joined : (L - 1,) bool
        Lines ``l`` and ``l + 1`` belong to the same surface (both valid and close).
    width : int
        Image columns.

    Returns
    -------
    (width,) float
        Row of the surface in each column (linear interpolation between joined lines,
        the nearest line within half a line spacing beyond the ends), ``nan`` elsewhere.
    """
    cols = np.arange(width, dtype=np.float64)
    out = np.full(width, np.nan)
    n = line_cols.shape[0]
    if n == 0 or not np.any(valid):
        return out
    k = np.searchsorted(line_cols, cols, side="right") - 1  # segment (k, k + 1)
    inner = (k >= 0) & (k < n - 1)
    kk = np.clip(k, 0, n - 2)
    seg_ok = inner & joined[kk]
    c0, c1 = line_cols[kk], line_cols[kk + 1]
    f = np.where(c1 > c0, (cols - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.0)
    rows = line_rows[kk] + f * (line_rows[kk + 1] - line_rows[kk])
    out[seg_ok] = rows[seg_ok]
    # columns nearest an isolated or end line (within half a spacing of its centre)
    spacing = np.diff(line_cols)
    half = (
        0.5 * np.concatenate([spacing[:1], np.minimum(spacing[:-1], spacing[1:]), spacing[-1:]])
        if n > 1
        else np.array([0.5])
    )
    near = np.clip(np.searchsorted(line_cols, cols), 0, n - 1)
    prev = np.clip(near - 1, 0, n - 1)
    pick = np.where(np.abs(line_cols[prev] - cols) < np.abs(line_cols[near] - cols), prev, near)
    fill = np.isnan(out) & valid[pick] & (np.abs(line_cols[pick] - cols) <= half[pick] + 1e-9)
    out[fill] = line_rows[pick][fill]
    return out


def band_mask(rows: NDArray[np.float64], height: int, half_thickness: float) -> NDArray[np.bool_]:
    """Annotated area: pixels within ``half_thickness`` rows of the curve, per column.

    Parameters
    ----------
    rows : (W,) float
        From :func:`surface_rows` (``nan``: no bone in that column).
    height : int
        Image rows.
    half_thickness : float
        Half band thickness in rows (at least 0.5: one pixel per annotated column).

    Returns
    -------
    (height, W) bool
    """
    h = max(float(half_thickness), 0.5)
    r = np.arange(height, dtype=np.float64)[:, None]
    target = np.where(np.isnan(rows), -1e9, rows)[None, :]
    mask = np.abs(r - target) <= h
    # a curve point rounds into the image even if the band centre lies just outside
    return mask & ~np.isnan(rows)[None, :]


def column_extent(mask: NDArray[np.bool_]) -> tuple[int | None, int | None]:
    """``(G_l, G_r)``: first and last column with an annotated pixel (``None`` if none)."""
    cols = np.flatnonzero(mask.any(axis=0))
    if cols.size == 0:
        return None, None
    return int(cols[0]), int(cols[-1])
