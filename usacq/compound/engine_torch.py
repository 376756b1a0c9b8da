"""The torch engine: batches of frames, vectorised, on CUDA when present (CPU otherwise).

Does the arithmetic of :mod:`usacq.compound.engine_numpy` (float64, same order of
operations and rounding) on a batch of frames at once, so the two engines give the same
volume.  A pixel's fractional voxel index is ``(p3 + row p1) + col p0``: the row term and
the column term are computed once per row and per column and added by broadcasting, as
the numpy engine adds them.  Pixels (or trilinear corners) outside the grid or the mask
go to one extra "dump" voxel past the end of the accumulators instead of being filtered
out, so a batch is a few dense operations.  Memory: the accumulators on the device plus,
per batch, the voxel indices and weights of the batch's pixels (``batch x pixels`` per
corner for linear splatting): bounded by the batch size, never the whole sweep.  torch is
imported here only, when this engine is chosen.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["TorchAccumulator", "torch_device"]


def torch_device(device: str | None = None) -> Any:
    """``device`` as a usable ``torch.device`` (default: ``cuda`` when present, else ``cpu``).

    Raises
    ------
    ValueError
        Not a device name, not a CPU or CUDA device (the engine's float64 arithmetic
        needs one), CUDA asked for but absent, no such CUDA device, or a device torch
        cannot allocate on; one line naming the device.
    """
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        d = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(
            f"device {device!r}: not a torch device (e.g. cpu, cuda, cuda:0)"
        ) from None
    if d.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r}: the torch engine runs on cpu or cuda")
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available to this torch")
        n = torch.cuda.device_count()
        if d.index is not None and d.index >= n:
            raise ValueError(f"device {device!r}: there are {n} CUDA device(s), 0 to {n - 1}")
    try:
        torch.zeros(1, device=d)
    except (RuntimeError, AssertionError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"device {device!r}: not usable ({first})") from None
    return d


class TorchAccumulator:
    """Accumulators on a torch device; :meth:`add_batch` splats frames, :meth:`result` returns.

    Parameters
    ----------
    shape : (3,) int
        Grid shape.
    image_shape : (H, W)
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
        self.device = torch_device(device)
        self.shape = tuple(int(v) for v in shape)
        self.n = int(np.prod(self.shape))
        self.method = method
        self.mode = mode
        f64 = torch.float64
        # One more voxel: the dump for everything outside the grid or the mask.
        self.val = torch.full(
            (self.n + 1,), -np.inf if mode == 1 else 0.0, dtype=f64, device=self.device
        )
        self.wgt = torch.zeros(self.n + 1, dtype=f64, device=self.device)
        h, w = image_shape
        self.h, self.w = h, w
        self.rows = torch.arange(h, dtype=f64, device=self.device)
        self.cols = torch.arange(w, dtype=f64, device=self.device)
        self.mask = (
            None
            if mask is None
            else torch.as_tensor(np.asarray(mask, dtype=bool).ravel(), device=self.device)
        )
        self.dims = [int(v) for v in self.shape]

    def _coords(self, p: Any, axis: int, offset: float) -> Any:
        """(B, H*W) fractional index along ``axis``: ``(p3 + r p1) + c p0 (+ offset)``."""
        row = p[:, axis, 3, None] + self.rows[None, :] * p[:, axis, 1, None]  # (B, H)
        col = self.cols[None, :] * p[:, axis, 0, None]  # (B, W)
        f = row[:, :, None] + col[:, None, :]
        if offset:
            f = f + offset
        return f.reshape(p.shape[0], -1)

    def add_batch(
        self, images: NDArray[np.generic], pixel2index: NDArray[np.float64], frame_ids: Any
    ) -> None:
        """Splat ``(B, H, W)`` frames with their ``(B, 3, 4)`` pixel-to-index maps."""
        torch = self.torch
        b = images.shape[0]
        img = torch.as_tensor(np.ascontiguousarray(images).reshape(b, -1), device=self.device)
        v = img.to(torch.float64)  # (B, HW)
        p = torch.as_tensor(np.asarray(pixel2index, dtype=np.float64), device=self.device)
        fid = torch.as_tensor(np.asarray(frame_ids, dtype=np.int64), device=self.device)
        keep = None if self.mask is None else self.mask[None, :].expand(b, -1)
        n1, n2 = self.dims[1], self.dims[2]
        if self.method == "pnn":
            lin = None
            ok = keep
            for axis, stride in ((0, n1 * n2), (1, n2), (2, 1)):
                g = self._coords(p, axis, 0.5)
                inside = (g >= 0) & (g < self.dims[axis])
                ok = inside if ok is None else ok & inside
                idx = torch.floor(g).to(torch.int64) * stride
                lin = idx if lin is None else lin + idx
                del g, inside, idx
            assert lin is not None and ok is not None
            lin = torch.where(ok, lin, self.n)
            self._accumulate(lin.reshape(-1), v.reshape(-1), ok.reshape(-1).to(v.dtype), None)
            return
        base = None
        frac = []
        lo_ok, hi_ok = [], []
        for axis, stride in ((0, n1 * n2), (1, n2), (2, 1)):
            f = self._coords(p, axis, 0.0)
            i0f = torch.floor(f)
            frac.append(f - i0f)
            i0 = i0f.to(torch.int64)
            lo_ok.append((i0 >= 0) & (i0 < self.dims[axis]))
            hi_ok.append((i0 + 1 >= 0) & (i0 + 1 < self.dims[axis]))
            base = i0 * stride if base is None else base + i0 * stride
            del f, i0f, i0
        assert base is not None
        fb = fid[:, None].expand_as(base)
        latest = self.mode == 2
        parts: list[tuple[Any, Any, Any, Any]] = []
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    sel = (hi_ok[0] if di else lo_ok[0]) & (hi_ok[1] if dj else lo_ok[1])
                    sel = sel & (hi_ok[2] if dk else lo_ok[2])
                    if keep is not None:
                        sel = sel & keep
                    wt = (
                        (frac[0] if di else 1.0 - frac[0])
                        * (frac[1] if dj else 1.0 - frac[1])
                        * (frac[2] if dk else 1.0 - frac[2])
                    )
                    sel = sel & (wt > 0.0)
                    lin = torch.where(sel, base + (di * n1 * n2 + dj * n2 + dk), self.n)
                    wt = torch.where(sel, wt, 0.0)
                    if latest:
                        parts.append(
                            (lin.reshape(-1), v.reshape(-1), wt.reshape(-1), fb.reshape(-1))
                        )
                    else:
                        self._accumulate(lin.reshape(-1), v.reshape(-1), wt.reshape(-1), None)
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
            best = torch.full((self.n + 1,), -1, dtype=torch.int64, device=self.device)
            best.scatter_reduce_(0, lin, pos, reduce="amax", include_self=True)
            win = best[lin] == pos
            self.val[lin[win]] = v[win]
            self.wgt.index_add_(0, lin, wt)
        else:
            # LATEST, linear: the weighted mean of the latest frame touching each voxel.
            latest = torch.full((self.n + 1,), -1, dtype=torch.int64, device=self.device)
            latest.scatter_reduce_(0, lin, fid, reduce="amax", include_self=True)
            keep = latest[lin] == fid
            touched = torch.unique(lin)
            self.val[touched] = 0.0
            self.wgt[touched] = 0.0
            self.val.index_add_(0, lin[keep], wt[keep] * v[keep])
            self.wgt.index_add_(0, lin[keep], wt[keep])

    def result(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(val, wgt)`` as (nx, ny, nz) float64 numpy arrays (the dump voxel dropped)."""
        return (
            self.val[: self.n].reshape(self.shape).cpu().numpy(),
            self.wgt[: self.n].reshape(self.shape).cpu().numpy(),
        )
