"""Volume reconstruction of a tracked sweep: :func:`compound`.

Two passes over the frames (each frame is read, used and dropped; an uncompressed file is
memory-mapped): the first places every frame (:mod:`usacq.compound.poses`), counts the
frames that cannot be placed and takes the volume's bounds and the fan; the second splats
the placed frames into the accumulators with the chosen engine.  Memory is the volume's
accumulators plus a bounded batch of frames (torch engine) or one frame (numpy engine).
See ``docs/compound.md``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.compound.engine_numpy import MODE_CODES, new_accumulators, splat_frame
from usacq.compound.grid import VolumeGrid, grid_from_bounds
from usacq.compound.holes import HoleFilling, fill_holes
from usacq.compound.masks import ClipRect, Fan, fan_from_images, pixel_mask
from usacq.compound.poses import TransformChain, frame_pose, resolve_chain
from usacq.io.sequence import TrackedFrame, TrackedSequence, iter_frames, read_metaimage_header

__all__ = [
    "ALPHA_FILLED",
    "ALPHA_MEASURED",
    "CompoundReport",
    "CompoundedVolume",
    "compound",
]

logger = logging.getLogger(__name__)

#: Alpha (coverage) values: a voxel hit by at least one pixel, one set by hole filling.
ALPHA_MEASURED = 255
ALPHA_FILLED = 128

Method = Literal["pnn", "linear"]
Compounding = Literal["mean", "max", "latest"]
Engine = Literal["numpy", "torch"]


@dataclass(frozen=True)
class CompoundReport:
    """What a reconstruction did.

    Attributes
    ----------
    frames : int
        Frames in the sweep.
    used : int
        Frames compounded.
    skipped : mapping of str to int
        Frames not compounded, by reason (``"ProbeToReference INVALID"``...).
    skipped_frames : tuple of int
        Their indices in the sweep.
    pixel_size_changes : tuple of (int, (float, float))
        ``(frame index, (sx, sy) m)`` wherever a placed frame's pixel size (spacing times
        the scale of its image-to-reference map) differs from the previous placed one;
        the first placed frame is listed too.
    chain : str
        The composition used, e.g. ``"ProbeToReference @ ImageToProbe"``.
    engine, device, method, compounding : str
    covered, filled : int
        Voxels measured; voxels set by hole filling.
    fan : Fan or None
        The fan mask taken from the images, if any.
    seconds : float
        Wall time of the splatting pass (the engine's speed).
    total_seconds : float
        Whole call.
    """

    frames: int
    used: int
    skipped: Mapping[str, int]
    skipped_frames: tuple[int, ...]
    pixel_size_changes: tuple[tuple[int, tuple[float, float]], ...]
    chain: str
    engine: str
    device: str
    method: str
    compounding: str
    covered: int
    filled: int
    fan: Fan | None
    seconds: float
    total_seconds: float

    @property
    def n_skipped(self) -> int:
        return self.frames - self.used

    def summary(self) -> str:
        """One line for a log or a terminal."""
        skip = ", ".join(f"{n} {why}" for why, n in self.skipped.items()) or "none"
        fps = self.used / self.seconds if self.seconds > 0 else float("inf")
        return (
            f"{self.used}/{self.frames} frames compounded (skipped: {skip}); "
            f"{self.method}/{self.compounding} on {self.engine} ({self.device}), "
            f"{fps:.0f} frames/s; {self.covered} voxels measured, {self.filled} filled"
        )


@dataclass(frozen=True, eq=False)
class CompoundedVolume:
    """A reconstructed volume on a reference-aligned grid.

    Attributes
    ----------
    values : (nx, ny, nz) float32
        Compounded intensity (0 where no pixel reached and no hole was filled).
    alpha : (nx, ny, nz) uint8
        Coverage: :data:`ALPHA_MEASURED`, :data:`ALPHA_FILLED` or 0.
    grid : VolumeGrid
        Voxel ``(i, j, k)`` at ``grid.origin + grid.spacing * (i, j, k)`` in the reference.
    report : CompoundReport
    reference : str
        Name of the frame the grid lies in (``"Reference"``: the robot base for usacq).
    """

    values: NDArray[np.float32]
    alpha: NDArray[np.uint8]
    grid: VolumeGrid
    report: CompoundReport
    reference: str = "Reference"


class _CallbackBar:
    """A progress callable in the place of a tqdm bar (``update`` and ``close``)."""

    def __init__(self, fn: Callable[[int], None]) -> None:
        self.fn = fn

    def update(self, n: int = 1) -> None:
        self.fn(n)

    def close(self) -> None:
        pass


@dataclass
class _Placed:
    index: int
    image2reference: NDArray[np.float64]


@dataclass
class _Pass1:
    n: int = 0
    placed: list[_Placed] = field(default_factory=list)
    reasons: Counter[str] = field(default_factory=Counter)
    skipped: list[int] = field(default_factory=list)
    samples: list[NDArray[Any]] = field(default_factory=list)
    shape: tuple[int, int] | None = None
    spacing: tuple[float, float] = (1e-3, 1e-3)


Source = str | os.PathLike[str] | TrackedSequence | Sequence[TrackedFrame]


def _frames(source: Source) -> tuple[Iterator[TrackedFrame], tuple[float, float], list[str]]:
    if isinstance(source, TrackedSequence):
        names = list(source.transform_names)
        return iter(source.frames), source.header.element_spacing, names
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        mh = read_metaimage_header(path)
        sp = mh.numbers("ElementSpacing") or (1.0, 1.0)
        names = []
        for key, _ in mh.fields:
            if key.startswith("Seq_Frame") and key.endswith("Transform"):
                names.append(key.split("_", 2)[2][: -len("Transform")])
        return iter_frames(path), (sp[0] * 1e-3, sp[1] * 1e-3), list(dict.fromkeys(names))
    frames = list(source)
    names = list(dict.fromkeys(n for f in frames for n in f.transforms))
    raise_if = not frames
    if raise_if:
        raise ValueError("compound: the sweep has no frames")
    return iter(frames), (1e-3, 1e-3), names


def _pixel_size(m: NDArray[np.float64], sp: tuple[float, float]) -> tuple[float, float]:
    return (
        float(np.linalg.norm(m[:3, 0]) * sp[0]),
        float(np.linalg.norm(m[:3, 1]) * sp[1]),
    )


def _first_pass(
    frames: Iterable[TrackedFrame], chain: TransformChain, sp: tuple[float, float]
) -> _Pass1:
    out = _Pass1(spacing=sp)
    for i, f in enumerate(frames):
        out.n += 1
        if out.shape is None and f.shape[0] * f.shape[1] > 0:
            out.shape = f.shape
        pose = frame_pose(f, chain)
        if pose.image2reference is None or f.shape != out.shape:
            reason = pose.reason or f"image shape {f.shape} differs from {out.shape}"
            out.reasons[reason] += 1
            out.skipped.append(i)
            continue
        out.placed.append(_Placed(i, pose.image2reference))
        if i % 8 == 0 and len(out.samples) < 24:
            out.samples.append(np.array(f.image))
    return out


def _bounds(
    placed: list[_Placed],
    mask: NDArray[np.bool_] | None,
    shape: tuple[int, int],
    sp: tuple[float, float],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    h, w = shape
    if mask is not None and mask.any():
        rr, cc = np.nonzero(mask)
        r0, r1, c0, c1 = rr.min(), rr.max(), cc.min(), cc.max()
    else:
        r0, r1, c0, c1 = 0, h - 1, 0, w - 1
    corners = np.array([[c * sp[0], r * sp[1], 0.0, 1.0] for r in (r0, r1) for c in (c0, c1)]).T
    pts = np.concatenate([(p.image2reference @ corners)[:3].T for p in placed])
    return pts.min(axis=0), pts.max(axis=0)


def _apart(a: tuple[ArrayLike, ArrayLike], b: tuple[ArrayLike, ArrayLike]) -> bool:
    """Whether two boxes ``(lo, hi)`` have no point in common."""
    return bool(np.any(np.asarray(a[1]) < b[0]) or np.any(np.asarray(a[0]) > b[1]))


def _mm_box(lo: ArrayLike, hi: ArrayLike) -> str:
    a, b = np.asarray(lo, dtype=np.float64) * 1e3, np.asarray(hi, dtype=np.float64) * 1e3
    return "x {:.1f}..{:.1f}, y {:.1f}..{:.1f}, z {:.1f}..{:.1f} mm".format(
        *(v for pair in zip(a, b, strict=True) for v in pair)
    )


def compound(
    source: Source,
    *,
    spacing: float = 3e-4,
    method: Method = "pnn",
    compounding: Compounding = "mean",
    fill: HoleFilling | bool = False,
    engine: Engine = "numpy",
    device: str | None = None,
    grid: VolumeGrid | None = None,
    bounds: tuple[ArrayLike, ArrayLike] | None = None,
    clip: ClipRect | None = None,
    fan: Fan | Literal["auto"] | None = "auto",
    image_frame: str = "Image",
    reference_frame: str = "Reference",
    transforms: Sequence[str] | None = None,
    calibration: Mapping[str, ArrayLike] | None = None,
    element_spacing: tuple[float, float] | None = None,
    batch_frames: int = 8,
    threads: int | None = None,
    progress: bool | Callable[[int], None] = False,
) -> CompoundedVolume:
    """Compound a tracked sweep into a volume.

    Parameters
    ----------
    source : path, TrackedSequence or sequence of TrackedFrame
        A PLUS sequence file (``.igs.mha``, ``.seq.mha``, ``.mha``/``.mhd``), ours or
        PLUS's / Slicer's, or frames in memory.
    spacing : float, m
        Output voxel size (isotropic). Default 0.3 mm.
    method : {"pnn", "linear"}
        Pixel nearest neighbour (each pixel into the voxel whose centre is nearest) or
        trilinear splatting (each pixel into its 8 neighbouring voxels, weighted).
    compounding : {"mean", "max", "latest"}
        How overlapping contributions combine (weighted mean; maximum; the latest frame).
    fill : HoleFilling or bool
        Fill holes (True: the default kernels).
    engine : {"numpy", "torch"}
        CPU loops compiled with numba, or torch (CUDA when present unless ``device``).
    grid : VolumeGrid, optional
        The output grid; default: the sweep's bounds (or ``bounds``) at ``spacing``.
    bounds : ((3,), (3,)) float, m, optional
        Box to cover in the reference frame, instead of the sweep's bounds.
    clip : ClipRect, optional
        Pixels kept (e.g. to drop a scale bar or the probe's logo).
    fan : Fan, "auto" or None
        Fan mask of a convex probe: ``"auto"`` takes it from the images (no fan found:
        none), None never masks.
    image_frame, reference_frame : str
        Frame names of the chain to compose (PLUS: ``Image``, ``Reference``).
    transforms : sequence of str, optional
        The chain spelled out from the image side, e.g.
        ``["ImageToProbe", "ProbeToTracker", "inv(ReferenceToTracker)"]``; default:
        found among the recorded names.
    calibration : mapping of str to (4, 4) float, m, optional
        Constant transforms (e.g. ``{"ImageToProbe": ...}``) when the file lacks them.
    element_spacing : (sx, sy) float, m, optional
        Pixel size for frames given in memory (a file or sequence carries its own).
    batch_frames : int
        Frames per batch of the torch engine.
    threads : int, optional
        CPU threads of the numpy engine for MEAN and MAXIMUM (frames alternate between
        per-thread accumulators, summed or maxed at the end: memory grows with them);
        default 1. LATEST always runs on one thread.
    progress : bool or callable
        True: a tqdm bar on stderr; a callable: called with the number of frames just
        compounded (e.g. :meth:`usacq.progress.Bar.update`).

    Returns
    -------
    CompoundedVolume

    Raises
    ------
    ValueError
        Bad options, no frame that can be placed, no transform chain
        (:class:`~usacq.compound.poses.ChainError`), ``bounds`` that miss the sweep,
        or no pixel inside the grid (nothing measured: no volume to return).
    """
    t_start = time.perf_counter()
    if method not in ("pnn", "linear"):
        raise ValueError(f"method: expected 'pnn' or 'linear', got {method!r}")
    if compounding not in MODE_CODES:
        raise ValueError(f"compounding: expected one of {sorted(MODE_CODES)}, got {compounding!r}")
    if engine not in ("numpy", "torch"):
        raise ValueError(f"engine: expected 'numpy' or 'torch', got {engine!r}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing: expected a size > 0 m, got {spacing!r}")
    if batch_frames < 1:
        raise ValueError(f"batch_frames: expected >= 1, got {batch_frames}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads: expected >= 1, got {threads}")
    filling = HoleFilling() if fill is True else (fill or None)
    if engine == "torch":
        from usacq.compound.engine_torch import torch_device

        device = str(torch_device(device))  # checked before any frame is read

    frames, sp, names = _frames(source)
    if element_spacing is not None:
        sp = (float(element_spacing[0]), float(element_spacing[1]))
    chain = resolve_chain(
        names, image_frame, reference_frame, constants=calibration, explicit=transforms
    )
    p1 = _first_pass(frames, chain, sp)
    if p1.shape is None or not p1.placed:
        why = ", ".join(f"{n} {r}" for r, n in p1.reasons.items()) or "no image data"
        raise ValueError(f"compound: none of the {p1.n} frames can be placed ({why})")
    if p1.skipped:
        logger.warning(
            "compound: %d of %d frames skipped: %s",
            len(p1.skipped),
            p1.n,
            ", ".join(f"{n} {r}" for r, n in p1.reasons.items()),
        )
    shape = p1.shape
    found_fan: Fan | None
    if fan == "auto":
        found_fan = fan_from_images(p1.samples, aspect=sp[1] / sp[0])
    else:
        found_fan = fan if isinstance(fan, Fan) else None
    mask = pixel_mask(shape, clip, found_fan)
    if mask is not None and not mask.any():
        raise ValueError("compound: the clip rectangle and fan mask leave no pixel")
    if grid is None:
        swept = _bounds(p1.placed, mask, shape, sp)
        lo, hi = swept if bounds is None else bounds
        if bounds is not None and _apart((lo, hi), swept):
            raise ValueError(
                f"compound: the box {_mm_box(lo, hi)} does not overlap the sweep's "
                f"{_mm_box(*swept)}"
            )
        grid = grid_from_bounds(lo, hi, spacing)

    changes: list[tuple[int, tuple[float, float]]] = []
    for p in p1.placed:
        ps = _pixel_size(p.image2reference, sp)
        if not changes or not np.allclose(ps, changes[-1][1], rtol=1e-6, atol=0.0):
            changes.append((p.index, ps))
    if len(changes) > 1:
        logger.warning(
            "compound: the pixel size changes %d time(s) in the sweep (frames %s); "
            "each frame is placed with its own",
            len(changes) - 1,
            [c[0] for c in changes[1:]],
        )

    index2ref = grid.ijk2reference
    ref2index = np.linalg.inv(index2ref)
    scale = np.diag([sp[0], sp[1], 1.0, 1.0])
    pmaps = {p.index: (ref2index @ p.image2reference @ scale)[:3] for p in p1.placed}
    mode = MODE_CODES[compounding]

    bar: Any = None
    if callable(progress):
        bar = _CallbackBar(progress)
    elif progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pmaps), desc="compound", unit="frame", leave=False)
    t0 = time.perf_counter()
    frames2, _, _ = _frames(source)
    if engine == "numpy":
        n_threads = 1 if threads is None else int(threads)
        if mode == 2:
            n_threads = 1  # LATEST depends on the order of all frames: one accumulator
        n_threads = max(1, n_threads)
        accs = [new_accumulators(grid.shape, method, mode) for _ in range(n_threads)]
        if n_threads == 1:
            val, wgt, last = accs[0]
            for i, f in enumerate(frames2):
                pm = pmaps.get(i)
                if pm is None:
                    continue
                splat_frame(f.image, mask, pm, method, mode, i, val, wgt, last)
                if bar is not None:
                    bar.update(1)
        else:
            # Frames alternate between accumulators, one thread each (numba releases
            # the GIL); at most one frame in flight per thread. Merged at the end.
            from concurrent.futures import Future, ThreadPoolExecutor

            pools = [ThreadPoolExecutor(1) for _ in range(n_threads)]
            pending: list[Future[None] | None] = [None] * n_threads
            try:
                k = 0
                for i, f in enumerate(frames2):
                    pm = pmaps.get(i)
                    if pm is None:
                        continue
                    slot = k % n_threads
                    k += 1
                    prev = pending[slot]
                    if prev is not None:
                        prev.result()
                        if bar is not None:
                            bar.update(1)
                    a = accs[slot]
                    pending[slot] = pools[slot].submit(
                        splat_frame, f.image, mask, pm, method, mode, i, a[0], a[1], a[2]
                    )
                for fut in pending:
                    if fut is not None:
                        fut.result()
                        if bar is not None:
                            bar.update(1)
            finally:
                for pool in pools:
                    pool.shutdown(wait=True)
            val, wgt, _ = accs[0]
            for other in accs[1:]:
                if mode == 0:
                    val += other[0]
                else:
                    np.maximum(val, other[0], out=val)
                wgt += other[1]
        dev = "cpu"
    else:
        from usacq.compound.engine_torch import TorchAccumulator

        acc = TorchAccumulator(grid.shape, shape, method, mode, mask, device)
        imgs: list[NDArray[Any]] = []
        maps: list[NDArray[np.float64]] = []
        ids: list[int] = []

        def flush() -> None:
            if imgs:
                acc.add_batch(np.stack(imgs), np.stack(maps), ids)
                if bar is not None:
                    bar.update(len(imgs))
                imgs.clear()
                maps.clear()
                ids.clear()

        for i, f in enumerate(frames2):
            pm = pmaps.get(i)
            if pm is None:
                continue
            imgs.append(np.asarray(f.image))
            maps.append(pm)
            ids.append(i)
            if len(imgs) >= batch_frames:
                flush()
        flush()
        val, wgt = acc.result()
        dev = str(acc.device)
    seconds = time.perf_counter() - t0
    if bar is not None:
        bar.close()

    known = wgt > 0
    if not known.any():
        raise ValueError(
            f"compound: no pixel of the {len(pmaps)} placed frames falls inside the grid "
            f"{_mm_box(grid.origin, grid.to_reference(np.subtract(grid.shape, 1)))}"
        )
    if mode == 0 or (mode == 2 and method == "linear"):
        out = np.zeros(grid.shape)
        np.divide(val, wgt, out=out, where=known)
    else:
        out = np.where(known, val, 0.0)
    alpha = np.where(known, ALPHA_MEASURED, 0).astype(np.uint8)
    n_filled = 0
    if filling is not None:
        out, filled = fill_holes(out, known, filling)
        alpha[filled] = ALPHA_FILLED
        n_filled = int(filled.sum())
    report = CompoundReport(
        frames=p1.n,
        used=len(pmaps),
        skipped=dict(p1.reasons),
        skipped_frames=tuple(p1.skipped),
        pixel_size_changes=tuple(changes),
        chain=str(chain),
        engine=engine,
        device=dev,
        method=method,
        compounding=compounding,
        covered=int(known.sum()),
        filled=n_filled,
        fan=found_fan,
        seconds=seconds,
        total_seconds=time.perf_counter() - t_start,
    )
    return CompoundedVolume(out.astype(np.float32), alpha, grid, report, reference_frame)
