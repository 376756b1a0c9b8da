"""OpenIGTLink framing: the 58-byte header, CRC64, timestamps, header v2 metadata.

Everything here is pure functions over bytes; nothing opens a socket.

Wire layout (all numbers big-endian), from the OpenIGTLink specification pages
"Message Header" (header version 1 and 2) and "Timestamp":

=======  ===========  ==========================================================
offset   field        type
=======  ===========  ==========================================================
0        version      uint16, header version: 1 (protocol 1 and 2) or 2 (protocol 3)
2        type         char[12], ASCII, zero-padded (``"IMAGE"``, ``"TRANSFORM"``, ...)
14       device name  char[20], ASCII, zero-padded
34       timestamp    uint64: upper 32 bits seconds since 1970, lower 32 bits the
                      fraction of a second in units of 2**-32 s; 0 = unused
42       body size    uint64, bytes after the header
50       CRC          uint64, CRC64 (ECMA-182) of the body
=======  ===========  ==========================================================

With header version 2 the body is ``extended header | content | metadata``:
extended header = size uint16 (12), metadata-header size uint16, metadata size
uint32, message id uint32; metadata = count uint16, then per entry key size
uint16, value encoding uint16 (IANA MIBenum), value size uint32, then all keys
and values.

Why not pyigtl's ``MessageBase.pack`` / ``unpack`` (pyigtl 0.3.4): it never checks
the CRC on receive; it silently truncates a device name longer than 20 bytes; it
raises ``UnicodeEncodeError`` for a non-ASCII metadata value (it catches
``UnicodeDecodeError`` instead); it raises a *string* (a ``TypeError``) for an
unknown metadata encoding; and its metadata parser calls ``.decode()`` on slices of
the body, so the body must be ``bytes`` -- one more copy of every image.  The
framing is therefore done here; pyigtl's codecs are used for message *content*
(see :mod:`usacq.igtl.codec`).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import anycrc

__all__ = [
    "DEFAULT_PORT",
    "EXTENDED_HEADER_SIZE",
    "HEADER_SIZE",
    "CRC_IS_C_BACKED",
    "BodyTooLargeError",
    "CrcMismatchError",
    "DecodeError",
    "Header",
    "HeaderError",
    "ProtocolError",
    "TruncatedMessageError",
    "crc64",
    "pack_header",
    "pack_metadata",
    "split_body",
    "timestamp_from_wire",
    "timestamp_to_wire",
    "unpack_header",
]

#: Size of the fixed OpenIGTLink header, bytes.
HEADER_SIZE = 58
#: Size of the header-v2 extended header, bytes.
EXTENDED_HEADER_SIZE = 12
#: Port 3D Slicer and PLUS use by default.
DEFAULT_PORT = 18944

_HEADER = struct.Struct(">H12s20sQQQ")
_EXTENDED = struct.Struct(">HHII")
_META_ENTRY = struct.Struct(">HHI")
_U16 = struct.Struct(">H")

#: IANA MIBenum values accepted for metadata values.
_MIB_TO_CODEC = {3: "ascii", 4: "latin-1", 106: "utf-8"}
_MIB_ASCII = 3
_MIB_UTF8 = 106

# ECMA-182 CRC64: polynomial 0x42F0E1EBA9EA3693, not reflected, initial value 0, no
# final xor.  anycrc computes it word-wise in C (about 20 GB/s here, 15 us for a
# 640x480 frame); crcmod's byte-table loop managed ~300 MB/s (1 ms per frame, holding
# the GIL), which capped the transport near 640 msg/s.
_CRC64 = anycrc.CRC(width=64, poly=0x42F0E1EBA9EA3693, init=0, refin=False, refout=False, xorout=0)

#: The CRC is computed in C (anycrc has no pure-Python fallback).
CRC_IS_C_BACKED: bool = True


class ProtocolError(ValueError):
    """Bytes received from a peer are not a valid OpenIGTLink message."""


class HeaderError(ProtocolError):
    """The 58-byte header is malformed (version, type or device name)."""


class BodyTooLargeError(ProtocolError):
    """A header announces a body larger than the configured maximum.

    The body is never allocated; the connection that sent it is closed because the
    stream cannot be resynchronised without reading it.
    """


class CrcMismatchError(ProtocolError):
    """The CRC64 in the header does not match the body received."""


class TruncatedMessageError(ProtocolError):
    """The stream ended (or stalled) in the middle of a message."""


class DecodeError(ProtocolError):
    """The body passed the CRC check but its content is not a valid message of its type."""


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC64 (ECMA-182) of ``data``, as OpenIGTLink computes it over a body.

    Parameters
    ----------
    data : bytes-like
        Any C-contiguous buffer; a ``memoryview`` is read without copying.
    crc : int
        CRC of the preceding bytes, to continue a running CRC over several buffers.

    Returns
    -------
    int
        Unsigned 64-bit CRC.  ``crc64(b"123456789") == 0x6C40DF5F0B497347``.
    """
    return int(_CRC64.calc(data, crc))


def timestamp_to_wire(seconds: float) -> int:
    """Seconds since 1970 -> OpenIGTLink 64-bit timestamp (32.32 fixed point).

    Raises
    ------
    ValueError
        If ``seconds`` is negative, not finite, or beyond 2**32 s.
    """
    if not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"timestamp: expected finite seconds >= 0, got {seconds!r}")
    whole = int(seconds)
    frac = round((seconds - whole) * 2**32)
    if frac >= 2**32:
        whole, frac = whole + 1, 0
    if whole >= 2**32:
        raise ValueError(f"timestamp: {seconds!r} s does not fit 32 bits of seconds")
    return (whole << 32) | frac


def timestamp_from_wire(value: int) -> float:
    """OpenIGTLink 64-bit timestamp -> seconds since 1970 (0.0 means unused)."""
    return (value >> 32) + (value & 0xFFFFFFFF) / 2**32


@dataclass(frozen=True)
class Header:
    """The fixed 58-byte OpenIGTLink header.

    Attributes
    ----------
    version : int
        Header version, 1 or 2.
    type : str
        Message type, at most 12 ASCII characters.
    device_name : str
        At most 20 bytes of ASCII.
    timestamp : float
        Seconds since 1970 on the sender's clock; 0.0 when unused.
    body_size : int
        Bytes following the header.
    crc : int
        CRC64 of the body, as sent.
    """

    version: int
    type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int


def _ascii_field(value: str, size: int, what: str) -> bytes:
    try:
        raw = value.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ValueError(f"{what}: expected ASCII, got {value!r}") from exc
    if len(raw) > size:
        raise ValueError(f"{what}: at most {size} bytes, got {len(raw)} ({value!r})")
    return raw


def pack_header(
    *,
    version: int,
    type: str,
    device_name: str,
    timestamp: float,
    body_size: int,
    crc: int,
) -> bytes:
    """Pack the 58-byte header.

    Raises
    ------
    ValueError
        If a field does not fit (type > 12 bytes, device name > 20 bytes, non-ASCII,
        version not 1 or 2).
    """
    if version not in (1, 2):
        raise ValueError(f"header version: expected 1 or 2, got {version!r}")
    type_raw = _ascii_field(type, 12, "message type")
    if not type_raw:
        raise ValueError("message type: must not be empty")
    name_raw = _ascii_field(device_name, 20, "device name")
    return _HEADER.pack(version, type_raw, name_raw, timestamp_to_wire(timestamp), body_size, crc)


def _strip_field(raw: bytes, what: str) -> str:
    text = raw.split(b"\0", 1)[0]
    try:
        return text.decode("ascii")
    except UnicodeDecodeError as exc:
        raise HeaderError(f"{what} is not ASCII: {raw!r}") from exc


def unpack_header(data: bytes | bytearray | memoryview, max_body_size: int | None = None) -> Header:
    """Parse and validate the 58-byte header.

    Parameters
    ----------
    data : bytes-like, 58 bytes
    max_body_size : int, optional
        Largest body accepted, bytes.

    Raises
    ------
    HeaderError
        Wrong size, unknown version, empty or non-printable type, non-ASCII name.
    BodyTooLargeError
        ``body_size > max_body_size``.
    """
    if len(data) != HEADER_SIZE:
        raise HeaderError(f"header: expected {HEADER_SIZE} bytes, got {len(data)}")
    version, type_raw, name_raw, stamp, body_size, crc = _HEADER.unpack(data)
    if version not in (1, 2):
        raise HeaderError(
            f"header version: expected 1 or 2, got {version} (type field {type_raw!r}); "
            "not an OpenIGTLink stream, or out of sync"
        )
    type_ = _strip_field(type_raw, "message type")
    if not type_ or not type_.isprintable():
        raise HeaderError(f"message type is empty or not printable: {type_raw!r}")
    device_name = _strip_field(name_raw, "device name")
    if max_body_size is not None and body_size > max_body_size:
        raise BodyTooLargeError(
            f"{type_} message from device {device_name!r} announces a body of {body_size} "
            f"bytes, more than max_body_size={max_body_size}"
        )
    if version == 2 and body_size < EXTENDED_HEADER_SIZE:
        raise HeaderError(
            f"{type_} header version 2 needs a body of at least {EXTENDED_HEADER_SIZE} bytes "
            f"(extended header), got {body_size}"
        )
    return Header(version, type_, device_name, timestamp_from_wire(stamp), body_size, crc)


def _encode_text(value: str) -> tuple[bytes, int]:
    try:
        return value.encode("ascii"), _MIB_ASCII
    except UnicodeEncodeError:
        return value.encode("utf-8"), _MIB_UTF8


def pack_metadata(metadata: Mapping[str, str], message_id: int) -> tuple[bytes, bytes]:
    """Header-v2 pieces around the content.

    Parameters
    ----------
    metadata : mapping of str to str
        Keys are UTF-8 (ASCII recommended by the specification), values ASCII when
        possible (MIBenum 3) and UTF-8 otherwise (MIBenum 106).
    message_id : int
        uint32.

    Returns
    -------
    extended_header : bytes, 12 bytes
        Goes before the content.
    metadata_block : bytes
        Count, entry headers, then keys and values; goes after the content.
    """
    if not 0 <= message_id < 2**32:
        raise ValueError(f"message id: expected a uint32, got {message_id!r}")
    if len(metadata) > 0xFFFF:
        raise ValueError(f"metadata: at most 65535 entries, got {len(metadata)}")
    entries = [_U16.pack(len(metadata))]
    payload: list[bytes] = []
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(
                f"metadata: keys and values must be str, got {type(key).__name__}: "
                f"{type(value).__name__} for {key!r}"
            )
        key_raw = key.encode("utf-8")
        value_raw, encoding = _encode_text(value)
        if len(key_raw) > 0xFFFF:
            raise ValueError(f"metadata key {key[:30]!r}...: at most 65535 bytes")
        entries.append(_META_ENTRY.pack(len(key_raw), encoding, len(value_raw)))
        payload.append(key_raw)
        payload.append(value_raw)
    meta_header = b"".join(entries)
    meta_body = b"".join(payload)
    if len(meta_header) > 0xFFFF:
        raise ValueError(f"metadata: entry table of {len(meta_header)} bytes exceeds 65535")
    ext = _EXTENDED.pack(EXTENDED_HEADER_SIZE, len(meta_header), len(meta_body), message_id)
    return ext, meta_header + meta_body


def split_body(version: int, body: memoryview) -> tuple[memoryview, Mapping[str, str], int]:
    """Separate a body into content, metadata and message id (without copying content).

    Parameters
    ----------
    version : int
        Header version, 1 or 2.
    body : memoryview
        The whole body.

    Returns
    -------
    content : memoryview
        A view into ``body``.
    metadata : read-only mapping of str to str
        Empty for header version 1.
    message_id : int
        0 for header version 1.

    Raises
    ------
    DecodeError
        When the extended header or metadata sizes are inconsistent with the body.
    """
    if version == 1:
        return body, MappingProxyType({}), 0
    if len(body) < EXTENDED_HEADER_SIZE:
        raise DecodeError(f"extended header: body of {len(body)} bytes is shorter than 12")
    ext_size, meta_header_size, meta_size, message_id = _EXTENDED.unpack(
        body[:EXTENDED_HEADER_SIZE]
    )
    if ext_size < EXTENDED_HEADER_SIZE:
        raise DecodeError(f"extended header: size field {ext_size} is below 12")
    meta_total = meta_header_size + meta_size
    if ext_size + meta_total > len(body):
        raise DecodeError(
            f"extended header: {ext_size} + metadata {meta_header_size} + {meta_size} bytes "
            f"exceed the body of {len(body)} bytes"
        )
    content_end = len(body) - meta_total
    content = body[ext_size:content_end]
    metadata = _unpack_metadata(body[content_end:], meta_header_size, meta_size)
    return content, metadata, int(message_id)


def _unpack_metadata(block: memoryview, header_size: int, size: int) -> Mapping[str, str]:
    if header_size == 0:
        if size:
            raise DecodeError(f"metadata: {size} bytes of values without an entry table")
        return MappingProxyType({})
    if header_size < 2:
        raise DecodeError(f"metadata: entry table of {header_size} bytes has no count")
    (count,) = _U16.unpack(block[:2])
    if header_size != 2 + count * _META_ENTRY.size:
        raise DecodeError(
            f"metadata: entry table of {header_size} bytes does not hold {count} entries "
            f"(expected {2 + count * _META_ENTRY.size})"
        )
    out: dict[str, str] = {}
    offset = header_size
    end = header_size + size
    for index in range(count):
        start = 2 + index * _META_ENTRY.size
        key_size, encoding, value_size = _META_ENTRY.unpack(block[start : start + _META_ENTRY.size])
        if offset + key_size + value_size > end:
            raise DecodeError(
                f"metadata entry {index}: key {key_size} + value {value_size} bytes run past "
                f"the metadata block of {size} bytes"
            )
        codec = _MIB_TO_CODEC.get(encoding)
        if codec is None:
            raise DecodeError(
                f"metadata entry {index}: unsupported value encoding MIBenum {encoding} "
                f"(supported: {sorted(_MIB_TO_CODEC)})"
            )
        try:
            key = bytes(block[offset : offset + key_size]).decode("utf-8")
            offset += key_size
            value = bytes(block[offset : offset + value_size]).decode(codec)
            offset += value_size
        except UnicodeDecodeError as exc:
            raise DecodeError(f"metadata entry {index}: {exc}") from exc
        out[key] = value
    if offset != end:
        raise DecodeError(f"metadata: {end - offset} trailing bytes after {count} entries")
    return MappingProxyType(out)
