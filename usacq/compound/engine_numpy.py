"""The CPU engine: per-pixel loops compiled with numba over numpy accumulators.

Every pixel of a frame is placed by the frame's affine map ``P`` (pixel ``(row, col)``
to a fractional voxel index ``P[:, 3] + row P[:, 1] + col P[:, 0]``) computed
incrementally, so no array of world coordinates is ever built: memory is the volume's
accumulators and the frame being read.  Neighbouring pixels mostly fall into the same voxel
(PNN) or the same cell of eight voxels (trilinear splatting): they are gathered in a run
whose sums are written once when the voxel or cell changes (for trilinear MEAN that
reads and writes each cell's eight voxels once per run of about five pixels instead of
once per pixel; speed in ``docs/results/compound.md``).  The arithmetic (float64, the same order of
operations, the same rounding) is the one :mod:`usacq.compound.engine_torch` does in
batches, so both engines give the same volume.

Accumulators (``(nx, ny, nz)`` float64 each; for trilinear MEAN the two halves of one
``(nx, ny, nz, 2)`` array, each voxel's value and weight side by side, from
:func:`new_accumulators`: the kernel is bound by memory, and a cell's eight voxels then lie
in half the cache lines):

* ``val``: sum of (weighted) values for MEAN, the running maximum for MAXIMUM (starts at
  ``-inf``), the latest value (PNN) or the latest frame's weighted sum (linear) for LATEST;
* ``wgt``: number of hits (PNN) or sum of trilinear weights (linear); for LATEST with
  linear splatting, the latest frame's weight sum;
* ``last``: (int64) the latest frame that touched the voxel (LATEST, linear only).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["MODE_CODES", "new_accumulators", "splat_frame"]

#: Compounding mode codes shared by both engines.
MODE_CODES = {"mean": 0, "max": 1, "latest": 2}

try:  # numba compiles the loops; without it they run as (slow) Python, still correct.
    from numba import njit
except ImportError:  # pragma: no cover - numba is a base dependency

    def njit(*args, **kwargs):  # type: ignore[no-untyped-def,no-redef]
        def wrap(f):  # type: ignore[no-untyped-def]
            return f

        return wrap(args[0]) if args and callable(args[0]) else wrap


@njit(cache=True, nogil=True)
def _pnn(img, mask, use_mask, p, mode, val, wgt):  # type: ignore[no-untyped-def]
    # Neighbouring pixels of a row mostly fall into the same voxel: they are gathered in
    # a run (sum, count, max or last value) that is written once when the voxel changes.
    h, w = img.shape
    n0, n1, n2 = val.shape
    fv = val.reshape(-1)
    fw = wgt.reshape(-1)
    for r in range(h):
        bx = p[0, 3] + r * p[0, 1]
        by = p[1, 3] + r * p[1, 1]
        bz = p[2, 3] + r * p[2, 1]
        cur = -1
        acc = 0.0
        cnt = 0.0
        for c in range(w + 1):
            lin = -1
            v = 0.0
            if c < w and (not use_mask or mask[r, c]):
                fx = bx + c * p[0, 0] + 0.5
                fy = by + c * p[1, 0] + 0.5
                fz = bz + c * p[2, 0] + 0.5
                if fx >= 0.0 and fy >= 0.0 and fz >= 0.0:
                    i = int(fx)
                    j = int(fy)
                    k = int(fz)
                    if i < n0 and j < n1 and k < n2:
                        lin = (i * n1 + j) * n2 + k
                        v = float(img[r, c])
            if lin != cur:
                if cur >= 0:
                    if mode == 0:
                        fv[cur] += acc
                    elif mode == 1:
                        if acc > fv[cur]:
                            fv[cur] = acc
                    else:
                        fv[cur] = acc
                    fw[cur] += cnt
                cur = lin
                cnt = 0.0
                acc = 0.0 if mode == 0 else -np.inf
            if lin >= 0:
                if mode == 0:
                    acc += v
                elif mode == 1:
                    if v > acc:
                        acc = v
                else:
                    acc = v
                cnt += 1.0


@njit(cache=True, nogil=True, inline="always")
def _put_cell(acc, ci, cj, ck, s0, s1, s2, s3, s4, s5, s6, s7, q0, q1, q2, q3, q4, q5, q6, q7):  # type: ignore[no-untyped-def]  # noqa: E501
    # The eight voxels of cell (ci, cj, ck) get a run's sums (s: weighted values, q:
    # weights).  ``acc`` holds each voxel's (value, weight) side by side: the 16 numbers
    # of a cell's eight voxels lie in 4 cache lines instead of 8 (the kernel is bound by
    # memory: about 1.3-1.5x faster than two separate arrays).  Corners outside the grid,
    # or that no pixel weighted, are left alone.
    g0, g1, g2, _ = acc.shape
    if ci >= 0 and ci + 1 < g0 and cj >= 0 and cj + 1 < g1 and ck >= 0 and ck + 1 < g2:
        acc[ci, cj, ck, 0] += s0
        acc[ci, cj, ck, 1] += q0
        acc[ci, cj, ck + 1, 0] += s1
        acc[ci, cj, ck + 1, 1] += q1
        acc[ci, cj + 1, ck, 0] += s2
        acc[ci, cj + 1, ck, 1] += q2
        acc[ci, cj + 1, ck + 1, 0] += s3
        acc[ci, cj + 1, ck + 1, 1] += q3
        acc[ci + 1, cj, ck, 0] += s4
        acc[ci + 1, cj, ck, 1] += q4
        acc[ci + 1, cj, ck + 1, 0] += s5
        acc[ci + 1, cj, ck + 1, 1] += q5
        acc[ci + 1, cj + 1, ck, 0] += s6
        acc[ci + 1, cj + 1, ck, 1] += q6
        acc[ci + 1, cj + 1, ck + 1, 0] += s7
        acc[ci + 1, cj + 1, ck + 1, 1] += q7
        return
    ss = (s0, s1, s2, s3, s4, s5, s6, s7)
    qq = (q0, q1, q2, q3, q4, q5, q6, q7)
    for q in range(8):
        i = ci + (q >> 2)
        j = cj + ((q >> 1) & 1)
        k = ck + (q & 1)
        if i < 0 or j < 0 or k < 0 or i >= g0 or j >= g1 or k >= g2:
            continue
        if qq[q] > 0.0:
            acc[i, j, k, 0] += ss[q]
            acc[i, j, k, 1] += qq[q]


@njit(cache=True, nogil=True)
def _linear_mean(img, mask, use_mask, p, acc):  # type: ignore[no-untyped-def]
    # Trilinear splatting for MEAN, in runs: consecutive pixels (row, then column order)
    # whose eight corners are the same cell (about five at 0.06 mm pixels into 0.3 mm
    # voxels) sum their corner weights and weighted values in registers, and the cell's
    # eight voxels are read and written once per run instead of once per pixel.  The sums
    # are those of adding the pixels one by one (``_linear``), up to the order of addition.
    # ``acc``: (nx, ny, nz, 2), each voxel's value and weight side by side.
    h, w = img.shape
    g0, g1, g2, _ = acc.shape
    ci = -2  # the open run's cell (-2: none)
    cj = -2
    ck = -2
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    q0 = q1 = q2 = q3 = q4 = q5 = q6 = q7 = 0.0
    dx = p[0, 0]
    dy = p[1, 0]
    dz = p[2, 0]
    for r in range(h):
        bx = p[0, 3] + r * p[0, 1]
        by = p[1, 3] + r * p[1, 1]
        bz = p[2, 3] + r * p[2, 1]
        for c in range(w):
            if use_mask and not mask[r, c]:
                continue
            fx = bx + c * dx
            fy = by + c * dy
            fz = bz + c * dz
            if fx <= -1.0 or fy <= -1.0 or fz <= -1.0 or fx >= g0 or fy >= g1 or fz >= g2:
                continue
            xf = np.floor(fx)
            yf = np.floor(fy)
            zf = np.floor(fz)
            i0 = int(xf)
            j0 = int(yf)
            k0 = int(zf)
            if i0 != ci or j0 != cj or k0 != ck:
                if ci > -2:
                    _put_cell(
                        acc, ci, cj, ck,
                        s0, s1, s2, s3, s4, s5, s6, s7, q0, q1, q2, q3, q4, q5, q6, q7,
                    )  # fmt: skip
                ci = i0
                cj = j0
                ck = k0
                s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
                q0 = q1 = q2 = q3 = q4 = q5 = q6 = q7 = 0.0
            ax = fx - xf
            ay = fy - yf
            az = fz - zf
            bx_ = 1.0 - ax
            by_ = 1.0 - ay
            bz_ = 1.0 - az
            w00 = bx_ * by_
            w01 = bx_ * ay
            w10 = ax * by_
            w11 = ax * ay
            v = float(img[r, c])
            t0 = w00 * bz_
            t1 = w00 * az
            t2 = w01 * bz_
            t3 = w01 * az
            t4 = w10 * bz_
            t5 = w10 * az
            t6 = w11 * bz_
            t7 = w11 * az
            q0 += t0
            q1 += t1
            q2 += t2
            q3 += t3
            q4 += t4
            q5 += t5
            q6 += t6
            q7 += t7
            s0 += t0 * v
            s1 += t1 * v
            s2 += t2 * v
            s3 += t3 * v
            s4 += t4 * v
            s5 += t5 * v
            s6 += t6 * v
            s7 += t7 * v
    if ci > -2:
        _put_cell(
            acc, ci, cj, ck,
            s0, s1, s2, s3, s4, s5, s6, s7, q0, q1, q2, q3, q4, q5, q6, q7,
        )  # fmt: skip


@njit(cache=True, nogil=True)
def _linear(img, mask, use_mask, p, mode, frame_id, val, wgt, last):  # type: ignore[no-untyped-def]
    # Trilinear splatting pixel by pixel, every mode (MAXIMUM and LATEST use it).
    h, w = img.shape
    n0, n1, n2 = val.shape
    for r in range(h):
        bx = p[0, 3] + r * p[0, 1]
        by = p[1, 3] + r * p[1, 1]
        bz = p[2, 3] + r * p[2, 1]
        for c in range(w):
            if use_mask and not mask[r, c]:
                continue
            fx = bx + c * p[0, 0]
            fy = by + c * p[1, 0]
            fz = bz + c * p[2, 0]
            if fx <= -1.0 or fy <= -1.0 or fz <= -1.0:
                continue
            if fx >= n0 or fy >= n1 or fz >= n2:
                continue
            i0 = int(np.floor(fx))
            j0 = int(np.floor(fy))
            k0 = int(np.floor(fz))
            ax = fx - i0
            ay = fy - j0
            az = fz - k0
            v = float(img[r, c])
            for di in range(2):
                i = i0 + di
                if i < 0 or i >= n0:
                    continue
                wx = ax if di == 1 else 1.0 - ax
                for dj in range(2):
                    j = j0 + dj
                    if j < 0 or j >= n1:
                        continue
                    wy = ay if dj == 1 else 1.0 - ay
                    for dk in range(2):
                        k = k0 + dk
                        if k < 0 or k >= n2:
                            continue
                        wz = az if dk == 1 else 1.0 - az
                        wt = wx * wy * wz
                        if wt <= 0.0:
                            continue
                        if mode == 0:
                            val[i, j, k] += wt * v
                        elif mode == 1:
                            if v > val[i, j, k]:
                                val[i, j, k] = v
                        else:
                            if last[i, j, k] != frame_id:
                                last[i, j, k] = frame_id
                                val[i, j, k] = 0.0
                                wgt[i, j, k] = 0.0
                            val[i, j, k] += wt * v
                        wgt[i, j, k] += wt


def new_accumulators(
    shape: tuple[int, int, int], method: str, mode: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64] | None]:
    """``(val, wgt, last)`` for :func:`splat_frame`, initialised for ``mode``.

    For trilinear MEAN, ``val`` and ``wgt`` are the two halves of one
    ``(nx, ny, nz, 2)`` array (each voxel's value and weight side by side, which the
    kernel needs to be fast: ``docs/results/compound.md``); otherwise two arrays.
    """
    if method == "linear" and mode == 0:
        acc = np.zeros((*shape, 2))
        return acc[..., 0], acc[..., 1], None
    val = np.full(shape, -np.inf if mode == 1 else 0.0)
    last = np.full(shape, -1, dtype=np.int64) if (method == "linear" and mode == 2) else None
    return val, np.zeros(shape), last


def _interleaved(val: NDArray[np.float64], wgt: NDArray[np.float64]) -> Any:
    """The ``(nx, ny, nz, 2)`` array whose halves ``val`` and ``wgt`` are, or ``None``."""
    base = val.base
    if (
        base is None
        or wgt.base is not base
        or base.shape != (*val.shape, 2)
        or base.dtype != np.float64
        or not base.flags.c_contiguous
        or val.ctypes.data != base.ctypes.data
        or wgt.ctypes.data != base.ctypes.data + base.itemsize
    ):
        return None
    return base


def splat_frame(
    image: NDArray[np.generic],
    mask: NDArray[np.bool_] | None,
    pixel2index: NDArray[np.float64],
    method: str,
    mode: int,
    frame_id: int,
    val: NDArray[np.float64],
    wgt: NDArray[np.float64],
    last: NDArray[np.int64] | None,
) -> None:
    """Add one frame to the accumulators (in place).

    Parameters
    ----------
    image : (H, W) array
    mask : (H, W) bool or None
        Pixels to use (None: all).
    pixel2index : (3, 4) float64
        Column 0: voxel-index step per column, 1: per row, 3: index of pixel (0, 0).
    method : {"pnn", "linear"}
    mode : int
        :data:`MODE_CODES` value.
    frame_id : int
        Increasing over the sweep (LATEST).
    val, wgt : (nx, ny, nz) float64
        From :func:`new_accumulators`: for trilinear MEAN the halves of one side-by-side
        array, which the run kernel needs; two separate arrays are splatted pixel by
        pixel (the same sums, slower).
    last : (nx, ny, nz) int64 or None
        Needed for LATEST with linear splatting.
    """
    m = mask if mask is not None else np.ones((1, 1), dtype=np.bool_)
    use = mask is not None
    p = np.ascontiguousarray(pixel2index, dtype=np.float64)
    img = np.ascontiguousarray(image)
    if method == "pnn":
        _pnn(img, m, use, p, mode, val, wgt)
    else:
        acc = _interleaved(val, wgt) if mode == 0 else None
        if acc is not None:
            _linear_mean(img, m, use, p, acc)
            return
        lst = last if last is not None else np.zeros((1, 1, 1), dtype=np.int64)
        _linear(img, m, use, p, mode, frame_id, val, wgt, lst)
