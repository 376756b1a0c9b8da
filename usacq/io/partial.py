"""The partial recording: the crash-safe folder a sweep is written to while it lasts, and
its recovery (the third layer of :mod:`usacq.io.sequence`).

A folder ``<name>.partial/`` beside the destination holds ``header.json`` (the sequence
header and writer options), ``pixels.raw`` (the raw pixels of each frame, appended) and
``frames.jsonl`` (one JSON line per frame: its fields, the byte range of its pixels and
their CRC-32).  :func:`recover_sequence` assembles the ``.igs.mha`` of a recording whose
writer never closed, keeping every complete frame and reporting the dropped ones
(:class:`RecoveryWarning`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import warnings
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from usacq.io.metaimage import (
    _CHUNK,
    SequenceError,
    format_metaimage_header,
    metaimage_element_type,
)
from usacq.io.tracked_frame import (
    SequenceHeader,
    TrackedFrame,
    _frame_lines,
    _sequence_fields,
)

__all__ = [
    "partial_recording_dir",
    "PARTIAL_FORMAT",
    "PARTIAL_VERSION",
    "PartialRecording",
    "RecoveryWarning",
    "inspect_partial",
    "recover_sequence",
]

_log = logging.getLogger(__name__)


#: Format name and version of the partial-recording folder (``header.json``).
PARTIAL_FORMAT = "usacq-sequence-partial"


PARTIAL_VERSION = 1


class RecoveryWarning(UserWarning):
    """Frames of a partial recording were incomplete and left out of the recovered file."""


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


def partial_recording_dir(dest: str | os.PathLike[str]) -> Path:
    """The partial-recording folder of a sequence being written to ``dest``."""
    p = Path(dest)
    return p.with_name(p.name + ".partial")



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
