"""Which pixels of a frame are compounded: a clip rectangle and a fan mask.

A convex probe's scan-converted frame is a fan inside a rectangle; the pixels outside
it carry no echo (0) and must not be compounded as black tissue.  :func:`fan_from_images`
takes the fan from the image geometry itself: the pixels that are non-zero in any of a
sample of frames, with the fan's two straight edges and its two arcs fitted to that
support (:class:`Fan`), so nothing is typed by hand and a probe with another fan angle
or depth just works.  A linear probe's support is its whole rectangle, which the fit
reports as such (no fan).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["ClipRect", "Fan", "fan_from_images", "pixel_mask"]


@dataclass(frozen=True)
class ClipRect:
    """Pixels kept: columns ``[x0, x0 + width)``, rows ``[y0, y0 + height)``."""

    x0: int
    y0: int
    width: int
    height: int

    def __post_init__(self) -> None:
        if min(self.x0, self.y0) < 0 or min(self.width, self.height) < 1:
            raise ValueError(f"clip rectangle: expected x0, y0 >= 0 and sizes >= 1, got {self}")

    def mask(self, shape: tuple[int, int]) -> NDArray[np.bool_]:
        """(H, W) bool."""
        m = np.zeros(shape, dtype=bool)
        m[self.y0 : self.y0 + self.height, self.x0 : self.x0 + self.width] = True
        return m


@dataclass(frozen=True)
class Fan:
    """A sector in pixel coordinates: apex, radii and the angles of its two edges.

    Attributes
    ----------
    apex : (2,) float
        ``(column, row)`` of the apex (usually above row 0, so a negative row).
    r_min, r_max : float
        Inner and outer radius, pixels (assumes square pixels after scaling by
        ``aspect``).
    theta_min, theta_max : float, rad
        Edge angles from the image's downward axis (+ towards higher columns).
    aspect : float
        Row spacing over column spacing: radii are measured in column pixels.
    """

    apex: tuple[float, float]
    r_min: float
    r_max: float
    theta_min: float
    theta_max: float
    aspect: float = 1.0

    def mask(self, shape: tuple[int, int], margin: float = 1.0) -> NDArray[np.bool_]:
        """(H, W) bool: pixels at least ``margin`` pixels inside the fan."""
        h, w = shape
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
        dx = cols - self.apex[0]
        dy = (rows - self.apex[1]) * self.aspect
        r = np.hypot(dx, dy)
        th = np.arctan2(dx, dy)
        dth = margin / np.maximum(r, 1.0)
        return (
            (r >= self.r_min + margin)
            & (r <= self.r_max - margin)
            & (th >= self.theta_min + dth)
            & (th <= self.theta_max - dth)
        )


def _support(images: Iterable[NDArray[np.generic]]) -> NDArray[np.bool_]:
    acc: NDArray[np.bool_] | None = None
    for img in images:
        nz = np.asarray(img) != 0
        acc = nz if acc is None else (acc | nz)
    if acc is None:
        raise ValueError("fan: no frames to take the image geometry from")
    return acc


def _edge_line(y: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(a, b)`` of the straight part of an edge ``x = a y + b``.

    Rows near the top and bottom of a fan have their extent set by the arcs, not the
    edges: the fit starts on the middle third of the rows and grows to the rows within
    1.5 pixels of the line.
    """
    n = y.size
    keep = np.zeros(n, dtype=bool)
    keep[n // 3 : max(2 * n // 3, n // 3 + 2)] = True
    coef = np.polyfit(y[keep], x[keep], 1)
    for _ in range(4):
        res = np.abs(np.polyval(coef, y) - x)
        new = res <= 1.5
        if new.sum() < 2 or np.array_equal(new, keep):
            break
        keep = new
        coef = np.polyfit(y[keep], x[keep], 1)
    return np.asarray(coef, dtype=np.float64)


def _hull_candidates(sup: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Indices (into ``np.nonzero(sup)``) of each row's first and last supported pixel."""
    rr, cc = np.nonzero(sup)
    first = np.r_[True, rr[1:] != rr[:-1]]
    last = np.r_[rr[1:] != rr[:-1], True]
    return np.nonzero(first | last)[0]


def fan_from_images(
    images: Iterable[NDArray[np.generic]], aspect: float = 1.0, min_tilt_deg: float = 2.0
) -> Fan | None:
    """Fit the fan of a convex probe to where a sample of frames has echoes.

    Parameters
    ----------
    images : iterable of (H, W) arrays
        A few frames of the sweep (10 evenly spread are plenty).
    aspect : float
        Row spacing / column spacing.
    min_tilt_deg : float
        Edges steeper than this from vertical count as a fan; otherwise the support is
        a rectangle and None is returned (a linear probe: use a :class:`ClipRect` or
        nothing).

    Returns
    -------
    Fan or None
    """
    raw = _support(images)
    h, w = raw.shape
    rr, cc = np.nonzero(raw)
    if rr.size < 16:
        return None
    # The echo-free parts inside the fan (an acoustic shadow) are zero too: take the
    # convex hull of what has echoes, which is the fan (or the whole rectangle).
    from scipy.spatial import Delaunay, QhullError

    pts = np.concatenate(
        [
            np.stack([rr, cc], axis=1),
        ]
    ).astype(np.float64)
    try:
        tri = Delaunay(pts[_hull_candidates(raw)])
    except QhullError:
        return None
    grid_r, grid_c = np.mgrid[0:h, 0:w]
    sup = (tri.find_simplex(np.stack([grid_r.ravel(), grid_c.ravel()], axis=1)) >= 0).reshape(
        h, w
    ) | raw
    if sup.mean() >= 0.98:
        return None
    rows = np.nonzero(sup.any(axis=1))[0]
    if rows.size < 8:
        return None
    left = np.array([np.argmax(sup[r]) for r in rows], dtype=np.float64)
    right = np.array([w - 1 - np.argmax(sup[r, ::-1]) for r in rows], dtype=np.float64)
    # Only the rows where the edge is inside the image (not clipped by its border).
    keep_l = left > 0
    keep_r = right < w - 1
    if keep_l.sum() < 8 or keep_r.sum() < 8:
        return None
    yl = (rows[keep_l] * aspect).astype(np.float64)
    yr = (rows[keep_r] * aspect).astype(np.float64)
    pl = _edge_line(yl, left[keep_l])  # column = a * y + b
    pr = _edge_line(yr, right[keep_r])
    tilt = math.degrees(min(abs(math.atan(pl[0])), abs(math.atan(pr[0]))))
    if tilt < min_tilt_deg or pl[0] >= 0 or pr[0] <= 0:
        return None
    # Apex: where the two edges meet.
    y_apex = (pr[1] - pl[1]) / (pl[0] - pr[0])
    x_apex = pl[0] * y_apex + pl[1]
    dist = np.hypot(cc - x_apex, rr * aspect - y_apex)
    # Inner arc: the nearest supported pixel per column band; robust: a low percentile.
    r_min = float(np.percentile(dist, 0.05))
    r_max = float(np.percentile(dist, 99.95))
    return Fan(
        (float(x_apex), float(y_apex / aspect)),
        r_min,
        r_max,
        float(math.atan(pl[0])),
        float(math.atan(pr[0])),
        float(aspect),
    )


def pixel_mask(
    shape: tuple[int, int],
    clip: ClipRect | None = None,
    fan: Fan | None = None,
    margin: float = 1.0,
) -> NDArray[np.bool_] | None:
    """(H, W) bool of the pixels to compound, or None for all of them."""
    m: NDArray[np.bool_] | None = None
    if clip is not None:
        m = clip.mask(shape)
    if fan is not None:
        f = fan.mask(shape, margin)
        m = f if m is None else (m & f)
    return m
