"""Point-spread function of the pulse-echo system.

The two-way (pulse-echo) impulse response is separable into

* an **axial** Gabor pulse ``g(z) cos(2 k z)``, ``g(z) = exp(-z^2 / (2 sigma_z^2))``,
  ``k = 2 pi f0 / c``, with a Gaussian spectrum whose -6 dB width is
  ``B f0`` (``B`` the fractional bandwidth): ``sigma_f = B f0 / (2 sqrt(2 ln 2))``,
  ``sigma_t = 1 / (2 pi sigma_f)``, ``sigma_z = c sigma_t / 2`` (depth = c t / 2);
* a **lateral** Gaussian beam profile whose width grows away from the transmit focus,
  combined with a dynamically focused receive aperture;
* an **elevational** profile, modelled geometrically by the elevation sub-rays of
  :class:`~usacq.sim.bmode.probe.BeamSet`.

The simulator works on the complex envelope (baseband, demodulated at ``f0``): a
scatterer of complex amplitude ``a`` at depth ``z_a`` contributes ``a g(z - z_a)``,
and ``|.|`` of the sum is exactly the Hilbert envelope of the RF signal
``Re{sum_a a g(z - z_a) exp(2 i k (z - z_a))}`` (both are the analytic signal).
:func:`rf_line` and :func:`hilbert_envelope` are that textbook RF chain; the tests use
them to check the fast path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Pulse",
    "hilbert_envelope",
    "lateral_kernels",
    "lateral_sigma",
    "rf_line",
]

_FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class Pulse:
    """Gaussian-envelope (Gabor) pulse-echo waveform.

    Attributes
    ----------
    frequency : float, Hz
        Centre frequency ``f0``.
    fractional_bandwidth : float
        -6 dB pulse-echo bandwidth over ``f0``, in (0, 2).
    speed_of_sound : float, m/s
    """

    frequency: float
    fractional_bandwidth: float = 0.6
    speed_of_sound: float = 1540.0

    def __post_init__(self) -> None:
        f, b, c = (
            float(self.frequency),
            float(self.fractional_bandwidth),
            float(self.speed_of_sound),
        )
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"frequency: expected > 0 Hz, got {self.frequency!r}")
        if not (0 < b < 2):
            raise ValueError(
                f"fractional_bandwidth: expected in (0, 2), got {self.fractional_bandwidth!r}"
            )
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"speed_of_sound: expected > 0 m/s, got {self.speed_of_sound!r}")
        object.__setattr__(self, "frequency", f)
        object.__setattr__(self, "fractional_bandwidth", b)
        object.__setattr__(self, "speed_of_sound", c)

    @property
    def wavelength(self) -> float:
        """``c / f0``, m."""
        return self.speed_of_sound / self.frequency

    @property
    def wavenumber(self) -> float:
        """``k = 2 pi f0 / c``, rad/m."""
        return 2.0 * math.pi / self.wavelength

    @property
    def sigma_z(self) -> float:
        """Standard deviation of the envelope along depth, m."""
        sigma_f = self.fractional_bandwidth * self.frequency / _FWHM
        return self.speed_of_sound / (2.0 * 2.0 * math.pi * sigma_f)

    def envelope_kernel(self, spacing: float) -> NDArray[np.float64]:
        """Samples of ``g(z)`` at ``spacing`` over +-3.5 sigma, peak 1, (2m + 1,)."""
        m = max(1, int(math.ceil(3.5 * self.sigma_z / spacing)))
        z = spacing * np.arange(-m, m + 1)
        return np.exp(-0.5 * (z / self.sigma_z) ** 2)

    def rf(self, z: ArrayLike) -> NDArray[np.float64]:
        """The RF pulse ``g(z) cos(2 k z)`` at depths ``z`` (m) from its centre."""
        zz = np.asarray(z, dtype=np.float64)
        return np.exp(-0.5 * (zz / self.sigma_z) ** 2) * np.cos(2.0 * self.wavenumber * zz)


def rf_line(
    pulse: Pulse, depths: ArrayLike, amplitudes: ArrayLike, spacing: float, samples: int
) -> NDArray[np.float64]:
    """RF A-line of point scatterers (the reference chain, slow and exact).

    Parameters
    ----------
    pulse : Pulse
    depths : (n,) array_like, m
        Scatterer depths.
    amplitudes : (n,) array_like, complex
        ``a = |a| exp(i phi)``: a scatterer of amplitude ``|a|`` whose echo carries
        the extra phase ``phi`` (sub-resolution position).
    spacing : float, m
        RF sample spacing (at least 4 samples per ``lambda / 2``).
    samples : int
        Sample ``n`` lies at depth ``(n + 0.5) spacing``.

    Returns
    -------
    (samples,) float
        ``sum_a Re{a g(z - z_a) exp(2 i k (z - z_a))}``.
    """
    z = (np.arange(samples) + 0.5) * spacing
    zs = np.asarray(depths, dtype=np.float64)
    a = np.asarray(amplitudes, dtype=np.complex128)
    dz = z[:, None] - zs[None, :]
    g = np.exp(-0.5 * (dz / pulse.sigma_z) ** 2)
    return np.real(g * np.exp(2j * pulse.wavenumber * dz) * a[None, :]).sum(axis=1)


def hilbert_envelope(rf: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """``|hilbert(rf)|`` (``scipy.signal.hilbert``) along ``axis``."""
    return np.abs(scipy.signal.hilbert(np.asarray(rf, dtype=np.float64), axis=axis))


def lateral_sigma(
    depth: ArrayLike,
    wavelength: float,
    transmit_focus: float,
    transmit_f_number: float,
    receive_f_number: float,
    max_receive_aperture: float,
    min_receive_aperture: float,
) -> NDArray[np.float64]:
    """Two-way lateral beam width (standard deviation of the amplitude profile), m.

    Transmit: a fixed focus ``F`` with aperture ``D_t = F / F#_t``; near the focus the
    width is diffraction limited, ``s_t0 = lambda F#_t / FWHM``; away from it the
    converging/diverging cone dominates, ``s_t = sqrt(s_t0^2 + (|z - F| / (4 F#_t))^2)``
    (the cone half-width ``|z - F| / (2 F#_t)`` covers +-2 s).
    Receive: dynamic focusing with constant ``F#_r`` while the aperture
    ``D_r = z / F#_r`` fits between ``min_receive_aperture`` and ``max_receive_aperture``:
    ``s_r = lambda z / (D_r FWHM)``.  Pulse-echo: ``1/s^2 = 1/s_t^2 + 1/s_r^2``
    (product of the two Gaussian profiles).

    Parameters
    ----------
    depth : array_like, m
    wavelength, transmit_focus : float, m
    transmit_f_number, receive_f_number : float
    max_receive_aperture, min_receive_aperture : float, m
    """
    z = np.maximum(np.asarray(depth, dtype=np.float64), 1e-6)
    st0 = wavelength * transmit_f_number / _FWHM
    st = np.sqrt(st0**2 + (np.abs(z - transmit_focus) / (4.0 * transmit_f_number)) ** 2)
    d_r = np.clip(z / receive_f_number, min_receive_aperture, max_receive_aperture)
    sr = wavelength * z / (d_r * _FWHM)
    return 1.0 / np.sqrt(1.0 / st**2 + 1.0 / sr**2)


def lateral_kernels(sigma_lines: ArrayLike, max_half_width: int = 12) -> NDArray[np.float64]:
    """Unit-sum sampled Gaussians, one per depth sample.

    Parameters
    ----------
    sigma_lines : (n,) array_like
        Lateral standard deviation in units of the line spacing at each depth.
    max_half_width : int
        Kernels are truncated at ``min(ceil(3 sigma), max_half_width)`` taps each side.

    Returns
    -------
    (n, 2 m + 1) float
        Row ``i`` is the kernel at depth sample ``i`` (sums to 1).
    """
    s = np.maximum(np.asarray(sigma_lines, dtype=np.float64), 0.3)
    m = int(min(max_half_width, max(1, math.ceil(3.0 * float(s.max())))))
    k = np.arange(-m, m + 1)
    w = np.exp(-0.5 * (k[None, :] / s[:, None]) ** 2)
    return w / w.sum(axis=1, keepdims=True)
