"""Tissue-fixed random scatterers.

Diffuse scattering (speckle) comes from many sub-resolution scatterers.  The simulator
represents the scatterers inside a small cubic cell of tissue (side ``cell``, a fraction
of the resolution cell) by one circular complex Gaussian amplitude, drawn once per
cell: the cell's integer coordinates ``(i, j, k) = floor(p / cell)`` in the *rest*
frame of the tissue are hashed to an index into a seeded table of complex Gaussians.
Nothing is stored per cell, the field is unbounded, and because the cells are fixed in
the tissue:

* the same tissue gives the same echo in every frame (a sweep is consistent: speckle
  moves with the tissue and decorrelates as the beam leaves the tissue it saw);
* two seeds give independent tissues.

Summed by the point-spread function, these amplitudes give a circular complex
Gaussian echo, whose envelope is Rayleigh distributed (fully developed speckle,
Goodman 1975; Burckhardt 1978; Wagner et al. 1983: envelope SNR
``mean / sd = sqrt(pi / (4 - pi)) = 1.91``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["ScattererField"]

_P1 = np.uint32(0x8DA6B343)
_P2 = np.uint32(0xD8163841)
_P3 = np.uint32(0xCB1AB31F)
_M1 = np.uint32(0x7FEB352D)
_M2 = np.uint32(0x846CA68B)
_S16, _S15 = np.uint32(16), np.uint32(15)


def _mix(
    ix: NDArray[np.int32], iy: NDArray[np.int32], iz: NDArray[np.int32], salt: np.uint32
) -> NDArray[np.uint32]:
    """32-bit hash of integer cell coordinates (``lowbias32`` finaliser)."""
    h = ix.view(np.uint32) * _P1
    h ^= iy.view(np.uint32) * _P2
    h ^= iz.view(np.uint32) * _P3
    h ^= salt
    h ^= h >> _S16
    h *= _M1
    h ^= h >> _S15
    h *= _M2
    h ^= h >> _S16
    return h


class ScattererField:
    """Hashed complex Gaussian scatterer amplitudes, fixed in tissue coordinates.

    Parameters
    ----------
    seed : int
        Seeds the table and the hash salt.
    cell : float, m
        Side of the cubic cells.
    table_bits : int
        The table holds ``2 ** table_bits`` complex64 values (unit mean power).
    """

    def __init__(self, seed: int, cell: float, table_bits: int = 18) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        c = float(cell)
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"cell: expected > 0 m, got {cell!r}")
        if not 8 <= int(table_bits) <= 24:
            raise ValueError(f"table_bits: expected 8 .. 24, got {table_bits!r}")
        rng = np.random.default_rng(int(seed))
        n = 1 << int(table_bits)
        g = rng.standard_normal((2, n), dtype=np.float32) * np.float32(math.sqrt(0.5))
        self.table = (g[0] + 1j * g[1]).astype(np.complex64)
        self.table.setflags(write=False)
        self.cell = c
        self._inv = 1.0 / c
        self._mask = np.uint32(n - 1)
        self._salt = int(rng.integers(0, 2**32))

    def _salted(self, salt: int) -> np.uint32:
        return np.uint32((self._salt + 0x9E3779B9 * int(salt)) & 0xFFFFFFFF)

    def sample(self, points: NDArray[np.float64], salt: int = 0) -> NDArray[np.complex64]:
        """Amplitudes of the cells containing ``points``.

        Parameters
        ----------
        points : (..., 3) float, m
            Rest-frame tissue coordinates.
        salt : int
            Selects an independent field (e.g. for a bone surface) over the same cells.

        Returns
        -------
        (...) complex64
        """
        p = np.asarray(points, dtype=np.float64)
        q = np.floor(p * self._inv).astype(np.int32)
        h = _mix(q[..., 0], q[..., 1], q[..., 2], self._salted(salt))
        return self.table[h & self._mask]

    def sample_lines(
        self,
        origins: NDArray[np.float64],
        directions: NDArray[np.float64],
        depths: NDArray[np.float32] | NDArray[np.float64],
    ) -> NDArray[np.complex64]:
        """Amplitudes along straight lines, ``origins[l] + depths[i, l] directions[l]``.

        The same cells as :meth:`sample` (up to float32 rounding at cell faces), without
        forming the (n, L, 3) points.

        Parameters
        ----------
        origins, directions : (L, 3) float, m
        depths : (n, L) float, m

        Returns
        -------
        (n, L) complex64
        """
        o = np.asarray(origins, dtype=np.float64)
        ref = np.floor(o.mean(axis=0) * self._inv)  # reference cell, keeps float32 small
        rel = (o * self._inv - ref).astype(np.float32)  # (L, 3), in cells
        dd = (np.asarray(directions, dtype=np.float64) * self._inv).astype(np.float32)
        s = np.asarray(depths, dtype=np.float32)
        # cells counted from ref - 2^20 are positive, so truncation is floor
        shift = np.float32(2**20)
        q = []
        for k in range(3):
            x = s * dd[:, k]
            x += rel[:, k] + shift
            q.append(x.astype(np.int32) + np.int32(ref[k] - 2**20))
        h = _mix(q[0], q[1], q[2], self._salted(0))
        return self.table[h & self._mask]

    def smooth(self, points: NDArray[np.float64], fields: int = 1) -> NDArray[np.float64]:
        """Smooth real Gaussian fields (unit variance, correlation length ~ ``cell``).

        Trilinear interpolation of unit-variance table values hashed at the cell corners.

        Parameters
        ----------
        points : (..., 3) float, m
        fields : int
            Number of independent fields.

        Returns
        -------
        (..., fields) float
        """
        p = np.asarray(points, dtype=np.float64) * self._inv - 0.5
        base = np.floor(p)
        f = p - base
        q = base.astype(np.int32)
        salted = self._salted(1)
        step = np.uint32(0x3C6EF372)
        out = np.zeros((*p.shape[:-1], fields))
        for dx in (0, 1):
            wx = f[..., 0] if dx else 1.0 - f[..., 0]
            for dy in (0, 1):
                wy = f[..., 1] if dy else 1.0 - f[..., 1]
                for dz in (0, 1):
                    wz = f[..., 2] if dz else 1.0 - f[..., 2]
                    h = _mix(q[..., 0] + dx, q[..., 1] + dy, q[..., 2] + dz, salted)
                    w = wx * wy * wz
                    for k in range(fields):
                        out[..., k] += w * self.table[(h + step * np.uint32(k)) & self._mask].real
        # corners are unit variance after x sqrt 2; trilinear weights lower the variance
        # by (2/3)^3 on average: rescale to unit variance
        return out * (math.sqrt(2.0) / (2.0 / 3.0) ** 1.5)
