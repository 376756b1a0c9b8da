"""MetaImage (``.mha`` / ``.mhd``) headers and pixel data, knowing nothing of sequences.

The bottom layer of the sequence files (:mod:`usacq.io.sequence`): a header parsed into
its key / value fields (:func:`read_metaimage_header`), written back
(:func:`format_metaimage_header`), and the pixels it describes, local or in a separate
file, raw or zlib-compressed (:func:`load_metaimage_data`); a volume reader or writer can
reuse it.  :class:`SequenceError` is the error of every layer above.
"""

from __future__ import annotations

import os
import re
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "METAIMAGE_ELEMENT_TYPES",
    "MetaImageHeader",
    "SequenceError",
    "format_metaimage_header",
    "load_metaimage_data",
    "metaimage_element_type",
    "read_metaimage_header",
]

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


_KEY_RE = re.compile(r"[^\s=]+\Z")


_MAX_LINE = 1 << 20


_CHUNK = 1 << 20


class SequenceError(ValueError):
    """A sequence file, partial recording, frame or header is invalid.

    The message names the file (when there is one) and the field.
    """


def _fail(where: str, msg: str) -> SequenceError:
    return SequenceError(f"{where}: {msg}" if where else msg)


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def _image_dtype(dtype: np.dtype[Any], where: str) -> np.dtype[Any]:
    native = dtype.newbyteorder("=")
    if native not in _DTYPE_TO_MET:
        allowed = sorted({str(d) for d in _DTYPE_TO_MET})
        raise _fail(where, f"unsupported pixel type {dtype} (expected one of {allowed})")
    return native


def metaimage_element_type(dtype: np.dtype[Any] | type) -> str:
    """MetaImage ``ElementType`` for a numpy dtype (``uint8`` -> ``"MET_UCHAR"``)."""
    return _DTYPE_TO_MET[_image_dtype(np.dtype(dtype), "dtype")]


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
