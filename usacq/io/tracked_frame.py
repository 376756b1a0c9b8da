"""Tracked frames and sequence headers: the records of a PLUS sequence file, and their
header fields (the second layer of :mod:`usacq.io.sequence`).

Units: metres inside usacq, millimetres in the file (``docs/formats.md``).
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from usacq.geometry import as_pixel_spacing, transform_to_mm
from usacq.io.metaimage import (
    _KEY_RE,
    METAIMAGE_ELEMENT_TYPES,
    _fail,
    _image_dtype,
    _readonly,
)

__all__ = [
    "SequenceHeader",
    "TrackedFrame",
    "TrackedSequence",
    "frames_transform",
]

_MM_PER_M = 1000.0


_NAME_RE = re.compile(r"[A-Za-z0-9_]+\Z")


_STATUS_RE = re.compile(r"[A-Z][A-Z0-9_]*\Z")


_ORIENTATION_RE = re.compile(r"[A-Z?]{2,3}\Z")


_IMAGE_TYPE_RE = re.compile(r"[A-Z][A-Z0-9_]*\Z")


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
        return as_pixel_spacing(value, "element_spacing")
    except ValueError as exc:
        raise _fail("element_spacing", str(exc).split(": ", 1)[-1]) from None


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


def _fmt(v: float) -> str:
    """Shortest exact text for a float; integers without a decimal point, no ``-0``."""
    x = float(v)
    if x == 0.0:
        return "0"
    if math.isfinite(x) and x.is_integer() and abs(x) < 1e16:
        return str(int(x))
    return repr(x)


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
