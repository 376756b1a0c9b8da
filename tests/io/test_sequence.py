"""PLUS sequence files (.igs.mha): round trips, the documented header, what PLUS and
Slicer write, every validation rule, and recovery after a crash."""

from __future__ import annotations

import gc
import os
import re
import signal
import subprocess
import sys
import textwrap
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from usacq.io.sequence import (
    RecoveryWarning,
    SequenceError,
    SequenceHeader,
    SequenceWriter,
    TrackedFrame,
    frames_transform,
    inspect_partial,
    iter_frames,
    read_metaimage_header,
    read_sequence,
    recover_sequence,
    write_sequence,
)

DATA = Path(__file__).parent / "data"
SAMPLE = DATA / "plus_style_sample.igs.mha"
REAL_EXCERPT = DATA / "plus_real_header_excerpt.txt"

# The order documented in docs/formats.md ("Sweep sequences"), after PLUS's "Sequence file".
PLUS_HEADER_KEYS = [
    "ObjectType",
    "NDims",
    "AnatomicalOrientation",
    "BinaryData",
    "BinaryDataByteOrderMSB",
    "CompressedData",
    "DimSize",
    "ElementNumberOfChannels",
    "ElementSpacing",
    "Kinds",
    "Offset",
    "TransformMatrix",
    "UltrasoundImageOrientation",
    "UltrasoundImageType",
]
PLUS_FRAME_FIELDS = [
    "ProbeToReferenceTransform",
    "ProbeToReferenceTransformStatus",
    "ImageToProbeTransform",
    "ImageToProbeTransformStatus",
    "Timestamp",
    "UnfilteredTimestamp",
    "FrameNumber",
    "ImageStatus",
]
CUSTOM_FIELDS = ["ProbeWrench", "ForceSetpoint", "Note"]
SHAPE = (24, 32)


def image2probe() -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    t[:3, 3] = [-0.0192, 0.0, 0.0125]
    return t


def make_frames(n: int = 6, shape=SHAPE, dtype=np.uint8, seed: int = 0) -> list[TrackedFrame]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        p2r = np.eye(4)
        p2r[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        p2r[:3, 3] = rng.uniform(-0.3, 0.3, 3)
        if np.issubdtype(dtype, np.integer):
            img = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True)
        else:
            img = rng.standard_normal(shape).astype(dtype)
        frames.append(
            TrackedFrame(
                image=img,
                timestamp=12.0 + i / 30,
                frame_number=500 + i,
                unfiltered_timestamp=12.0 + i / 30 + 1e-3 * rng.random(),
                transforms={"ProbeToReference": p2r, "ImageToProbe": image2probe()},
                transform_status={"ProbeToReference": "INVALID"} if i == 2 else {},
                image_status="INVALID" if i == 4 else "OK",
                fields={
                    "ProbeWrench": rng.normal(0, 2, 6),
                    "ForceSetpoint": 5.0,
                    "Note": "sweep 1",
                },
            )
        )
    return frames


def assert_same_frame(got: TrackedFrame, want: TrackedFrame) -> None:
    np.testing.assert_array_equal(got.image, want.image)
    assert got.image.dtype == want.image.dtype
    assert got.timestamp == want.timestamp
    assert got.unfiltered_timestamp == want.unfiltered_timestamp
    assert got.frame_number == want.frame_number
    assert got.image_status == want.image_status
    assert list(got.transforms) == list(want.transforms)
    for name, m in want.transforms.items():
        # metres inside, mm in the file: exact to a unit in the last place
        np.testing.assert_allclose(got.transforms[name], m, rtol=0, atol=1e-15)
    assert got.transform_status == want.transform_status
    assert list(got.fields) == list(want.fields)
    for name, v in want.fields.items():
        if isinstance(v, str):
            assert got.fields[name] == v
        else:
            np.testing.assert_array_equal(got.fields[name], v)


def header_lines(path: Path) -> list[str]:
    raw = path.read_bytes()
    end = raw.index(b"ElementDataFile")
    end = raw.index(b"\n", end) + 1
    return raw[:end].decode().splitlines()


def data_after_header(path: Path) -> bytes:
    raw = path.read_bytes()
    end = raw.index(b"\n", raw.index(b"ElementDataFile")) + 1
    return raw[end:]


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "zlib"])
def test_round_trip_streamed(tmp_path, compress):
    frames = make_frames()
    dest = tmp_path / "sweep.igs.mha"
    header = SequenceHeader(element_spacing=(1e-4, 1.2e-4), extra=(("Operator", "robot A"),))
    with SequenceWriter(dest, header, compress=compress) as w:
        assert w.partial_dir.is_dir()
        for f in frames:
            w.write(f)
        assert w.n_frames == len(frames)
    assert w.closed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.igs.mha"]  # no temp, no partial

    seq = read_sequence(dest)
    assert len(seq) == len(frames)
    assert seq.header.dimensions == (SHAPE[1], SHAPE[0])
    assert seq.header.element_type == "MET_UCHAR"
    np.testing.assert_allclose(seq.header.element_spacing, (1e-4, 1.2e-4), rtol=1e-15)
    assert seq.header.extra == (("Operator", "robot A"),)
    assert isinstance(seq.images, np.memmap) is (not compress)
    assert seq.images.shape == (len(frames), *SHAPE)
    np.testing.assert_array_equal(seq.images, np.stack([f.image for f in frames]))
    for got, want in zip(seq.frames, frames, strict=True):
        assert_same_frame(got, want)
    assert not seq[0].image.flags.writeable
    np.testing.assert_array_equal(seq.frame_numbers, [f.frame_number for f in frames])
    np.testing.assert_array_equal(seq.timestamps, [f.timestamp for f in frames])
    assert seq.transform_names == ("ProbeToReference", "ImageToProbe")


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_round_trip_other_pixel_types(tmp_path, dtype):
    frames = make_frames(3, shape=(5, 7), dtype=dtype)
    p = write_sequence(tmp_path / "s.igs.mha", frames, compress=dtype is np.float32)
    seq = read_sequence(p)
    assert seq.images.dtype == dtype
    for got, want in zip(seq, frames, strict=True):
        assert_same_frame(got, want)


def test_transforms_are_mm_in_the_file_and_metres_inside(tmp_path):
    frames = make_frames(2)
    p = write_sequence(tmp_path / "s.igs.mha", frames)
    fields = dict(line.split(" = ", 1) for line in header_lines(p))
    on_disk = np.array(fields["Seq_Frame0001_ProbeToReferenceTransform"].split(), float)
    want = frames[1].transforms["ProbeToReference"].copy()
    want[:3, 3] *= 1000.0
    np.testing.assert_allclose(on_disk.reshape(4, 4), want, rtol=1e-15)  # row by row, mm
    assert fields["Seq_Frame0000_ImageToProbeTransform"].split()[3] == "-19.2"
    assert fields["ElementSpacing"] == "1 1 1"  # default spacing 1 mm, as PLUS writes it
    stack = frames_transform(read_sequence(p), "ProbeToReference")
    np.testing.assert_allclose(stack[1], frames[1].transforms["ProbeToReference"], atol=1e-15)


def test_write_sequence_of_no_frames(tmp_path):
    p = write_sequence(tmp_path / "empty.igs.mha", [], SequenceHeader(dimensions=(32, 24)))
    assert "DimSize = 32 24 0" in header_lines(p)
    seq = read_sequence(p)
    assert len(seq) == 0 and seq.images.shape == (0, 24, 32)


# --------------------------------------------------------------------------- the header


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "zlib"])
def test_header_follows_the_documented_plus_order_line_by_line(tmp_path, compress):
    frames = make_frames(3)
    p = write_sequence(tmp_path / "s.igs.mha", frames, compress=compress)
    lines = header_lines(p)
    for line in lines:
        assert re.fullmatch(r"[A-Za-z0-9_]+ = \S(.*\S)?", line), line  # "Key = value", no padding
    keys = [line.split(" = ", 1)[0] for line in lines]
    expected = list(PLUS_HEADER_KEYS)
    if compress:
        expected.insert(expected.index("CompressedData") + 1, "CompressedDataSize")
    for i in range(3):
        expected += [f"Seq_Frame{i:04d}_{f}" for f in PLUS_FRAME_FIELDS + CUSTOM_FIELDS]
    expected += ["ElementType", "ElementDataFile"]
    assert keys == expected

    v = dict(line.split(" = ", 1) for line in lines)
    assert v["ObjectType"] == "Image"
    assert v["NDims"] == "3"
    assert v["AnatomicalOrientation"] == "RAI"
    assert v["BinaryData"] == "True"
    assert v["BinaryDataByteOrderMSB"] == "False"
    assert v["CompressedData"] == str(compress)
    assert v["DimSize"] == f"{SHAPE[1]} {SHAPE[0]} 3"  # W H N
    assert v["ElementNumberOfChannels"] == "1"
    assert v["Kinds"] == "domain domain list"
    assert v["Offset"] == "0 0 0"
    assert v["TransformMatrix"] == "1 0 0 0 1 0 0 0 1"
    assert v["UltrasoundImageOrientation"] == "MF"
    assert v["UltrasoundImageType"] == "BRIGHTNESS"
    assert v["Seq_Frame0002_ProbeToReferenceTransformStatus"] == "INVALID"
    assert v["Seq_Frame0001_FrameNumber"] == "501"
    assert len(v["Seq_Frame0000_ProbeWrench"].split()) == 6
    assert v["ElementType"] == "MET_UCHAR"
    assert v["ElementDataFile"] == "LOCAL"

    data = data_after_header(p)
    pixels = np.stack([f.image for f in frames]).tobytes()
    if compress:
        assert len(data) == int(v["CompressedDataSize"])
        assert zlib.decompress(data) == pixels
    else:
        assert data == pixels


def sample_frames() -> list[TrackedFrame]:
    """The frames of tests/io/data/plus_style_sample.igs.mha, in usacq units (m, s, N)."""
    rot_z90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    i2p = np.eye(4)
    i2p[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    i2p[:3, 3] = [-0.0192, 0, 0.0125]
    out = []
    specs = [
        ((0.125, -0.05, 0.3), 100.04, 100.0415, [0.5, -0.25, -5, 0.01, 0.02, -0.003]),
        ((0.1255, -0.049, 0.301), 100.08, 100.0817, [0.55, -0.2, -5.1, 0.011, 0.019, -0.002]),
        (None, 100.12, 100.1219, [0, 0, -0.1, 0, 0, 0]),
    ]
    letters = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghij"
    for i, (t, ts, uts, wrench) in enumerate(specs):
        p2r = np.eye(4)
        if t is not None:
            p2r[:3, :3] = rot_z90
            p2r[:3, 3] = t
        out.append(
            TrackedFrame(
                image=np.frombuffer(letters[12 * i : 12 * i + 12], np.uint8).reshape(3, 4),
                timestamp=ts,
                unfiltered_timestamp=uts,
                frame_number=17 + i,
                transforms={"ProbeToReference": p2r, "ImageToProbe": i2p},
                transform_status={"ProbeToReference": "INVALID" if t is None else "OK"},
                image_status="INVALID" if t is None else "OK",
                fields={"ProbeWrench": wrench, "ForceSetpoint": 5.0},
            )
        )
    return out


def test_writer_reproduces_the_plus_style_sample_byte_for_byte(tmp_path):
    p = write_sequence(
        tmp_path / "s.igs.mha", sample_frames(), SequenceHeader(element_spacing=(1e-4, 1e-4))
    )
    assert header_lines(p) == header_lines(SAMPLE)  # readable diff first
    assert p.read_bytes() == SAMPLE.read_bytes()


def test_reader_reads_the_plus_style_sample():
    seq = read_sequence(SAMPLE)
    assert len(seq) == 3
    assert seq.header.dimensions == (4, 3)
    np.testing.assert_allclose(seq.header.element_spacing, (1e-4, 1e-4))
    assert seq.header.image_orientation == "MF" and seq.header.image_type == "BRIGHTNESS"
    assert seq.images[1].tobytes() == b"MNOPQRSTUVWX"
    for got, want in zip(seq, sample_frames(), strict=True):
        assert_same_frame(got, want)
    p2r = frames_transform(seq, "ProbeToReference")
    np.testing.assert_allclose(p2r[0, :3, 3], [0.125, -0.05, 0.3])
    assert np.isnan(p2r[2]).all()  # INVALID in frame 2


def test_real_plus_header_lines_parse_and_missing_data_is_reported():
    mh = read_metaimage_header(REAL_EXCERPT)
    keys = [k for k, _ in mh.fields]
    assert keys[:3] == ["ObjectType", "NDims", "AnatomicalOrientation"]
    assert keys[-1] == "ElementDataFile"
    assert mh.integers("DimSize", 3) == (820, 616, 21)  # padded by PLUS
    assert mh.get("Kinds") == "domain domain               list"
    with pytest.raises(SequenceError, match=r"CompressedDataSize = 23774 but only 0 bytes") as e:
        read_sequence(REAL_EXCERPT)
    assert str(REAL_EXCERPT) in str(e.value)


def test_reads_real_plus_header_with_its_quirks(tmp_path):
    text = REAL_EXCERPT.read_text()
    rng = np.random.default_rng(7)
    pixels = rng.integers(0, 256, (2, 616, 820), dtype=np.uint8)
    comp = zlib.compress(pixels.tobytes())
    text = re.sub(r"(DimSize = 820 616\s+)21", r"\g<1>2", text)
    text = text.replace("CompressedDataSize = 23774", f"CompressedDataSize = {len(comp)}")
    p = tmp_path / "real.igs.mha"
    p.write_bytes(text.encode() + comp)

    seq = read_sequence(p)
    assert len(seq) == 2
    assert seq.header.image_orientation == "MFA"
    assert ("CenterOfRotation", "0 0 0") in seq.header.extra
    np.testing.assert_allclose(seq.header.element_spacing, (1e-3, 1e-3))
    np.testing.assert_array_equal(seq.images, pixels)
    f0 = seq[0]
    assert set(f0.transforms) == {"ProbeToTracker", "ReferenceToTracker"}
    p2t = f0.transforms["ProbeToTracker"]
    np.testing.assert_allclose(p2t[:3, 3], [0.267890625, -0.01410165511690984, 0.2789031451573606])
    assert p2t[0, 0] == 0.2381746423714529  # the linear part is not scaled
    assert f0.timestamp == 1109.632623849416
    assert f0.unfiltered_timestamp == f0.timestamp  # absent: defaults to Timestamp
    assert [f.frame_number for f in seq] == [0, 1]  # absent: the frame index
    assert f0.transform_status == {"ProbeToTracker": "OK", "ReferenceToTracker": "OK"}
    streamed = list(iter_frames(p))
    assert len(streamed) == 2
    np.testing.assert_array_equal(streamed[1].image, pixels[1])


# --------------------------------------------------------------------------- tolerance


def handmade(n: int = 3, w: int = 4, h: int = 2, etype: str = "MET_UCHAR"):
    """Header lines of a small sequence, as three lists (head, per-frame, tail)."""
    head = [
        "ObjectType = Image",
        "NDims = 3",
        "AnatomicalOrientation = RAI",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        "CompressedData = False",
        f"DimSize = {w} {h} {n}",
        "ElementNumberOfChannels = 1",
        "ElementSpacing = 0.2 0.25 1",
        "Kinds = domain domain list",
        "Offset = 0 0 0",
        "TransformMatrix = 1 0 0 0 1 0 0 0 1",
        "UltrasoundImageOrientation = MF",
        "UltrasoundImageType = BRIGHTNESS",
    ]
    frames = []
    for i in range(n):
        s = f"Seq_Frame{i:04d}_"
        frames.append(
            [
                f"{s}ProbeToReferenceTransform = 1 0 0 {10 * i} 0 1 0 20 0 0 1 30 0 0 0 1",
                f"{s}ProbeToReferenceTransformStatus = OK",
                f"{s}Timestamp = {1.5 + i}",
                f"{s}UnfilteredTimestamp = {1.25 + i}",
                f"{s}FrameNumber = {7 + i}",
                f"{s}ImageStatus = OK",
            ]
        )
    return head, frames, [f"ElementType = {etype}", "ElementDataFile = LOCAL"]


def pixels(n: int = 3, h: int = 2, w: int = 4, dtype=np.uint8) -> np.ndarray:
    return (np.arange(n * h * w) % 251).astype(dtype).reshape(n, h, w)


def save(path: Path, head, frames, tail, data: bytes, eol: str = "\n") -> Path:
    lines = head + [line for fl in frames for line in fl] + tail
    path.write_bytes((eol.join(lines) + eol).encode() + data)
    return path


VARIANTS = ["crlf", "shuffled", "no_kinds", "minimal", "extra_keys", "seq_mha", "names", "msb"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_reader_tolerates_what_plus_and_slicer_write(tmp_path, variant):
    head, frames, tail = handmade()
    px = pixels()
    data = px.tobytes()
    name, eol = "t.igs.mha", "\n"
    if variant == "crlf":
        eol = "\r\n"
    elif variant == "shuffled":  # Seq_Frame fields in any order, even across frames
        flat = [line for fl in frames for line in fl]
        order = np.random.default_rng(3).permutation(len(flat))
        frames = [[flat[i] for i in order]]
    elif variant == "no_kinds":
        head = [line for line in head if not line.startswith("Kinds")]
    elif variant == "minimal":  # only a timestamp per frame
        frames = [[line for line in fl if "_Timestamp" in line] for fl in frames]
    elif variant == "extra_keys":
        head += ["CenterOfRotation = 0 0 0", "CustomFieldNames = X", "VendorNote = hello world "]
    elif variant == "seq_mha":
        name = "t.seq.mha"
    elif variant == "names":
        frames = [
            [line.replace("ProbeToReference", "StylusTipToTracker") for line in fl] for fl in frames
        ]
    elif variant == "msb":
        head = [line.replace("MSB = False", "MSB = True") for line in head]
        px = pixels(dtype=np.uint16) * 300
        data = px.astype(">u2").tobytes()
        tail = ["ElementType = MET_USHORT", "ElementDataFile = LOCAL"]
    seq = read_sequence(save(tmp_path / name, head, frames, tail, data, eol))

    assert len(seq) == 3
    np.testing.assert_array_equal(seq.images, px)
    np.testing.assert_allclose(seq.header.element_spacing, (0.2e-3, 0.25e-3))
    assert [f.timestamp for f in seq] == [1.5, 2.5, 3.5]
    tname = "StylusTipToTracker" if variant == "names" else "ProbeToReference"
    if variant == "minimal":
        assert [f.frame_number for f in seq] == [0, 1, 2]
        assert [f.unfiltered_timestamp for f in seq] == [1.5, 2.5, 3.5]
        assert all(f.image_status == "OK" and not f.transforms for f in seq)
    else:
        assert [f.frame_number for f in seq] == [7, 8, 9]
        assert [f.unfiltered_timestamp for f in seq] == [1.25, 2.25, 3.25]
        np.testing.assert_allclose(frames_transform(seq, tname)[:, 0, 3], [0.0, 0.01, 0.02])
    if variant == "extra_keys":
        assert seq.header.extra == (
            ("CenterOfRotation", "0 0 0"),
            ("CustomFieldNames", "X"),
            ("VendorNote", "hello world"),
        )


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "zraw"])
def test_separate_data_file(tmp_path, compress):
    head, frames, _ = handmade()
    px = pixels()
    data = zlib.compress(px.tobytes()) if compress else px.tobytes()
    ext = "zraw" if compress else "raw"
    if compress:
        i = head.index("CompressedData = False")
        head[i : i + 1] = ["CompressedData = True", f"CompressedDataSize = {len(data)}"]
    (tmp_path / f"t.{ext}").write_bytes(data)
    p = save(
        tmp_path / "t.igs.mhd",
        head,
        frames,
        ["ElementType = MET_UCHAR", f"ElementDataFile = t.{ext}"],
        b"",
    )
    seq = read_sequence(p)
    np.testing.assert_array_equal(seq.images, px)
    assert [f.frame_number for f in iter_frames(p)] == [7, 8, 9]


def test_compressed_data_without_its_size_and_tracking_only_sequences(tmp_path):
    head, frames, tail = handmade()
    head[head.index("CompressedData = False")] = "CompressedData = True"
    p = save(tmp_path / "z.mha", head, frames, tail, zlib.compress(pixels().tobytes()))
    np.testing.assert_array_equal(read_sequence(p).images, pixels())

    head, frames, tail = handmade(w=0, h=0)  # transforms only: "DimSize = 0 0 N"
    seq = read_sequence(save(tmp_path / "tracking.mha", head, frames, tail, b""))
    assert seq.images.shape == (3, 0, 0)
    assert frames_transform(seq, "ProbeToReference").shape == (3, 4, 4)


def _sub(prefix, new):
    return lambda lines, data: ([new if x.startswith(prefix) else x for x in lines], data)


def _drop(prefix):
    return lambda lines, data: ([x for x in lines if not x.startswith(prefix)], data)


def _before(prefix, new):
    def op(lines, data):
        i = next(i for i, x in enumerate(lines) if x.startswith(prefix))
        return [*lines[:i], new, *lines[i:]], data

    return op


def _data(fn):
    return lambda lines, data: (lines, fn(data))


_T1 = "Seq_Frame0001_ProbeToReferenceTransform "
_T0 = "Seq_Frame0000_ProbeToReferenceTransform "
_S0 = "Seq_Frame0000_ProbeToReferenceTransformStatus"
_ZLIB = _sub("CompressedData", "CompressedData = True")

BAD_FILES = {
    "not_key_value": (
        [_before(_T0, "this line has no equals sign")],
        r"header line 15: expected 'key = value'",
    ),
    "dimsize_text": ([_sub("DimSize", "DimSize = 4 x 3")], r"DimSize: expected integers"),
    "dimsize_count": ([_sub("DimSize", "DimSize = 4 2")], r"DimSize: expected 3 integers"),
    "dimsize_missing": ([_drop("DimSize")], r"DimSize: missing"),
    "truncated": ([_data(lambda d: d[:-5])], r"pixel data truncated: .* need 24 bytes, 19"),
    "surplus_frames": (
        [_data(lambda d: d + d[:8])],
        r"DimSize: 3 frame\(s\), but bad.igs.mha holds 4 frames",
    ),
    "element_type": (
        [_sub("ElementType", "ElementType = MET_FOO")],
        r"ElementType: unknown pixel type 'MET_FOO'",
    ),
    "element_type_missing": ([_drop("ElementType")], r"ElementType: missing"),
    "no_data_file_line": (
        [_drop("ElementDataFile"), _data(lambda d: b"")],
        r"ElementDataFile: missing",
    ),
    "transform_12": (
        [_sub(_T1, _T1 + "= 1 0 0 0 0 1 0 0 0 0 1 0")],
        r"Seq_Frame0001_ProbeToReferenceTransform: expected 16 numbers, got 12",
    ),
    "timestamp_text": (
        [_sub("Seq_Frame0000_Timestamp", "Seq_Frame0000_Timestamp = soon")],
        r"Seq_Frame0000_Timestamp: expected numbers, got 'soon'",
    ),
    "frame_out_of_range": (
        [_before("ElementType", "Seq_Frame0003_Timestamp = 9")],
        r"Seq_Frame0003_Timestamp: frame index 3 but DimSize has 3 frame",
    ),
    "not_image": ([_sub("ObjectType", "ObjectType = Transform")], r"ObjectType: expected Image"),
    "ndims": ([_sub("NDims", "NDims = 4")], r"NDims: expected 3"),
    "channels": (
        [_sub("ElementNumberOfChannels", "ElementNumberOfChannels = 3")],
        r"ElementNumberOfChannels: only 1 channel",
    ),
    "bad_status": (
        [_sub(_S0, _S0 + " = ok?")],
        r"Seq_Frame0000: transform_status\['ProbeToReference'\]: expected a status token",
    ),
    "status_without_transform": (
        [_drop(_T0)],
        r"Seq_Frame0000_ProbeToReferenceTransformStatus: status of a transform the frame",
    ),
    "not_homogeneous": (
        [_sub(_T0, _T0 + "= 1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1")],
        r"Seq_Frame0000: transforms\['ProbeToReference'\]: last row must be \[0, 0, 0, 1\]",
    ),
    "corrupt_zlib": (
        [_ZLIB, _data(lambda d: b"not zlib at all" * 3)],
        r"compressed pixel data is corrupt",
    ),
    "short_zlib": (
        [_ZLIB, _data(lambda d: zlib.compress(d[:20]))],
        r"inflates to 20 bytes, but DimSize and ElementType need 24",
    ),
    "long_zlib": (
        [_ZLIB, _data(lambda d: zlib.compress(d + d))],
        r"inflates to more than the 24 bytes",
    ),
    "missing_raw": (
        [_sub("ElementDataFile", "ElementDataFile = gone.raw"), _data(lambda d: b"")],
        r"ElementDataFile: data file .*gone.raw not found",
    ),
    "file_list": (
        [_sub("ElementDataFile", "ElementDataFile = LIST"), _data(lambda d: b"")],
        r"ElementDataFile: file lists are not supported",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_files_raise_errors_naming_the_file_and_field(tmp_path, case):
    ops, match = BAD_FILES[case]
    head, frames, tail = handmade()
    lines, data = head + [x for fl in frames for x in fl] + tail, pixels().tobytes()
    for op in ops:
        lines, data = op(lines, data)
    p = save(tmp_path / "bad.igs.mha", lines, [], [], data)
    with pytest.raises(ValueError, match=match) as e:
        read_sequence(p)
    assert isinstance(e.value, SequenceError)
    assert str(p) in str(e.value)


def test_missing_file_and_lazy_iterator_errors(tmp_path):
    with pytest.raises(SequenceError, match="no such file"):
        read_sequence(tmp_path / "nope.igs.mha")
    head, frames, tail = handmade()
    head = [x.replace("NDims = 3", "NDims = 5") for x in head]
    p = save(tmp_path / "bad.mha", head, frames, tail, b"")
    with pytest.raises(SequenceError, match="NDims"):
        iter_frames(p)  # the header is checked by the call, not at the first frame


# --------------------------------------------------------------------------- writer rules


def test_closed_writer_refuses_frames_and_close_is_idempotent(tmp_path):
    frames = make_frames(2)
    w = SequenceWriter(tmp_path / "s.igs.mha")
    w.write(frames[0])
    first = w.close()
    assert w.close() == first
    with pytest.raises(SequenceError, match=r"the writer is closed \(1 frames recorded\)"):
        w.write(frames[1])
    assert len(read_sequence(first)) == 1


def test_mixed_shapes_and_dtypes_are_rejected_without_losing_frames(tmp_path):
    frames = make_frames(4)
    dest = tmp_path / "s.igs.mha"
    with SequenceWriter(dest) as w:
        for f in frames[:3]:
            w.write(f)
        bigger = TrackedFrame(np.zeros((30, 40), np.uint8), 13.0, 99)
        with pytest.raises(ValueError, match=r"frame 3 \(FrameNumber 99\): image is \(30, 40\)"):
            w.write(bigger)
        wider = TrackedFrame(np.zeros(SHAPE, np.uint16), 13.0, 98)
        with pytest.raises(SequenceError, match=r"FrameNumber 98.*the 3 frames already recorded"):
            w.write(wider)
        w.write(frames[3])  # still usable
    seq = read_sequence(dest)
    assert len(seq) == 4
    for got, want in zip(seq, frames, strict=True):
        assert_same_frame(got, want)


def test_header_dimensions_and_type_are_checked_against_the_first_frame(tmp_path):
    w = SequenceWriter(tmp_path / "s.igs.mha", SequenceHeader(dimensions=(10, 10)))
    with pytest.raises(SequenceError, match=r"header.dimensions is \(10, 10\)"):
        w.write(make_frames(1)[0])
    w.close()
    w = SequenceWriter(tmp_path / "t.igs.mha", SequenceHeader(element_type="MET_FLOAT"))
    with pytest.raises(SequenceError, match="header.element_type is MET_FLOAT"):
        w.write(make_frames(1)[0])
    w.close()


def test_existing_files_are_never_clobbered(tmp_path):
    dest = tmp_path / "s.igs.mha"
    write_sequence(dest, make_frames(1))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        SequenceWriter(dest)
    write_sequence(dest, make_frames(2), overwrite=True)
    assert len(read_sequence(dest)) == 2

    other = tmp_path / "o.igs.mha"
    w = SequenceWriter(other)  # left open: its partial folder stays
    with pytest.raises(FileExistsError, match=r"never closed; recover it with recover_sequence"):
        SequenceWriter(other)
    w.close()
    with pytest.raises(SequenceError, match=r"name ending in \.mha"):
        SequenceWriter(tmp_path / "s.igs.mhd")
    with pytest.raises(ValueError, match="fsync_every"):
        SequenceWriter(tmp_path / "x.mha", fsync_every=-1)


def test_context_manager_assembles_the_file_when_the_block_raises(tmp_path):
    frames = make_frames(2)
    dest = tmp_path / "s.igs.mha"
    with pytest.raises(RuntimeError), SequenceWriter(dest) as w:
        w.write(frames[0])
        raise RuntimeError("robot stopped")
    assert len(read_sequence(dest)) == 1
    assert not w.partial_dir.exists()


# --------------------------------------------------------------------------- crash recovery


def abandon(n: int, tmp_path: Path, **kw) -> tuple[list[TrackedFrame], Path, Path]:
    """Write n frames and drop the writer without closing it (the process 'dies')."""
    frames = make_frames(n)
    dest = tmp_path / "s.igs.mha"
    w = SequenceWriter(dest, **kw)
    for f in frames:
        w.write(f)
    partial = w.partial_dir
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        del w
        gc.collect()
    assert not dest.exists()
    return frames, dest, partial


def test_crash_with_a_frame_in_flight_keeps_every_complete_frame(tmp_path):
    frames, dest, partial = abandon(5, tmp_path)
    frame_bytes = frames[0].image.nbytes
    with open(partial / "pixels.raw", "ab") as f:  # half of the next frame's pixels
        f.write(b"\x07" * (frame_bytes // 2))
    with open(partial / "frames.jsonl", "ab") as f:  # and half of its record
        f.write(b'{"offset": 1, "nbytes"')
    info = inspect_partial(partial)
    assert (info.n_frames, info.n_dropped, info.dest) == (5, 1, dest)
    assert "incomplete (the frame in flight)" in info.dropped[0]
    with pytest.warns(RecoveryWarning, match=r"recovered 5 complete frame\(s\).*dropped 1"):
        out = recover_sequence(partial)
    assert out == dest and not partial.exists()
    seq = read_sequence(out)
    assert len(seq) == 5
    for got, want in zip(seq, frames, strict=True):
        assert_same_frame(got, want)


def test_crash_with_a_truncated_last_pixel_chunk_drops_only_that_frame(tmp_path):
    frames, dest, partial = abandon(5, tmp_path, compress=True)
    pix = partial / "pixels.raw"
    os.truncate(pix, pix.stat().st_size - frames[0].image.nbytes // 3)
    with pytest.warns(RecoveryWarning, match=r"FrameNumber 504\): pixels truncated"):
        out = recover_sequence(partial)
    seq = read_sequence(out)
    assert len(seq) == 4
    assert "CompressedData = True" in header_lines(out)
    for got, want in zip(seq, frames[:4], strict=True):
        assert_same_frame(got, want)


def test_recovery_drops_corrupt_frames_and_orphan_pixels(tmp_path):
    frames, dest, partial = abandon(4, tmp_path)
    pix = partial / "pixels.raw"
    raw = bytearray(pix.read_bytes())
    raw[frames[0].image.nbytes + 5] ^= 0xFF  # corrupt frame 1
    raw += b"\x01" * frames[0].image.nbytes  # pixels of a frame whose record never came
    pix.write_bytes(bytes(raw))
    info = inspect_partial(partial)
    assert info.n_frames == 3 and info.n_dropped == 2
    assert "pixel CRC mismatch" in info.dropped[0] and "past the last record" in info.dropped[1]
    with pytest.warns(RecoveryWarning):
        seq = read_sequence(recover_sequence(partial, tmp_path / "elsewhere.igs.mha"))
    assert [f.frame_number for f in seq] == [500, 502, 503]


def test_recovery_drops_a_garbled_record_and_keeps_the_rest(tmp_path):
    frames, dest, partial = abandon(3, tmp_path)
    log = partial / "frames.jsonl"
    lines = log.read_bytes().split(b"\n")
    lines[1] = lines[1].replace(b'"frame_number":501', b'"frame_number":-1')
    log.write_bytes(b"\n".join(lines))
    info = inspect_partial(partial)
    assert info.n_frames == 2
    assert "frames.jsonl record 1: invalid (frame_number" in info.dropped[0]
    with pytest.warns(RecoveryWarning, match="dropped 1"):
        seq = read_sequence(recover_sequence(partial))
    assert [f.frame_number for f in seq] == [500, 502]
    assert_same_frame(seq[1], frames[2])


def test_recovery_refuses_to_overwrite_and_rejects_other_folders(tmp_path):
    _, dest, partial = abandon(2, tmp_path)
    dest.write_bytes(b"someone else's file")
    with pytest.raises(FileExistsError, match="partial recording .* is kept"):
        recover_sequence(partial)
    assert partial.is_dir()
    assert recover_sequence(partial, overwrite=True) == dest
    with pytest.raises(SequenceError, match="not a usacq partial recording"):
        inspect_partial(tmp_path)


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_recording_survives_a_killed_process(tmp_path):
    dest = tmp_path / "killed.igs.mha"
    script = textwrap.dedent(
        f"""
        import os, signal
        import numpy as np
        from usacq.io.sequence import SequenceWriter, TrackedFrame
        w = SequenceWriter({str(dest)!r}, compress=True)
        for i in range(4):
            t = np.eye(4); t[:3, 3] = [0.01 * i, 0.0, 0.1]
            w.write(TrackedFrame(np.full((16, 20), 10 * i, np.uint8), 1.0 + i, i,
                                 transforms={{"ProbeToReference": t}},
                                 fields={{"ProbeWrench": [0, 0, -5.0 - i, 0, 0, 0]}}))
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    partial = dest.with_name(dest.name + ".partial")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecoveryWarning)  # nothing was in flight
        out = recover_sequence(partial)
    seq = read_sequence(out)
    assert len(seq) == 4
    for i, f in enumerate(seq):
        assert (f.image == 10 * i).all() and f.timestamp == 1.0 + i
        np.testing.assert_allclose(f.transforms["ProbeToReference"][0, 3], 0.01 * i)
        assert f.fields["ProbeWrench"][2] == -5.0 - i


# --------------------------------------------------------------------------- helpers


def test_frames_transform_stacks_metres_and_handles_invalid_frames(tmp_path):
    frames = make_frames(5)
    seq = read_sequence(write_sequence(tmp_path / "s.igs.mha", frames))
    stack = frames_transform(seq, "ProbeToReference")
    assert stack.shape == (5, 4, 4)
    assert np.isnan(stack[2]).all()  # INVALID
    np.testing.assert_allclose(stack[3], frames[3].transforms["ProbeToReference"], atol=1e-15)
    kept = frames_transform(frames, "ProbeToReference", invalid="keep")
    np.testing.assert_array_equal(kept[2], frames[2].transforms["ProbeToReference"])
    with pytest.raises(SequenceError, match=r"frame 2 \(FrameNumber 502\): ProbeToReference is"):
        frames_transform(seq, "ProbeToReference", invalid="raise")
    with pytest.raises(KeyError, match="StylusToReference"):
        frames_transform(seq, "StylusToReference")


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "zlib"])
def test_iter_frames_matches_read_sequence(tmp_path, compress):
    frames = make_frames(4)
    p = write_sequence(tmp_path / "s.igs.mha", frames, compress=compress)
    streamed = list(iter_frames(p))
    assert len(streamed) == 4
    for got, want in zip(streamed, frames, strict=True):
        assert_same_frame(got, want)


# --------------------------------------------------------------------------- record validation


def frame_kwargs(**over):
    kw = dict(
        image=np.zeros((3, 4), np.uint8),
        timestamp=1.0,
        frame_number=0,
        transforms={"ProbeToReference": np.eye(4)},
    )
    kw.update(over)
    return kw


_BAD_ROW = np.eye(4)
_BAD_ROW[3, 0] = 0.5
_NAN = np.full((4, 4), np.nan)

BAD_FRAMES = [
    (dict(image=np.zeros((2, 3, 4), np.uint8)), r"image: expected shape \(H, W\)"),
    (dict(image=np.zeros((3, 4), bool)), r"image: unsupported pixel type bool"),
    (dict(timestamp=float("inf")), r"timestamp: expected a finite time"),
    (dict(timestamp="noon"), r"timestamp: expected a time in s"),
    (dict(unfiltered_timestamp=float("-inf")), r"unfiltered_timestamp"),
    (dict(frame_number=-1), r"frame_number: expected an integer >= 0, got -1"),
    (dict(frame_number=1.5), r"frame_number: expected an integer"),
    (dict(frame_number=True), r"frame_number"),
    (
        dict(transforms={"ProbeToReference": np.eye(4)[:3]}),
        r"expected shape \(4, 4\), got \(3, 4\)",
    ),
    (dict(transforms={"ProbeToReference": _BAD_ROW}), r"last row must be \[0, 0, 0, 1\]"),
    (
        dict(transforms={"ProbeToReference": _NAN}),
        r"non-finite value in a transform with status OK",
    ),
    (dict(transforms={"Probe To": np.eye(4)}), r"transforms\['Probe To'\]: expected a name"),
    (dict(transform_status={"ProbeToReference": "ok"}), r"transform_status\['ProbeToReference'\]"),
    (dict(transform_status={"StylusToReference": "OK"}), r"status given for a missing transform"),
    (dict(image_status=""), r"image_status: expected a status token"),
    (dict(fields={"Timestamp": "1"}), r"fields\['Timestamp'\]: name is reserved"),
    (dict(fields={"ExtraTransform": [1.0]}), r"fields\['ExtraTransform'\]: name is reserved"),
    (dict(fields={"Note": "two\nlines"}), r"fields\['Note'\]: a string field cannot contain"),
    (dict(fields={"Wrench": []}), r"fields\['Wrench'\]: expected a string or a non-empty vector"),
    (dict(fields={"Wrench": np.zeros((2, 3))}), r"non-empty vector, got shape \(2, 3\)"),
    (dict(fields={"Wrench": object()}), r"fields\['Wrench'\]: expected a string or numbers"),
    (dict(fields=[("Wrench", 1.0)]), r"fields: expected a mapping, got list"),
]


@pytest.mark.parametrize(("over", "match"), BAD_FRAMES)
def test_frame_validation(over, match):
    with pytest.raises(ValueError, match=match):
        TrackedFrame(**frame_kwargs(**over))


def test_invalid_transforms_may_hold_nan_and_images_are_read_only_views():
    img = np.zeros((3, 4), np.uint8)
    f = TrackedFrame(
        **frame_kwargs(
            image=img,
            transforms={"ProbeToReference": _NAN},
            transform_status={"ProbeToReference": "INVALID"},
        )
    )
    assert not f.transform_ok("ProbeToReference")
    assert not f.image.flags.writeable and np.shares_memory(f.image, img)
    assert f.unfiltered_timestamp == f.timestamp


BAD_HEADERS = [
    (dict(element_spacing=(0.0, 1e-3)), r"element_spacing: expected \(dx, dy\) > 0 in m"),
    (dict(element_spacing=(1e-3,)), r"element_spacing: expected \(dx, dy\) > 0 in m, got \(0.001"),
    (dict(image_orientation="mf"), r"image_orientation: expected a PLUS orientation"),
    (dict(image_type="B mode"), r"image_type"),
    (dict(dimensions=(-1, 3)), r"dimensions: expected \(W, H\) >= 0"),
    (dict(element_type="MET_X"), r"element_type: unknown MetaImage type 'MET_X'"),
    (dict(extra=(("DimSize", "1 2 3"),)), r"extra\['DimSize'\]: key is written by the"),
    (dict(extra=(("Seq_Frame0000_X", "1"),)), r"extra\['Seq_Frame0000_X'\]"),
    (dict(extra=(("two words", "1"),)), r"extra\['two words'\]: a key must be"),
    (dict(extra=(("Note", "a\nb"),)), r"extra\['Note'\]: a value cannot contain a line break"),
]


@pytest.mark.parametrize(("over", "match"), BAD_HEADERS)
def test_header_validation(over, match):
    with pytest.raises(ValueError, match=match):
        SequenceHeader(**over)
