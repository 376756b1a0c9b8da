"""What a detector checks of the frames it is given: pixel spacing and image orientation.

A detector is only as good as the geometry it is told. Three mistakes pass silently
otherwise (each turns a bone into "no bone"):

* **a spacing in the wrong unit or scale**: B-mode pixels are between about 0.02 mm
  (a high-frequency probe's fine grid) and 1 mm (a deep abdominal frame);
  :func:`check_spacing` refuses anything outside :data:`SPACING_RANGE_M`;
* **(dy, dx) given for (dx, dy)**: B-mode speckle is longer laterally than axially (the
  beam is wider than the pulse is long), so when the frame's speckle, measured in pixels
  and scaled by the spacing given, comes out more than :data:`SWAP_RATIO` times shorter
  laterally than axially while the swapped spacing would make it longer, the spacing is
  refused as swapped (:func:`speckle_size`). This is detectable only when the pixels are
  anisotropic (by about 1.6 or more) and the frame has speckle; near-square pixels
  swapped change nothing a detector does;
* **a flipped frame**: the detectors work on the PLUS orientation ``"MF"`` (the marked
  side of the transducer on the image's left, far rows at the bottom). A sweep's
  ``UltrasoundImageOrientation`` (``SequenceHeader.image_orientation``) says how its
  frames are stored; :func:`to_canonical` flips them to ``MF`` and
  :func:`rows_from_canonical` maps the detected rows back onto the frames as stored, so
  the result is compared with annotations in the stored image's pixels.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from bone_eval.metrics import as_spacing

__all__ = [
    "CANONICAL_ORIENTATION",
    "SPACING_RANGE_M",
    "SWAP_RATIO",
    "check_spacing",
    "orientation_flips",
    "rows_from_canonical",
    "speckle_size",
    "to_canonical",
]

#: Plausible B-mode pixel size (m per pixel, each axis).
SPACING_RANGE_M: tuple[float, float] = (2e-5, 1e-3)
#: The given spacing is refused as swapped when the speckle comes out this many times
#: shorter laterally than axially (and the swapped spacing would make it longer).
SWAP_RATIO = 2.5
#: The orientation the detectors work in.
CANONICAL_ORIENTATION = "MF"

_HIGH_PASS_PX = 4.0


def speckle_size(image: ArrayLike) -> tuple[float, float]:
    """Speckle correlation length of a frame in pixels, ``(axial, lateral)``.

    Along each axis: the frame high-passed along that axis only (a Gaussian of 4 pixels
    subtracted, which removes tissue layers without touching the speckle), its
    autocorrelation along the axis summed over the other, and the lag at which it falls
    to one half (linear interpolation). ``nan`` for an axis without texture.

    Parameters
    ----------
    image : (H, W) array

    Returns
    -------
    (axial, lateral) : float, pixels
    """
    f = np.asarray(image, dtype=np.float64)
    out = []
    for axis in (0, 1):
        g = f - ndi.gaussian_filter1d(f, _HIGH_PASS_PX, axis=axis, mode="nearest")
        n = f.shape[axis]
        spec = np.fft.rfft(g, n=2 * n, axis=axis)
        ac = np.fft.irfft(np.abs(spec) ** 2, axis=axis).sum(axis=1 - axis)[: n // 2]
        if ac.size < 3 or not ac[0] > 1e-9 * max(float(np.sum(g * g)), 1e-300) or ac[0] <= 0:
            out.append(math.nan)
            continue
        ac = ac / ac[0]
        below = np.flatnonzero(ac < 0.5)
        if below.size == 0:
            out.append(math.nan)
            continue
        i = int(below[0])
        out.append(i - 1 + (ac[i - 1] - 0.5) / (ac[i - 1] - ac[i]))
    return out[0], out[1]


def check_spacing(
    spacing: ArrayLike, image: ArrayLike | None = None, name: str = "spacing"
) -> tuple[float, float]:
    """Validate a detector's pixel spacing ``(dx, dy)`` in metres (module docstring).

    Parameters
    ----------
    spacing : (dx, dy), m per column / per row
    image : (H, W) array, optional
        A frame imaged at this spacing; with it a swapped ``(dy, dx)`` is detected where
        the speckle tells.
    name : str
        Named in the error.

    Returns
    -------
    (dx, dy) : float, m

    Raises
    ------
    ValueError
        One line naming ``name``: not two finite positive numbers, outside
        :data:`SPACING_RANGE_M`, or (dy, dx) swapped.
    """
    dx, dy = as_spacing(spacing, name)
    lo, hi = SPACING_RANGE_M
    for axis, v in (("dx", dx), ("dy", dy)):
        if not (lo <= v <= hi):
            raise ValueError(
                f"{name}: {axis} = {v * 1e3:.4g} mm per pixel is implausible for a B-mode "
                f"frame (expected {lo * 1e3:g} to {hi * 1e3:g} mm): check the unit (m) and "
                "the header"
            )
    if image is not None and max(dx, dy) / min(dx, dy) > math.sqrt(SWAP_RATIO):
        ax_px, lat_px = speckle_size(image)
        if math.isfinite(ax_px) and math.isfinite(lat_px) and ax_px > 0 and lat_px > 0:
            ratio = (lat_px * dx) / (ax_px * dy)
            swapped = (lat_px * dy) / (ax_px * dx)
            if ratio * SWAP_RATIO < 1.0 and swapped > 1.0:
                raise ValueError(
                    f"{name}: (dx, dy) = ({dx * 1e3:.4g}, {dy * 1e3:.4g}) mm looks swapped: "
                    f"the speckle would be {1 / ratio:.1f}x shorter laterally than axially "
                    "(B-mode speckle is longer laterally); pass "
                    f"({dy * 1e3:.4g}, {dx * 1e3:.4g}) mm as (dx, dy) if that is the frame's"
                )
    return dx, dy


def orientation_flips(orientation: str, name: str = "orientation") -> tuple[bool, bool]:
    """``(flip_rows, flip_columns)`` that take a frame of ``orientation`` to ``MF``.

    Parameters
    ----------
    orientation : str
        PLUS ``UltrasoundImageOrientation``: ``"MF"``, ``"MN"``, ``"UF"``, ``"UN"`` (a
        third letter, 3D, is ignored); ``"??"`` (not recorded) is taken as ``MF``, the
        PLUS default.

    Raises
    ------
    ValueError
        Any other value (one line naming ``name``).
    """
    o = str(orientation).strip().upper()
    if o in ("", "??", "???"):
        return False, False
    if len(o) not in (2, 3) or o[0] not in "MU" or o[1] not in "FN":
        raise ValueError(
            f"{name}: expected a PLUS UltrasoundImageOrientation (MF, MN, UF or UN), "
            f"got {orientation!r}"
        )
    return o[1] == "N", o[0] == "U"


def to_canonical(images: ArrayLike, orientation: str = "MF") -> NDArray[np.generic]:
    """Frames ``(..., H, W)`` stored in ``orientation`` flipped to ``MF`` (a view)."""
    arr = np.asarray(images)
    flip_rows, flip_cols = orientation_flips(orientation)
    if flip_rows:
        arr = arr[..., ::-1, :]
    if flip_cols:
        arr = arr[..., :, ::-1]
    return arr


def rows_from_canonical(
    rows: ArrayLike, height: int, orientation: str = "MF"
) -> NDArray[np.float64]:
    """Surface rows ``(..., W)`` found on ``MF`` frames mapped back onto the stored frames.

    Parameters
    ----------
    rows : (..., W) float
        Fractional rows (pixel-centre convention), ``nan`` = none.
    height : int
        Rows ``H`` of the frames.
    orientation : str
        How the frames are stored.
    """
    r = np.asarray(rows, dtype=np.float64)
    flip_rows, flip_cols = orientation_flips(orientation)
    if flip_rows:
        r = (int(height) - 1) - r
    if flip_cols:
        r = r[..., ::-1]
    return np.ascontiguousarray(r)
