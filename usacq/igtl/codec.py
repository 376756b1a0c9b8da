"""OpenIGTLink message content: IMAGE, TRANSFORM, STRING, POINT, SENSOR.

:class:`Message` is what is sent; :func:`encode_message` turns it into one frame
(header + body, CRC64 filled in) and :func:`decode_body` / :func:`decode_frame`
turn received bytes back into a :class:`Message`, checking the CRC.  Message types
without a codec here arrive as :class:`RawContent`, so nothing is dropped.

Where pyigtl (0.3.4) is correct it does the work, behind validation of our own:

IMAGE
    pyigtl decodes (after the layout, scalar type, sub-volume and pixel count are
    checked here: pyigtl would raise a bare ``reshape`` error on a short body, a
    ``NotImplementedError`` on a sub-volume and a ``KeyError`` on an unknown scalar
    type).  Given a ``memoryview`` it is zero-copy: the pixels are a read-only
    ``numpy.frombuffer`` view of the received body.  Encoding is ours: pyigtl packs
    a 2-D ``(rows, columns)`` array with size ``(1, columns, rows)`` -- a one-voxel
    wide volume, not an image -- and copies the pixels three times (``tobytes`` and
    two concatenations) before computing a CRC over them; here they are copied once
    into the outgoing frame and the CRC is computed over that.  For 3-D arrays the
    bytes are identical to pyigtl's (tested).
TRANSFORM, POINT
    pyigtl encodes and decodes; we check sizes and lengths first (pyigtl truncates
    names silently and ignores trailing bytes).
STRING
    pyigtl decodes after the encoding and length are checked; encoding is ours
    because pyigtl's raises ``UnicodeEncodeError`` on any non-ASCII text.
SENSOR
    ours (:mod:`usacq.igtl.sensor`); pyigtl has none.

Geometry convention of IMAGE (specification page "Image", and the reference
implementation): the 12 floats are the i, j and k direction vectors each scaled by
its spacing, then the position ``(px, py, pz)`` of the *centre* of the image, that
is of voxel index ``((ni - 1) / 2, (nj - 1) / 2, (nk - 1) / 2)``; lengths in mm.
3D Slicer (OpenIGTLinkIO's ``IGTLTransformToVTKTransform``) converts it back to the
first voxel the same way.  :class:`Image` holds ``ijk2world`` whose last column is
the first voxel, and converts at the wire.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal, TypeAlias

import numpy as np
import pyigtl
from numpy.typing import ArrayLike, NDArray

from usacq.igtl.framing import (
    HEADER_SIZE,
    CrcMismatchError,
    DecodeError,
    Header,
    TruncatedMessageError,
    crc64,
    pack_header,
    pack_metadata,
    split_body,
    unpack_header,
)
from usacq.igtl.sensor import Sensor, decode_sensor, encode_sensor

__all__ = [
    "Content",
    "Image",
    "Message",
    "PointElement",
    "Points",
    "RawContent",
    "String",
    "Transform",
    "decode_body",
    "decode_frame",
    "encode_message",
]

_IMAGE_HEADER = struct.Struct(">HBBBBHHH12f6H")  # 72 bytes
_STRING_HEADER = struct.Struct(">HH")
_POINT_SIZE = 64 + 32 + 4 + 12 + 4 + 20  # 136 bytes per element
_TRANSFORM_SIZE = 48
_MIB_ASCII = 3
_MIB_UTF8 = 106

#: OpenIGTLink scalar type code -> numpy dtype (pyigtl's table, which is the specification's).
_SCALAR_TYPES: dict[int, np.dtype[Any]] = {
    code: np.dtype(kind) for code, kind in pyigtl.ImageMessage.scalar_types.items()
}
_CODE_OF_KIND = {dtype.str[1:]: code for code, dtype in _SCALAR_TYPES.items()}


def _pyigtl_fields(message_type: str) -> dict[str, Any]:
    """Header fields pyigtl's ``unpack`` wants; v1 so it treats the buffer as pure content."""
    return {"header_version": 1, "message_type": message_type, "device_name": "", "timestamp": 0.0}


def _float_matrix(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers, got {type(value).__name__}") from exc
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: non-finite value(s) (NaN or inf)")
    if not np.array_equal(arr[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    if np.max(np.abs(arr[:3])) > float(np.finfo(np.float32).max):
        raise ValueError(f"{name}: values beyond float32 range cannot be sent")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Image:
    """IMAGE content: a 2-D image or 3-D volume with its pose.

    Attributes
    ----------
    pixels : (nk, nj, ni, ncomp) ndarray, read-only view
        Voxels, slowest axis first: ``pixels[k, j, i, c]``.  The constructor also
        takes ``(nj, ni)`` (one grey image: rows, columns) and ``(nk, nj, ni)``.
        dtype int8, uint8, int16, uint16, int32, uint32, float32 or float64, either
        byte order.  Not copied; a received image views the receive buffer.
    ijk2world : (4, 4) float64, mm
        Maps a voxel index ``(i, j, k, 1)`` to world (``coordinate``) coordinates.
        Columns 0-2 are the i, j, k directions scaled by the spacing; column 3 is
        the position of voxel ``(0, 0, 0)`` (not the centre the wire carries).
    coordinate : {"RAS", "LPS"}
        World frame named in the message.  3D Slicer reads the matrix as RAS
        whatever this says.
    """

    pixels: NDArray[Any]
    ijk2world: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    coordinate: Literal["RAS", "LPS"] = "RAS"

    def __post_init__(self) -> None:
        arr = np.asarray(self.pixels).view()
        if arr.ndim == 2:
            arr = arr[np.newaxis, :, :, np.newaxis]
        elif arr.ndim == 3:
            arr = arr[..., np.newaxis]
        elif arr.ndim != 4:
            raise ValueError(
                "image pixels: expected (nj, ni), (nk, nj, ni) or (nk, nj, ni, ncomp), "
                f"got shape {arr.shape}"
            )
        if arr.dtype.str[1:] not in _CODE_OF_KIND:
            raise ValueError(
                f"image pixels: dtype {arr.dtype} is not an OpenIGTLink scalar type "
                "(int8/16/32, uint8/16/32, float32, float64)"
            )
        nk, nj, ni, ncomp = arr.shape
        if min(nk, nj, ni, ncomp) < 1 or max(nk, nj, ni) > 0xFFFF or ncomp > 0xFF:
            raise ValueError(
                f"image pixels: shape {arr.shape} out of range (each size 1..65535, "
                "components 1..255)"
            )
        matrix = _float_matrix(self.ijk2world, "image ijk2world")
        if np.any(np.linalg.norm(matrix[:3, :3], axis=0) == 0.0):
            raise ValueError("image ijk2world: a direction column has zero length (spacing 0)")
        if self.coordinate not in ("RAS", "LPS"):
            raise ValueError(f"image coordinate: expected 'RAS' or 'LPS', got {self.coordinate!r}")
        arr.setflags(write=False)
        object.__setattr__(self, "pixels", arr)
        object.__setattr__(self, "ijk2world", matrix)

    @property
    def size(self) -> tuple[int, int, int]:
        """``(ni, nj, nk)``: columns, rows, slices."""
        nk, nj, ni, _ = self.pixels.shape
        return ni, nj, nk

    @property
    def spacing(self) -> NDArray[np.float64]:
        """(3,) float, mm: voxel size along i, j, k."""
        return np.linalg.norm(self.ijk2world[:3, :3], axis=0)

    @property
    def center(self) -> NDArray[np.float64]:
        """(3,) float, mm: world position of the image centre (what the wire carries)."""
        ni, nj, nk = self.size
        index = np.array([(ni - 1) / 2.0, (nj - 1) / 2.0, (nk - 1) / 2.0, 1.0])
        return (self.ijk2world @ index)[:3]

    @property
    def frame(self) -> NDArray[Any]:
        """The single slice as ``(nj, ni)`` (or ``(nj, ni, ncomp)``), a view.

        Raises
        ------
        ValueError
            If the image has more than one slice.
        """
        if self.pixels.shape[0] != 1:
            raise ValueError(f"image frame: image has {self.pixels.shape[0]} slices, not 1")
        plane = self.pixels[0]
        return plane[..., 0] if plane.shape[-1] == 1 else plane


@dataclass(frozen=True, eq=False)
class Transform:
    """TRANSFORM content.

    Attributes
    ----------
    matrix : (4, 4) float64, read-only
        Homogeneous affine transform, translation in mm (OpenIGTLink's unit).  Only
        the upper 3x4 travels, so the last row must be ``[0, 0, 0, 1]``; it need not
        be rigid (PLUS sends scaled image-to-probe calibrations).  Values travel as
        float32.
    """

    matrix: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _float_matrix(self.matrix, "transform matrix"))


@dataclass(frozen=True)
class String:
    """STRING content.

    Attributes
    ----------
    text : str
        At most 65535 bytes once encoded.
    encoding : int
        IANA MIBenum: 3 (US-ASCII) or 106 (UTF-8).  Chosen from the text when not
        given: ASCII if it is, else UTF-8.
    """

    text: str
    encoding: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.text, str):
            raise ValueError(f"string text: expected str, got {type(self.text).__name__}")
        encoding = self.encoding or (_MIB_ASCII if self.text.isascii() else _MIB_UTF8)
        if encoding not in (_MIB_ASCII, _MIB_UTF8):
            raise ValueError(f"string encoding: expected MIBenum 3 or 106, got {self.encoding!r}")
        try:
            raw = self.text.encode("ascii" if encoding == _MIB_ASCII else "utf-8")
        except UnicodeEncodeError as exc:
            raise ValueError(f"string text: not US-ASCII, use encoding 106: {exc}") from exc
        if len(raw) > 0xFFFF:
            raise ValueError(f"string text: at most 65535 bytes, got {len(raw)}")
        object.__setattr__(self, "encoding", encoding)


def _text_field(value: str, size: int, what: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{what}: expected str, got {type(value).__name__}")
    if len(value.encode("utf-8")) > size:
        raise ValueError(f"{what}: at most {size} bytes, got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class PointElement:
    """One point of a POINT message.

    Attributes
    ----------
    name : str, at most 64 bytes
    position : (3,) float64, mm
    group : str, at most 32 bytes
    rgba : (int, int, int, int)
        Colour, 0..255 each.
    diameter : float, mm
    owner : str, at most 20 bytes
        Device name of the owner image, if any.
    """

    name: str = ""
    position: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    group: str = ""
    rgba: tuple[int, int, int, int] = (255, 255, 0, 255)
    diameter: float = 0.0
    owner: str = ""

    def __post_init__(self) -> None:
        _text_field(self.name, 64, "point name")
        _text_field(self.group, 32, "point group")
        _text_field(self.owner, 20, "point owner")
        pos = np.array(self.position, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"point position: expected 3 finite numbers, got {self.position!r}")
        rgba = tuple(int(v) for v in self.rgba)
        if len(rgba) != 4 or not all(0 <= v <= 255 for v in rgba):
            raise ValueError(f"point rgba: expected 4 values 0..255, got {self.rgba!r}")
        if not math.isfinite(self.diameter):
            raise ValueError(f"point diameter: expected a finite number, got {self.diameter!r}")
        pos.setflags(write=False)
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "rgba", rgba)
        object.__setattr__(self, "diameter", float(self.diameter))


@dataclass(frozen=True)
class Points:
    """POINT content: a list of points (fiducials)."""

    elements: tuple[PointElement, ...] = ()

    def __post_init__(self) -> None:
        elements = tuple(self.elements)
        for index, element in enumerate(elements):
            if not isinstance(element, PointElement):
                raise ValueError(
                    f"points: element {index} is {type(element).__name__}, not PointElement"
                )
        object.__setattr__(self, "elements", elements)


@dataclass(frozen=True)
class RawContent:
    """Content of a message type without a codec here, kept as bytes.

    Attributes
    ----------
    type : str
        Message type from the header (``"STATUS"``, ``"GET_IMAGE"``, ...).
    data : bytes
        The content (extended header and metadata removed).
    """

    type: str
    data: bytes = b""

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", bytes(self.data))


Content: TypeAlias = Image | Transform | String | Points | Sensor | RawContent

_TYPE_OF: dict[type, str] = {
    Image: "IMAGE",
    Transform: "TRANSFORM",
    String: "STRING",
    Points: "POINT",
    Sensor: "SENSOR",
}


@dataclass(frozen=True)
class Message:
    """One OpenIGTLink message to send (or as decoded).

    Attributes
    ----------
    device_name : str
        At most 20 ASCII bytes; PLUS conventions: ``"Image_Reference"`` for an image
        in frame Reference, ``"ProbeToReference"`` for a transform.
    content : Image | Transform | String | Points | Sensor | RawContent
    timestamp : float or None
        Seconds since 1970, sender clock.  ``None``: stamped with ``time.time()``
        when encoded.  0.0 means "unused" on the wire.
    metadata : mapping of str to str
        Header version 2 only.
    header_version : {1, 2}
        1 for peers built on OpenIGTLink < 3 (the Debian 1.11 library, older PLUS).
    message_id : int
        uint32, header version 2 only.
    """

    device_name: str
    content: Content
    timestamp: float | None = None
    metadata: Mapping[str, str] = field(default_factory=dict)
    header_version: int = 1
    message_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.device_name, str) or not self.device_name.isascii():
            raise ValueError(f"device name: expected ASCII str, got {self.device_name!r}")
        if len(self.device_name) > 20:
            raise ValueError(
                f"device name: at most 20 bytes, got {len(self.device_name)} ({self.device_name!r})"
            )
        if not isinstance(self.content, (*_TYPE_OF, RawContent)):
            raise ValueError(f"message content: unsupported type {type(self.content).__name__}")
        if self.header_version not in (1, 2):
            raise ValueError(f"header version: expected 1 or 2, got {self.header_version!r}")
        if self.header_version == 1 and (self.metadata or self.message_id):
            raise ValueError("metadata and message_id need header_version=2")
        if not 0 <= self.message_id < 2**32:
            raise ValueError(f"message id: expected a uint32, got {self.message_id!r}")
        if self.timestamp is not None and not (
            math.isfinite(self.timestamp) and 0 <= self.timestamp < 2**32
        ):
            raise ValueError(f"timestamp: expected seconds in [0, 2**32), got {self.timestamp!r}")
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def type(self) -> str:
        """OpenIGTLink message type, e.g. ``"IMAGE"``."""
        if isinstance(self.content, RawContent):
            return self.content.type
        return _TYPE_OF[type(self.content)]


# --------------------------------------------------------------------------- encode


def _encode_image(image: Image) -> list[bytes | memoryview]:
    pixels = image.pixels
    nk, nj, ni, ncomp = pixels.shape
    order = pixels.dtype.byteorder
    big = order == ">" or (order == "=" and sys.byteorder == "big")
    m = image.ijk2world
    header = _IMAGE_HEADER.pack(
        1,  # image header version
        ncomp,
        _CODE_OF_KIND[pixels.dtype.str[1:]],
        1 if big else 2,
        1 if image.coordinate == "RAS" else 2,
        ni,
        nj,
        nk,
        *m[:3, 0],
        *m[:3, 1],
        *m[:3, 2],
        *image.center,
        0,
        0,
        0,
        ni,
        nj,
        nk,
    )
    flat = np.ascontiguousarray(pixels).reshape(-1).view(np.uint8)
    return [header, flat.data]


def _pyigtl_content(message: pyigtl.MessageBase) -> bytes:
    return bytes(message.pack()[HEADER_SIZE:])


def _encode_transform(transform: Transform) -> list[bytes | memoryview]:
    message = pyigtl.TransformMessage(transform.matrix, timestamp=0.0, device_name="")
    return [_pyigtl_content(message)]


def _encode_string(string: String) -> list[bytes | memoryview]:
    raw = string.text.encode("ascii" if string.encoding == _MIB_ASCII else "utf-8")
    return [_STRING_HEADER.pack(string.encoding, len(raw)), raw]


def _encode_points(points: Points) -> list[bytes | memoryview]:
    elements = points.elements
    if not elements:
        return []
    message = pyigtl.PointMessage(
        positions=np.array([e.position for e in elements]),
        names=[e.name for e in elements],
        rgba_colors=[list(e.rgba) for e in elements],
        diameters=[e.diameter for e in elements],
        groups=[e.group for e in elements],
        owners=[e.owner for e in elements],
        timestamp=0.0,
        device_name="",
    )
    return [_pyigtl_content(message)]


def _encode_content(content: Content) -> list[bytes | memoryview]:
    if isinstance(content, Image):
        return _encode_image(content)
    if isinstance(content, Transform):
        return _encode_transform(content)
    if isinstance(content, String):
        return _encode_string(content)
    if isinstance(content, Points):
        return _encode_points(content)
    if isinstance(content, Sensor):
        return [encode_sensor(content)]
    return [content.data]


def encode_message(message: Message) -> bytearray:
    """Serialise a message into one frame: header, body, CRC64 filled in.

    The pixels of an image are copied once, into the frame; the frame does not
    depend on the caller's arrays afterwards.

    Returns
    -------
    bytearray
        ``HEADER_SIZE + body_size`` bytes, ready for ``socket.sendall``.
    """
    parts = _encode_content(message.content)
    if message.header_version == 2:
        ext, meta = pack_metadata(message.metadata, message.message_id)
        parts = [ext, *parts, meta]
    body_size = sum(len(p) for p in parts)
    frame = bytearray(HEADER_SIZE + body_size)
    view = memoryview(frame)
    offset = HEADER_SIZE
    for part in parts:
        view[offset : offset + len(part)] = part
        offset += len(part)
    stamp = time.time() if message.timestamp is None else message.timestamp
    view[:HEADER_SIZE] = pack_header(
        version=message.header_version,
        type=message.type,
        device_name=message.device_name,
        timestamp=stamp,
        body_size=body_size,
        crc=crc64(view[HEADER_SIZE:]),
    )
    return frame


# --------------------------------------------------------------------------- decode


def _decode_image(content: memoryview) -> Image:
    if len(content) < _IMAGE_HEADER.size:
        raise DecodeError(
            f"IMAGE: content of {len(content)} bytes is shorter than the 72-byte image header"
        )
    fields = _IMAGE_HEADER.unpack(content[: _IMAGE_HEADER.size])
    ncomp, scalar, endian, coordinate = fields[1:5]
    size = fields[5:8]
    sub_offset, sub_size = fields[20:23], fields[23:26]
    if scalar not in _SCALAR_TYPES:
        raise DecodeError(f"IMAGE: unknown scalar type {scalar} (known: {sorted(_SCALAR_TYPES)})")
    if endian not in (1, 2) or coordinate not in (1, 2) or ncomp < 1:
        raise DecodeError(
            f"IMAGE: invalid header (endian {endian}, coordinate {coordinate}, components {ncomp})"
        )
    if sub_offset != (0, 0, 0) or sub_size != size:
        raise DecodeError(
            f"IMAGE: sub-volume transfer (offset {sub_offset}, size {sub_size} of {size}) "
            "is not supported"
        )
    expected = math.prod(size) * ncomp * _SCALAR_TYPES[scalar].itemsize
    if len(content) - _IMAGE_HEADER.size != expected:
        raise DecodeError(
            f"IMAGE: size {size} x {ncomp} of {_SCALAR_TYPES[scalar]} needs {expected} pixel "
            f"bytes, got {len(content) - _IMAGE_HEADER.size}"
        )
    decoded = pyigtl.ImageMessage()
    decoded.unpack(_pyigtl_fields("IMAGE"), content)
    pixels = np.asarray(decoded.image).reshape(size[2], size[1], size[0], ncomp)
    return Image(pixels, decoded.ijk_to_world_matrix, "RAS" if coordinate == 1 else "LPS")


def _decode_transform(content: memoryview) -> Transform:
    if len(content) != _TRANSFORM_SIZE:
        raise DecodeError(f"TRANSFORM: expected 48 content bytes, got {len(content)}")
    decoded = pyigtl.TransformMessage()
    decoded.unpack(_pyigtl_fields("TRANSFORM"), content)
    return Transform(decoded.matrix)


def _decode_string(content: memoryview) -> String:
    if len(content) < _STRING_HEADER.size:
        raise DecodeError(f"STRING: content of {len(content)} bytes is shorter than 4")
    encoding, length = _STRING_HEADER.unpack(content[: _STRING_HEADER.size])
    if encoding not in (_MIB_ASCII, _MIB_UTF8):
        raise DecodeError(f"STRING: unsupported encoding MIBenum {encoding} (supported: 3, 106)")
    if len(content) != _STRING_HEADER.size + length:
        raise DecodeError(
            f"STRING: length field says {length} bytes, content holds {len(content) - 4}"
        )
    decoded = pyigtl.StringMessage()
    try:
        # pyigtl calls .decode() on a slice, so it needs bytes, not a memoryview.
        decoded.unpack(_pyigtl_fields("STRING"), bytes(content))
    except UnicodeDecodeError as exc:
        raise DecodeError(f"STRING: text does not decode as MIBenum {encoding}: {exc}") from exc
    return String(decoded.string, encoding)


def _decode_points(content: memoryview) -> Points:
    if len(content) % _POINT_SIZE:
        raise DecodeError(
            f"POINT: content of {len(content)} bytes is not a multiple of {_POINT_SIZE}"
        )
    decoded = pyigtl.PointMessage()
    try:
        decoded.unpack(_pyigtl_fields("POINT"), content)
    except UnicodeDecodeError as exc:
        raise DecodeError(f"POINT: a name is not UTF-8: {exc}") from exc
    elements = tuple(
        PointElement(
            name=decoded.names[i],
            position=np.array(decoded.positions[i], dtype=np.float64),
            group=decoded.groups[i],
            rgba=decoded.rgba_colors[i],
            diameter=decoded.diameters[i],
            owner=decoded.owners[i],
        )
        for i in range(len(decoded.names))
    )
    return Points(elements)


_DECODERS: dict[str, Callable[[memoryview], Content]] = {
    "IMAGE": _decode_image,
    "TRANSFORM": _decode_transform,
    "STRING": _decode_string,
    "POINT": _decode_points,
    "SENSOR": decode_sensor,
}


def decode_body(
    header: Header, body: bytes | bytearray | memoryview, *, check_crc: bool = True
) -> Message:
    """Decode a body received after ``header``.

    Parameters
    ----------
    header : Header
        From :func:`~usacq.igtl.framing.unpack_header`.
    body : bytes-like, ``header.body_size`` bytes
        Kept alive by the result: image pixels are views into it.
    check_crc : bool
        Compare the CRC64 of ``body`` with ``header.crc`` (default).

    Raises
    ------
    CrcMismatchError
        The CRC does not match.
    DecodeError
        The body is not valid content of its type.
    """
    view = memoryview(body)
    if len(view) != header.body_size:
        raise DecodeError(
            f"{header.type}: body of {len(view)} bytes, header says {header.body_size}"
        )
    if check_crc:
        actual = crc64(view)
        if actual != header.crc:
            raise CrcMismatchError(
                f"{header.type} from device {header.device_name!r}: header CRC64 "
                f"0x{header.crc:016x}, body of {header.body_size} bytes gives 0x{actual:016x}"
            )
    content_view, metadata, message_id = split_body(header.version, view)
    decoder = _DECODERS.get(header.type)
    try:
        content = decoder(content_view) if decoder else RawContent(header.type, bytes(content_view))
    except DecodeError:
        raise
    except (ValueError, struct.error) as exc:
        raise DecodeError(f"{header.type} from device {header.device_name!r}: {exc}") from exc
    return Message(
        device_name=header.device_name,
        content=content,
        timestamp=header.timestamp,
        metadata=metadata,
        header_version=header.version,
        message_id=message_id,
    )


def decode_frame(
    frame: bytes | bytearray | memoryview,
    *,
    max_body_size: int | None = None,
    check_crc: bool = True,
) -> tuple[Header, Message]:
    """Decode one complete frame (header + body), e.g. from :func:`encode_message`.

    Raises
    ------
    TruncatedMessageError
        Fewer bytes than the header announces.
    DecodeError
        Bytes left over after the body.
    """
    view = memoryview(frame)
    if len(view) < HEADER_SIZE:
        raise TruncatedMessageError(
            f"frame of {len(view)} bytes is shorter than the 58-byte header"
        )
    header = unpack_header(view[:HEADER_SIZE], max_body_size)
    end = HEADER_SIZE + header.body_size
    if len(view) < end:
        raise TruncatedMessageError(
            f"{header.type} from device {header.device_name!r}: body of {header.body_size} bytes "
            f"announced, {len(view) - HEADER_SIZE} present"
        )
    if len(view) > end:
        raise DecodeError(f"{len(view) - end} bytes after the end of the {header.type} message")
    return header, decode_body(header, view[HEADER_SIZE:], check_crc=check_crc)
