"""An independent B-mode image source for held-out bone detection tests (never trained on).

Other physics than ``usacq.sim`` (which ray-casts a scene's meshes and convolves a
Field-II-like PSF per scan line), written apart from it and imported by nothing that
trains or tunes a detector (``usacq.train_cnn`` and ``bone_eval`` never import
``benchmarks``):

* **tissue**: point scatterers (Poisson, ``density`` per mm^2) with complex Gaussian
  amplitudes on a 2x finer grid, scaled by a layered echogenicity map (skin, fat with
  septa, muscle with fibres);
* **PSF**: a separable complex baseband pulse: axial Gaussian envelope of
  ``0.6 / f`` mm (f in MHz) standard deviation, lateral Gaussian whose width grows away
  from the focal depth (``w0 sqrt(1 + ((z - z_f) / z_R)^2)``), applied by depth bands;
  the envelope of tissue convolved with it is fully developed speckle at high density,
  sparser at low;
* **an anechoic standoff** (gel pad, no scatterers) of ``standoff_mm`` above the skin;
* **bone**: a specular line (one coherent reflector per column on the surface), echo
  amplitude ``exp(-(theta / theta0)^2)`` of the local in-plane angle ``theta`` of the
  surface to the beam's perpendicular (10 deg) over a floor of diffuse cortical scatter,
  no cortical tail; below it the acoustic shadow (tissue scatter x 0.02);
* **TGC and display**: attenuation ``alpha f`` dB/cm/MHz round trip, a TGC that
  compensates a different alpha (so a residual depth gradient remains), electronic noise,
  log compression to ``dynamic_range_db`` with ``gain_db``, uint8.

Ground truth: the bone surface row per column and the annotated band (1.5 mm centred on
the surface), the same conventions as ``usacq.sim`` (pixel-centre rows).

Used by ``benchmarks/bone_cnn.py`` (the held-out source ``independent``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi

__all__ = ["IndependentFrame", "IndependentSettings", "render", "render_set"]


@dataclass(frozen=True)
class IndependentSettings:
    """One phantom; lengths in mm, angles in deg, frequency in MHz.

    Attributes
    ----------
    shape : (rows, columns)
    spacing_mm : (dx, dy)
    bone_depth_mm : depth of the bone surface at the image centre
    in_plane_deg : the bone's slope in the image plane
    curvature_per_mm : second derivative of the surface depth (1/mm), a gentle arch
    out_of_plane_deg : tilt of the beam out of the bone's plane: the echo falls like in-plane
    standoff_mm : anechoic gel above the skin
    skin : a skin and fat layer below the standoff
    density : scatterers per mm^2
    frequency_mhz, focus_mm, lateral_width_mm : the PSF
    gain_db, dynamic_range_db, noise_db : display (noise relative to the tissue level)
    alpha : attenuation dB/cm/MHz (the TGC compensates ``tgc_alpha``)
    seed : random realisation
    """

    shape: tuple[int, int] = (256, 256)
    spacing_mm: tuple[float, float] = (0.150, 0.156)
    bone_depth_mm: float = 20.0
    in_plane_deg: float = 0.0
    curvature_per_mm: float = 0.004
    out_of_plane_deg: float = 0.0
    standoff_mm: float = 5.0
    skin: bool = True
    density: float = 12.0
    frequency_mhz: float = 7.5
    focus_mm: float = 20.0
    lateral_width_mm: float = 0.35
    gain_db: float = 0.0
    dynamic_range_db: float = 55.0
    noise_db: float = -45.0
    alpha: float = 0.6
    tgc_alpha: float = 0.4
    seed: int = 0
    theta0_deg: float = 10.0
    bone_width_fraction: tuple[float, float] = field(default=(0.08, 0.92))


@dataclass(frozen=True)
class IndependentFrame:
    """A rendered frame and its ground truth.

    Attributes
    ----------
    image : (H, W) uint8
    rows : (W,) float, surface row per column (nan: no bone)
    mask : (H, W) bool, 1.5 mm band centred on the surface
    spacing : (dx, dy) m
    echo : float, mean envelope of the bone line relative to an untilted one (the
        physics' own echo fall, reported beside lambda_c)
    settings : IndependentSettings
    """

    image: NDArray[np.uint8]
    rows: NDArray[np.float64]
    mask: NDArray[np.bool_]
    spacing: tuple[float, float]
    echo: float
    settings: IndependentSettings


def _echogenicity(z: NDArray[np.float64], s: IndependentSettings, rng: np.random.Generator,
                  x: NDArray[np.float64]) -> NDArray[np.float64]:
    """(H2, W2) tissue echogenicity (amplitude) on the fine grid; 0 in the standoff."""
    e = np.ones((z.shape[0], x.shape[0]))
    top = s.standoff_mm
    zz = z[:, None]
    if s.skin:
        skin_t = rng.uniform(1.2, 2.2)
        fat_t = rng.uniform(1.5, 5.0)
        e = np.where(zz < top + skin_t, 2.2, e)
        fat = (zz >= top + skin_t) & (zz < top + skin_t + fat_t)
        e = np.where(fat, 0.45, e)
        for _ in range(int(rng.integers(0, 3))):  # septa in the fat
            d = top + skin_t + rng.uniform(0.2, fat_t)
            e += 1.5 * np.exp(-0.5 * ((zz - d - 0.3 * np.sin(x[None, :] / 7.0)) / 0.12) ** 2)
        start = top + skin_t + fat_t
    else:
        start = top
    # muscle fibres: faint oblique striations
    ang = math.radians(rng.uniform(-12, 12))
    stri = 0.25 * np.sin(2 * math.pi * (zz * math.cos(ang) + x[None, :] * math.sin(ang)) / 1.3)
    e = np.where(zz >= start, e * (1.0 + stri), e)
    e = np.where(zz < top, 0.0, e)
    return np.clip(e, 0.0, None)


def render(s: IndependentSettings) -> IndependentFrame:
    """Render one phantom (a pure function of ``s``)."""
    rng = np.random.default_rng(s.seed)
    h, w = s.shape
    dx, dy = s.spacing_mm
    up = 2
    h2, w2 = h * up, w * up
    z = (np.arange(h2) + 0.5) / up * dy - 0.5 * dy  # mm, fine grid row centres
    x = (np.arange(w2) + 0.5) / up * dx - 0.5 * dx
    xc = x - 0.5 * w * dx
    # bone surface depth per fine column
    slope = math.tan(math.radians(s.in_plane_deg))
    surf = s.bone_depth_mm + slope * xc + 0.5 * s.curvature_per_mm * xc**2
    lo, hi = s.bone_width_fraction
    has = (x >= lo * w * dx) & (x <= hi * w * dx) & (surf > s.standoff_mm + 1.0) & (surf < h * dy - 1.0)
    # tissue scatterers, counted per fine cell (Poisson) with complex Gaussian amplitudes
    cell = (dx / up) * (dy / up)
    n = rng.poisson(s.density * cell, size=(h2, w2))
    amp = (rng.normal(size=(h2, w2)) + 1j * rng.normal(size=(h2, w2))) * np.sqrt(n)
    field_ = amp * _echogenicity(z, s, rng, x)
    below = has[None, :] & (z[:, None] > surf[None, :] + 0.15)
    field_ = np.where(below, 0.02 * field_, field_)
    # the specular bone line: a coherent reflector per column, echo by local angle
    local = np.degrees(np.arctan(np.abs(slope + s.curvature_per_mm * xc)))
    theta = np.hypot(local, s.out_of_plane_deg)
    echo = np.exp(-((theta / s.theta0_deg) ** 2))
    diffuse = 0.06
    rb = np.clip(np.floor(surf / dy * up + 0.5).astype(int), 0, h2 - 1)
    cols = np.flatnonzero(has)
    strength = 9.0 * np.sqrt(s.density * cell) * (echo + diffuse)
    phase = np.exp(1j * rng.uniform(0, 0.3, cols.size))  # a specular line is nearly in phase
    field_[rb[cols], cols] += strength[cols] * phase
    # PSF: axial Gaussian, lateral width by depth band
    sig_z = 0.6 / s.frequency_mhz / (dy / up)  # fine rows
    env = ndi.gaussian_filter1d(field_.real, sig_z, axis=0) + 1j * ndi.gaussian_filter1d(
        field_.imag, sig_z, axis=0
    )
    zr = 12.0
    out = np.zeros_like(env)
    bands = np.array_split(np.arange(h2), 8)
    for b in bands:
        zm = float(z[b].mean())
        wlat = s.lateral_width_mm * math.sqrt(1.0 + ((zm - s.focus_mm) / zr) ** 2) / (dx / up)
        out[b] = ndi.gaussian_filter1d(env[b].real, wlat, axis=1) + 1j * ndi.gaussian_filter1d(
            env[b].imag, wlat, axis=1
        )
    mag = np.abs(out)
    # attenuation and a TGC that compensates another alpha
    att_db = -2 * (s.alpha - s.tgc_alpha) * s.frequency_mhz * z / 10.0
    mag = mag * (10 ** (att_db / 20.0))[:, None]
    top_bone = float(np.min(surf[has])) if has.any() else h * dy
    ref_rows = (z > s.standoff_mm + 0.5) & (z < max(top_bone - 0.5, s.standoff_mm + 1.0))
    tissue = float(np.median(mag[ref_rows])) if ref_rows.any() else 1.0
    tissue = tissue if tissue > 0 else 1.0
    mag = mag + tissue * 10 ** (s.noise_db / 20) * np.abs(
        rng.normal(size=mag.shape) + 1j * rng.normal(size=mag.shape)
    )
    # area-downsample the envelope, log-compress
    env2 = mag.reshape(h, up, w, up).mean(axis=(1, 3))
    ref = tissue * 10 ** (20.0 / 20.0)  # tissue sits 20 dB below the white level at 0 dB gain
    db = 20 * np.log10(np.maximum(env2, 1e-12) / ref) + s.gain_db
    img = np.clip((db + s.dynamic_range_db) / s.dynamic_range_db * 255.0, 0, 255)
    # ground truth on the output grid
    xo = np.arange(w) * dx
    surf_o = s.bone_depth_mm + slope * (xo - 0.5 * w * dx) + 0.5 * s.curvature_per_mm * (
        xo - 0.5 * w * dx
    ) ** 2
    has_o = (xo >= lo * w * dx) & (xo <= hi * w * dx) & (surf_o > s.standoff_mm + 1.0) & (
        surf_o < h * dy - 1.0
    )
    rows = np.where(has_o, surf_o / dy, np.nan)
    rr = np.arange(h)[:, None] * dy
    mask = has_o[None, :] & (np.abs(rr - surf_o[None, :]) <= 0.75)
    echo_mean = float(np.mean(echo[has])) if has.any() else math.nan
    return IndependentFrame(
        np.rint(img).astype(np.uint8), rows, mask, (dx * 1e-3, dy * 1e-3), echo_mean, s
    )


def render_set(
    n: int, seed: int, **fixed: object
) -> list[IndependentFrame]:
    """``n`` phantoms with randomised anatomy and imaging; ``fixed`` settings override.

    Randomised per phantom: bone depth 8-30 mm, curvature, standoff 0-8 mm, skin or not,
    density 4-20 per mm^2, 5-10 MHz, focus, lateral width, gain -8..8 dB, dynamic range
    45-65 dB, attenuation.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        base = {
            "bone_depth_mm": float(rng.uniform(8.0, 30.0)),
            "curvature_per_mm": float(rng.uniform(-0.006, 0.008)),
            "standoff_mm": float(rng.choice([0.0, 3.0, 5.0, 8.0])),
            "skin": bool(rng.random() < 0.7),
            "density": float(rng.uniform(4.0, 20.0)),
            "frequency_mhz": float(rng.uniform(5.0, 10.0)),
            "focus_mm": float(rng.uniform(12.0, 30.0)),
            "lateral_width_mm": float(rng.uniform(0.3, 0.6)),
            "gain_db": float(rng.uniform(-8.0, 8.0)),
            "dynamic_range_db": float(rng.uniform(45.0, 65.0)),
            "alpha": float(rng.uniform(0.4, 0.8)),
            "seed": int(seed * 1000 + i),
        }
        base.update(fixed)  # type: ignore[arg-type]
        out.append(render(IndependentSettings(**base)))  # type: ignore[arg-type]
    return out
