"""Fuzzing the file readers (docs/safety.md): a damaged or hostile sequence file or
alignment log reads, or raises our one error type (``SequenceError``,
``AlignmentLogError``) naming the file; never another exception, never a hang, and never
an allocation the file's bytes cannot justify (a header announcing 10^12 pixels)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usacq.io import read_sequence, write_sequence
from usacq.io.alignment_log import AlignmentLogError, read_alignment_log, write_alignment_log
from usacq.io.metaimage import SequenceError
from usacq.io.tracked_frame import TrackedFrame
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

FUZZ = settings(
    max_examples=150, deadline=3000, database=None, suppress_health_check=[HealthCheck.too_slow]
)
MB = 1 << 20
_DIR = Path(tempfile.mkdtemp(prefix="usacq-fuzz-"))
atexit.register(shutil.rmtree, _DIR, True)


def _frames(n: int = 3) -> list[TrackedFrame]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        p2r = np.eye(4)
        p2r[:3, 3] = [0.01 * i, 0.0, 0.1]
        out.append(
            TrackedFrame(
                image=rng.integers(0, 255, (6, 8), dtype=np.uint8),
                timestamp=1.0 + 0.05 * i,
                frame_number=i,
                transforms={"ProbeToReference": p2r},
                fields={"SensorWrench": rng.normal(0, 1, 6)},
            )
        )
    return out


def _sequence_bytes(compress: bool) -> bytes:
    path = _DIR / f"valid{int(compress)}.igs.mha"
    write_sequence(path, _frames(), compress=compress)
    return path.read_bytes()


SEQUENCES = [_sequence_bytes(False), _sequence_bytes(True)]
_VALUE = st.text(alphabet="0123456789 -+.eEnaifNAIF,xX_", max_size=24)


def _read_bounded(data: bytes, mmap: bool) -> None:
    path = _DIR / "case.igs.mha"
    path.unlink(missing_ok=True)  # a new file: an earlier case's memory map stays valid
    path.write_bytes(data)
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        try:
            seq = read_sequence(path, mmap=mmap)
            for f in seq.frames:
                np.asarray(f.image).sum()  # touch every pixel
        except SequenceError as exc:
            assert str(path) in str(exc) or path.name in str(exc)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.monotonic() - t0 < 2.0
    assert peak < 8 * len(data) + 4 * MB


@FUZZ
@given(
    st.sampled_from(SEQUENCES),
    st.integers(0, 200),
    st.one_of(_VALUE, st.none()),
    st.booleans(),
)
def test_a_sequence_with_a_header_line_changed_reads_or_raises_sequence_error(
    data: bytes, line: int, value: str | None, mmap: bool
) -> None:
    head, sep, rest = data.partition(b"ElementDataFile = LOCAL\n")
    lines = head.split(b"\n")
    i = line % len(lines)
    key = lines[i].split(b"=", 1)[0]
    if value is None:
        del lines[i]  # a line missing
    else:
        lines[i] = key + b"= " + value.encode()
    _read_bounded(b"\n".join(lines) + sep + rest, mmap)


@FUZZ
@given(
    st.sampled_from(SEQUENCES),
    st.lists(st.tuples(st.integers(0, 1 << 14), st.integers(0, 255)), max_size=6),
    st.integers(0, 1 << 14),
    st.booleans(),
)
def test_a_sequence_with_bytes_changed_or_cut_reads_or_raises_sequence_error(
    data: bytes, flips: list[tuple[int, int]], cut: int, mmap: bool
) -> None:
    raw = bytearray(data)
    for pos, v in flips:
        raw[pos % len(raw)] = v
    _read_bounded(bytes(raw), mmap)
    _read_bounded(bytes(raw[: cut % (len(raw) + 1)]), mmap)


_LOG = _DIR / "valid.h5"
write_alignment_log(_LOG, synthesize_log(SyntheticLogConfig(), seed=3))
_LOG_BYTES = _LOG.read_bytes()
with h5py.File(_LOG, "r") as _f:
    _DATASETS: list[str] = []
    _f.visititems(
        lambda name, obj: _DATASETS.append(name) if isinstance(obj, h5py.Dataset) else None
    )
_DATASETS.sort()


def _read_log(path: Path) -> None:
    t0 = time.monotonic()
    try:
        read_alignment_log(path)
    except AlignmentLogError as exc:
        assert str(path) in str(exc)
    assert time.monotonic() - t0 < 2.0


_ARRAYS = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=12).map(np.array),
    st.tuples(st.integers(0, 5), st.integers(0, 7)).map(lambda s: np.zeros(s)),
    st.integers(0, 40).map(lambda n: np.linspace(1.0, -1.0, n)),
    st.text(max_size=8).map(lambda t: np.array(t.encode("utf-8", "replace"))),
)


@FUZZ
@given(st.integers(0, 1 << 16), st.one_of(_ARRAYS, st.none()))
def test_an_alignment_log_with_a_dataset_replaced_reads_or_raises(
    which: int, value: np.ndarray | None
) -> None:
    path = _DIR / "case.h5"
    path.write_bytes(_LOG_BYTES)
    name = _DATASETS[which % len(_DATASETS)]
    with h5py.File(path, "r+") as f:
        attrs = dict(f[name].attrs)
        del f[name]
        if value is not None:  # None: the dataset missing
            f[name] = value
            f[name].attrs.update(attrs)
    _read_log(path)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=6))
def test_an_alignment_log_with_bytes_changed_reads_or_raises(flips: list[tuple[int, int]]) -> None:
    raw = bytearray(_LOG_BYTES)
    for pos, v in flips:
        raw[pos % len(raw)] = v
    path = _DIR / "case.h5"
    path.write_bytes(bytes(raw))
    _read_log(path)


def test_the_samples_are_valid() -> None:
    for data in SEQUENCES:
        path = _DIR / "ok.igs.mha"
        path.write_bytes(data)
        assert len(read_sequence(path).frames) == 3
    assert len(read_alignment_log(_LOG).rotations) >= 2
    assert os.path.getsize(_LOG) == len(_LOG_BYTES)
