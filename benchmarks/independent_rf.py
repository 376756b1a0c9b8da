"""A second independent B-mode source: RF scan lines of point scatterers (never trained on).

Written after ``benchmarks/independent_bmode.py`` had been used to diagnose the CNN (its
figures are no longer blind, see docs/bone_eval.md), and before any detector was run on
it; nothing that trains or tunes a detector imports it. Its physics differs from both
``usacq.sim`` and ``independent_bmode``:

* **scan lines, not a convolved grid**: a linear array with line pitch ``pitch_mm``;
  every line is the real RF echo (sampled at ``fs``) of point scatterers at continuous
  random positions, each weighted by the two-way lateral beam and delayed by its depth;
* **beam**: transmit focus at ``focus_mm`` of an aperture ``aperture_mm`` (width
  ``sqrt((lambda z / D)^2 + (D |z - z_f| / z_f)^2) / 2``, the diffraction limit and the
  geometric defocus; the same energy at every depth, so brighter in the focal zone)
  times a dynamically focused receive beam of F-number ``f_number``; both ``sinc``
  profiles, side lobes included;
* **pulse**: a Gaussian-windowed carrier at ``frequency_mhz`` with a -6 dB fractional
  bandwidth ``bandwidth``; attenuation of ``alpha`` dB/cm/MHz lowers its centre frequency
  with depth (Gaussian spectrum: ``df = 2 ln(10) / 20 * alpha z sigma_f^2``, per depth
  band) and its amplitude; thermal noise in the pulse's band is added to the RF before
  the TGC, which
  compensates a nominal attenuation with slider offsets, so the noise grows with depth
  (45-70 dB under the tissue's echo at the skin, before the TGC);
* **tissue**: Poisson scatterers (``density`` per mm^2, real Gaussian amplitudes) in a
  layered echogenicity (gel standoff without scatterers, hyperechoic skin, muscle), an
  optional anechoic vessel above the bone with a bright wall and posterior enhancement;
* **bone**: a rough surface (``roughness_mm`` rms, correlated over ~1 mm) of dense surface
  points whose amplitude is ``(1 - d) exp(-(theta / theta_s)^2) + d cos(theta)^n`` of the
  local incidence angle ``theta`` (a specular lobe and a Lambertian-like diffuse part;
  the roughness makes the echo partly incoherent by itself, through the RF phase); below
  it the tissue transmits ``transmission`` of the amplitude (the acoustic shadow);
* **display**: envelope (Hilbert), log compression to ``dynamic_range_db`` with
  ``gain_db``, a scanner's S-shaped grey map of strength ``grey_map``, scan conversion to
  the pixel grid ``spacing_mm`` (0.12 x 0.10 mm: another grid than the network's).

Ground truth: the rough surface's row per output column and the 1.5 mm band centred on
it (the conventions of ``usacq.sim``); ``echo`` is the physics' own mean amplitude of the
bone's reflection law over its columns, relative to normal incidence.

Used by ``benchmarks/bone_cnn.py`` (the held-out source ``independent_rf``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi
from scipy.signal import fftconvolve, hilbert

__all__ = ["RFFrame", "RFSettings", "render", "render_set"]

C_MM_US = 1.54  # speed of sound, mm/us
FS_MHZ = 50.0  # RF sampling
BANDS = 6  # depth bands of the attenuated pulse


@dataclass(frozen=True)
class RFSettings:
    """One phantom; lengths in mm, angles in deg, frequency in MHz.

    Attributes
    ----------
    depth_mm, width_mm : imaged depth and width
    spacing_mm : (dx, dy) of the output pixels
    pitch_mm : scan line pitch
    bone_depth_mm : depth of the mean bone surface at the image centre
    in_plane_deg : the bone's slope in the image plane
    curvature_per_mm : second derivative of the surface depth (1/mm)
    out_of_plane_deg : tilt of the beam out of the bone's plane (adds to the incidence)
    bone_extent : (start, end) of the bone as fractions of the width
    roughness_mm : rms height of the surface's roughness (correlation ~1 mm)
    specular_deg, diffuse, diffuse_power : the reflection law (theta_s, d, n)
    contrast_db : a flat bone at normal incidence over the tissue's median envelope
    transmission : amplitude transmitted below the bone (the shadow)
    density : tissue scatterers per mm^2
    frequency_mhz, bandwidth : pulse centre frequency and -6 dB fractional bandwidth
    aperture_mm, focus_mm, f_number : transmit aperture and focus, receive F-number
    alpha, tgc_alpha : attenuation and the TGC's nominal compensation, dB/cm/MHz
    tgc_db : (8,) slider offsets of the TGC from the top to the bottom, dB
    noise_db : thermal noise over the tissue's RF level at the skin
    standoff_mm : gel above the skin, skin : a hyperechoic skin layer
    vessel : an anechoic vessel between skin and bone
    gain_db, dynamic_range_db, grey_map : display
    seed : random realisation
    """

    depth_mm: float = 38.4
    width_mm: float = 38.4
    spacing_mm: tuple[float, float] = (0.12, 0.10)
    pitch_mm: float = 0.2
    bone_depth_mm: float = 18.0
    in_plane_deg: float = 0.0
    curvature_per_mm: float = 0.004
    out_of_plane_deg: float = 0.0
    bone_extent: tuple[float, float] = (0.1, 0.9)
    roughness_mm: float = 0.1
    specular_deg: float = 8.0
    diffuse: float = 0.15
    diffuse_power: float = 4.0
    contrast_db: float = 20.0
    transmission: float = 0.02
    density: float = 15.0
    frequency_mhz: float = 7.5
    bandwidth: float = 0.7
    aperture_mm: float = 14.0
    focus_mm: float = 20.0
    f_number: float = 2.0
    alpha: float = 0.5
    tgc_alpha: float = 0.5
    tgc_db: tuple[float, ...] = (0.0,) * 8
    noise_db: float = -60.0
    standoff_mm: float = 0.0
    skin: bool = True
    vessel: bool = False
    gain_db: float = 0.0
    dynamic_range_db: float = 55.0
    grey_map: float = 2.0
    seed: int = 0


@dataclass(frozen=True)
class RFFrame:
    """A rendered frame and its ground truth.

    Attributes
    ----------
    image : (H, W) uint8
    rows : (W,) float, surface row per column (nan: no bone)
    mask : (H, W) bool, 1.5 mm band centred on the surface
    spacing : (dx, dy) m
    echo : float, mean reflection law over the bone's columns (1 at normal incidence)
    settings : RFSettings
    """

    image: NDArray[np.uint8]
    rows: NDArray[np.float64]
    mask: NDArray[np.bool_]
    spacing: tuple[float, float]
    echo: float
    settings: RFSettings


def _surface(s: RFSettings, x: NDArray[np.float64], rng: np.random.Generator
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Surface depth and local slope angle (deg) at ``x`` (mm, from the image centre)."""
    step = 0.02
    grid = np.arange(-0.5 * s.width_mm - 2.0, 0.5 * s.width_mm + 2.0, step)
    rough = ndi.gaussian_filter1d(rng.normal(size=grid.size), 1.0 / step)
    rough *= s.roughness_mm / max(float(rough.std()), 1e-12)
    mean = (s.bone_depth_mm + math.tan(math.radians(s.in_plane_deg)) * grid
            + 0.5 * s.curvature_per_mm * grid**2)
    depth = mean + rough
    slope = np.degrees(np.arctan(np.gradient(depth, step)))
    return np.interp(x, grid, depth), np.interp(x, grid, slope)


def _lateral(dx: NDArray[np.float64], z: NDArray[np.float64], s: RFSettings, lam: float
             ) -> NDArray[np.float64]:
    """Two-way lateral amplitude of a scatterer ``dx`` off the line at depth ``z``.

    The transmit beam carries the same energy at every depth (``integral p^2 dx``): its
    peak scales as ``sqrt(w_focus / w_tx)``, brighter in the focal zone.
    """
    zz = np.maximum(z, 0.5)
    d = s.aperture_mm
    w_min = 0.5 * lam * s.f_number
    w_tx = 0.5 * np.sqrt((lam * zz / d) ** 2 + (d * np.abs(zz - s.focus_mm) / s.focus_mm) ** 2)
    w_tx = np.maximum(w_tx, w_min)
    w_focus = max(0.5 * lam * s.focus_mm / d, w_min)
    w_rx = lam * s.f_number
    return np.sqrt(w_focus / w_tx) * np.sinc(dx / w_tx) * np.sinc(dx / w_rx)


def _pulse(f_mhz: float, sigma_f: float) -> NDArray[np.float64]:
    """Real RF pulse (Gaussian window of spectral sigma ``sigma_f``), samples at FS."""
    sigma_t = 1.0 / (2.0 * math.pi * sigma_f)  # us
    t = np.arange(-4.0 * sigma_t, 4.0 * sigma_t + 1e-9, 1.0 / FS_MHZ)
    return np.exp(-0.5 * (t / sigma_t) ** 2) * np.cos(2.0 * math.pi * f_mhz * t)


def render(s: RFSettings) -> RFFrame:
    """Render one phantom (a pure function of ``s``)."""
    rng = np.random.default_rng(s.seed)
    lam = C_MM_US / s.frequency_mhz
    dz = C_MM_US / (2.0 * FS_MHZ)  # mm per RF sample (round trip)
    n_s = int(math.ceil(s.depth_mm / dz)) + 1
    z_s = np.arange(n_s) * dz
    lines = np.arange(-0.5 * s.width_mm + 0.5 * s.pitch_mm, 0.5 * s.width_mm, s.pitch_mm)
    n_l = lines.size
    # --- tissue scatterers
    area = s.width_mm * s.depth_mm
    n_sc = int(rng.poisson(s.density * area))
    xs = rng.uniform(-0.5 * s.width_mm, 0.5 * s.width_mm, n_sc)
    zs = rng.uniform(0.0, s.depth_mm, n_sc)
    amp = rng.normal(size=n_sc)
    surf_s, _ = _surface(s, xs, np.random.default_rng(s.seed + 1))
    lo = (s.bone_extent[0] - 0.5) * s.width_mm
    hi = (s.bone_extent[1] - 0.5) * s.width_mm
    on_bone = (xs >= lo) & (xs <= hi)
    ech = np.ones(n_sc)
    ech[zs < s.standoff_mm] = 0.0
    top = s.standoff_mm
    if s.skin:
        skin_t = float(rng.uniform(1.0, 2.0))
        ech[(zs >= top) & (zs < top + skin_t)] = 2.5
        top += skin_t
    fibre = math.radians(float(rng.uniform(-15.0, 15.0)))
    muscle = zs >= top
    ech[muscle] *= 1.0 + 0.3 * np.sin(
        2 * math.pi * (zs[muscle] * math.cos(fibre) + xs[muscle] * math.sin(fibre)) / 1.6
    )
    if s.vessel:
        r_v = float(rng.uniform(1.2, 2.5))
        zc = float(rng.uniform(top + r_v + 0.5, max(top + r_v + 0.6, s.bone_depth_mm - r_v - 2.0)))
        xc = float(rng.uniform(-0.3, 0.3)) * s.width_mm
        rr = np.hypot(xs - xc, zs - zc)
        ech[rr < r_v] = 0.0
        ech[(rr >= r_v) & (rr < r_v + 0.35)] *= 3.0
        behind = (zs > zc) & (np.abs(xs - xc) < r_v)
        ech[behind] *= 10 ** (float(rng.uniform(2.0, 4.0)) / 20.0)
    shadow = on_bone & (zs > surf_s + 0.1)
    ech[shadow] *= s.transmission
    amp = amp * ech
    # --- bone surface points
    step = 0.02
    xb = np.arange(lo, hi, step)
    zb, slope = _surface(s, xb, np.random.default_rng(s.seed + 1))
    theta = np.radians(np.hypot(slope, s.out_of_plane_deg))
    law = (1.0 - s.diffuse) * np.exp(-((np.degrees(theta) / s.specular_deg) ** 2)) + (
        s.diffuse * np.cos(theta) ** s.diffuse_power
    )
    keep = (zb > s.standoff_mm + 0.5) & (zb < s.depth_mm - 0.5)
    xb, zb, law = xb[keep], zb[keep], law[keep]
    # tissue envelope level (rms of the summed RF of unit scatterers) near the bone: the
    # two-way beam's energy integral times the density, for the contrast's reference
    z_ref = s.bone_depth_mm
    xq = np.linspace(-4.0, 4.0, 801)
    beam_e = float(np.sum(_lateral(xq, np.full_like(xq, z_ref), s, lam) ** 2) * (xq[1] - xq[0]))
    sigma_f = s.bandwidth * s.frequency_mhz / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    sigma_z = C_MM_US / (4.0 * math.pi * sigma_f)  # pulse envelope sigma in depth, mm
    pulse_e = math.sqrt(math.pi) * sigma_z  # integral of the squared envelope
    tissue_rms = math.sqrt(s.density * beam_e * pulse_e)
    w_ref = min(float(np.sum(_lateral(xq, np.full_like(xq, z_ref), s, lam)) * (xq[1] - xq[0])),
                4.0)
    scale = tissue_rms * 10 ** (s.contrast_db / 20.0) / max(w_ref, 1e-6)
    all_x = np.concatenate([xs, xb])
    all_z = np.concatenate([zs, zb])
    all_a = np.concatenate([amp, scale * law * step])
    # --- impulses per line (scatterers within the beam's reach)
    reach = 6.0 * max(lam * s.f_number, 0.5)
    rf = np.zeros((n_l, n_s))
    order = np.argsort(all_x)
    ax, az, aa = all_x[order], all_z[order], all_a[order]
    for li, xl in enumerate(lines):
        a0, a1 = np.searchsorted(ax, [xl - reach, xl + reach])
        if a1 <= a0:
            continue
        w = aa[a0:a1] * _lateral(ax[a0:a1] - xl, az[a0:a1], s, lam)
        pos = az[a0:a1] / dz
        i0 = np.floor(pos).astype(int)
        fr = pos - i0
        ok = (i0 >= 0) & (i0 + 1 < n_s)
        rf[li] += np.bincount(i0[ok], w[ok] * (1.0 - fr[ok]), minlength=n_s)
        rf[li] += np.bincount(i0[ok] + 1, w[ok] * fr[ok], minlength=n_s)
    # --- pulse by depth band: centre frequency falls with depth (attenuation)
    edges = np.linspace(0.0, s.depth_mm, BANDS + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    out = np.zeros_like(rf)
    weight = np.zeros(n_s)
    for zc_b in centres:
        shift = 2.0 * math.log(10.0) / 20.0 * s.alpha * (zc_b / 10.0) * sigma_f**2
        f_b = max(s.frequency_mhz - shift, 0.4 * s.frequency_mhz)
        p = _pulse(f_b, sigma_f)
        band = fftconvolve(rf, p[None, :], mode="same", axes=1)
        tri = np.clip(1.0 - np.abs(z_s - zc_b) / (edges[1] - edges[0]), 0.0, None)
        out += band * tri[None, :]
        weight += tri
    rf = out / np.maximum(weight, 1e-9)[None, :]
    # --- attenuation, thermal noise, TGC
    att = 10 ** (-2.0 * s.alpha * s.frequency_mhz * (z_s / 10.0) / 20.0)
    rf *= att[None, :]
    # thermal noise in the receive band (the pulse's spectrum), RF rms over the tissue's
    p0 = _pulse(s.frequency_mhz, sigma_f)
    noise = fftconvolve(rng.normal(size=rf.shape), (p0 / np.sqrt(np.sum(p0**2)))[None, :],
                        mode="same", axes=1)
    rf += tissue_rms / math.sqrt(2.0) * 10 ** (s.noise_db / 20.0) * noise
    tgc_db = 2.0 * s.tgc_alpha * s.frequency_mhz * (z_s / 10.0) + np.interp(
        z_s, np.linspace(0.0, s.depth_mm, len(s.tgc_db)), np.asarray(s.tgc_db, dtype=float)
    )
    rf *= (10 ** (tgc_db / 20.0))[None, :]
    pad = 512  # the FFT's Hilbert transform is circular: keep the deep noise off the top
    env = np.abs(hilbert(np.pad(rf, ((0, 0), (pad, pad))), axis=1))[:, pad:-pad]
    # --- display: log compression, grey map, scan conversion
    ref = tissue_rms * 10 ** (18.0 / 20.0)  # tissue ~18 dB under white at 0 dB gain
    db = 20.0 * np.log10(np.maximum(env, 1e-12) / ref) + s.gain_db
    g = np.clip((db + s.dynamic_range_db) / s.dynamic_range_db, 0.0, 1.0)
    if s.grey_map > 0:
        k = s.grey_map
        g = (1.0 / (1.0 + np.exp(-k * (g - 0.5))) - 1.0 / (1.0 + math.exp(0.5 * k))) / (
            1.0 / (1.0 + math.exp(-0.5 * k)) - 1.0 / (1.0 + math.exp(0.5 * k))
        )
    dxo, dyo = s.spacing_mm
    h, w = int(round(s.depth_mm / dyo)), int(round(s.width_mm / dxo))
    # axial: average the samples inside each output row, then interpolate across lines
    per = max(int(round(dyo / dz)), 1)
    zo = (np.arange(h) + 0.5) * dyo
    csum = np.cumsum(np.pad(g, ((0, 0), (1, 0))), axis=1)
    i_lo = np.clip(np.rint(zo / dz - 0.5 * per).astype(int), 0, n_s - 1)
    i_hi = np.clip(i_lo + per, 1, n_s)
    rows_g = (csum[:, i_hi] - csum[:, i_lo]) / (i_hi - i_lo)[None, :]  # (L, h)
    xo = (np.arange(w) + 0.5) * dxo - 0.5 * s.width_mm
    img = np.empty((h, w))
    for r in range(h):
        img[r] = np.interp(xo, lines, rows_g[:, r])
    image = np.rint(255.0 * np.clip(img, 0.0, 1.0)).astype(np.uint8)
    # --- ground truth on the output grid
    surf_o, slope_o = _surface(s, xo, np.random.default_rng(s.seed + 1))
    has = (xo >= lo) & (xo <= hi) & (surf_o > s.standoff_mm + 1.0) & (surf_o < s.depth_mm - 1.0)
    rows = np.where(has, surf_o / dyo - 0.5, np.nan)  # pixel-centre rows
    rr = ((np.arange(h) + 0.5) * dyo)[:, None]
    mask = has[None, :] & (np.abs(rr - surf_o[None, :]) <= 0.75)
    th = np.radians(np.hypot(slope_o[has], s.out_of_plane_deg))
    law_o = (1.0 - s.diffuse) * np.exp(-((np.degrees(th) / s.specular_deg) ** 2)) + (
        s.diffuse * np.cos(th) ** s.diffuse_power
    )
    echo = float(np.mean(law_o)) if has.any() else math.nan
    return RFFrame(image, rows, mask, (dxo * 1e-3, dyo * 1e-3), echo, s)


def render_set(n: int, seed: int, **fixed: object) -> list[RFFrame]:
    """``n`` phantoms with randomised anatomy and imaging; ``fixed`` settings override.

    Randomised per phantom: bone depth 8-28 mm, slope-free curvature, extent, roughness
    0.03-0.25 mm, reflection law, contrast 12-30 dB, transmission 0.5-5 %, density 5-30 per
    mm^2, 5-12 MHz, bandwidth 0.5-0.9, aperture, focus, F-number, attenuation 0.3-0.8 and
    its TGC compensation (+-0.1 off it), TGC sliders +-4 dB, noise -70 to -45 dB, gel standoff (p 0.3, 1-4 mm), skin
    (p 0.7), a vessel (p 0.4), gain -6..6 dB, dynamic range 40-70 dB, grey map 0-5.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = float(rng.uniform(0.0, 0.2))
        base: dict[str, object] = {
            "bone_depth_mm": float(rng.uniform(8.0, 28.0)),
            "curvature_per_mm": float(rng.uniform(-0.006, 0.008)),
            "bone_extent": (a, float(rng.uniform(0.8, 1.0))),
            "roughness_mm": float(rng.uniform(0.03, 0.25)),
            "specular_deg": float(rng.uniform(4.0, 12.0)),
            "diffuse": float(rng.uniform(0.05, 0.3)),
            "diffuse_power": float(rng.uniform(2.0, 8.0)),
            "contrast_db": float(rng.uniform(12.0, 30.0)),
            "transmission": float(10 ** rng.uniform(-2.3, -1.3)),
            "density": float(rng.uniform(5.0, 30.0)),
            "frequency_mhz": float(rng.uniform(5.0, 12.0)),
            "bandwidth": float(rng.uniform(0.5, 0.9)),
            "aperture_mm": float(rng.uniform(10.0, 20.0)),
            "focus_mm": float(rng.uniform(10.0, 30.0)),
            "f_number": float(rng.uniform(1.5, 3.0)),
            "alpha": (alpha := float(rng.uniform(0.3, 0.8))),
            "tgc_alpha": alpha + float(rng.uniform(-0.1, 0.1)),  # an operator's setting
            "tgc_db": tuple(float(v) for v in rng.uniform(-4.0, 4.0, 8)),
            "noise_db": float(rng.uniform(-70.0, -45.0)),
            "standoff_mm": float(rng.uniform(1.0, 4.0)) if rng.random() < 0.3 else 0.0,
            "skin": bool(rng.random() < 0.7),
            "vessel": bool(rng.random() < 0.4),
            "gain_db": float(rng.uniform(-6.0, 6.0)),
            "dynamic_range_db": float(rng.uniform(40.0, 70.0)),
            "grey_map": float(rng.uniform(0.0, 5.0)),
            "seed": int(seed * 1000 + i),
        }
        base.update(fixed)
        out.append(render(RFSettings(**base)))  # type: ignore[arg-type]
    return out
