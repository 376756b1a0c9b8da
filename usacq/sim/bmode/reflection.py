"""Echo returned by a smooth-to-rough reflecting surface (bone, fascia) to the array.

A beam ray with unit direction ``b`` meets a surface at point ``P`` with unit normal
``n`` (oriented towards the probe, ``n . b < 0``); the incidence angle is ``alpha``,
``cos(alpha) = -n . b``.  The intensity returned into the receive aperture, as a
fraction of the energy reflected (``R``, the intensity reflection coefficient), is
split into a coherent (specular) and an incoherent (diffuse) part:

Roughness (Kirchhoff / Beckmann-Spizzichino): a surface with RMS height ``sigma_h``
reflects the coherent fraction ``C = exp(-(2 k sigma_h cos(alpha))^2)`` specularly
and scatters ``1 - C`` diffusely (``k = 2 pi f0 / c``).

Specular part: the mirror ray ``r = b - 2 (b . n) n`` from ``P`` lands on the plane of
the array (through the line's element ``E``, normal to the beam axis ``a_z``) at
``Q = P + tau r``, ``tau = -((P - E) . a_z) / (r . a_z)``; ``Delta = Q - E`` in the
array axes gives the in-plane (``a_x``, along the array) and elevational (``a_y``)
displacements, about ``2 d tan(alpha)`` each for a tilt ``alpha`` at depth ``d``.  The
echo is received if ``Q`` falls in the receive aperture: the active sub-aperture
``|Delta_x| <~ a_r(d)`` (half-width ``a_r = d / (2 F#)`` within the element limits)
in-plane, the element height ``|Delta_y| <~ h / 2`` out of plane.  Each aperture is a
Gaussian window of the same second moment (``s_a = a / sqrt(3)``); micro-facets with
RMS slope ``sigma_f`` spread the landing point by ``s_f = 2 tau tan(sigma_f)``; the
captured fraction of the spread spot is the Gaussian overlap

    A_j = s_a,j / sqrt(s_a,j^2 + s_f^2) * exp(-Delta_j^2 / (2 (s_a,j^2 + s_f^2)))

for ``j = x, y``, times the part of the spot that lands on the array at all
(``f_edge``, an erf of the distance to the array ends).  Because the elevational
aperture (4 mm for the linear probe) is much smaller than the in-plane one, an
out-of-plane tilt removes the specular echo fastest.

Diffuse part: the incoherent energy is scattered with a Lambertian (``cos``) law;
the aperture of area ``(2 a_r) h`` at distance ``rho = |P - E|`` subtends
``Omega = 2 a_r h / rho^2`` and receives ``cos(alpha) Omega / pi`` of it.

    I_spec / R = C A_x A_y f_edge,     I_diff / R = (1 - C) cos(alpha) Omega / pi.

Sources: Beckmann & Spizzichino, *The Scattering of Electromagnetic Waves from Rough
Surfaces* (1963) for ``C``; the mirror/aperture construction is geometric acoustics
(Snell's law of reflection) applied per ray as in ray-traced ultrasound simulators
(Burger et al., IEEE TMI 32(3), 2013, who use a Phong-like ``cos^n`` lobe instead);
Jiang et al. (2021) Sec. II for the observation that the bone echo is lost when the
reflected wave misses the probe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray

__all__ = ["ReceiveAperture", "SurfaceEcho", "intensity_reflection", "surface_echo"]


def intensity_reflection(z1: ArrayLike, z2: ArrayLike) -> NDArray[np.float64]:
    """Normal-incidence intensity reflection coefficient ``((Z2 - Z1) / (Z2 + Z1))^2``.

    Parameters
    ----------
    z1, z2 : float or array, Rayl (kg m^-2 s^-1)
    """
    a = np.asarray(z1, dtype=np.float64)
    b = np.asarray(z2, dtype=np.float64)
    return ((b - a) / (b + a)) ** 2


@dataclass(frozen=True)
class ReceiveAperture:
    """Receive aperture of the array at one scan line.

    Attributes
    ----------
    f_number : float
        Dynamic receive F-number (``D_r = d / F#``).
    min_width, max_width : float, m
        Limits of the in-plane receive aperture ``D_r``.
    height : float, m
        Elevational aperture (element height).
    array_length : float, m
        Length of the array (linear) or of its arc (convex).
    """

    f_number: float
    min_width: float
    max_width: float
    height: float
    array_length: float

    def half_width(self, depth: NDArray[np.float64]) -> NDArray[np.float64]:
        """In-plane receive half-aperture at ``depth`` (m), m."""
        return 0.5 * np.clip(np.asarray(depth) / self.f_number, self.min_width, self.max_width)


@dataclass(frozen=True, eq=False)
class SurfaceEcho:
    """Returned intensity fractions of surface hits (see the module notes).

    Attributes
    ----------
    specular, diffuse : (...) float
        ``I_spec / R`` and ``I_diff / R``.
    incidence : (...) float, rad
        Angle between the beam ray and the surface normal.
    displacement : (..., 2) float, m
        ``(Delta_x, Delta_y)`` of the mirror ray at the array (``nan`` where it does not
        come back towards the array).
    """

    specular: NDArray[np.float64]
    diffuse: NDArray[np.float64]
    incidence: NDArray[np.float64]
    displacement: NDArray[np.float64]


def surface_echo(
    points: ArrayLike,
    normals: ArrayLike,
    rays: ArrayLike,
    element: ArrayLike,
    axis_x: ArrayLike,
    axis_y: ArrayLike,
    axis_z: ArrayLike,
    element_position: ArrayLike,
    aperture: ReceiveAperture,
    wavenumber: float,
    roughness_rms: float,
    facet_slope: float,
) -> SurfaceEcho:
    """Specular and diffuse return of surface hits (all arrays broadcast together).

    Parameters
    ----------
    points : (..., 3) float, m
        Hit points ``P``.
    normals : (..., 3) float
        Unit surface normals (either orientation).
    rays : (..., 3) float
        Unit directions of the incident rays.
    element : (..., 3) float, m
        Element position ``E`` of each hit's scan line.
    axis_x, axis_y, axis_z : (..., 3) float
        Array direction, elevation direction and beam axis at ``E``.
    element_position : (...) float, m
        Position of ``E`` along the array, from its centre (for the array ends).
    aperture : ReceiveAperture
    wavenumber : float, rad/m
    roughness_rms : float, m
        ``sigma_h``.
    facet_slope : float, rad
        ``sigma_f``.
    """
    n = np.asarray(normals, dtype=np.float64)
    b = np.asarray(rays, dtype=np.float64)
    axis_x, axis_y, axis_z = (np.asarray(a, dtype=np.float64) for a in (axis_x, axis_y, axis_z))
    dot = np.einsum("...i,...i->...", n, b)
    n = np.where((dot > 0)[..., None], -n, n)
    cos_a = np.clip(np.abs(dot), 0.0, 1.0)
    r = b + 2.0 * cos_a[..., None] * n  # b - 2 (b . n) n with b . n = -cos_a
    pe = np.asarray(points, dtype=np.float64) - np.asarray(element, dtype=np.float64)
    depth = np.einsum("...i,...i->...", pe, axis_z)
    r_z = np.einsum("...i,...i->...", r, axis_z)
    back = r_z < -1e-9
    tau = np.where(back, -depth / np.where(back, r_z, -1.0), 0.0)
    q = pe + tau[..., None] * r
    dx = np.einsum("...i,...i->...", q, axis_x)
    dy = np.einsum("...i,...i->...", q, axis_y)
    a_half = aperture.half_width(np.maximum(depth, 0.0))
    sa_x2 = (a_half / math.sqrt(3.0)) ** 2
    sa_y2 = (0.5 * aperture.height / math.sqrt(3.0)) ** 2
    sf2 = (2.0 * tau * math.tan(facet_slope)) ** 2 + 1e-14
    acc_x = np.sqrt(sa_x2 / (sa_x2 + sf2)) * np.exp(-0.5 * dx * dx / (sa_x2 + sf2))
    acc_y = np.sqrt(sa_y2 / (sa_y2 + sf2)) * np.exp(-0.5 * dy * dy / (sa_y2 + sf2))
    xi = np.asarray(element_position, dtype=np.float64) + dx
    half_len = 0.5 * aperture.array_length
    sf = np.sqrt(2.0 * sf2)  # sqrt(2) x the spot's standard deviation
    f_edge = 0.5 * (
        scipy.special.erf((half_len - xi) / sf) + scipy.special.erf((half_len + xi) / sf)
    )
    coherent = np.exp(-((2.0 * wavenumber * roughness_rms * cos_a) ** 2))
    spec = np.where(back, coherent * acc_x * acc_y * np.clip(f_edge, 0.0, 1.0), 0.0)
    rho2 = np.maximum(np.einsum("...i,...i->...", pe, pe), 1e-8)
    omega = 2.0 * a_half * aperture.height / rho2
    diff = (1.0 - coherent) * cos_a * np.minimum(omega / math.pi, 1.0)
    disp = np.stack([np.where(back, dx, np.nan), np.where(back, dy, np.nan)], axis=-1)
    return SurfaceEcho(spec, diff, np.arccos(cos_a), disp)
