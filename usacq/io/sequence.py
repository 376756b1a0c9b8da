"""Tracked-frame sequences in PLUS's sequence metafile format (``.igs.mha``).

A sweep is a list of B-mode frames, each with its timestamps, frame number, the
transforms recorded with it (``ProbeToReference``, ``ImageToProbe``...) and any
custom per-frame field (``SensorWrench``, ``ForceSetpoint``). PLUS, the SlicerIGT
tools and 3D Slicer's Sequences module read and write such sweeps as a MetaImage
(``.mha``) whose header carries one ``Seq_FrameNNNN_<field> = <value>`` line per
frame field, followed by the pixels of all frames (``DimSize = W H N``). See
``docs/formats.md`` ("Sweep sequences") and PLUS's "Sequence file" page.

Units: metres inside usacq, millimetres in the file. A transform ``A2B`` read
from or written to the file is converted by conjugation with
``diag(1000, 1000, 1000, 1)``: the translation column is scaled, the linear part
is kept. This is exact for every frame measured in length units, including
PLUS's ``Image`` frame once its coordinates are read as
``pixel index x ElementSpacing``: a PLUS file with ``ElementSpacing = 1 1 1`` and
the mm/pixel scale inside ``ImageToProbe`` reads as spacing 1 mm and the same
scaled matrix, which maps the same pixel to the same point. Custom fields are
written verbatim (usacq writes them in SI units: N, N m).

Crash safety. MetaImage puts every per-frame field in the header, before the
pixels, so a sequence file can only be written once the sweep is over. While
recording, :class:`SequenceWriter` therefore appends to a *partial recording*, a
folder ``<name>.partial/`` beside the destination:

``header.json``   the sequence header and writer options, written atomically at open;
``pixels.raw``    the raw pixels of each frame, appended in order;
``frames.jsonl``  one JSON line per frame: its fields, the byte range of its pixels
                  in ``pixels.raw`` and their CRC-32.

A frame is committed when its JSON line is complete: the pixels are written (and,
every ``fsync_every`` frames, forced to disk) *before* the line. A crash of the
process loses at most the frame in flight (every write goes straight to the
operating system); a crash of the machine loses at most the last
``fsync_every`` frames (1 by default). :meth:`SequenceWriter.close` assembles the
final ``.igs.mha`` atomically (temporary file in the destination folder, then
``os.replace``) and removes the partial folder; :func:`recover_sequence` does the
same for a recording whose writer never closed, keeping every frame whose record
is complete and whose pixels are present with the right CRC, and reporting the
dropped ones (:class:`RecoveryWarning`).

Layers, each in a module of its own and importing only the ones below: the MetaImage
header and pixels (:mod:`usacq.io.metaimage`), the tracked-frame records and their header
fields (:mod:`usacq.io.tracked_frame`), the partial recording and its recovery
(:mod:`usacq.io.partial`), and here the sequence reader and writer.  The names of the
lower layers a sequence file is read and written with are importable from here too.
"""


from __future__ import annotations

import datetime as _dt
import json
import math
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from usacq.geometry import transform_from_mm
from usacq.io.metaimage import (  # re-exported: the sequence file's API
    METAIMAGE_ELEMENT_TYPES,
    MetaImageHeader,
    SequenceError,
    _data_source,
    _fail,
    _inflate,
    _parse_floats,
    _pixel_dtype,
    format_metaimage_header,
    load_metaimage_data,
    metaimage_element_type,
    read_metaimage_header,
)
from usacq.io.partial import (  # re-exported: the sequence file's API
    PARTIAL_FORMAT,
    PARTIAL_VERSION,
    PartialRecording,
    RecoveryWarning,
    _finalize,
    _frame_record,
    _fsync_dir,
    _header_to_json,
    _write_all,
    inspect_partial,
    partial_recording_dir,
    recover_sequence,
)
from usacq.io.tracked_frame import (  # re-exported: the sequence file's API
    _MM_PER_M,
    _RESERVED_FIELDS,
    _SEQ_FIELD_RE,
    _STANDARD_KEYS,
    SequenceHeader,
    TrackedFrame,
    TrackedSequence,
    frames_transform,
)

__all__ = [
    "METAIMAGE_ELEMENT_TYPES",
    "PARTIAL_FORMAT",
    "PARTIAL_VERSION",
    "MetaImageHeader",
    "PartialRecording",
    "RecoveryWarning",
    "SequenceError",
    "SequenceHeader",
    "SequenceWriter",
    "TrackedFrame",
    "TrackedSequence",
    "format_metaimage_header",
    "frames_transform",
    "inspect_partial",
    "iter_frames",
    "load_metaimage_data",
    "metaimage_element_type",
    "read_metaimage_header",
    "read_sequence",
    "recover_sequence",
    "write_sequence",
]

@dataclass
class _Layout:
    header: SequenceHeader
    n: int
    height: int
    width: int
    dtype: np.dtype[Any]
    frame_fields: list[dict[str, str]]


def _layout(mh: MetaImageHeader) -> _Layout:
    where = f"{mh.path}"
    obj = mh.get("ObjectType")
    if obj is not None and obj.lower() != "image":
        raise _fail(where, f"ObjectType: expected Image, got {obj!r}")
    if not mh.flag("BinaryData", True):
        raise _fail(where, "BinaryData: ASCII pixel data is not supported")
    ndims = mh.integers("NDims", 1)
    nd = 3 if ndims is None else ndims[0]
    if nd not in (2, 3):
        raise _fail(where, f"NDims: expected 3 (W H frames), got {nd}")
    dims = mh.integers("DimSize")
    if dims is None:
        raise _fail(where, "DimSize: missing header field")
    if len(dims) != nd:
        raise _fail(where, f"DimSize: expected {nd} integers (NDims = {nd}), got {dims}")
    w, h = dims[0], dims[1]
    n = dims[2] if nd == 3 else 1
    channels = mh.integers("ElementNumberOfChannels", 1)
    if channels is not None and channels[0] != 1:
        raise _fail(
            where, f"ElementNumberOfChannels: only 1 channel is supported, got {channels[0]}"
        )
    et = mh.require("ElementType")
    if et.upper() not in METAIMAGE_ELEMENT_TYPES:
        raise _fail(
            where,
            f"ElementType: unknown pixel type {et!r} (known: {sorted(METAIMAGE_ELEMENT_TYPES)})",
        )
    et = et.upper()
    spacing = mh.numbers("ElementSpacing")
    if spacing is None:
        spacing = (1.0, 1.0)
    if len(spacing) < 2:
        raise _fail(where, f"ElementSpacing: expected at least 2 numbers, got {spacing}")
    sx, sy = spacing[0] / _MM_PER_M, spacing[1] / _MM_PER_M

    frame_fields: list[dict[str, str]] = [{} for _ in range(n)]
    extra: list[tuple[str, str]] = []
    for key, value in mh.fields:
        m = _SEQ_FIELD_RE.match(key)
        if m is not None:
            i = int(m.group(1))
            if i >= n:
                raise _fail(where, f"{key}: frame index {i} but DimSize has {n} frame(s)")
            frame_fields[i][m.group(2)] = value
        elif key.lower() not in _STANDARD_KEYS:
            extra.append((key, value))
    try:
        header = SequenceHeader(
            image_orientation=(mh.get("UltrasoundImageOrientation") or "??").upper(),
            image_type=(mh.get("UltrasoundImageType") or "BRIGHTNESS").upper(),
            element_spacing=(sx, sy),
            dimensions=(w, h),
            element_type=et,
            extra=tuple(extra),
        )
    except SequenceError as exc:
        raise _fail(where, str(exc)) from None
    return _Layout(header, n, h, w, METAIMAGE_ELEMENT_TYPES[et], frame_fields)


def _frame(path: Path, i: int, ff: Mapping[str, str], image: NDArray[Any]) -> TrackedFrame:
    prefix = f"{path}: Seq_Frame{i:04d}_"

    def num(key: str) -> float | None:
        v = ff.get(key)
        if v is None:
            return None
        vals = _parse_floats(v, f"{prefix}{key}", 1)
        return vals[0]

    transforms: dict[str, NDArray[np.float64]] = {}
    status: dict[str, str] = {}
    fields: dict[str, str | NDArray[np.float64]] = {}
    for key, value in ff.items():
        if key.endswith("TransformStatus"):
            name = key[: -len("TransformStatus")]
            if f"{name}Transform" not in ff:
                raise _fail(f"{prefix}{key}", "status of a transform the frame does not have")
            status[name] = value.upper()
        elif key.endswith("Transform"):
            vals = _parse_floats(value, f"{prefix}{key}", 16)
            m = transform_from_mm(np.array(vals, dtype=np.float64).reshape(4, 4))
            transforms[key[: -len("Transform")]] = m
        elif key not in _RESERVED_FIELDS:
            try:
                vals = _parse_floats(value, key)
            except SequenceError:
                vals = ()
            fields[key] = np.array(vals, dtype=np.float64) if vals else value
    ts = num("Timestamp")
    fn = num("FrameNumber")
    if fn is not None and not (fn.is_integer() and fn >= 0):
        raise _fail(f"{prefix}FrameNumber", f"expected an integer >= 0, got {ff['FrameNumber']!r}")
    try:
        return TrackedFrame(
            image=image,
            timestamp=math.nan if ts is None else ts,
            frame_number=i if fn is None else int(fn),
            unfiltered_timestamp=num("UnfilteredTimestamp"),
            transforms=transforms,
            transform_status=status,
            image_status=ff.get("ImageStatus", "OK").upper(),
            fields=fields,
        )
    except SequenceError as exc:
        raise SequenceError(f"{prefix[:-1]}: {exc}") from None


def _check_frame_count(mh: MetaImageHeader, lay: _Layout) -> None:
    """Uncompressed data holding whole frames more than ``DimSize`` says is a mismatch."""
    if mh.flag("CompressedData", False):
        return
    frame_bytes = lay.height * lay.width * _pixel_dtype(mh, lay.dtype).itemsize
    if frame_bytes == 0:
        return
    src, _, available = _data_source(mh, frame_bytes * lay.n)
    if available >= frame_bytes * (lay.n + 1):
        raise _fail(
            f"{mh.path}",
            f"DimSize: {lay.n} frame(s), but {src.name} holds {available // frame_bytes} "
            f"frames of pixel data",
        )


def read_sequence(path: str | os.PathLike[str], *, mmap: bool = True) -> TrackedSequence:
    """Read a PLUS sequence file (``.igs.mha``, ``.seq.mha``, ``.mha`` or ``.mhd``).

    Tolerant of what PLUS and Slicer write: ``LOCAL`` data or a separate
    ``.raw``/``.zraw`` file, zlib-compressed data, ``Seq_Frame`` fields in any
    order, any transform names, missing optional fields (``UnfilteredTimestamp``
    defaults to ``Timestamp``, ``FrameNumber`` to the frame index, statuses to
    ``OK``, a missing ``Timestamp`` reads as ``nan``), CRLF line endings, padded
    values, ``Kinds`` absent; unknown header keys are kept in ``header.extra``.

    Parameters
    ----------
    path : path-like
    mmap : bool
        Memory-map uncompressed pixel data (default) rather than load it.

    Raises
    ------
    SequenceError
        For a malformed header, a pixel-data size that does not match ``DimSize``
        (truncated file), an unknown ``ElementType``, or an invalid frame field;
        the message names the file and the field.
    """
    mh = read_metaimage_header(path)
    lay = _layout(mh)
    _check_frame_count(mh, lay)
    images = load_metaimage_data(mh, (lay.n, lay.height, lay.width), lay.dtype, mmap=mmap)
    frames = tuple(_frame(mh.path, i, lay.frame_fields[i], images[i]) for i in range(lay.n))
    return TrackedSequence(lay.header, images, frames, mh.path)


def iter_frames(path: str | os.PathLike[str]) -> Iterator[TrackedFrame]:
    """Yield the frames of a sequence file one at a time.

    For large files: uncompressed data is memory-mapped, compressed data is
    inflated frame by frame, so memory stays at about one frame. The header is
    read and validated by this call (errors raise here); pixel-data errors
    surface when iteration reaches them.
    """
    mh = read_metaimage_header(path)
    lay = _layout(mh)
    _check_frame_count(mh, lay)
    return _iter_frames(mh, lay)


def _iter_frames(mh: MetaImageHeader, lay: _Layout) -> Iterator[TrackedFrame]:
    shape = (lay.height, lay.width)
    if not mh.flag("CompressedData", False):
        images = load_metaimage_data(mh, (lay.n, *shape), lay.dtype, mmap=True)
        for i in range(lay.n):
            yield _frame(mh.path, i, lay.frame_fields[i], images[i])
        return
    dt = _pixel_dtype(mh, lay.dtype)
    frame_bytes = lay.height * lay.width * dt.itemsize
    total = frame_bytes * lay.n
    src, offset, available = _data_source(mh, total)
    if frame_bytes == 0:
        for i in range(lay.n):
            yield _frame(mh.path, i, lay.frame_fields[i], np.zeros(shape, lay.dtype))
        return
    buf = bytearray()
    i = 0
    for chunk in _inflate(mh, src, offset, available, total):
        buf += chunk
        while len(buf) >= frame_bytes:
            img = np.frombuffer(bytes(buf[:frame_bytes]), dtype=dt).reshape(shape)
            del buf[:frame_bytes]
            yield _frame(mh.path, i, lay.frame_fields[i], img.astype(lay.dtype, copy=False))
            i += 1


class SequenceWriter:
    """Stream tracked frames to a PLUS sequence file, crash-safely.

    Frames go to a partial recording ``<path>.partial/`` as they arrive (see the
    module docstring); :meth:`close` assembles ``path`` atomically and removes the
    partial folder. Use as a context manager; the file is assembled on exit, also
    when the block raised (the frames recorded are valid).

    Parameters
    ----------
    path : path-like
        Destination, ending in ``.mha`` (``sweep.igs.mha`` recommended).
    header : SequenceHeader, optional
        Orientation, image type, pixel spacing, extra header lines.
    compress : bool
        zlib-compress the pixel data of the final file (``CompressedData = True``).
    compression_level : int
        zlib level 0..9 used when ``compress``.
    fsync_every : int
        Force the recording to disk every this many frames (1, the default: a
        machine crash loses at most the frame in flight; 0: only at close). Every
        frame is handed to the operating system at once whatever the value, so a
        crash of the process alone never loses a completed frame.
    overwrite : bool
        Replace an existing file at ``path`` on close.

    Raises
    ------
    FileExistsError
        If ``path`` exists (and not ``overwrite``), or an unrecovered partial
        recording for it exists.

    Notes
    -----
    Not thread-safe: write from one thread (or hold a lock).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        header: SequenceHeader | None = None,
        *,
        compress: bool = False,
        compression_level: int = 6,
        fsync_every: int = 1,
        overwrite: bool = False,
    ) -> None:
        dest = Path(path)
        if not dest.name.lower().endswith(".mha"):
            raise SequenceError(
                f"{dest}: a sequence with LOCAL data needs a name ending in .mha "
                "(e.g. sweep.igs.mha)"
            )
        if isinstance(fsync_every, bool) or not isinstance(fsync_every, int) or fsync_every < 0:
            raise ValueError(f"fsync_every: expected an integer >= 0, got {fsync_every!r}")
        if not (isinstance(compression_level, int) and 0 <= compression_level <= 9):
            raise ValueError(f"compression_level: expected 0..9, got {compression_level!r}")
        self._header = header if header is not None else SequenceHeader()
        if not isinstance(self._header, SequenceHeader):
            raise TypeError(f"header: expected SequenceHeader, got {type(header).__name__}")
        self._dest = dest
        self._partial = partial_recording_dir(dest)
        self._overwrite = bool(overwrite)
        self._fsync_every = fsync_every
        self._n = 0
        self._pix_end = 0
        self._log_end = 0
        self._shape: tuple[int, int] | None = None
        self._dtype: np.dtype[Any] | None = None
        self._closed = False
        self._result: Path | None = None
        if dest.exists() and not overwrite:
            raise FileExistsError(f"{dest}: already exists (pass overwrite=True to replace it)")
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._partial.mkdir()
        except FileExistsError:
            raise FileExistsError(
                f"{self._partial}: an earlier recording to {dest.name} was never closed; "
                f"recover it with recover_sequence({str(self._partial)!r}) or delete it"
            ) from None
        meta = {
            "format": PARTIAL_FORMAT,
            "version": PARTIAL_VERSION,
            "dest": dest.name,
            "compress": bool(compress),
            "compression_level": compression_level,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "header": _header_to_json(self._header),
        }
        try:
            tmp = self._partial / "header.json.tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(meta, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self._partial / "header.json")
            self._pix: IO[bytes] = open(self._partial / "pixels.raw", "wb", buffering=0)
            self._log: IO[bytes] = open(self._partial / "frames.jsonl", "wb", buffering=0)
            _fsync_dir(self._partial)
            _fsync_dir(dest.parent)
        except BaseException:
            for name in ("_pix", "_log"):
                if hasattr(self, name):
                    getattr(self, name).close()
            shutil.rmtree(self._partial, ignore_errors=True)
            raise

    # -- properties
    @property
    def path(self) -> Path:
        """The destination file."""
        return self._dest

    @property
    def header(self) -> SequenceHeader:
        """The header the sequence is written with."""
        return self._header

    @property
    def partial_dir(self) -> Path:
        """The partial recording folder (``<path>.partial``)."""
        return self._partial

    @property
    def n_frames(self) -> int:
        """Frames recorded so far."""
        return self._n

    @property
    def closed(self) -> bool:
        return self._closed

    # -- recording
    def write(self, frame: TrackedFrame) -> None:
        """Append one frame; it is on disk (see ``fsync_every``) when this returns.

        Raises
        ------
        SequenceError
            If the writer is closed, or the frame's image shape or dtype differs from
            the first frame's (naming the frame); the frames already recorded are kept
            and the writer stays usable.
        """
        if self._closed:
            raise SequenceError(
                f"{self._dest}: the writer is closed ({self._n} frames recorded); "
                "cannot write another frame"
            )
        if not isinstance(frame, TrackedFrame):
            raise TypeError(f"frame: expected TrackedFrame, got {type(frame).__name__}")
        img = frame.image
        dtype = img.dtype.newbyteorder("<")
        where = f"{self._dest}: frame {self._n} (FrameNumber {frame.frame_number})"
        if self._shape is None:
            hd = self._header
            if hd.dimensions is not None and hd.dimensions != (img.shape[1], img.shape[0]):
                raise _fail(
                    where,
                    f"image is {img.shape[1]}x{img.shape[0]} (W x H), header.dimensions "
                    f"is {hd.dimensions}",
                )
            if hd.dtype is not None and hd.dtype != dtype.newbyteorder("="):
                raise _fail(
                    where, f"image is {img.dtype}, header.element_type is {hd.element_type}"
                )
        elif img.shape != self._shape or dtype != self._dtype:
            raise _fail(
                where,
                f"image is {img.shape} {img.dtype}, but this sequence's frames are "
                f"{self._shape} {self._dtype}; frame not written (the {self._n} frames "
                "already recorded are kept)",
            )
        arr = np.ascontiguousarray(img, dtype=dtype)
        data = arr.data.cast("B") if arr.size else memoryview(b"")
        line = _frame_record(frame, self._pix_end, data, dtype.str).encode("utf-8")
        due = self._fsync_every > 0 and (self._n + 1) % self._fsync_every == 0
        try:
            _write_all(self._pix, self._pix_end, data)
            if due:
                os.fsync(self._pix.fileno())
            _write_all(self._log, self._log_end, line)
            if due:
                os.fsync(self._log.fileno())
        except BaseException:
            # Roll the frame in flight back so the next frame lands where it belongs.
            for f, end in ((self._pix, self._pix_end), (self._log, self._log_end)):
                try:
                    f.truncate(end)
                except OSError:  # pragma: no cover - recovery ignores the leftovers
                    pass
            raise
        self._pix_end += data.nbytes
        self._log_end += len(line)
        if self._shape is None:
            self._shape = (int(img.shape[0]), int(img.shape[1]))
            self._dtype = dtype
        self._n += 1

    def close(self) -> Path:
        """Assemble the sequence file and remove the partial recording.

        Idempotent: a second call returns the same path. If assembling fails (disk
        full...), the partial recording is kept; calling ``close`` again retries,
        and :func:`recover_sequence` works on it too.

        Returns
        -------
        Path of the ``.igs.mha`` file.
        """
        if self._result is not None:
            return self._result
        if not self._closed:
            self._closed = True
            try:
                for f in (self._pix, self._log):
                    os.fsync(f.fileno())
            finally:
                self._pix.close()
                self._log.close()
        # The writer saw every frame through; recovery is what checks the CRCs.
        self._result = _finalize(
            self._partial, self._dest, overwrite=self._overwrite, verify_crc=False
        )
        return self._result

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"SequenceWriter({str(self._dest)!r}, {self._n} frames, {state})"


def write_sequence(
    path: str | os.PathLike[str],
    frames: Iterable[TrackedFrame],
    header: SequenceHeader | None = None,
    *,
    compress: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write frames that are all in memory (one ``fsync`` at the end)."""
    with SequenceWriter(path, header, compress=compress, fsync_every=0, overwrite=overwrite) as w:
        for f in frames:
            w.write(f)
    return w.close()
