"""A quick bone annotation view: draw the bone line on a frame of a recorded sweep,
propagate it to the neighbouring frames, correct, save as the sweep's ground truth.

The logic (:class:`SweepAnnotation`, :func:`track_line`) works without a browser; the
card (:func:`annotation_card`) is its NiceGUI face on the page. What is saved is
``<name>.bone.json`` beside ``<name>.igs.mha``, bone_eval's per-frame surface points
(``docs/formats.md``, "Bone annotations"), which ``bone-eval tilt-study`` finds beside
the sweep and scores lambda_c against.

Propagation (:func:`track_line`): from an annotated frame to the next, each column of
the line looks for the brightest echo (the frame smoothed by 0.1 mm axially and 0.3 mm
laterally, against speckle) within ``search_mm`` of its row; the per-column shifts are
then median-filtered along the line (over ``smooth_mm``), so the line moves as a whole
and a speckle spot cannot pull one column away; the result is kept as control points
about every ``point_mm`` that the annotator can correct. Propagation never overwrites a
frame drawn by hand (it stops there) and marks what it wrote as ``"propagated"`` until
it is redrawn.
"""

from __future__ import annotations

import base64
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from bone_eval.annotations import read_surface_points, rows_from_points, write_surface_points
from usacq.io.sequence import read_sequence
from usacq.io.tracked_frame import TrackedSequence

__all__ = ["SweepAnnotation", "annotation_card", "annotation_path", "track_line"]

FrameState = Literal["drawn", "propagated", "no bone"]


def annotation_path(sweep: str | os.PathLike[str]) -> Path:
    """``<name>.bone.json`` beside ``<name>.igs.mha``."""
    p = Path(sweep)
    name = p.name
    for suffix in (".igs.mha", ".seq.mha", ".mha", ".mhd"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".bone.json")


def track_line(
    image: ArrayLike,
    rows: ArrayLike,
    spacing: tuple[float, float],
    search_mm: float = 1.0,
    smooth_mm: float = 3.0,
) -> NDArray[np.float64]:
    """The line of the previous frame moved onto the echo of this one.

    Parameters
    ----------
    image : (H, W) array
        The frame to annotate.
    rows : (W,) float
        The line in the neighbouring frame, ``nan`` where there is none.
    spacing : (dx, dy), m
    search_mm : float
        How far up or down a column looks for the echo.
    smooth_mm : float
        Length along the line over which the shifts are median-filtered.

    Returns
    -------
    (W,) float, ``nan`` where ``rows`` is.
    """
    img = np.asarray(image, dtype=np.float64)
    r = np.asarray(rows, dtype=np.float64)
    h, w = img.shape
    if r.shape != (w,):
        raise ValueError(f"rows: expected ({w},), got shape {r.shape}")
    dx, dy = float(spacing[0]), float(spacing[1])
    sm = ndi.gaussian_filter(img, (0.1e-3 / dy, 0.3e-3 / dx), mode="nearest")
    cols = np.flatnonzero(np.isfinite(r))
    out = np.full(w, np.nan)
    if cols.size == 0:
        return out
    reach = max(1, int(round(search_mm * 1e-3 / dy)))
    shift = np.zeros(cols.size)
    for n, c in enumerate(cols):
        centre = int(np.clip(np.floor(r[c] + 0.5), 0, h - 1))
        lo, hi = max(0, centre - reach), min(h, centre + reach + 1)
        k = lo + int(np.argmax(sm[lo:hi, c]))
        sub = 0.0
        if 0 < k < h - 1:  # parabola through the peak and its neighbours
            a, b, cc = sm[k - 1, c], sm[k, c], sm[k + 1, c]
            den = a - 2 * b + cc
            sub = 0.5 * (a - cc) / den if den < 0 else 0.0
        shift[n] = (k + sub) - r[c]
    size = max(1, int(round(smooth_mm * 1e-3 / dx)) | 1)
    shift = ndi.median_filter(shift, size=min(size, cols.size | 1), mode="nearest")
    out[cols] = np.clip(r[cols] + shift, 0, h - 1)
    return out


def _points(rows: NDArray[np.float64], every: int) -> NDArray[np.float64]:
    """Control points of a line: every ``every`` columns of each run, its ends kept."""
    cols = np.flatnonzero(np.isfinite(rows))
    if cols.size == 0:
        return np.zeros((0, 2))
    keep = cols[:: max(1, every)]
    if keep[-1] != cols[-1]:
        keep = np.append(keep, cols[-1])
    return np.column_stack([keep.astype(np.float64), rows[keep]])


class SweepAnnotation:
    """The bone lines of a sweep's frames, being annotated.

    Parameters
    ----------
    sequence : TrackedSequence
    path : path-like, optional
        Where :meth:`save` writes (default :func:`annotation_path` of the sweep).

    Attributes
    ----------
    lines : dict of int to list of (P, 2) float
        Per annotated frame, its lines as ``(column, row)`` control points (pixels of the
        frame as stored); an empty list: annotated, no bone.
    state : dict of int to {"drawn", "propagated", "no bone"}
    """

    def __init__(
        self, sequence: TrackedSequence, path: str | os.PathLike[str] | None = None
    ) -> None:
        self.sequence = sequence
        if path is None and sequence.path is None:
            raise ValueError("a sweep read from no file: give the annotation's path")
        self.path = Path(path) if path is not None else annotation_path(sequence.path or "")
        self.lines: dict[int, list[NDArray[np.float64]]] = {}
        self.state: dict[int, FrameState] = {}
        self._current: dict[int, int] = {}  # the line of a frame that clicks extend

    @classmethod
    def open(cls, sweep: str | os.PathLike[str]) -> SweepAnnotation:
        """Read a sweep and, when there is one, its ``.bone.json`` (to go on correcting)."""
        ann = cls(read_sequence(sweep))
        if ann.path.is_file():
            for k, pts in read_surface_points(ann.path).items():
                ann._check(k)
                breaks = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
                parts = [p for p in np.split(pts, breaks) if p.size]
                parts = [p[np.all(np.isfinite(p), axis=1)] for p in parts]
                ann.lines[k] = [p for p in parts if p.size]
                ann.state[k] = "drawn" if ann.lines[k] else "no bone"
        return ann

    # ------------------------------------------------------------------ geometry
    def __len__(self) -> int:
        return len(self.sequence)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of a frame."""
        _, h, w = self.sequence.images.shape
        return int(h), int(w)

    def _check(self, frame: int) -> int:
        k = int(frame)
        if not 0 <= k < len(self):
            raise ValueError(f"frame {frame}: the sweep has frames 0 to {len(self) - 1}")
        return k

    def rows(self, frame: int) -> NDArray[np.float64]:
        """(W,) the frame's line, one row per column (the shallower of two lines)."""
        k = self._check(frame)
        out = np.full(self.shape[1], np.nan)
        for line in self.lines.get(k, []):
            out = np.fmin(out, rows_from_points(line, self.shape[1]))
        return out

    # ------------------------------------------------------------------ editing
    def add_point(
        self,
        frame: int,
        column: float,
        row: float,
        new_line: bool = False,
        snap_px: float = 6.0,
    ) -> None:
        """Draw or correct: a click within ``snap_px`` of a control point moves it, any
        other click adds a point to the current line (the last one started or touched;
        ``new_line``: start another). The frame is then drawn by hand (a propagated line
        so corrected is kept, and trusted). Points are kept in column order."""
        k = self._check(frame)
        h, w = self.shape
        if not (0 <= column <= w - 1 and 0 <= row <= h - 1):
            raise ValueError(f"point ({column:g}, {row:g}) outside the {w} x {h} frame")
        lines = [np.array(line) for line in self.lines.get(k, [])]
        p = np.array([float(column), float(row)])
        if new_line or not lines:
            lines.append(p[None, :])
            li = len(lines) - 1
        else:
            dist = [np.hypot(*(line - p).T) for line in lines]
            li = int(np.argmin([d.min() for d in dist]))
            if dist[li].min() <= snap_px:
                lines[li][int(np.argmin(dist[li]))] = p
            else:
                li = min(self._current.get(k, len(lines) - 1), len(lines) - 1)
                lines[li] = np.vstack([lines[li], p])
            lines[li] = lines[li][np.argsort(lines[li][:, 0], kind="stable")]
        self.lines[k] = lines
        self._current[k] = li
        self.state[k] = "drawn"

    def set_line(self, frame: int, points: ArrayLike) -> None:
        """Replace the frame's lines by one, drawn by hand."""
        k = self._check(frame)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        self.lines[k] = [p[np.argsort(p[:, 0], kind="stable")]] if p.size else []
        self.state[k] = "drawn" if p.size else "no bone"

    def mark_no_bone(self, frame: int) -> None:
        """The frame is annotated and shows no bone."""
        k = self._check(frame)
        self.lines[k] = []
        self.state[k] = "no bone"

    def clear(self, frame: int) -> None:
        """The frame is not annotated."""
        k = self._check(frame)
        self.lines.pop(k, None)
        self.state.pop(k, None)

    def propagate(
        self,
        frame: int,
        count: int = 5,
        direction: Literal["both", "forward", "backward"] = "both",
        *,
        search_mm: float = 1.0,
        point_mm: float = 1.0,
    ) -> list[int]:
        """Carry the frame's lines to up to ``count`` neighbours each way, frame by frame.

        Stops at a frame drawn by hand or marked "no bone" (never overwritten) and at the
        ends of the sweep. Returns the frames written, marked ``"propagated"``.
        """
        k = self._check(frame)
        if k not in self.lines:
            raise ValueError(f"frame {k} has no line to propagate: draw it first")
        if count < 1:
            raise ValueError(f"count: expected >= 1, got {count}")
        steps = {"both": (1, -1), "forward": (1,), "backward": (-1,)}[direction]
        spacing = self.sequence.header.element_spacing
        every = max(1, int(round(point_mm * 1e-3 / spacing[0])))
        written = []
        for step in steps:
            lines = [rows_from_points(line, self.shape[1]) for line in self.lines[k]]
            for j in range(1, count + 1):
                target = k + step * j
                if not 0 <= target < len(self) or self.state.get(target) in ("drawn", "no bone"):
                    break
                image = self.sequence.images[target]
                lines = [track_line(image, r, spacing, search_mm) for r in lines]
                self.lines[target] = [p for p in (_points(r, every) for r in lines) if p.size]
                self.state[target] = "propagated"
                written.append(target)
        return sorted(written)

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write the annotated frames (``.bone.json``); returns the path."""
        out = Path(path) if path is not None else self.path
        sweep = self.sequence.path.name if self.sequence.path is not None else ""
        return write_surface_points(out, self.lines, sweep)

    def summary(self) -> str:
        """One line: how many frames are drawn, propagated, without bone."""
        states = list(self.state.values())
        counts = {s: states.count(s) for s in ("drawn", "propagated", "no bone")}
        return (
            f"{len(self.state)} of {len(self)} frames annotated: {counts['drawn']} drawn, "
            f"{counts['propagated']} propagated, {counts['no bone']} without bone"
        )


# --------------------------------------------------------------------------- the card

_COLOURS = {"drawn": "#00e5ff", "propagated": "#ffb300"}


def _frame_url(image: NDArray[Any]) -> str:
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        full = float(np.iinfo(img.dtype).max) if img.dtype.kind in "ui" else 1.0
        img = np.clip(img.astype(np.float64) / full * 255, 0, 255).astype(np.uint8)
    ok, png = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - cv2 encodes any uint8 image
        raise ValueError("could not encode the frame")
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")


def overlay_svg(ann: SweepAnnotation, frame: int) -> str:
    """SVG of the frame's lines and control points, in image pixel coordinates."""
    colour = _COLOURS.get(ann.state.get(frame, "drawn"), "#00e5ff")
    out = []
    for line in ann.lines.get(frame, []):
        pts = " ".join(f"{c + 0.5:.2f},{r + 0.5:.2f}" for c, r in line)
        out.append(
            f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="1.5" '
            'vector-effect="non-scaling-stroke" />'
        )
        out += [
            f'<circle cx="{c + 0.5:.2f}" cy="{r + 0.5:.2f}" r="2.5" fill="{colour}" />'
            for c, r in line
        ]
    return "".join(out)


def annotation_card(acq: Any, sweep: str | os.PathLike[str] | None = None) -> None:
    """The annotation view (a NiceGUI card) for the page; ``acq.last_sweep`` (when there is
    one) is what "Open last sweep" opens."""
    from nicegui import ui

    view: dict[str, Any] = {"ann": None, "frame": 0, "new_line": False}

    with ui.card().classes("w-full").mark("annotate"):
        ui.label("Annotate a sweep (bone line per frame)").classes("font-bold")
        with ui.row().classes("items-center gap-2 w-full"):
            path_in = ui.input("sweep (.igs.mha)", value=str(sweep or "")).classes("grow")
            path_in.mark("annotate-path")
            ui.button("Open", on_click=lambda: _open(path_in.value)).mark("annotate-open")
            ui.button("Open last sweep", on_click=lambda: _open_last()).mark("annotate-last")
        image = ui.interactive_image(on_mouse=lambda e: _click(e), events=["click"], cross=True)
        image.classes("w-[640px] bg-black").mark("annotate-image")
        slider = ui.slider(min=0, max=1, value=0, on_change=lambda e: _show(int(e.value or 0)))
        slider.classes("w-[640px]").mark("annotate-frame")
        with ui.row().classes("items-center gap-2"):
            ui.button("New line", on_click=lambda: _new_line()).mark("annotate-new-line")
            ui.button("Clear frame", on_click=lambda: _edit("clear")).mark("annotate-clear")
            ui.button("No bone", on_click=lambda: _edit("mark_no_bone")).mark("annotate-no-bone")
            count = ui.number("frames each way", value=5, min=1, max=500, step=1).classes("w-32")
            ui.button("Propagate", on_click=lambda: _propagate(int(count.value or 1))).mark(
                "annotate-propagate"
            )
            ui.button("Save", on_click=lambda: _save(), color="green").mark("annotate-save")
        info = ui.label("open a sweep, click along the bone's echo").classes("text-xs")
        info.mark("annotate-info")

    def _fail(exc: Exception) -> None:
        ui.notify(str(exc), type="warning")

    def _open(path: str) -> None:
        try:
            view["ann"] = SweepAnnotation.open(path.strip())
        except (OSError, ValueError) as exc:
            _fail(exc)
            return
        slider.props(f"max={len(view['ann']) - 1}")
        slider.value = 0
        _show(0)

    def _open_last() -> None:
        last = getattr(acq, "last_sweep", None)
        if last is None:
            ui.notify("no sweep recorded yet", type="warning")
            return
        path_in.value = str(last)
        _open(str(last))

    def _show(frame: int) -> None:
        ann = view["ann"]
        if ann is None:
            return
        view["frame"] = frame = max(0, min(int(frame), len(ann) - 1))
        view["new_line"] = False
        image.set_source(_frame_url(ann.sequence.images[frame]))
        image.set_content(overlay_svg(ann, frame))
        state = ann.state.get(frame, "not annotated")
        info.set_text(f"frame {frame} of {len(ann) - 1}: {state}. {ann.summary()}")

    def _click(e: Any) -> None:
        ann = view["ann"]
        if ann is None:
            return
        try:
            ann.add_point(view["frame"], e.image_x - 0.5, e.image_y - 0.5, view["new_line"])
        except ValueError as exc:
            _fail(exc)
            return
        _show(view["frame"])

    def _new_line() -> None:
        view["new_line"] = True

    def _edit(what: str) -> None:
        ann = view["ann"]
        if ann is not None:
            getattr(ann, what)(view["frame"])
            _show(view["frame"])

    def _propagate(n: int) -> None:
        ann = view["ann"]
        if ann is None:
            return
        try:
            done = ann.propagate(view["frame"], n)
        except ValueError as exc:
            _fail(exc)
            return
        ui.notify(f"propagated to {len(done)} frame(s): check and correct them")
        _show(view["frame"])

    def _save() -> None:
        ann = view["ann"]
        if ann is None:
            return
        try:
            out = ann.save()
        except OSError as exc:
            _fail(exc)
            return
        ui.notify(f"saved {out}")
        info.set_text(f"saved {out}. {ann.summary()}")
