"""Bone annotations made by hand, as the ground truth of a recorded sweep.

A real recording has no simulator's ``.gt.npz``; its ground truth is what an annotator
marked on its frames. Read here, each into a :class:`bone_eval.ground_truth.GroundTruth`
on the sweep's pixels (the frames as stored), the same for ``"full"`` and ``"visible"``:

* a **3D Slicer segmentation** (``.seg.nrrd``, 3 spatial axes, or 4 with a ``list`` axis
  of layers when segments overlap; the segment picked by name or ID) or a **labelmap**
  (``.nrrd``, a label value) painted on the sweep loaded as a volume: the bone *area* of
  each frame; every frame counts as annotated (``frames="all"``) or only those with
  painted pixels (``frames="nonempty"``);
* **Slicer markups** (``.mrk.json``, one or more curves, lines or point lists; LPS or
  RAS): the bone *line* of the frame its points lie on; the frames with a markup are
  the annotated ones;
* **per-frame surface points**, plain CSV (``frame,column,row``; a row with an empty
  column and row marks a frame annotated without bone) or JSON
  (:data:`SURFACE_FORMAT`, which the GUI's annotation view writes: :func:`write_surface_points`).

Geometry. Loaded in Slicer as a plain volume (Add data, "Volume" rather than
"Sequence"), a ``.igs.mha`` sweep is a stack of its frames in LPS: column ``i`` along
L, row ``j`` along P, frame ``k`` along S, at ``(i dx, j dy, k dz)`` mm with ``dx, dy``
the sweep's ``ElementSpacing`` and ``dz`` its third value, 1 mm as usacq and PLUS write
it (``frame_spacing_mm``). A segmentation must lie on that grid (its space directions
the sweep's spacing in plane and ``frame_spacing_mm`` between slices, its origin a whole
voxel away, every painted voxel on one of the sweep's frames and pixels, as Slicer saves
a segmentation made on that volume, cropped to the painted extent); markups points are
mapped through the same geometry, and all points of one markup must lie on one frame.
Points (markups, CSV, JSON) must be finite and inside the frame's image; a file that
annotates no frame is an error.

Lines become areas as the simulator's annotator makes them: a band ``band_mm`` (1.5 mm)
thick centred on the line in each column; between its points the line is linear in the
column (one row per column: a curve is read as a function of the column, its points
sorted by column). An area's surface (for precision / recall) is the middle of its first
run of pixels in each column (:func:`bone_eval.metrics.surface_from_mask`). Where two
lines of a frame share a column, the shallower (first hit) is kept.

Errors are :class:`AnnotationError` (a :class:`~bone_eval.ground_truth.GroundTruthError`)
naming the file and what is wrong.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bone_eval.ground_truth import GroundTruth, GroundTruthError, ground_truth_path
from bone_eval.metrics import column_extent, surface_from_mask
from usacq.io.tracked_frame import TrackedSequence

__all__ = [
    "ANNOTATION_SUFFIXES",
    "SURFACE_FORMAT",
    "AnnotationError",
    "find_annotation",
    "ground_truth_from_masks",
    "ground_truth_from_rows",
    "load_annotations",
    "read_markups",
    "read_segmentation",
    "read_surface_points",
    "rows_from_points",
    "write_surface_points",
]

#: The names :func:`find_annotation` looks for beside ``<name>.igs.mha``, in order.
ANNOTATION_SUFFIXES = (".seg.nrrd", ".label.nrrd", ".mrk.json", ".bone.json", ".bone.csv")
#: ``format`` of the JSON surface points file.
SURFACE_FORMAT = "usacq-bone-surface"
_SURFACE_VERSION = 1
_LPS = ("left-posterior-superior", "lps")
_RAS = ("right-anterior-superior", "ras")

FrameSelection = Literal["all", "nonempty"]


class AnnotationError(GroundTruthError):
    """An annotation file is malformed or does not fit its sweep (names the file)."""


# --------------------------------------------------------------------------- building


def rows_from_points(points: ArrayLike, width: int) -> NDArray[np.float64]:
    """One row per column from surface points, linear between them.

    Parameters
    ----------
    points : (P, 2) float
        ``(column, row)`` in pixels (pixel-centre convention), any order.
    width : int
        Columns ``W`` of the frame.

    Returns
    -------
    (W,) float
        Rows at the integer columns from the first point's column to the last (rounded
        inwards), ``nan`` elsewhere; one point gives its nearest column. Points at the
        same column are averaged.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.full(int(width), np.nan)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] == 0:
        return out
    cols, inv = np.unique(p[:, 0], return_inverse=True)
    rows = np.bincount(inv, weights=p[:, 1]) / np.bincount(inv)
    if cols.size == 1:
        c = int(np.floor(cols[0] + 0.5))
        if 0 <= c < width:
            out[c] = rows[0]
        return out
    lo = max(int(math.ceil(cols[0] - 1e-9)), 0)
    hi = min(int(math.floor(cols[-1] + 1e-9)), int(width) - 1)
    if hi >= lo:
        at = np.arange(lo, hi + 1)
        out[at] = np.interp(at, cols, rows)
    return out


def _band(rows: NDArray[np.float64], height: int, dy: float, band_mm: float) -> NDArray[np.bool_]:
    """(H, W) band of ``band_mm`` centred on ``rows`` in each column."""
    half = 0.5 * band_mm * 1e-3 / dy
    rr = np.arange(height, dtype=np.float64)[:, None]
    with np.errstate(invalid="ignore"):
        return np.abs(rr - rows[None, :]) <= half


def _extents(mask: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    left, right = [], []
    for m in mask:
        lo, hi = column_extent(m)
        left.append(-1 if lo is None else lo)
        right.append(-1 if hi is None else hi)
    return np.array(left, dtype=np.int64), np.array(right, dtype=np.int64)


def ground_truth_from_rows(
    rows: ArrayLike,
    sequence: TrackedSequence,
    annotated: ArrayLike,
    *,
    band_mm: float = 1.5,
    source: str = "annotation",
    path: str | os.PathLike[str] = "",
) -> GroundTruth:
    """Ground truth from annotated bone lines.

    Parameters
    ----------
    rows : (N, W) float
        The line per frame, ``nan`` = no bone in that column.
    sequence : TrackedSequence
        The sweep (shape, spacing, timestamps).
    annotated : (N,) bool
        Frames that were annotated.
    band_mm : float
        Thickness of the annotated band around the line.
    """
    n, h, w = sequence.images.shape
    r = np.asarray(rows, dtype=np.float64)
    if r.shape != (n, w):
        raise AnnotationError(f"{path}: rows: expected shape {(n, w)}, got {r.shape}")
    if not (math.isfinite(band_mm) and band_mm > 0):
        raise ValueError(f"band_mm: expected a thickness > 0 in mm, got {band_mm!r}")
    dy = float(sequence.header.element_spacing[1])
    mask = (
        np.stack([_band(r[i], h, dy, band_mm) for i in range(n)])
        if n
        else np.zeros((0, h, w), bool)
    )
    return _ground_truth(mask, r, sequence, annotated, source, path)


def _ground_truth(
    mask: np.ndarray,
    rows: np.ndarray,
    sequence: TrackedSequence,
    annotated: ArrayLike,
    source: str,
    path: str | os.PathLike[str],
) -> GroundTruth:
    """The record of annotated bone: ``mask`` (N, H, W) bool, ``rows`` (N, W) its line."""
    left, right = _extents(mask)
    return GroundTruth(
        path=Path(path),
        bone_mask=mask,
        full_bone_mask=mask,
        bone_rows=rows,
        g_left=left,
        g_right=right,
        timestamp=np.asarray(sequence.timestamps, dtype=np.float64),
        annotated=np.asarray(annotated, dtype=bool),
        source=source,
    )


def ground_truth_from_masks(
    masks: ArrayLike,
    sequence: TrackedSequence,
    annotated: ArrayLike,
    *,
    source: str = "annotation",
    path: str | os.PathLike[str] = "",
) -> GroundTruth:
    """Ground truth from annotated bone areas, ``masks`` (N, H, W) bool on the sweep."""
    m = np.asarray(masks, dtype=bool)
    if m.shape != tuple(sequence.images.shape):
        raise AnnotationError(
            f"{path}: masks: expected the sweep's shape {tuple(sequence.images.shape)}, "
            f"got {m.shape}"
        )
    rows = np.stack([surface_from_mask(f) for f in m]) if len(m) else np.zeros((0, m.shape[2]))
    return _ground_truth(m, rows, sequence, annotated, source, path)


# --------------------------------------------------------------------------- geometry


def _stack_spacing(sequence: TrackedSequence, frame_spacing_mm: float) -> NDArray[np.float64]:
    """(3,) mm per column, row, frame of the sweep loaded as a volume."""
    if not (math.isfinite(frame_spacing_mm) and frame_spacing_mm > 0):
        raise ValueError(f"frame_spacing_mm: expected > 0, got {frame_spacing_mm!r}")
    dx, dy = sequence.header.element_spacing
    return np.array([dx * 1e3, dy * 1e3, float(frame_spacing_mm)])


def _to_lps(points: NDArray[np.float64], system: str, where: str) -> NDArray[np.float64]:
    s = system.strip().lower()
    if s in _LPS:
        return points
    if s in _RAS:
        return points * np.array([-1.0, -1.0, 1.0])
    raise AnnotationError(f"{where}: coordinate system {system!r}: expected LPS or RAS")


# --------------------------------------------------------------------------- segmentation


def _segments(header: Mapping[str, Any]) -> list[dict[str, str]]:
    found: dict[int, dict[str, str]] = {}
    for key, value in header.items():
        if key.startswith("Segment") and "_" in key and not key.startswith("Segmentation_"):
            head, _, attr = key.partition("_")
            num = head[len("Segment") :]
            if num.isdigit():
                found.setdefault(int(num), {"_index": num})[attr] = str(value)
    return [found[k] for k in sorted(found)]


def _pick_segment(segments: list[dict[str, str]], wanted: str | None, where: str) -> dict[str, str]:
    names = [s.get("Name", s.get("ID", "?")) for s in segments]
    if wanted is not None:
        for s in segments:
            if wanted in (s.get("Name"), s.get("ID")):
                return s
        raise AnnotationError(f"{where}: no segment {wanted!r} (segments: {names})")
    if len(segments) == 1:
        return segments[0]
    bone = [s for s in segments if "bone" in s.get("Name", "").lower()]
    if len(bone) == 1:
        return bone[0]
    raise AnnotationError(
        f"{where}: {len(segments)} segments {names}: name the bone's (segment=...)"
    )


def read_segmentation(
    path: str | os.PathLike[str],
    sequence: TrackedSequence,
    *,
    segment: str | None = None,
    label: int | None = None,
    frame_spacing_mm: float = 1.0,
) -> NDArray[np.bool_]:
    """The painted bone area of each frame, from a Slicer ``.seg.nrrd`` or a labelmap.

    Parameters
    ----------
    path : path-like
    sequence : TrackedSequence
        The sweep it was painted on.
    segment : str, optional
        Segment name or ID (``.seg.nrrd``): default the only segment, or the one whose
        name contains "bone".
    label : int, optional
        Label value of a labelmap without segment fields: default every non-zero voxel.
    frame_spacing_mm : float
        Spacing between frames of the sweep loaded as a volume (module docstring).

    Returns
    -------
    (N, H, W) bool
    """
    import nrrd

    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such annotation file")
    try:
        data, header = nrrd.read(str(p))
    except (nrrd.NRRDError, OSError, ValueError, StopIteration, KeyError, IndexError) as exc:
        raise AnnotationError(
            f"{where}: not a readable NRRD file ({str(exc) or 'empty'})"
        ) from None
    space = str(header.get("space", "left-posterior-superior"))
    try:
        dirs = np.asarray(header.get("space directions"), dtype=np.float64)
        origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
    except (TypeError, ValueError):
        dirs = origin = np.zeros(0)
    if dirs.ndim != 2 or dirs.shape[1] != 3 or origin.shape != (3,):
        raise AnnotationError(
            f"{where}: needs 'space directions' and 'space origin' (3-D geometry), got "
            f"{header.get('space directions')!r}"
        )
    spatial = np.all(np.isfinite(dirs), axis=1)
    if data.ndim == 4 and spatial.tolist() == [False, True, True, True]:
        layers = data
        dirs = dirs[1:]
    elif data.ndim == 3 and spatial.all():
        layers = data[None]
    else:
        raise AnnotationError(
            f"{where}: expected 3 spatial axes (or a list axis of layers and 3), got "
            f"{data.ndim} axes with kinds {header.get('kinds')}"
        )
    segs = _segments(header)
    if segs:
        seg = _pick_segment(segs, segment, where)
        # files before Slicer 4.11 have no Layer / LabelValue: one layer per segment, 1
        layer = int(seg.get("Layer") or (seg["_index"] if layers.shape[0] > 1 else 0))
        value = int(seg.get("LabelValue", "1") or 1)
        if not 0 <= layer < layers.shape[0]:
            raise AnnotationError(f"{where}: segment layer {layer} of {layers.shape[0]}")
        painted = layers[layer] == value
    else:
        if segment is not None:
            raise AnnotationError(f"{where}: a labelmap without segments (segment={segment!r})")
        if layers.shape[0] != 1:
            raise AnnotationError(f"{where}: a labelmap must have 3 axes")
        painted = layers[0] == label if label is not None else layers[0] != 0
    # to the sweep's stack: LPS (mm) = origin + index @ dirs
    origin = _to_lps(origin, space, where)
    dirs = _to_lps(dirs, space, where)
    step = _stack_spacing(sequence, frame_spacing_mm)
    hint = (
        "(paint it on the sweep loaded as a volume, with that volume as the segmentation's "
        "geometry)"
    )
    if not np.allclose(dirs, np.diag(np.diag(dirs)), rtol=0, atol=1e-6) or not np.allclose(
        np.diag(dirs)[:2], step[:2], rtol=1e-3, atol=1e-6
    ):
        raise AnnotationError(
            f"{where}: not on the sweep's grid: in-plane spacing (space directions "
            f"{dirs.tolist()} mm), the sweep's pixels {step[0]:g} x {step[1]:g} mm along L "
            f"and P {hint}"
        )
    if not np.isclose(dirs[2, 2], step[2], rtol=1e-3, atol=1e-6):
        raise AnnotationError(
            f"{where}: not on the sweep's grid: slice spacing {dirs[2, 2]:g} mm, the sweep's "
            f"frames {step[2]:g} mm apart (frame_spacing_mm) {hint}"
        )
    start = origin / step
    offset = np.round(start).astype(np.int64)
    if np.any(np.abs(start - offset) > 0.01):
        raise AnnotationError(
            f"{where}: space origin {origin.tolist()} mm is not a whole voxel of the sweep's "
            "grid from its first pixel"
        )
    n, h, w = sequence.images.shape
    out = np.zeros((n, h, w), dtype=bool)
    ii, jj, kk = np.nonzero(painted)
    ci, rj, fk = ii + offset[0], jj + offset[1], kk + offset[2]
    inside = (ci >= 0) & (ci < w) & (rj >= 0) & (rj < h) & (fk >= 0) & (fk < n)
    if ii.size and not inside.any():
        raise AnnotationError(
            f"{where}: every painted voxel lies outside the sweep's {n} frames of {h} x {w} "
            "pixels: it belongs to another recording"
        )
    if not inside.all():
        size = [int(v.max()) + 1 for v in (fk, rj, ci)]
        raise AnnotationError(
            f"{where}: not on the sweep's grid: size: painted voxels reach {size[0]} frames of "
            f"{size[1]} x {size[2]} pixels (from a first voxel at frame {int(fk.min())}, row "
            f"{int(rj.min())}, column {int(ci.min())}), the sweep has {n} frames of {h} x {w} "
            "pixels"
        )
    out[fk, rj, ci] = True
    return out


# --------------------------------------------------------------------------- markups


def read_markups(
    path: str | os.PathLike[str], sequence: TrackedSequence, *, frame_spacing_mm: float = 1.0
) -> dict[int, NDArray[np.float64]]:
    """Surface points per frame from a Slicer ``.mrk.json``.

    Each markup (curve, line, point list) is one annotated line; its defined control
    points are mapped onto the sweep (module docstring) and must lie on one frame.

    Returns
    -------
    dict of frame index to (P, 2) float
        ``(column, row)`` pixels; a frame with several markups has all their points
        (kept apart as a list of arrays; see :func:`load_annotations`).
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such annotation file")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AnnotationError(f"{where}: not a readable JSON file ({exc})") from None
    markups = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(markups, list) or not markups:
        raise AnnotationError(f"{where}: no 'markups' list (a Slicer .mrk.json)")
    step = _stack_spacing(sequence, frame_spacing_mm)
    n = len(sequence)
    out: dict[int, list[NDArray[np.float64]]] = {}
    for m, mk in enumerate(markups):
        if not isinstance(mk, dict):
            raise AnnotationError(f"{where}: markup {m}: expected an object, got {mk!r:.40}")
        label = f"{where}: markup {m} ({mk.get('name', mk.get('type', '?'))!s})"
        if str(mk.get("coordinateUnits", "mm")) != "mm":
            raise AnnotationError(
                f"{label}: coordinateUnits {mk.get('coordinateUnits')!r}, expected mm"
            )
        pts = []
        cps = mk.get("controlPoints")
        if cps is None:
            cps = []
        if not isinstance(cps, list):
            raise AnnotationError(f"{label}: controlPoints: expected a list, got {cps!r:.40}")
        for c, cp in enumerate(cps):
            if not isinstance(cp, dict):
                raise AnnotationError(
                    f"{label}: control point {c}: expected an object, got {cp!r:.40}"
                )
            if cp.get("positionStatus", "defined") != "defined":
                continue
            raw = cp.get("position")
            if not (isinstance(raw, list) and len(raw) == 3 and all(_finite(v) for v in raw)):
                raise AnnotationError(
                    f"{label}: control point {cp.get('id', c)!r}: position {raw!r:.60}: "
                    "expected 3 finite numbers (mm)"
                )
            pts.append(np.array(raw, dtype=np.float64))
        if not pts:
            continue
        lps = _to_lps(np.array(pts), str(mk.get("coordinateSystem", "LPS")), label)
        idx = lps / step  # (column, row, frame)
        frames = np.round(idx[:, 2]).astype(np.int64)
        if np.any(frames != frames[0]) or np.any(np.abs(idx[:, 2] - frames) > 0.25):
            raise AnnotationError(
                f"{label}: points on frames {sorted(set(idx[:, 2].round(2).tolist()))}: each "
                "markup must lie on one frame"
            )
        k = int(frames[0])
        if not 0 <= k < n:
            raise AnnotationError(f"{label}: on frame {k}, but the sweep has {n} frames")
        out.setdefault(k, []).append(idx[:, :2])
    return {k: _join(v) for k, v in out.items()}


def _join(parts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Several lines of one frame as one (P, 2) array with a nan row between them."""
    sep = np.full((1, 2), np.nan)
    out: list[NDArray[np.float64]] = []
    for i, a in enumerate(parts):
        if i:
            out.append(sep)
        out.append(a)
    return np.vstack(out)


# --------------------------------------------------------------------------- points


def read_surface_points(
    path: str | os.PathLike[str], sweep: str | os.PathLike[str] | None = None
) -> dict[int, NDArray[np.float64]]:
    """Per-frame surface points from a CSV (``frame,column,row``) or JSON file.

    CSV: a header line naming ``frame``, ``column`` and ``row`` (pixels, pixel-centre
    convention; other columns ignored); a row whose column and row are empty marks its
    frame annotated without bone. JSON: ``{"format": "usacq-bone-surface", "version": 1,
    "frames": [{"frame": k, "points": [[column, row], ...]}, ...]}``; several lines in
    one frame: ``"lines": [[[c, r], ...], ...]`` instead of ``"points"``.

    JSON ``"units"`` must be ``"pixel"`` (or absent); a non-empty ``"sweep"`` must name
    the file name of ``sweep`` when that is given. Every number must be finite.

    Returns
    -------
    dict of frame index to (P, 2) float
        Lines of one frame separated by a ``nan`` row; ``(0, 2)`` for "no bone".
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such annotation file")
    if p.suffix.lower() == ".csv":
        return _read_csv(p)
    return _read_json(p, sweep)


def _read_csv(p: Path) -> dict[int, NDArray[np.float64]]:
    out: dict[int, list[tuple[float, float]]] = {}
    with open(p, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        need = {"frame", "column", "row"}
        if reader.fieldnames is None or not need <= {c.strip() for c in reader.fieldnames}:
            raise AnnotationError(f"{p}: expected a header with columns frame,column,row")
        for line, rec in enumerate(reader, start=2):
            rec = {k.strip(): (v or "").strip() for k, v in rec.items() if k is not None}
            try:
                k = int(rec["frame"])
                pts = out.setdefault(k, [])
                if rec["column"] == "" and rec["row"] == "":
                    continue
                c, r = float(rec["column"]), float(rec["row"])
                if not (math.isfinite(c) and math.isfinite(r)):
                    raise ValueError("not finite")
                pts.append((c, r))
            except ValueError:
                raise AnnotationError(
                    f"{p}:{line}: expected an integer frame and finite numbers column,row, got "
                    f"{rec['frame']!r},{rec['column']!r},{rec['row']!r}"
                ) from None
            if k < 0:
                raise AnnotationError(f"{p}:{line}: frame {k}: expected >= 0")
    return {k: np.array(v, dtype=np.float64).reshape(-1, 2) for k, v in out.items()}


def _point(v: object) -> bool:
    """A ``[column, row]`` of two finite numbers."""
    return isinstance(v, list) and len(v) == 2 and all(_finite(x) for x in v)


def _finite(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _read_json(p: Path, sweep: str | os.PathLike[str] | None) -> dict[int, NDArray[np.float64]]:
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AnnotationError(f"{p}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SURFACE_FORMAT:
        raise AnnotationError(f"{p}: expected 'format': {SURFACE_FORMAT!r}")
    if doc.get("version") != _SURFACE_VERSION:
        raise AnnotationError(f"{p}: version {doc.get('version')!r}: expected {_SURFACE_VERSION}")
    units = doc.get("units", "pixel")
    if units not in ("pixel", "pixels", "px"):
        raise AnnotationError(f"{p}: units {units!r}: expected 'pixel' (column, row)")
    named = doc.get("sweep") or ""
    if not isinstance(named, str):
        raise AnnotationError(f"{p}: sweep {named!r}: expected the sweep's file name")
    if named and sweep is not None and Path(named).name != Path(sweep).name:
        raise AnnotationError(
            f"{p}: sweep {named!r}: made on another sweep than {Path(sweep).name}"
        )
    frames = doc.get("frames", [])
    if not isinstance(frames, list):
        raise AnnotationError(f"{p}: frames: expected a list, got {frames!r:.40}")
    out: dict[int, NDArray[np.float64]] = {}
    shape = "expected {'frame': k, 'points': [[column, row], ...]} with finite numbers"
    for e, entry in enumerate(frames):
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("frame"), int)
            or (isinstance(entry.get("frame"), bool))
        ):
            raise AnnotationError(f"{p}: frames[{e}]: {shape} (an integer frame)")
        k = int(entry["frame"])
        lines = entry["lines"] if "lines" in entry else [entry.get("points") or []]
        if not isinstance(lines, list) or not all(
            isinstance(line, list) and all(_point(v) for v in line) for line in lines
        ):
            raise AnnotationError(f"{p}: frames[{e}]: frame {k}: {shape}")
        parts = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
        if k < 0 or k in out:
            raise AnnotationError(f"{p}: frames[{e}]: frame {k} negative or given twice")
        parts = [a for a in parts if a.size]
        out[k] = _join(parts) if parts else np.zeros((0, 2))
    return out


def write_surface_points(
    path: str | os.PathLike[str],
    lines: Mapping[int, Sequence[ArrayLike]],
    sweep: str = "",
) -> Path:
    """Write per-frame bone lines as JSON (:data:`SURFACE_FORMAT`), atomically.

    Parameters
    ----------
    lines : mapping of frame index to a list of (P, 2) ``(column, row)`` arrays
        An empty list: the frame was annotated and has no bone.
    sweep : str
        The sweep's file name, recorded for the reader's benefit.
    """
    frames = []
    for k in sorted(lines):
        parts = [np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in lines[k]]
        frames.append(
            {
                "frame": int(k),
                "lines": [[[float(c), float(r)] for c, r in a] for a in parts if a.size],
            }
        )
    doc = {
        "format": SURFACE_FORMAT,
        "version": _SURFACE_VERSION,
        "units": "pixel",
        "sweep": sweep,
        "frames": frames,
    }
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    os.replace(tmp, out)
    return out


# --------------------------------------------------------------------------- loading


def _rows_of(points: NDArray[np.float64], width: int) -> NDArray[np.float64]:
    """Rows of a frame's lines (nan-separated), the shallower where two share a column."""
    rows = np.full(width, np.nan)
    if points.size == 0:
        return rows
    breaks = np.flatnonzero(~np.all(np.isfinite(points), axis=1))
    for part in np.split(points, breaks):
        part = part[np.all(np.isfinite(part), axis=1)]
        r = rows_from_points(part, width)
        rows = np.fmin(rows, r)
    return rows


def find_annotation(sequence_path: str | os.PathLike[str]) -> Path | None:
    """The annotation file beside ``<name>.igs.mha``: ``<name>`` + one of
    :data:`ANNOTATION_SUFFIXES`; ``None`` if there is none.

    Raises
    ------
    AnnotationError
        When there are several (pass the one meant).
    """
    stem = ground_truth_path(sequence_path).name[: -len(".gt.npz")]
    folder = Path(sequence_path).parent
    found = [folder / (stem + s) for s in ANNOTATION_SUFFIXES if (folder / (stem + s)).is_file()]
    if len(found) > 1:
        raise AnnotationError(
            f"{sequence_path}: several annotation files beside it ({[f.name for f in found]}): "
            "pass the one meant"
        )
    return found[0] if found else None


def load_annotations(
    path: str | os.PathLike[str],
    sequence: TrackedSequence,
    *,
    segment: str | None = None,
    label: int | None = None,
    band_mm: float = 1.5,
    frame_spacing_mm: float = 1.0,
    frames: FrameSelection = "all",
) -> GroundTruth:
    """The ground truth of ``sequence`` from an annotation file (format by its name).

    Parameters
    ----------
    path : path-like
        ``.seg.nrrd`` / ``.nrrd`` / ``.nhdr`` (segmentation or labelmap), ``.mrk.json``
        (markups), ``.csv`` or ``.json`` (surface points).
    sequence : TrackedSequence
        The sweep annotated.
    segment, label : optional
        Which segment / label value (:func:`read_segmentation`).
    band_mm : float
        Thickness of the band made around a line (markups, points).
    frame_spacing_mm : float
        Spacing between frames of the sweep loaded as a volume in Slicer.
    frames : {"all", "nonempty"}
        Segmentations: every frame annotated, or only those with painted pixels.

    Raises
    ------
    FileNotFoundError, AnnotationError
    """
    p = Path(path)
    name = p.name.lower()
    n, h, w = sequence.images.shape
    if frames not in ("all", "nonempty"):
        raise ValueError(f"frames: expected 'all' or 'nonempty', got {frames!r}")
    if name.endswith((".nrrd", ".nhdr")):
        masks = read_segmentation(
            p, sequence, segment=segment, label=label, frame_spacing_mm=frame_spacing_mm
        )
        annotated = masks.any(axis=(1, 2)) if frames == "nonempty" else np.ones(n, dtype=bool)
        if not annotated.any():
            raise AnnotationError(f"{p}: no annotated frame (nothing painted)")
        kind = "segmentation" if name.endswith(".seg.nrrd") else "labelmap"
        return ground_truth_from_masks(masks, sequence, annotated, source=kind, path=p)
    if name.endswith(".mrk.json"):
        per_frame = read_markups(p, sequence, frame_spacing_mm=frame_spacing_mm)
        kind = "markups"
    elif name.endswith((".csv", ".json")):
        per_frame = read_surface_points(p, sequence.path)
        kind = "surface points"
    else:
        raise AnnotationError(
            f"{p}: unknown annotation format (expected .seg.nrrd, .nrrd, .mrk.json, .csv, .json)"
        )
    if not per_frame:
        raise AnnotationError(f"{p}: no annotated frame")
    beyond = sorted(k for k in per_frame if k >= n)
    if beyond:
        raise AnnotationError(f"{p}: frame(s) {beyond[:5]} beyond the sweep's {n} frames")
    for k in sorted(per_frame):
        pts = per_frame[k]
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        off = (
            (pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5)
        )
        if off.any():
            c, r = pts[np.argmax(off)]
            raise AnnotationError(
                f"{p}: frame {k}: point (column {c:g}, row {r:g}) outside the sweep's image "
                f"of {w} columns x {h} rows"
            )
    rows = np.full((n, w), np.nan)
    annotated = np.zeros(n, dtype=bool)
    for k, pts in per_frame.items():
        rows[k] = _rows_of(pts, w)
        annotated[k] = True
    return ground_truth_from_rows(rows, sequence, annotated, band_mm=band_mm, source=kind, path=p)
