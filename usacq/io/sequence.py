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

The MetaImage part (:func:`read_metaimage_header`, :func:`load_metaimage_data`,
:func:`format_metaimage_header`, :data:`METAIMAGE_ELEMENT_TYPES`) knows nothing
of sequences, so a volume reader or writer can reuse it.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import operator
import os
import re
import shutil
import tempfile
import warnings
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any, Literal

import numpy as np
from numpy.typing import NDArray

from usacq.geometry import transform_from_mm, transform_to_mm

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

_log = logging.getLogger(__name__)

#: Format name and version of the partial-recording folder (``header.json``).
PARTIAL_FORMAT = "usacq-sequence-partial"
PARTIAL_VERSION = 1

#: MetaImage ``ElementType`` -> numpy dtype (byte order is set by the header).
METAIMAGE_ELEMENT_TYPES: Mapping[str, np.dtype[Any]] = MappingProxyType(
    {
        "MET_CHAR": np.dtype(np.int8),
        "MET_UCHAR": np.dtype(np.uint8),
        "MET_SHORT": np.dtype(np.int16),
        "MET_USHORT": np.dtype(np.uint16),
        "MET_INT": np.dtype(np.int32),
        "MET_UINT": np.dtype(np.uint32),
        "MET_LONG": np.dtype(np.int32),
        "MET_ULONG": np.dtype(np.uint32),
        "MET_LONG_LONG": np.dtype(np.int64),
        "MET_ULONG_LONG": np.dtype(np.uint64),
        "MET_FLOAT": np.dtype(np.float32),
        "MET_DOUBLE": np.dtype(np.float64),
    }
)
_DTYPE_TO_MET: dict[np.dtype[Any], str] = {}
for _name, _dt_ in METAIMAGE_ELEMENT_TYPES.items():
    _DTYPE_TO_MET.setdefault(_dt_, _name)  # MET_INT/MET_UINT win over MET_LONG/MET_ULONG
del _name, _dt_

_MM_PER_M = 1000.0
_NAME_RE = re.compile(r"[A-Za-z0-9_]+\Z")
_STATUS_RE = re.compile(r"[A-Z][A-Z0-9_]*\Z")
_ORIENTATION_RE = re.compile(r"[A-Z?]{2,3}\Z")
_IMAGE_TYPE_RE = re.compile(r"[A-Z][A-Z0-9_]*\Z")
_KEY_RE = re.compile(r"[^\s=]+\Z")
_SEQ_FIELD_RE = re.compile(r"Seq_Frame(\d+)_(.+)\Z")
_RESERVED_FIELDS = ("Timestamp", "UnfilteredTimestamp", "FrameNumber", "ImageStatus")

# Header keys this module interprets or always writes itself; every other
# non-per-frame key of a file is kept in ``SequenceHeader.extra``.
_STANDARD_KEYS = frozenset(
    k.lower()
    for k in (
        "ObjectType",
        "NDims",
        "AnatomicalOrientation",
        "BinaryData",
        "BinaryDataByteOrderMSB",
        "ElementByteOrderMSB",
        "CompressedData",
        "CompressedDataSize",
        "DimSize",
        "ElementNumberOfChannels",
        "ElementSpacing",
        "ElementSize",
        "Kinds",
        "Offset",
        "Position",
        "Origin",
        "TransformMatrix",
        "Rotation",
        "Orientation",
        "HeaderSize",
        "UltrasoundImageOrientation",
        "UltrasoundImageType",
        "ElementType",
        "ElementDataFile",
    )
)

_MAX_LINE = 1 << 20
_CHUNK = 1 << 20


class SequenceError(ValueError):
    """A sequence file, partial recording, frame or header is invalid.

    The message names the file (when there is one) and the field.
    """


class RecoveryWarning(UserWarning):
    """Frames of a partial recording were incomplete and left out of the recovered file."""


def _fail(where: str, msg: str) -> SequenceError:
    return SequenceError(f"{where}: {msg}" if where else msg)


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def _token(value: object, where: str, pattern: re.Pattern[str], what: str) -> str:
    if not isinstance(value, str) or not pattern.match(value):
        raise _fail(where, f"expected {what}, got {value!r}")
    return value


def _time(value: object, where: str) -> float:
    try:
        t = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise _fail(where, f"expected a time in s, got {value!r}") from None
    if math.isinf(t):
        raise _fail(where, f"expected a finite time in s (or nan = not recorded), got {t}")
    return t


def _image_dtype(dtype: np.dtype[Any], where: str) -> np.dtype[Any]:
    native = dtype.newbyteorder("=")
    if native not in _DTYPE_TO_MET:
        allowed = sorted({str(d) for d in _DTYPE_TO_MET})
        raise _fail(where, f"unsupported pixel type {dtype} (expected one of {allowed})")
    return native


def metaimage_element_type(dtype: np.dtype[Any] | type) -> str:
    """MetaImage ``ElementType`` for a numpy dtype (``uint8`` -> ``"MET_UCHAR"``)."""
    return _DTYPE_TO_MET[_image_dtype(np.dtype(dtype), "dtype")]


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class TrackedFrame:
    """One tracked ultrasound frame.

    Attributes
    ----------
    image : (H, W) ndarray
        ``uint8`` B-mode (``uint16``, ``float32`` and the other MetaImage pixel types
        are allowed). Stored as a read-only view, not copied: do not modify the array
        it was made from. ``H = W = 0`` for a tracking-only frame.
    timestamp : float, s
        Filtered acquisition time on the session clock (``nan``: not recorded).
    frame_number : int
        The source's frame counter (PLUS ``FrameNumber``), >= 0.
    unfiltered_timestamp : float, s, optional
        Raw arrival time; defaults to ``timestamp``.
    transforms : mapping of str to (4, 4) float
        ``"ProbeToReference"``, ``"ImageToProbe"``... (PLUS ``<From>To<To>`` names,
        without the ``Transform`` suffix), **metres**. A transform whose status is
        ``"OK"`` must be finite with last row ``[0, 0, 0, 1]``; an invalid one may hold
        anything (``nan``).
    transform_status : mapping of str to str
        ``"OK"`` or ``"INVALID"`` (or another PLUS status token) per transform;
        missing entries are ``"OK"``.
    image_status : str
        ``"OK"`` or ``"INVALID"``.
    fields : mapping of str to str or (k,) float
        Custom per-frame fields, e.g. ``"SensorWrench"`` (6,) in N and N m,
        ``"ForceSetpoint"`` (1,) in N. Written verbatim; a string that parses as
        numbers reads back as a vector, and surrounding whitespace is not kept.
    """

    image: NDArray[Any]
    timestamp: float
    frame_number: int
    unfiltered_timestamp: float | None = None
    transforms: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    transform_status: Mapping[str, str] = field(default_factory=dict)
    image_status: str = "OK"
    fields: Mapping[str, str | NDArray[np.float64]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray):
            img = np.asarray(img)
        if img.ndim != 2:
            raise _fail("image", f"expected shape (H, W), got {img.shape}")
        _image_dtype(img.dtype, "image")
        view = img.view()
        object.__setattr__(self, "image", _readonly(view))

        t = _time(self.timestamp, "timestamp")
        object.__setattr__(self, "timestamp", t)
        u = (
            t
            if self.unfiltered_timestamp is None
            else _time(self.unfiltered_timestamp, "unfiltered_timestamp")
        )
        object.__setattr__(self, "unfiltered_timestamp", u)
        if isinstance(self.frame_number, bool):
            raise _fail("frame_number", f"expected an integer >= 0, got {self.frame_number!r}")
        try:
            n = operator.index(self.frame_number)
        except TypeError:
            raise _fail(
                "frame_number", f"expected an integer >= 0, got {self.frame_number!r}"
            ) from None
        if n < 0:
            raise _fail("frame_number", f"expected an integer >= 0, got {n}")
        object.__setattr__(self, "frame_number", n)

        for key in ("transforms", "transform_status", "fields"):
            if not isinstance(getattr(self, key), Mapping):
                raise _fail(key, f"expected a mapping, got {type(getattr(self, key)).__name__}")
        statuses = dict(self.transform_status)
        for name in statuses:
            if name not in self.transforms:
                raise _fail(f"transform_status[{name!r}]", "status given for a missing transform")
        transforms: dict[str, NDArray[np.float64]] = {}
        clean_status: dict[str, str] = {}
        for name, value in self.transforms.items():
            where = f"transforms[{name!r}]"
            _token(name, where, _NAME_RE, "a name of letters, digits and _")
            status = _token(
                statuses.get(name, "OK"),
                f"transform_status[{name!r}]",
                _STATUS_RE,
                "a status token such as 'OK' or 'INVALID'",
            )
            try:
                m = np.array(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise _fail(where, f"expected numbers, got {type(value).__name__}") from None
            if m.shape != (4, 4):
                raise _fail(where, f"expected shape (4, 4), got {m.shape}")
            if status == "OK":
                if not np.all(np.isfinite(m)):
                    raise _fail(where, "non-finite value in a transform with status OK")
                if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
                    raise _fail(where, f"last row must be [0, 0, 0, 1], got {m[3].tolist()}")
            transforms[name] = _readonly(m)
            clean_status[name] = status
        object.__setattr__(self, "transforms", transforms)
        object.__setattr__(self, "transform_status", clean_status)

        _token(self.image_status, "image_status", _STATUS_RE, "a status token such as 'OK'")

        fields: dict[str, str | NDArray[np.float64]] = {}
        for name, fv in self.fields.items():
            where = f"fields[{name!r}]"
            _token(name, where, _NAME_RE, "a name of letters, digits and _")
            if name in _RESERVED_FIELDS or name.endswith(("Transform", "TransformStatus")):
                raise _fail(where, "name is reserved for a standard PLUS field or a transform")
            if isinstance(fv, str):
                if "\n" in fv or "\r" in fv:
                    raise _fail(where, "a string field cannot contain a line break")
                fields[name] = fv
                continue
            try:
                v = np.array(fv, dtype=np.float64)
            except (TypeError, ValueError):
                raise _fail(
                    where, f"expected a string or numbers, got {type(fv).__name__}"
                ) from None
            if v.ndim == 0:
                v = v.reshape(1)
            if v.ndim != 1 or v.size == 0:
                raise _fail(where, f"expected a string or a non-empty vector, got shape {v.shape}")
            fields[name] = _readonly(v)
        object.__setattr__(self, "fields", fields)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the image."""
        h, w = self.image.shape
        return int(h), int(w)

    def transform_ok(self, name: str) -> bool:
        """Whether the frame has transform ``name`` with status ``"OK"``."""
        return self.transform_status.get(name) == "OK"


def _spacing(value: object) -> tuple[float, float]:
    try:
        sx, sy = (float(v) for v in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise _fail("element_spacing", f"expected (sx, sy) in m, got {value!r}") from None
    for s in (sx, sy):
        if not (math.isfinite(s) and s > 0):
            raise _fail("element_spacing", f"expected finite spacings > 0 m, got {(sx, sy)}")
    return sx, sy


@dataclass(frozen=True)
class SequenceHeader:
    """Sequence-wide metadata.

    Attributes
    ----------
    image_orientation : str
        PLUS ``UltrasoundImageOrientation``: ``"MF"`` (marked side of the transducer on
        the image's left, far rows at the bottom), ``"UF"``, ``"MN"``, ``"UN"``; a third
        letter for 3D (``"MFA"``); ``"??"`` when unknown.
    image_type : str
        PLUS ``UltrasoundImageType``: ``"BRIGHTNESS"``, ``"RF_REAL"``, ``"RGB_COLOR"``...
    element_spacing : (2,) float, m
        Pixel size along image x (columns) and y (rows). The image frame's coordinates
        are ``pixel index x spacing``; every ``Image*`` transform is relative to them.
        The default, 1 mm, is PLUS's ``ElementSpacing = 1 1 1``.
    dimensions : (2,) int or None
        ``(W, H)`` of every frame; ``None`` until known (the writer takes it from the
        first frame and checks it against a given value).
    element_type : str or None
        MetaImage pixel type, ``"MET_UCHAR"`` for ``uint8``; ``None`` until known.
    extra : tuple of (str, str)
        Further header lines, in order (unknown keys of a file read are kept here,
        e.g. PLUS's ``CenterOfRotation``); written after ``UltrasoundImageType``.
    """

    image_orientation: str = "MF"
    image_type: str = "BRIGHTNESS"
    element_spacing: tuple[float, float] = (1e-3, 1e-3)
    dimensions: tuple[int, int] | None = None
    element_type: str | None = None
    extra: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        _token(
            self.image_orientation,
            "image_orientation",
            _ORIENTATION_RE,
            "a PLUS orientation such as 'MF' or '??'",
        )
        _token(self.image_type, "image_type", _IMAGE_TYPE_RE, "a token such as 'BRIGHTNESS'")
        object.__setattr__(self, "element_spacing", _spacing(self.element_spacing))
        if self.dimensions is not None:
            try:
                w, h = (operator.index(v) for v in self.dimensions)
            except (TypeError, ValueError):
                raise _fail(
                    "dimensions", f"expected (W, H) integers, got {self.dimensions!r}"
                ) from None
            if w < 0 or h < 0:
                raise _fail("dimensions", f"expected (W, H) >= 0, got {(w, h)}")
            object.__setattr__(self, "dimensions", (w, h))
        if self.element_type is not None and self.element_type not in METAIMAGE_ELEMENT_TYPES:
            raise _fail(
                "element_type",
                f"unknown MetaImage type {self.element_type!r} "
                f"(expected one of {sorted(METAIMAGE_ELEMENT_TYPES)})",
            )
        pairs = self.extra.items() if isinstance(self.extra, Mapping) else self.extra
        extra: list[tuple[str, str]] = []
        for item in pairs:
            try:
                key, value = item
            except (TypeError, ValueError):
                raise _fail("extra", f"expected (key, value) pairs, got {item!r}") from None
            where = f"extra[{key!r}]"
            if not isinstance(key, str) or not _KEY_RE.match(key):
                raise _fail(where, "a key must be non-empty, without spaces or '='")
            if key.lower() in _STANDARD_KEYS or _SEQ_FIELD_RE.match(key):
                raise _fail(where, "key is written by the sequence writer itself")
            value = str(value)
            if "\n" in value or "\r" in value:
                raise _fail(where, "a value cannot contain a line break")
            extra.append((key, value.strip()))
        object.__setattr__(self, "extra", tuple(extra))

    @property
    def dtype(self) -> np.dtype[Any] | None:
        """numpy dtype of the pixels (native byte order), if known."""
        return None if self.element_type is None else METAIMAGE_ELEMENT_TYPES[self.element_type]


@dataclass(frozen=True, eq=False)
class TrackedSequence:
    """A sweep read from a sequence file.

    Attributes
    ----------
    header : SequenceHeader
        With ``dimensions`` and ``element_type`` set.
    images : (N, H, W) ndarray
        All frames; a read-only ``numpy.memmap`` of the file when the data is
        uncompressed, an in-memory array otherwise.
    frames : tuple of TrackedFrame
        ``frames[i].image`` is a view of ``images[i]``.
    path : Path or None
        The file it was read from.
    """

    header: SequenceHeader
    images: NDArray[Any]
    frames: tuple[TrackedFrame, ...]
    path: Path | None = None

    def __post_init__(self) -> None:
        frames = tuple(self.frames)
        imgs = self.images
        if imgs.ndim != 3:
            raise _fail("images", f"expected shape (N, H, W), got {imgs.shape}")
        if len(frames) != imgs.shape[0]:
            raise _fail("frames", f"{len(frames)} frames but {imgs.shape[0]} images")
        w_h = (int(imgs.shape[2]), int(imgs.shape[1]))
        if self.header.dimensions is not None and self.header.dimensions != w_h:
            raise _fail("header.dimensions", f"{self.header.dimensions} but images are {w_h}")
        object.__setattr__(self, "frames", frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[TrackedFrame]:
        return iter(self.frames)

    def __getitem__(self, index: int) -> TrackedFrame:
        return self.frames[index]

    @property
    def timestamps(self) -> NDArray[np.float64]:
        """(N,) filtered timestamps, s."""
        return np.array([f.timestamp for f in self.frames], dtype=np.float64)

    @property
    def frame_numbers(self) -> NDArray[np.int64]:
        """(N,) frame numbers."""
        return np.array([f.frame_number for f in self.frames], dtype=np.int64)

    @property
    def transform_names(self) -> tuple[str, ...]:
        """Names of all transforms present in any frame, in order of first appearance."""
        seen: dict[str, None] = {}
        for f in self.frames:
            for name in f.transforms:
                seen.setdefault(name, None)
        return tuple(seen)


def frames_transform(
    sequence: TrackedSequence | Iterable[TrackedFrame],
    name: str,
    *,
    invalid: Literal["nan", "keep", "raise"] = "nan",
) -> NDArray[np.float64]:
    """Stack one transform over all frames.

    Parameters
    ----------
    sequence : TrackedSequence or iterable of TrackedFrame
    name : str
        E.g. ``"ProbeToReference"``.
    invalid : {"nan", "keep", "raise"}
        What to do with frames whose transform status is not ``"OK"``: fill with
        ``nan`` (default), return the stored matrix, or raise. Frames lacking the
        transform are ``nan`` (or raise).

    Returns
    -------
    (N, 4, 4) float64 ndarray, metres.

    Raises
    ------
    KeyError
        If no frame has the transform.
    SequenceError
        With ``invalid="raise"``, naming the first frame that is missing or invalid.
    """
    if invalid not in ("nan", "keep", "raise"):
        raise ValueError(f"invalid: expected 'nan', 'keep' or 'raise', got {invalid!r}")
    frames = sequence.frames if isinstance(sequence, TrackedSequence) else tuple(sequence)
    out = np.full((len(frames), 4, 4), np.nan)
    seen = False
    for i, f in enumerate(frames):
        m = f.transforms.get(name)
        if m is None:
            if invalid == "raise":
                raise _fail(f"frame {i} (FrameNumber {f.frame_number})", f"no {name!r} transform")
            continue
        seen = True
        status = f.transform_status[name]
        if status != "OK":
            if invalid == "raise":
                raise _fail(f"frame {i} (FrameNumber {f.frame_number})", f"{name} is {status}")
            if invalid == "nan":
                continue
        out[i] = m
    if frames and not seen:
        names = sorted({n for f in frames for n in f.transforms})
        raise KeyError(f"no frame has a {name!r} transform (the sequence has {names})")
    return out


# --------------------------------------------------------------------------- MetaImage


@dataclass(frozen=True)
class MetaImageHeader:
    """The text header of a MetaImage file (``.mha`` / ``.mhd``).

    Attributes
    ----------
    path : Path
        The header file.
    fields : tuple of (str, str)
        ``key = value`` lines in file order, values stripped, up to and including
        ``ElementDataFile``.
    data_offset : int
        Byte offset just after the ``ElementDataFile`` line (where ``LOCAL`` data starts).
    """

    path: Path
    fields: tuple[tuple[str, str], ...]
    data_offset: int

    def get(self, key: str, default: str | None = None) -> str | None:
        """Value of ``key`` (case-insensitive; the last occurrence wins)."""
        k = key.lower()
        for name, value in reversed(self.fields):
            if name.lower() == k:
                return value
        return default

    def require(self, key: str) -> str:
        value = self.get(key)
        if value is None:
            raise _fail(f"{self.path}", f"{key}: missing header field")
        return value

    def numbers(self, key: str, count: int | None = None) -> tuple[float, ...] | None:
        """Whitespace-separated numbers of ``key`` (``None`` when absent)."""
        value = self.get(key)
        if value is None:
            return None
        return _parse_floats(value, f"{self.path}: {key}", count)

    def integers(self, key: str, count: int | None = None) -> tuple[int, ...] | None:
        """Whitespace-separated non-negative integers of ``key`` (``None`` when absent)."""
        value = self.get(key)
        if value is None:
            return None
        out = []
        for tok in value.split():
            try:
                n = int(tok)
            except ValueError:
                raise _fail(
                    f"{self.path}", f"{key}: expected integers >= 0, got {value!r}"
                ) from None
            if n < 0:
                raise _fail(f"{self.path}", f"{key}: expected integers >= 0, got {value!r}")
            out.append(n)
        if count is not None and len(out) != count:
            raise _fail(f"{self.path}", f"{key}: expected {count} integers, got {value!r}")
        return tuple(out)

    def flag(self, key: str, default: bool = False) -> bool:
        """A ``True``/``False`` field (``1``/``0`` accepted)."""
        value = self.get(key)
        if value is None:
            return default
        v = value.lower()
        if v in ("true", "1"):
            return True
        if v in ("false", "0"):
            return False
        raise _fail(f"{self.path}", f"{key}: expected True or False, got {value!r}")


def _parse_floats(value: str, where: str, count: int | None = None) -> tuple[float, ...]:
    try:
        out = tuple(float(tok) for tok in value.split())
    except ValueError:
        raise _fail(where, f"expected numbers, got {value!r}") from None
    if count is not None and len(out) != count:
        raise _fail(where, f"expected {count} numbers, got {len(out)}")
    return out


def read_metaimage_header(path: str | os.PathLike[str]) -> MetaImageHeader:
    """Read the text header of a MetaImage file, up to ``ElementDataFile``.

    Tolerates CRLF line endings, blank lines, padding spaces (PLUS pads values it
    patches later) and any key order. Reads line by line, so the pixel data of a
    ``LOCAL`` file is never touched.

    Raises
    ------
    SequenceError
        If the file is missing, a line is not ``key = value`` text, or the header
        has no ``ElementDataFile`` line; the message names the file and the line.
    """
    p = Path(path)
    if not p.is_file():
        raise SequenceError(f"{p}: no such file")
    fields: list[tuple[str, str]] = []
    with open(p, "rb") as f:
        line_no = 0
        while True:
            raw = f.readline(_MAX_LINE)
            line_no += 1
            if not raw:
                raise _fail(f"{p}", "ElementDataFile: missing (the header never ends)")
            if len(raw) >= _MAX_LINE and not raw.endswith(b"\n"):
                raise _fail(f"{p}", f"header line {line_no}: longer than 1 MiB (binary data?)")
            try:
                text = raw.decode("utf-8").rstrip("\r\n")
            except UnicodeDecodeError:
                raise _fail(
                    f"{p}",
                    f"header line {line_no}: not text (binary data before ElementDataFile?)",
                ) from None
            if not text.strip():
                continue
            key, sep, value = text.partition("=")
            key = key.strip()
            if not sep or not key or any(c.isspace() for c in key):
                shown = text if len(text) <= 60 else text[:57] + "..."
                raise _fail(f"{p}", f"header line {line_no}: expected 'key = value', got {shown!r}")
            fields.append((key, value.strip()))
            if key.lower() == "elementdatafile":
                return MetaImageHeader(p, tuple(fields), f.tell())


def format_metaimage_header(fields: Iterable[tuple[str, str]]) -> bytes:
    """``key = value`` lines joined with ``\\n`` (the last must be ``ElementDataFile``)."""
    out = []
    for key, value in fields:
        if not _KEY_RE.match(key) or "\n" in value or "\r" in value:
            raise SequenceError(f"header field {key!r}: invalid key or value {value!r}")
        out.append(f"{key} = {value}\n")
    return "".join(out).encode("utf-8")


def _data_source(header: MetaImageHeader, nbytes: int) -> tuple[Path, int, int]:
    """(file, offset, bytes available) of the pixel data described by a header."""
    edf = header.require("ElementDataFile")
    if edf.upper() == "LOCAL":
        src, offset = header.path, header.data_offset
    elif edf.upper().startswith("LIST") or "%" in edf or len(edf.split()) > 1:
        raise _fail(f"{header.path}", f"ElementDataFile: file lists are not supported ({edf!r})")
    else:
        src = header.path.parent / edf
        if not src.is_file():
            raise _fail(f"{header.path}", f"ElementDataFile: data file {src} not found")
        hs = header.get("HeaderSize")
        offset = 0
        if hs is not None:
            try:
                offset = int(hs)
            except ValueError:
                raise _fail(
                    f"{header.path}", f"HeaderSize: expected an integer, got {hs!r}"
                ) from None
            if offset == -1:  # MetaIO: the data is the last nbytes of the file
                offset = max(0, src.stat().st_size - nbytes)
            elif offset < 0:
                raise _fail(f"{header.path}", f"HeaderSize: expected >= 0 or -1, got {offset}")
    return src, offset, src.stat().st_size - offset


def _inflate(
    header: MetaImageHeader, src: Path, offset: int, available: int, nbytes: int
) -> Iterator[bytes]:
    """Yield the decompressed pixel bytes in chunks; exactly ``nbytes`` in total."""
    csize_s = header.get("CompressedDataSize")
    if csize_s is None:
        csize = available
    else:
        try:
            csize = int(csize_s)
        except ValueError:
            raise _fail(
                f"{header.path}", f"CompressedDataSize: expected an integer, got {csize_s!r}"
            ) from None
        if csize > available:
            raise _fail(
                f"{header.path}",
                f"CompressedDataSize = {csize} but only {available} bytes of data follow in "
                f"{src.name} (truncated?)",
            )
    d = zlib.decompressobj(zlib.MAX_WBITS | 32)  # zlib or gzip stream
    produced = 0
    remaining = csize

    def check(out: bytes) -> None:
        if produced + len(out) > nbytes:
            raise _fail(
                f"{header.path}",
                f"compressed pixel data inflates to more than the {nbytes} bytes "
                "DimSize and ElementType need",
            )

    with open(src, "rb") as f:
        f.seek(offset)
        try:
            while not d.eof:
                if d.unconsumed_tail:
                    data = d.unconsumed_tail
                else:
                    data = f.read(min(_CHUNK, remaining)) if remaining > 0 else b""
                    remaining -= len(data)
                    if not data:
                        break
                out = d.decompress(data, _CHUNK)
                check(out)
                produced += len(out)
                if out:
                    yield out
            out = d.flush()
            check(out)
            produced += len(out)
            if out:
                yield out
        except zlib.error as exc:
            raise _fail(
                f"{header.path}", f"compressed pixel data is corrupt or truncated ({exc})"
            ) from None
    if produced != nbytes:
        raise _fail(
            f"{header.path}",
            f"compressed pixel data inflates to {produced} bytes, but DimSize and "
            f"ElementType need {nbytes} (truncated?)",
        )


def _pixel_dtype(header: MetaImageHeader, dtype: np.dtype[Any]) -> np.dtype[Any]:
    msb = header.flag("BinaryDataByteOrderMSB", header.flag("ElementByteOrderMSB", False))
    return dtype.newbyteorder(">" if msb else "<")


def load_metaimage_data(
    header: MetaImageHeader,
    shape: tuple[int, ...],
    dtype: np.dtype[Any] | type,
    *,
    mmap: bool = True,
) -> NDArray[Any]:
    """Load the pixel data a MetaImage header describes.

    Handles ``ElementDataFile = LOCAL`` or a separate ``.raw`` / ``.zraw`` file
    (relative to the header), ``CompressedData`` (zlib; gzip accepted) with or
    without ``CompressedDataSize``, and either byte order.

    Parameters
    ----------
    header : MetaImageHeader
    shape : tuple of int
        numpy (C-order) shape of the data, e.g. ``(N, H, W)`` for ``DimSize = W H N``.
    dtype : numpy dtype
        From ``ElementType`` (:data:`METAIMAGE_ELEMENT_TYPES`).
    mmap : bool
        Memory-map uncompressed little-endian data (read-only) instead of reading it.

    Raises
    ------
    SequenceError
        If the data file is missing, shorter than ``shape`` needs (truncated), or
        the compressed stream is corrupt or of the wrong size.
    """
    dt = _pixel_dtype(header, np.dtype(dtype))
    nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    src, offset, available = _data_source(header, nbytes)
    native = dt.newbyteorder("=")
    if header.flag("CompressedData", False):
        out = np.empty(nbytes, dtype=np.uint8)
        pos = 0
        for chunk in _inflate(header, src, offset, available, nbytes):
            out[pos : pos + len(chunk)] = np.frombuffer(chunk, dtype=np.uint8)
            pos += len(chunk)
        return out.view(dt).reshape(shape).astype(native, copy=False)
    if available < nbytes:
        raise _fail(
            f"{header.path}",
            f"pixel data truncated: DimSize and ElementType need {nbytes} bytes, "
            f"{max(available, 0)} follow in {src.name}",
        )
    if nbytes == 0:
        return np.zeros(shape, dtype=native)
    if mmap and dt == native:
        return np.memmap(src, dtype=dt, mode="r", offset=offset, shape=shape)
    arr = np.fromfile(src, dtype=dt, count=nbytes // dt.itemsize, offset=offset)
    return arr.reshape(shape).astype(native, copy=False)


# --------------------------------------------------------------------------- reading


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


# --------------------------------------------------------------------------- writing


def _fmt(v: float) -> str:
    """Shortest exact text for a float; integers without a decimal point, no ``-0``."""
    x = float(v)
    if x == 0.0:
        return "0"
    if math.isfinite(x) and x.is_integer() and abs(x) < 1e16:
        return str(int(x))
    return repr(x)


def _frame_record(frame: TrackedFrame, offset: int, data: memoryview, dtype: str) -> str:
    rec = {
        "offset": offset,
        "nbytes": data.nbytes,
        "crc32": zlib.crc32(data),
        "shape": list(frame.shape),
        "dtype": dtype,
        "timestamp": frame.timestamp,
        "unfiltered_timestamp": frame.unfiltered_timestamp,
        "frame_number": frame.frame_number,
        "image_status": frame.image_status,
        "transforms": {k: m.ravel().tolist() for k, m in frame.transforms.items()},
        "transform_status": dict(frame.transform_status),
        "fields": {k: v if isinstance(v, str) else v.tolist() for k, v in frame.fields.items()},
    }
    return json.dumps(rec, separators=(",", ":")) + "\n"


def _frame_lines(i: int, frame: TrackedFrame) -> list[tuple[str, str]]:
    """Header fields of one frame, in PLUS's documented order, file units (mm)."""
    p = f"Seq_Frame{i:04d}_"
    out: list[tuple[str, str]] = []
    for name, m in frame.transforms.items():
        mm = transform_to_mm(m)
        out.append((f"{p}{name}Transform", " ".join(_fmt(x) for x in mm.ravel())))
        out.append((f"{p}{name}TransformStatus", frame.transform_status[name]))
    out.append((f"{p}Timestamp", _fmt(frame.timestamp)))
    u = frame.timestamp if frame.unfiltered_timestamp is None else frame.unfiltered_timestamp
    out.append((f"{p}UnfilteredTimestamp", _fmt(u)))
    out.append((f"{p}FrameNumber", str(frame.frame_number)))
    out.append((f"{p}ImageStatus", frame.image_status))
    for name, value in frame.fields.items():
        text = value if isinstance(value, str) else " ".join(_fmt(x) for x in value)
        out.append((f"{p}{name}", text))
    return out


def _sequence_fields(
    header: SequenceHeader,
    width: int,
    height: int,
    n: int,
    element_type: str,
    compressed_size: int | None,
    frame_fields: list[tuple[str, str]],
) -> list[tuple[str, str]]:
    """All header fields of a sequence file in PLUS's order."""
    sx, sy = (s * _MM_PER_M for s in header.element_spacing)
    fields = [
        ("ObjectType", "Image"),
        ("NDims", "3"),
        ("AnatomicalOrientation", "RAI"),
        ("BinaryData", "True"),
        ("BinaryDataByteOrderMSB", "False"),
    ]
    if compressed_size is None:
        fields.append(("CompressedData", "False"))
    else:
        fields += [("CompressedData", "True"), ("CompressedDataSize", str(compressed_size))]
    fields += [
        ("DimSize", f"{width} {height} {n}"),
        ("ElementNumberOfChannels", "1"),
        ("ElementSpacing", f"{_fmt(sx)} {_fmt(sy)} 1"),
        ("Kinds", "domain domain list"),
        ("Offset", "0 0 0"),
        ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
        ("UltrasoundImageOrientation", header.image_orientation),
        ("UltrasoundImageType", header.image_type),
        *header.extra,
        *frame_fields,
        ("ElementType", element_type),
        ("ElementDataFile", "LOCAL"),
    ]
    return fields


def _write_all(f: IO[bytes], offset: int, data: bytes | memoryview) -> None:
    f.seek(offset)
    view = memoryview(data).cast("B")
    while view.nbytes:
        n = f.write(view)
        if n is None:  # pragma: no cover - only for non-blocking files
            n = 0
        view = view[n:]


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - Windows cannot open folders
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _header_to_json(h: SequenceHeader) -> dict[str, Any]:
    return {
        "image_orientation": h.image_orientation,
        "image_type": h.image_type,
        "element_spacing": list(h.element_spacing),
        "dimensions": None if h.dimensions is None else list(h.dimensions),
        "element_type": h.element_type,
        "extra": [list(kv) for kv in h.extra],
    }


def _header_from_json(d: Mapping[str, Any]) -> SequenceHeader:
    dims = d.get("dimensions")
    return SequenceHeader(
        image_orientation=d["image_orientation"],
        image_type=d["image_type"],
        element_spacing=tuple(d["element_spacing"]),  # type: ignore[arg-type]
        dimensions=None if dims is None else (int(dims[0]), int(dims[1])),
        element_type=d.get("element_type"),
        extra=tuple((str(k), str(v)) for k, v in d.get("extra", [])),
    )


def _partial_dir(dest: Path) -> Path:
    return dest.with_name(dest.name + ".partial")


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
        self._partial = _partial_dir(dest)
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


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class PartialRecording:
    """What a partial recording folder holds.

    Attributes
    ----------
    path : Path
        The ``<name>.partial`` folder.
    dest : Path
        The sequence file it was recording to.
    header : SequenceHeader
    compress : bool
    n_frames : int
        Complete frames (record and pixels present, CRC correct).
    dropped : tuple of str
        One reason per incomplete frame (the frame in flight, a truncated pixel chunk...).
    """

    path: Path
    dest: Path
    header: SequenceHeader
    compress: bool
    n_frames: int
    dropped: tuple[str, ...]

    @property
    def n_dropped(self) -> int:
        return len(self.dropped)


@dataclass(frozen=True)
class _Record:
    offset: int
    nbytes: int
    frame: TrackedFrame  # with a zero-stride stand-in image of the right shape and dtype


def _record(raw: bytes) -> tuple[_Record, int]:
    """Parse and validate one ``frames.jsonl`` line; returns the record and its CRC-32."""
    rec = json.loads(raw)
    shape = tuple(int(v) for v in rec["shape"])
    stand_in = np.broadcast_to(np.zeros((), dtype=np.dtype(rec["dtype"])), shape)
    frame = TrackedFrame(
        image=stand_in,
        timestamp=rec["timestamp"],
        frame_number=rec["frame_number"],
        unfiltered_timestamp=rec["unfiltered_timestamp"],
        transforms={
            k: np.array(v, dtype=np.float64).reshape(4, 4) for k, v in rec["transforms"].items()
        },
        transform_status=rec["transform_status"],
        image_status=rec["image_status"],
        fields={
            k: v if isinstance(v, str) else np.array(v, dtype=np.float64)
            for k, v in rec["fields"].items()
        },
    )
    offset, nbytes = int(rec["offset"]), int(rec["nbytes"])
    if offset < 0 or nbytes != stand_in.size * stand_in.itemsize:
        raise ValueError(f"byte range {offset}+{nbytes} does not fit image {shape}")
    return _Record(offset, nbytes, frame), int(rec["crc32"])


def _scan_partial(
    partial_dir: str | os.PathLike[str], *, verify_crc: bool = True
) -> tuple[PartialRecording, list[_Record], int]:
    folder = Path(partial_dir)
    hp = folder / "header.json"
    try:
        meta = json.loads(hp.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise SequenceError(
            f"{folder}: not a usacq partial recording (header.json missing or unreadable)"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != PARTIAL_FORMAT:
        raise SequenceError(f"{hp}: format is not {PARTIAL_FORMAT!r}")
    if meta.get("version") != PARTIAL_VERSION:
        raise SequenceError(
            f"{hp}: version {meta.get('version')!r} (this reader knows {PARTIAL_VERSION})"
        )
    try:
        header = _header_from_json(meta["header"])
        dest = folder.parent / str(meta["dest"])
        compress = bool(meta.get("compress", False))
        level = int(meta.get("compression_level", 6))
    except (KeyError, TypeError, ValueError) as exc:
        raise SequenceError(f"{hp}: malformed ({exc})") from None
    pix = folder / "pixels.raw"
    pix_size = pix.stat().st_size if pix.is_file() else 0
    try:
        lines = (folder / "frames.jsonl").read_bytes().split(b"\n")
    except OSError:
        lines = [b""]
    complete, tail = lines[:-1], lines[-1]
    records: list[_Record] = []
    dropped: list[str] = []
    covered = 0
    ref: tuple[tuple[int, int], np.dtype[Any]] | None = None
    with open(pix if pix.is_file() else os.devnull, "rb") as pf:
        for k, raw in enumerate(complete):
            where = f"frames.jsonl record {k}"
            try:
                rec, crc = _record(raw)
            except (ValueError, TypeError, KeyError, AttributeError) as exc:
                dropped.append(f"{where}: invalid ({exc})")
                continue
            end = rec.offset + rec.nbytes
            covered = max(covered, end)
            where = f"{where} (FrameNumber {rec.frame.frame_number})"
            if end > pix_size:
                have = max(0, pix_size - rec.offset)
                dropped.append(f"{where}: pixels truncated ({have} of {rec.nbytes} bytes on disk)")
                continue
            if verify_crc:
                pf.seek(rec.offset)
                if zlib.crc32(pf.read(rec.nbytes)) != crc:
                    dropped.append(f"{where}: pixel CRC mismatch")
                    continue
            key = (rec.frame.shape, rec.frame.image.dtype)
            if ref is None:
                ref = key
            elif key != ref:
                dropped.append(f"{where}: image {key} differs from the first frame's {ref}")
                continue
            records.append(rec)
    if tail.strip():
        dropped.append(f"frames.jsonl record {len(complete)}: incomplete (the frame in flight)")
    elif pix_size > covered:
        dropped.append(
            f"pixels.raw: {pix_size - covered} bytes past the last record "
            "(the frame in flight, its record never written)"
        )
    info = PartialRecording(folder, dest, header, compress, len(records), tuple(dropped))
    return info, records, level


def inspect_partial(partial_dir: str | os.PathLike[str]) -> PartialRecording:
    """Look at a partial recording without changing it.

    Raises
    ------
    SequenceError
        If the folder is not a usacq partial recording.
    """
    return _scan_partial(partial_dir)[0]


def _copy_ranges(
    src: Path, ranges: list[tuple[int, int]], out: IO[bytes], compressor: Any = None
) -> int:
    """Copy byte ranges of ``src`` to ``out`` (through ``compressor``); bytes written."""
    merged: list[list[int]] = []
    for off, nb in ranges:
        if merged and merged[-1][0] + merged[-1][1] == off:
            merged[-1][1] += nb
        else:
            merged.append([off, nb])
    written = 0
    with open(src, "rb") as f:
        for off, nb in merged:
            f.seek(off)
            left = nb
            while left:
                chunk = f.read(min(_CHUNK, left))
                if not chunk:
                    raise SequenceError(f"{src}: shorter than its frame records")
                left -= len(chunk)
                data = compressor.compress(chunk) if compressor is not None else chunk
                out.write(data)
                written += len(data)
    if compressor is not None:
        data = compressor.flush()
        out.write(data)
        written += len(data)
    return written


def _assemble(info: PartialRecording, records: list[_Record], level: int, dest: Path) -> None:
    header = info.header
    if records:
        h, w = records[0].frame.shape
        dtype = records[0].frame.image.dtype
    else:
        w, h = header.dimensions if header.dimensions is not None else (0, 0)
        dtype = header.dtype if header.dtype is not None else np.dtype(np.uint8)
    element_type = metaimage_element_type(dtype)
    frame_fields = [kv for i, r in enumerate(records) for kv in _frame_lines(i, r.frame)]
    ranges = [(r.offset, r.nbytes) for r in records]
    pix = info.path / "pixels.raw"
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    zpath = info.path / "pixels.zlib"
    try:
        with os.fdopen(fd, "wb") as out:
            if info.compress:
                with open(zpath, "wb") as z:
                    csize = _copy_ranges(pix, ranges, z, zlib.compressobj(level))
                out.write(
                    format_metaimage_header(
                        _sequence_fields(
                            header, w, h, len(records), element_type, csize, frame_fields
                        )
                    )
                )
                with open(zpath, "rb") as z:
                    shutil.copyfileobj(z, out, _CHUNK)
            else:
                out.write(
                    format_metaimage_header(
                        _sequence_fields(
                            header, w, h, len(records), element_type, None, frame_fields
                        )
                    )
                )
                if ranges:
                    _copy_ranges(pix, ranges, out)
            out.flush()
            os.fsync(out.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    finally:
        if zpath.exists():
            zpath.unlink()


def _finalize(
    partial: Path, dest: Path | None, *, overwrite: bool, verify_crc: bool = True
) -> Path:
    info, records, level = _scan_partial(partial, verify_crc=verify_crc)
    target = info.dest if dest is None else Path(dest)
    if target.exists() and not overwrite:
        raise FileExistsError(
            f"{target}: already exists; the partial recording {partial} is kept "
            "(pass overwrite=True or another destination)"
        )
    if info.dropped:
        msg = (
            f"{partial}: recovered {info.n_frames} complete frame(s) into {target.name}; "
            f"dropped {info.n_dropped}: " + "; ".join(info.dropped)
        )
        _log.warning(msg)
        warnings.warn(msg, RecoveryWarning, stacklevel=3)
    _assemble(info, records, level, target)
    shutil.rmtree(partial)
    return target


def recover_sequence(
    partial_dir: str | os.PathLike[str],
    dest: str | os.PathLike[str] | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Rebuild a valid sequence file from a recording whose writer never closed.

    Keeps every frame whose record is complete and whose pixels are on disk with
    the right CRC; the others (normally only the frame in flight) are dropped,
    counted and reported with a :class:`RecoveryWarning` (and a log warning). The
    file is assembled atomically; the partial folder is removed afterwards.

    Parameters
    ----------
    partial_dir : path-like
        The ``<name>.partial`` folder.
    dest : path-like, optional
        Where to write; default: the file the recording was meant for.
    overwrite : bool
        Replace an existing ``dest``.

    Returns
    -------
    Path of the recovered file. :func:`inspect_partial` tells beforehand what it
    will hold.
    """
    return _finalize(Path(partial_dir), None if dest is None else Path(dest), overwrite=overwrite)
