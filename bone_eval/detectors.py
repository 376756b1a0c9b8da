"""Bone surface detectors for B-mode frames.

A detector maps one frame to one surface row per image column (:class:`Detector`):

    rows = detector.detect(image, spacing)   # (H, W) uint8, (dx, dy) m -> (W,) float, nan = none

:class:`ClassicalDetector` is a feature-based detector in the manner of Foroughi et al.
2007 (P. Foroughi, E. Boctor, M. J. Swartz, R. H. Taylor, G. Fichtinger, "Ultrasound
bone segmentation using dynamic programming", IEEE Ultrasonics Symposium 2007,
pp. 2523-2526): a bone-probability map from what bone looks like in ultrasound, then
the surface as the globally best path through it by dynamic programming, one row per
column, with a penalty on its curvature (not its slope). The map combines

* **intensity**: the bone surface is a strong reflector (speckle-smoothed grey level);
* **shadow**: nothing comes back from below the surface, so the mean intensity in a
  window below the pixel is low compared with the tissue above it;
* **local phase symmetry** (Kovesi 1997; monogenic signal, Felsberg & Sommer 2001; used
  for bone by Hacihaliloglu et al. 2009 and with dynamic programming by Jia et al. 2016):
  a contrast-invariant measure of a bright ridge, high on the bone line and low on
  edges and speckle, computed with ``phasepack.phasesymmono`` on an isotropic resampling
  of the frame.

The three are multiplied (a bone pixel must be bright, ridge-like and shadowing).
The dynamic programme (:func:`extract_surface`) adds an "off" state per column, so
columns with too little evidence are left ``nan``; the scores are in physical units
(evidence per mm of surface, penalty per mm of jump), so the same settings work at any
pixel spacing.

Detectors are found by name with :func:`get_detector`: ``"classical"`` here, ``"cnn"``
from ``bone_eval.cnn`` when that module is present (imported only when asked for).
"""

from __future__ import annotations

import importlib
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from bone_eval.image_input import check_spacing, rows_from_canonical, to_canonical
from bone_eval.metrics import as_spacing

__all__ = [
    "BoneFeatures",
    "ClassicalDetector",
    "Detector",
    "DetectorUnavailableError",
    "MissingWeightsError",
    "available_detectors",
    "detect_frames",
    "extract_surface",
    "get_detector",
    "phase_symmetry",
    "register_detector",
]


class DetectorUnavailableError(LookupError):
    """A detector name is unknown, or its implementation or weights are not installed."""


class MissingWeightsError(DetectorUnavailableError):
    """A learned detector's weights file is missing (raise it from ``bone_eval.cnn``)."""


@runtime_checkable
class Detector(Protocol):
    """What the tilt study needs of a bone detector.

    Attributes
    ----------
    name : str
        Short name, written to the report and the per-frame CSV.

    Methods
    -------
    detect(image, spacing) -> (W,) float
        ``image`` (H, W) uint8 B-mode (MF orientation: far rows at the bottom),
        ``spacing`` ``(dx, dy)`` m per column / per row. Returns the fractional row of
        the bone surface in each column, ``nan`` where there is none. The built-in
        detectors also take ``orientation=`` (PLUS ``UltrasoundImageOrientation``) and
        check the spacing (:mod:`bone_eval.image_input`); :func:`detect_frames` does both
        for any detector.

    A detector may also provide ``detect_batch(images (N, H, W), spacing) -> (N, W)``
    (a CNN runs batches faster); :func:`detect_frames` uses it when present.
    """

    @property
    def name(self) -> str:
        """Short name of the detector."""
        ...

    def detect(self, image: NDArray[np.uint8], spacing: tuple[float, float]) -> NDArray[np.float64]:
        """(W,) surface rows, ``nan`` for no bone."""
        ...


def _check_image(image: ArrayLike, name: str = "image") -> NDArray[np.float64]:
    arr = np.asarray(image)
    if arr.ndim != 2 or arr.shape[0] < 8 or arr.shape[1] < 2:
        raise ValueError(f"{name}: expected an (H, W) B-mode frame, H >= 8, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64) / 255.0
    if np.issubdtype(arr.dtype, np.floating):
        f = arr.astype(np.float64)
        if not np.all(np.isfinite(f)) or f.min() < 0 or f.max() > 1:
            raise ValueError(f"{name}: a float image must be finite within [0, 1]")
        return f
    raise ValueError(f"{name}: expected uint8 (or float in [0, 1]), got dtype {arr.dtype}")


# --------------------------------------------------------------------------- phase symmetry


def _phasepack() -> Callable[..., Any]:
    try:
        with warnings.catch_warnings():
            # phasepack warns at import that pyfftw is absent and falls back on scipy
            warnings.simplefilter("ignore", UserWarning)
            from phasepack import phasesymmono
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise DetectorUnavailableError(
            "the classical detector needs phasepack (Kovesi's phase symmetry): "
            "pip install phasepack"
        ) from exc
    return phasesymmono  # type: ignore[no-any-return]


def phase_symmetry(
    image: ArrayLike,
    spacing: ArrayLike,
    min_wavelength_mm: float = 0.6,
    scales: int = 3,
    mult: float = 2.0,
    noise_k: float = 2.0,
) -> NDArray[np.float64]:
    """Bright-ridge phase symmetry in [0, 1] (``phasepack.phasesymmono``, polarity +1).

    The frame is resampled to square pixels of the larger spacing, filtered with
    ``scales`` log-Gabor scales of wavelengths ``min_wavelength_mm * mult**s``, and the
    result resampled back, so the filters have the same physical size along both axes.

    Parameters
    ----------
    image : (H, W) float
    spacing : (dx, dy), m
    min_wavelength_mm, scales, mult, noise_k
        Smallest filter wavelength (mm), number of scales, ratio between scales, noise
        threshold in standard deviations (Kovesi's ``k``).

    Returns
    -------
    (H, W) float
    """
    img = np.asarray(image, dtype=np.float64)
    dx, dy = as_spacing(spacing)
    if not (min_wavelength_mm > 0 and scales >= 1 and mult > 1 and noise_k >= 0):
        raise ValueError(
            "phase symmetry: expected min_wavelength_mm > 0, scales >= 1, mult > 1, "
            f"noise_k >= 0, got {min_wavelength_mm}, {scales}, {mult}, {noise_k}"
        )
    iso = max(dx, dy)
    zoom = (dy / iso, dx / iso)
    small = ndi.zoom(img, zoom, order=1, mode="nearest", grid_mode=True) if zoom != (1, 1) else img
    wavelength_px = max(min_wavelength_mm * 1e-3 / iso, 2.0)
    sym = _phasepack()(
        small,
        nscale=int(scales),
        minWaveLength=wavelength_px,
        mult=float(mult),
        sigmaOnf=0.55,
        k=float(noise_k),
        polarity=1,
    )[0]
    if sym.shape != img.shape:
        back = (img.shape[0] / sym.shape[0], img.shape[1] / sym.shape[1])
        sym = ndi.zoom(sym, back, order=1, mode="nearest", grid_mode=True)
        sym = sym[: img.shape[0], : img.shape[1]]
        if sym.shape != img.shape:  # zoom rounding: pad by edge values
            sym = np.pad(
                sym, [(0, img.shape[0] - sym.shape[0]), (0, img.shape[1] - sym.shape[1])], "edge"
            )
    return np.clip(np.asarray(sym, dtype=np.float64), 0.0, 1.0)


# --------------------------------------------------------------------------- features


@dataclass(frozen=True)
class BoneFeatures:
    """The maps a :class:`ClassicalDetector` combines, all (H, W) float in [0, 1].

    Attributes
    ----------
    intensity : smoothed grey level (1 = white).
    shadow : 1 - (mean intensity in the window below) / (mean intensity in the window
        above), clipped; 0 where the window below is shorter than the gap.
    symmetry : bright-ridge phase symmetry.
    probability : intensity * shadow * symmetry.
    """

    intensity: NDArray[np.float64]
    shadow: NDArray[np.float64]
    symmetry: NDArray[np.float64]
    probability: NDArray[np.float64]


def _window_mean(
    cum: NDArray[np.float64], start: NDArray[np.int64], stop: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Mean over rows [start, stop) per (row, column) from a cumulative sum with a 0 row."""
    n = np.maximum(stop - start, 1)[:, None]
    return (cum[stop] - cum[start]) / n


def _shadow(
    intensity: NDArray[np.float64],
    dy: float,
    gap_mm: float,
    below_mm: float,
    above_mm: float,
    floor: float,
) -> NDArray[np.float64]:
    h = intensity.shape[0]
    cum = np.concatenate([np.zeros((1, intensity.shape[1])), np.cumsum(intensity, axis=0)])
    r = np.arange(h)
    gap = max(int(round(gap_mm * 1e-3 / dy)), 1)
    nb = max(int(round(below_mm * 1e-3 / dy)), 1)
    na = max(int(round(above_mm * 1e-3 / dy)), 1)
    b0 = np.minimum(r + gap, h)
    b1 = np.minimum(r + gap + nb, h)
    a1 = np.maximum(r - gap, 0)
    a0 = np.maximum(r - gap - na, 0)
    below = _window_mean(cum, b0, b1)
    above = _window_mean(cum, a0, a1)
    # no rows above (top of the image): compare with the pixel's own smoothed level
    above = np.where((a1 > a0)[:, None], above, intensity)
    s = 1.0 - below / np.maximum(above, floor)
    s[b1 - b0 < gap] = 0.0  # too close to the bottom to see a shadow
    return np.clip(s, 0.0, 1.0)


# --------------------------------------------------------------------------- dynamic programming


def extract_surface(
    probability: ArrayLike,
    spacing: ArrayLike,
    threshold: float = 0.08,
    bend_cost: float = 0.25,
    gap_cost: float = 0.3,
    max_slope: float = 1.0,
    min_length_mm: float = 1.0,
    slope_steps: int = 4,
) -> NDArray[np.float64]:
    """Best surface through a bone-probability map, one row per column (or none).

    Maximises, over paths with a depth and a slope per column (or "off" = no bone),

    ``sum_c (P[r_c, c] - threshold) dx  -  bend_cost sum_c |s_c - s_(c-1)|
    -  gap_cost (number of on/off switches)``

    with lengths in mm and ``s`` the surface's slope (depth per lateral distance). The
    smoothness term penalises **curvature, not slope**: ``sum |ds|`` is the surface's
    total turning (``integral |kappa| dx``, independent of the pixel size), so a
    straight surface costs nothing at any inclination and a bone tilted in the image
    plane pays nothing for its tilt. The depth is tracked in ``1 / slope_steps`` of a
    row and the slope in ``1 / slope_steps`` of a row per column, so a straight line of
    any slope is followed without the zig-zag of whole-row steps (the evidence is read
    at the nearest row); the slope changes by at most one such step per column (a
    sharper bend goes through "off"). A segment's first column has no slope yet and
    pays none; starting or ending a segment costs ``gap_cost``. Slopes are limited to
    ``max_slope`` (at least one row per column). Where the rows are much coarser than
    the columns (``dy > 1.5 dx``) the map is max-pooled laterally for the programme to
    about square cells and the path interpolated back. Rows are refined per column to
    the best of the path's row and its neighbours, then to sub-pixel by a parabola;
    segments shorter than ``min_length_mm`` are dropped.

    Parameters
    ----------
    probability : (H, W) float, >= 0
    spacing : (dx, dy), m
    threshold : float
        Evidence a column needs to be on the surface (probability units).
    bend_cost : float
        Penalty per unit change of slope (probability x mm).
    gap_cost : float
        Penalty for each start or end of a segment (probability x mm).
    max_slope : float
        Largest depth change per lateral distance.
    min_length_mm : float
    slope_steps : int
        Sub-row resolution of depth and slope.

    Returns
    -------
    (W,) float
        Fractional rows, ``nan`` where off.
    """
    p = np.asarray(probability, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 3 or p.shape[1] < 1:
        raise ValueError(f"probability: expected an (H, W) map with H >= 3, got shape {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0:
        raise ValueError("probability: expected finite values >= 0")
    dx, dy = as_spacing(spacing)
    for name, v in (
        ("threshold", threshold),
        ("bend_cost", bend_cost),
        ("gap_cost", gap_cost),
        ("max_slope", max_slope),
        ("min_length_mm", min_length_mm),
    ):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")
    if isinstance(slope_steps, bool) or not isinstance(slope_steps, int) or slope_steps < 1:
        raise ValueError(f"slope_steps: expected an integer >= 1, got {slope_steps!r}")
    h, w = p.shape
    pool = int(round(dy / dx)) if dy > 1.5 * dx else 1
    wd = -(-w // pool)
    if pool > 1:
        padded_p = np.zeros((h, wd * pool))
        padded_p[:, :w] = p
        pd_map = padded_p.reshape(h, wd, pool).max(axis=2)
    else:
        pd_map = p
    dxd = dx * pool
    m = slope_steps
    q = dy / dxd  # slope of one row per column
    n_s = max(int(math.floor(m * max_slope / q + 1e-9)), m)  # slope states each side
    ns = 2 * n_s + 1
    hm = h * m
    row_of = np.minimum((np.arange(hm) + m // 2) // m, h - 1)  # nearest row of each depth
    unary = ((pd_map - threshold) * dxd * 1e3)[row_of].T  # (wd, hm)
    step_cost = bend_cost * q / m  # one slope step
    neg = -np.inf
    score = np.full((ns, hm), neg)
    score[:] = unary[0] - gap_cost  # a segment starting at column 0, any slope
    score_off = 0.0
    # back[c, i, y]: 0, 1, 2 = slope step -1, 0, +1 from column c - 1; 3 = started from off
    back = np.full((wd, ns, hm), 3, dtype=np.int8)
    back_off = np.full((wd, 2), -1, dtype=np.int64)  # (slope, depth) held before off
    # skewed views: new[i, y] = M[i, y - s_i], s_i = i - n_s, over M padded by n_s each side
    width = hm + 2 * n_s
    mp = np.full((ns, width), neg)
    bp = np.zeros((ns, width), dtype=np.int8)

    def skew(a: NDArray[Any]) -> NDArray[Any]:
        flat = a.reshape(-1)
        return np.lib.stride_tricks.as_strided(
            flat[2 * n_s :],
            shape=(ns, hm),
            strides=((width - 1) * flat.itemsize, flat.itemsize),
            writeable=False,
        )

    mv, bv = skew(mp), skew(bp)
    best = np.empty((ns, hm))
    arg = np.empty((ns, hm), dtype=np.int8)
    for c in range(1, wd):
        # best predecessor per (new slope, predecessor depth): slope step -1, 0 or +1
        np.copyto(best, score)
        arg.fill(1)
        up = score[:-1] - step_cost  # new slope i from i - 1: step +1
        better = up > best[1:]
        best[1:][better] = up[better]
        arg[1:][better] = 2
        down = score[1:] - step_cost  # new slope i from i + 1: step -1
        better = down > best[:-1]
        best[:-1][better] = down[better]
        arg[:-1][better] = 0
        mp[:, n_s : n_s + hm] = best
        bp[:, n_s : n_s + hm] = arg
        new = np.array(mv)
        b_new = np.array(bv)
        from_off = score_off - gap_cost
        start = from_off > new
        new[start] = from_off
        b_new[start] = 3
        back[c] = b_new
        flat = int(np.argmax(score))
        end_score = score.flat[flat] - gap_cost
        if end_score > score_off:
            new_off = end_score
            back_off[c] = divmod(flat, hm)
        else:
            new_off = score_off
        score = new + unary[c][None, :]
        score_off = new_off
    # backtrack from the better final state (ending on the surface costs the end too)
    depth = np.full(wd, -1, dtype=np.int64)
    flat = int(np.argmax(score))
    state: tuple[int, int] | None = None
    if score.flat[flat] - gap_cost > score_off:
        state = divmod(flat, hm)
    for c in range(wd - 1, -1, -1):
        if state is not None:
            i, y = state
            depth[c] = y
            code = int(back[c, i, y])
            if code == 3 or c == 0:
                state = None
            else:
                state = (i - (code - 1), y - (i - n_s))
        elif c > 0 and back_off[c, 0] >= 0:
            state = (int(back_off[c, 0]), int(back_off[c, 1]))  # held in column c - 1
    out = np.full(w, np.nan)
    on_d = depth >= 0
    if not on_d.any():
        return out
    rows_d = np.where(on_d, depth / m, np.nan)
    if pool > 1:  # back to the frame's columns: linear within runs, nearest at their ends
        centres = (np.arange(wd) + 0.5) * pool - 0.5
        cols = np.arange(w)
        lin = np.interp(cols, centres, np.where(on_d, rows_d, 0.0))
        idx = np.minimum(cols // pool, wd - 1)
        nb = np.clip(np.rint((cols - centres[idx]) / pool).astype(np.int64) + idx, 0, wd - 1)
        ok = on_d[idx] & on_d[nb]
        coarse = np.where(ok, lin, np.where(on_d[idx], rows_d[idx], np.nan))
    else:
        coarse = rows_d
    cols = np.flatnonzero(np.isfinite(coarse))
    r0 = np.clip(np.rint(coarse[cols]).astype(np.int64), 0, h - 1)
    cand = np.stack([np.clip(r0 + d, 0, h - 1) for d in (-1, 0, 1)])
    r = cand[np.argmax(p[cand, cols[None, :]], axis=0), np.arange(cols.size)]
    pc = p[r, cols]
    pu = p[np.maximum(r - 1, 0), cols]
    pdn = p[np.minimum(r + 1, h - 1), cols]
    denom = pu - 2 * pc + pdn
    shift = np.where(denom < 0, 0.5 * (pu - pdn) / np.where(denom < 0, denom, -1.0), 0.0)
    out[cols] = r + np.clip(shift, -0.5, 0.5)
    if min_length_mm > 0:
        out = _drop_short(out, min_length_mm / (dx * 1e3))
    return out


def _drop_short(rows: NDArray[np.float64], min_columns: float) -> NDArray[np.float64]:
    on = np.isfinite(rows)
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    out = rows.copy()
    for a, b in zip(starts, stops, strict=True):
        if b - a < min_columns:
            out[a:b] = np.nan
    return out


# --------------------------------------------------------------------------- the detector


@dataclass(frozen=True)
class ClassicalDetector:
    """Intensity x shadow x phase symmetry, then dynamic programming (module docstring).

    Attributes
    ----------
    smooth_axial_mm, smooth_lateral_mm : float
        Gaussian smoothing (standard deviation) of the frame before the intensity and
        shadow features, mm along depth / laterally (speckle suppression).
    shadow_gap_mm : float
        Rows within this distance of the pixel are left out of the windows above and
        below it (the bone line's own thickness).
    shadow_below_mm, shadow_above_mm : float
        Window lengths below and above.
    shadow_floor : float
        Smallest level (normalised grey) the window below is compared with.
    shadow_reference : float
        Fraction of the frame's tissue level (the median of the pixels brighter than a
        tenth of the bright percentile: neither standoff nor shadow) the window above is
        floored at: where the tissue just above the bone is an anechoic standoff or a dark
        layer, the shadow is judged against the frame's tissue instead (0: the window
        above only).
    bright_percentile, bright_level : float
        Intensity normalisation: a frame whose ``bright_percentile``-th percentile of the
        smoothed grey level is below ``bright_level`` is scaled up until it is there
        (never down: a bright frame's evidence is already there, and scaling a saturated
        frame down dims its bone line with its tissue), so a low gain does not starve the
        evidence (``bright_level`` 0: no normalisation). The percentile is that of the
        frame's brightest structures (bone, skin, fascia), not of its tissue: standoffs
        and shadows can cover most of a frame.
    min_wavelength_mm, scales, mult, noise_k : float, int, float, float
        Phase symmetry filters (:func:`phase_symmetry`).
    threshold, bend_cost, gap_cost, max_slope, min_length_mm, slope_steps : float, int
        Dynamic programme (:func:`extract_surface`).
    name : str
    """

    smooth_axial_mm: float = 0.1
    smooth_lateral_mm: float = 0.3
    shadow_gap_mm: float = 1.0
    shadow_below_mm: float = 5.0
    shadow_above_mm: float = 4.0
    shadow_floor: float = 0.05
    shadow_reference: float = 0.5
    bright_percentile: float = 99.0
    bright_level: float = 0.6
    min_wavelength_mm: float = 0.6
    scales: int = 3
    mult: float = 2.0
    noise_k: float = 2.0
    threshold: float = 0.08
    bend_cost: float = 0.25
    gap_cost: float = 0.3
    max_slope: float = 1.0
    min_length_mm: float = 1.0
    slope_steps: int = 4
    name: str = "classical"

    def __post_init__(self) -> None:
        for key in (
            "smooth_axial_mm",
            "smooth_lateral_mm",
            "shadow_gap_mm",
            "shadow_below_mm",
            "shadow_above_mm",
            "shadow_floor",
            "shadow_reference",
            "bright_percentile",
            "bright_level",
            "min_wavelength_mm",
            "mult",
            "noise_k",
            "threshold",
            "bend_cost",
            "gap_cost",
            "max_slope",
            "min_length_mm",
        ):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{key}: expected a finite number >= 0, got {v!r}")
        if self.shadow_below_mm <= 0 or self.min_wavelength_mm <= 0 or self.mult <= 1:
            raise ValueError(
                "shadow_below_mm and min_wavelength_mm must be > 0 and mult > 1, got "
                f"{self.shadow_below_mm}, {self.min_wavelength_mm}, {self.mult}"
            )
        if self.bright_percentile > 100 or self.shadow_reference > 1 or self.bright_level > 1:
            raise ValueError(
                "bright_percentile must be <= 100, bright_level and shadow_reference <= 1, "
                f"got {self.bright_percentile}, {self.bright_level}, {self.shadow_reference}"
            )
        if not (isinstance(self.slope_steps, int) and self.slope_steps >= 1):
            raise ValueError(f"slope_steps: expected an integer >= 1, got {self.slope_steps!r}")
        if not (isinstance(self.scales, int) and self.scales >= 1):
            raise ValueError(f"scales: expected an integer >= 1, got {self.scales!r}")

    def features(self, image: ArrayLike, spacing: ArrayLike) -> BoneFeatures:
        """The feature maps and the bone probability of one frame."""
        img = _check_image(image)
        dx, dy = check_spacing(spacing)
        sigma = (self.smooth_axial_mm * 1e-3 / dy, self.smooth_lateral_mm * 1e-3 / dx)
        inten = ndi.gaussian_filter(img, sigma, mode="nearest")
        bright = float(np.percentile(inten, self.bright_percentile))
        if 1e-3 < bright < self.bright_level:
            inten = np.clip(inten * (self.bright_level / bright), 0.0, 1.0)
        # the frame's tissue level: the median of what is neither standoff nor shadow
        lit = inten[inten > 0.1 * max(bright, 1e-3)]
        tissue = float(np.median(lit)) if lit.size else 0.0
        shadow = _shadow(
            inten,
            dy,
            self.shadow_gap_mm,
            self.shadow_below_mm,
            self.shadow_above_mm,
            max(self.shadow_floor, self.shadow_reference * tissue),
        )
        sym = phase_symmetry(
            inten, (dx, dy), self.min_wavelength_mm, self.scales, self.mult, self.noise_k
        )
        prob = inten * shadow * sym
        return BoneFeatures(inten, shadow, sym, prob)

    def detect(
        self, image: NDArray[np.uint8], spacing: tuple[float, float], *, orientation: str = "MF"
    ) -> NDArray[np.float64]:
        """(W,) surface rows of the frame as given, ``nan`` where no bone is found.

        ``spacing`` is checked (:func:`bone_eval.image_input.check_spacing`: plausible
        size, not swapped where the speckle tells); a frame stored in another PLUS
        ``orientation`` than ``"MF"`` is flipped for the detection and the rows mapped
        back.
        """
        arr = np.asarray(image)
        sp = check_spacing(spacing, arr if arr.ndim == 2 else None)
        img = to_canonical(arr, orientation)
        rows = self._detect_mf(img, sp)
        return rows_from_canonical(rows, arr.shape[0], orientation)

    def _detect_mf(self, image: ArrayLike, spacing: tuple[float, float]) -> NDArray[np.float64]:
        f = self.features(image, spacing)
        return extract_surface(
            f.probability,
            spacing,
            self.threshold,
            self.bend_cost,
            self.gap_cost,
            self.max_slope,
            self.min_length_mm,
            self.slope_steps,
        )


def detect_frames(
    detector: Detector,
    images: ArrayLike,
    spacing: ArrayLike,
    progress: Callable[[int], None] | None = None,
    orientation: str = "MF",
) -> NDArray[np.float64]:
    """Run a detector over ``(N, H, W)`` frames; ``(N, W)`` rows of the frames as stored.

    The spacing is checked once against the middle frame
    (:func:`bone_eval.image_input.check_spacing`); frames stored in another PLUS
    ``orientation`` (a sweep's ``SequenceHeader.image_orientation``) are flipped to
    ``"MF"`` for the detector and its rows mapped back. Uses ``detector.detect_batch``
    when the detector has one; ``progress(k)`` is called with the number of frames just
    done.
    """
    stored = np.asarray(images)
    if stored.ndim != 3:
        raise ValueError(f"images: expected (N, H, W), got shape {stored.shape}")
    sp = check_spacing(spacing, stored[stored.shape[0] // 2] if stored.shape[0] else None)
    imgs = np.ascontiguousarray(to_canonical(stored, orientation))
    batch = getattr(detector, "detect_batch", None)
    if callable(batch):
        out = np.asarray(batch(imgs, sp), dtype=np.float64)
        if progress is not None:
            progress(imgs.shape[0])
    else:
        out = np.full((imgs.shape[0], imgs.shape[2]), np.nan)
        # The spacing was checked once above: the classical detector's own detect()
        # would estimate every frame's speckle again for that check (a sixth of its time)
        one = detector._detect_mf if isinstance(detector, ClassicalDetector) else detector.detect
        for i in range(imgs.shape[0]):
            out[i] = one(imgs[i], sp)
            if progress is not None:
                progress(1)
    if out.shape != (imgs.shape[0], imgs.shape[2]):
        raise ValueError(
            f"detector {getattr(detector, 'name', detector)!r} returned shape {out.shape}, "
            f"expected {(imgs.shape[0], imgs.shape[2])}"
        )
    return rows_from_canonical(out, imgs.shape[1], orientation)


# --------------------------------------------------------------------------- registry

_REGISTRY: dict[str, Callable[..., Detector]] = {"classical": ClassicalDetector}


def _cnn_factory(**kwargs: Any) -> Detector:
    try:
        mod = importlib.import_module("bone_eval.cnn")
    except ModuleNotFoundError as exc:
        if exc.name not in ("bone_eval.cnn", "bone_eval"):
            raise DetectorUnavailableError(
                f"the 'cnn' detector needs {exc.name!r}, which is not installed "
                "(pip install 'usacq[cnn]'; README, Set-up)"
            ) from exc
        raise DetectorUnavailableError(
            "the 'cnn' detector is not part of this installation (no module bone_eval.cnn); "
            f"available: {', '.join(available_detectors())}"
        ) from exc
    make = getattr(mod, "create_detector", None) or getattr(mod, "CNNDetector", None)
    if make is None:
        raise DetectorUnavailableError(
            "bone_eval.cnn defines neither create_detector() nor CNNDetector"
        )
    try:
        det = make(**kwargs)
    except DetectorUnavailableError:
        raise
    except FileNotFoundError as exc:
        raise MissingWeightsError(
            f"the 'cnn' detector's weights are missing: {exc}. Train or download them "
            "into bone_eval/weights/ (see docs/bone_eval.md)"
        ) from exc
    return det  # type: ignore[no-any-return]


def register_detector(name: str, factory: Callable[..., Detector]) -> None:
    """Make ``get_detector(name)`` call ``factory(**kwargs)`` (replaces an existing name)."""
    if not isinstance(name, str) or not name or not name.replace("-", "_").isidentifier():
        raise ValueError(f"name: expected an identifier-like string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory: expected a callable, got {type(factory).__name__}")
    _REGISTRY[name] = factory


def available_detectors() -> tuple[str, ...]:
    """Registered names, plus ``"cnn"`` (resolved only when asked for)."""
    return tuple(sorted(set(_REGISTRY) | {"cnn"}))


def get_detector(name: str | Detector, **kwargs: Any) -> Detector:
    """A detector by name (``"classical"``, ``"cnn"``, or a registered one).

    A :class:`Detector` instance is returned as is (so APIs accept either).

    Raises
    ------
    DetectorUnavailableError
        Unknown name, ``bone_eval.cnn`` absent, or (:class:`MissingWeightsError`) its
        weights missing; the message says which.
    """
    if not isinstance(name, str):
        if isinstance(name, Detector):
            return name
        raise ValueError(f"detector: expected a name or a Detector, got {type(name).__name__}")
    if name in _REGISTRY:
        return _REGISTRY[name](**kwargs)
    if name == "cnn":
        return _cnn_factory(**kwargs)
    raise DetectorUnavailableError(
        f"unknown detector {name!r}; available: {', '.join(available_detectors())}"
    )
