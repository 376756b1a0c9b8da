"""The torch engine: batches of frames, vectorised, on CUDA when present (CPU otherwise).

Does the arithmetic of :mod:`usacq.compound.engine_numpy` (float64, same order of
operations and rounding) on a batch of frames at once, so the two engines give the same
volume.  Memory: the accumulators on the device plus, per batch, the voxel indices and
weights of the batch's pixels (``batch x pixels x 8`` entries for linear splatting):
bounded by the batch size, never the whole sweep.  torch is imported here only, when
this engine is chosen.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["TorchAccumulator"]


class TorchAccumulator:
    """Accumulators on a torch device; :meth:`add_batch` splats frames, :meth:`result` returns.

    Parameters
    ----------
    shape : (3,) int
        Grid shape.
    method : {"pnn", "linear"}
    mode : int
        ``MODE_CODES`` value (0 mean, 1 max, 2 latest).
    mask : (H, W) bool or None
    device : str or None
        ``"cuda"`` when available, else ``"cpu"``, by default.
    """

    def __init__(
        self,
        shape: tuple[int, int, int],
        image_shape: tuple[int, int],
        method: str,
        mode: int,
        mask: NDArray[np.bool_] | None,
        device: str | None = None,
    ) -> None:
        import torch

        self.torch = torch
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.shape = tuple(int(v) for v in shape)
        self.n = int(np.prod(self.shape))
        self.method = method
        self.mode = mode
        f64 = torch.float64
        self.val = torch.full(
            (self.n,), -np.inf if mode == 1 else 0.0, dtype=f64, device=self.device
        )
        self.wgt = torch.zeros(self.n, dtype=f64, device=self.device)
        h, w = image_shape
        rows, cols = np.mgrid[0:h, 0:w]
        if mask is not None:
            keep = np.asarray(mask, dtype=bool).ravel()
        else:
            keep = np.ones(h * w, dtype=bool)
        self.keep = torch.as_tensor(np.nonzero(keep)[0], device=self.device)
        self.rows = torch.as_tensor(rows.ravel()[keep], dtype=f64, device=self.device)
        self.cols = torch.as_tensor(cols.ravel()[keep], dtype=f64, device=self.device)
        self.dims = torch.as_tensor(self.shape, dtype=torch.int64, device=self.device)

    def _coords(self, p: Any) -> Any:
        # (B, 3, npix): (p3 + r p1) + c p0, the numpy engine's order of operations.
        base = p[:, :, 3:4] + self.rows[None, None, :] * p[:, :, 1:2]
        return base + self.cols[None, None, :] * p[:, :, 0:1]

    def add_batch(
        self, images: NDArray[np.generic], pixel2index: NDArray[np.float64], frame_ids: Any
    ) -> None:
        """Splat ``(B, H, W)`` frames with their ``(B, 3, 4)`` pixel-to-index maps."""
        torch = self.torch
        b = images.shape[0]
        img = torch.as_tensor(np.ascontiguousarray(images).reshape(b, -1), device=self.device)
        v = img[:, self.keep].to(torch.float64)  # (B, npix)
        p = torch.as_tensor(np.asarray(pixel2index, dtype=np.float64), device=self.device)
        f = self._coords(p)  # (B, 3, npix)
        fid = torch.as_tensor(np.asarray(frame_ids, dtype=np.int64), device=self.device)
        if self.method == "pnn":
            g = f + 0.5
            ok = ((g >= 0) & (g < self.dims[None, :, None].to(g.dtype))).all(dim=1)
            idx = torch.floor(g).to(torch.int64)
            lin = (idx[:, 0] * self.shape[1] + idx[:, 1]) * self.shape[2] + idx[:, 2]
            lin = lin[ok]
            vals = v[ok]
            self._accumulate(lin, vals, torch.ones_like(vals), None)
            return
        i0f = torch.floor(f)
        a = f - i0f
        i0 = i0f.to(torch.int64)
        del f, i0f
        n1, n2 = self.shape[1], self.shape[2]
        base = (i0[:, 0] * n1 + i0[:, 1]) * n2 + i0[:, 2]
        dims = self.dims[None, :, None]
        ok_lo = (i0 >= 0) & (i0 < dims)  # corner offset 0 inside, per axis
        ok_hi = (i0 + 1 >= 0) & (i0 + 1 < dims)  # corner offset 1 inside
        w_lo, w_hi = 1.0 - a, a
        fb = fid[:, None].expand_as(base)
        latest = self.mode == 2
        parts: list[tuple[Any, Any, Any, Any]] = []
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    sel = (ok_hi if di else ok_lo)[:, 0]
                    sel = sel & (ok_hi if dj else ok_lo)[:, 1] & (ok_hi if dk else ok_lo)[:, 2]
                    wt = (
                        (w_hi if di else w_lo)[:, 0]
                        * (w_hi if dj else w_lo)[:, 1]
                        * (w_hi if dk else w_lo)[:, 2]
                    )
                    sel &= wt > 0.0
                    lin = base[sel] + (di * n1 * n2 + dj * n2 + dk)
                    if latest:
                        parts.append((lin, v[sel], wt[sel], fb[sel]))
                    else:
                        self._accumulate(lin, v[sel], wt[sel], None)
        if latest:
            self._accumulate(
                torch.cat([q[0] for q in parts]),
                torch.cat([q[1] for q in parts]),
                torch.cat([q[2] for q in parts]),
                torch.cat([q[3] for q in parts]),
            )

    def _accumulate(self, lin: Any, v: Any, wt: Any, fid: Any) -> None:
        torch = self.torch
        if lin.numel() == 0:
            return
        if self.mode == 0:
            self.val.index_add_(0, lin, wt * v if self.method == "linear" else v)
            self.wgt.index_add_(0, lin, wt)
        elif self.mode == 1:
            self.val.scatter_reduce_(0, lin, v, reduce="amax", include_self=True)
            self.wgt.index_add_(0, lin, wt)
        elif self.method == "pnn":
            # LATEST: the last pixel in sweep order (frame, then row, then column) wins.
            pos = torch.arange(lin.numel(), device=self.device)
            best = torch.full((self.n,), -1, dtype=torch.int64, device=self.device)
            best.scatter_reduce_(0, lin, pos, reduce="amax", include_self=True)
            win = best[lin] == pos
            self.val[lin[win]] = v[win]
            self.wgt.index_add_(0, lin, wt)
        else:
            # LATEST, linear: the weighted mean of the latest frame touching each voxel.
            latest = torch.full((self.n,), -1, dtype=torch.int64, device=self.device)
            latest.scatter_reduce_(0, lin, fid, reduce="amax", include_self=True)
            keep = latest[lin] == fid
            touched = torch.unique(lin)
            self.val[touched] = 0.0
            self.wgt[touched] = 0.0
            self.val.index_add_(0, lin[keep], wt[keep] * v[keep])
            self.wgt.index_add_(0, lin[keep], wt[keep])

    def result(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(val, wgt)`` as (nx, ny, nz) float64 numpy arrays."""
        return (
            self.val.reshape(self.shape).cpu().numpy(),
            self.wgt.reshape(self.shape).cpu().numpy(),
        )
