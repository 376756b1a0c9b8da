"""Codecs: round trips, the CRC, the IMAGE geometry convention, pyigtl cross-checks, errors."""

from __future__ import annotations

import struct
import time

import numpy as np
import pyigtl
import pytest

from usacq.igtl import (
    HEADER_SIZE,
    BodyTooLargeError,
    CrcMismatchError,
    DecodeError,
    HeaderError,
    Image,
    Message,
    PointElement,
    Points,
    RawContent,
    Sensor,
    String,
    Transform,
    TruncatedMessageError,
    crc64,
    decode_body,
    decode_frame,
    encode_message,
    pack_unit,
    unpack_header,
    unpack_unit,
)
from usacq.igtl.framing import (
    CRC_IS_C_BACKED,
    pack_header,
    pack_metadata,
    timestamp_from_wire,
    timestamp_to_wire,
)
from usacq.igtl.sensor import UNIT_NEWTON, UNIT_NEWTON_METER

RNG = np.random.default_rng(20240601)


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q * np.sign(np.linalg.det(q))
    m[:3, 3] = rng.uniform(-200.0, 200.0, 3)
    return m


def _roundtrip(message: Message) -> Message:
    header, decoded = decode_frame(encode_message(message))
    assert header.type == message.type
    assert header.device_name == message.device_name
    assert header.version == message.header_version
    assert decoded.metadata == message.metadata
    assert decoded.message_id == message.message_id
    return decoded


# ------------------------------------------------------------------------- CRC, time


def test_crc64_ecma182_check_value() -> None:
    # The standard check value of CRC-64/ECMA-182 (poly 0x42F0E1EBA9EA3693, init 0,
    # no reflection, no xor out) over the ASCII digits "123456789".
    assert crc64(b"123456789") == 0x6C40DF5F0B497347
    assert crc64(b"") == 0
    assert crc64(b"6789", crc64(b"12345")) == crc64(b"123456789")
    assert crc64(memoryview(bytearray(b"123456789"))) == 0x6C40DF5F0B497347
    assert CRC_IS_C_BACKED


def test_crc_matches_pyigtl_on_a_frame() -> None:
    frame = pyigtl.TransformMessage(_rigid(1), timestamp=1.0, device_name="T").pack()
    (crc,) = struct.unpack(">Q", frame[50:58])
    assert crc64(frame[HEADER_SIZE:]) == crc


@pytest.mark.parametrize("seconds", [0.0, 1.5, 1_700_000_000.25, 2.0**32 - 1e-3])
def test_timestamp_roundtrip(seconds: float) -> None:
    wire = timestamp_to_wire(seconds)
    assert abs(timestamp_from_wire(wire) - seconds) < 1e-6
    if seconds == 1.5:
        assert wire == (1 << 32) | (1 << 31)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), 2.0**32])
def test_timestamp_rejects(bad: float) -> None:
    with pytest.raises(ValueError, match="timestamp"):
        timestamp_to_wire(bad)


# ------------------------------------------------------------------------ round trips

VERSIONS = [
    pytest.param(1, {}, 0, id="v1"),
    pytest.param(2, {}, 0, id="v2-no-metadata"),
    pytest.param(2, {"Status": "OK", "Probe": "L14-5", "Note": "µm, ü"}, 42, id="v2-metadata"),
]


@pytest.mark.parametrize(("version", "metadata", "message_id"), VERSIONS)
@pytest.mark.parametrize(
    "pixels",
    [
        RNG.integers(0, 256, (480, 640), dtype=np.uint8),
        RNG.integers(0, 4096, (3, 20, 30), dtype=np.uint16),
        RNG.integers(-1000, 1000, (2, 5, 7), dtype=np.int16).astype(">i2"),
        RNG.random((1, 8, 9, 3)).astype(np.float32),
        RNG.random((2, 3, 4)).astype(np.float64),
        RNG.integers(-100, 100, (4, 4), dtype=np.int8),
    ],
    ids=["uint8-2d", "uint16-3d", "int16-big-endian", "float32-rgb", "float64-3d", "int8"],
)
def test_image_roundtrip(
    pixels: np.ndarray, version: int, metadata: dict[str, str], message_id: int
) -> None:
    ijk2world = np.array(
        [[0.0, 0.25, 0.0, 12.5], [-0.5, 0.0, 0.0, -3.0], [0.0, 0.0, 2.0, 40.0], [0, 0, 0, 1]]
    )
    sent = Message(
        "Image_Reference", Image(pixels, ijk2world, "LPS"), 123.25, metadata, version, message_id
    )
    got = _roundtrip(sent).content
    assert isinstance(got, Image)
    assert got.coordinate == "LPS"
    assert got.pixels.dtype == pixels.dtype
    np.testing.assert_array_equal(got.pixels, sent.content.pixels)
    np.testing.assert_allclose(got.ijk2world, ijk2world, rtol=1e-6, atol=1e-5)
    if pixels.ndim == 2:
        np.testing.assert_array_equal(got.frame, pixels)


@pytest.mark.parametrize(("version", "metadata", "message_id"), VERSIONS)
def test_other_types_roundtrip(version: int, metadata: dict[str, str], message_id: int) -> None:
    def send(content: object) -> object:
        return _roundtrip(Message("Dev", content, 5.0, metadata, version, message_id)).content  # type: ignore[arg-type]

    matrix = _rigid(3)
    matrix[:3, :3] *= 0.1  # affine, like a PLUS ImageToProbe calibration
    got = send(Transform(matrix))
    assert isinstance(got, Transform)
    np.testing.assert_allclose(got.matrix, matrix, rtol=1e-6, atol=1e-4)

    for text in ["MOVE 1 2 3", "", "Grüße 🚀"]:
        string = send(String(text))
        assert isinstance(string, String) and string.text == text
        assert string.encoding == (3 if text.isascii() else 106)

    elements = tuple(
        PointElement(f"P{i}", RNG.normal(size=3) * 10, "Bone", (i, 2 * i, 3, 255), 1.5 * i, "Img")
        for i in range(3)
    )
    for subset in [(), elements[:1], elements]:
        points = send(Points(subset))
        assert isinstance(points, Points) and len(points.elements) == len(subset)
        for a, b in zip(points.elements, subset, strict=True):
            assert (a.name, a.group, a.rgba, a.owner) == (b.name, b.group, b.rgba, b.owner)
            np.testing.assert_allclose(a.position, b.position, rtol=1e-6)
            assert a.diameter == pytest.approx(b.diameter)

    wrench = np.array([1.5, -2.0, 30.0, 0.1, -0.2, 0.003])
    sensor = send(Sensor.from_wrench(wrench))
    assert isinstance(sensor, Sensor) and sensor.unit == UNIT_NEWTON
    np.testing.assert_array_equal(sensor.as_wrench(), wrench)

    raw = send(RawContent("STATUS", b"\x00\x01rest"))
    assert raw == RawContent("STATUS", b"\x00\x01rest")


def test_header_fields_and_timestamp() -> None:
    frame = encode_message(Message("ProbeToReference", Transform(np.eye(4)), 1_700_000_000.5))
    header = unpack_header(frame[:HEADER_SIZE])
    assert (header.version, header.type, header.device_name) == (1, "TRANSFORM", "ProbeToReference")
    assert header.timestamp == 1_700_000_000.5
    assert header.body_size == 48 == len(frame) - HEADER_SIZE
    assert header.crc == crc64(frame[HEADER_SIZE:])


def test_unset_timestamp_is_stamped_at_encode() -> None:
    before = time.time()
    header, _ = decode_frame(encode_message(Message("T", Transform(np.eye(4)))))
    assert before - 1e-3 <= header.timestamp <= time.time() + 1e-3


def test_decoded_image_is_a_read_only_view_of_the_body() -> None:
    pixels = RNG.integers(0, 256, (480, 640), dtype=np.uint8)
    frame = encode_message(Message("Image_Reference", Image(pixels)))
    header = unpack_header(frame[:HEADER_SIZE])
    body = bytearray(frame[HEADER_SIZE:])
    image = decode_body(header, body).content
    assert isinstance(image, Image)
    assert np.shares_memory(image.pixels, np.frombuffer(body, dtype=np.uint8))
    assert not image.pixels.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        image.pixels[0, 0, 0, 0] = 1


def test_encoded_frame_does_not_depend_on_the_callers_array() -> None:
    pixels = np.zeros((4, 5), dtype=np.uint8)
    frame = encode_message(Message("Image_Reference", Image(pixels)))
    pixels[:] = 255
    _, message = decode_frame(frame)
    assert isinstance(message.content, Image)
    assert not message.content.pixels.any()


# ---------------------------------------------------------- IMAGE geometry on the wire


def test_image_position_on_the_wire_is_the_centre() -> None:
    # Specification page "Image": PX, PY, PZ is the centre of the image; the
    # reference library and Slicer (OpenIGTLinkIO) take it as voxel ((n-1)/2).
    ijk2world = np.array(
        [[0.0, 0.3, 0.0, 10.0], [0.2, 0.0, 0.0, 20.0], [0.0, 0.0, 1.5, 30.0], [0, 0, 0, 1]]
    )
    image = Image(np.zeros((3, 480, 640), np.uint8), ijk2world, "RAS")
    frame = encode_message(Message("Image_Reference", image))
    fields = struct.unpack(">HBBBBHHH12f6H", frame[HEADER_SIZE : HEADER_SIZE + 72])
    assert fields[:8] == (1, 1, 3, 2, 1, 640, 480, 3)  # version, comps, uint8, little, RAS, size
    t, s, n, p = (np.array(fields[8 + 3 * k : 11 + 3 * k]) for k in range(4))
    np.testing.assert_allclose(t, [0.0, 0.2, 0.0], rtol=1e-6)  # i direction x spacing
    np.testing.assert_allclose(s, [0.3, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(n, [0.0, 0.0, 1.5], rtol=1e-6)
    centre = ijk2world @ [639 / 2, 479 / 2, 1.0, 1.0]
    np.testing.assert_allclose(p, centre[:3], rtol=1e-6)
    np.testing.assert_allclose(image.center, centre[:3])
    assert fields[20:] == (0, 0, 0, 640, 480, 3)  # whole volume, no sub-volume


def test_image_matches_pyigtl_bytes_for_volumes() -> None:
    """For (nk, nj, ni) arrays pyigtl's IMAGE packing is correct and ours is byte-identical."""
    pixels = RNG.integers(0, 256, (2, 6, 9), dtype=np.uint8)
    ijk2world = np.array([[0.5, 0, 0, 1.0], [0, 0.25, 0, 2.0], [0, 0, 2.0, 3.0], [0, 0, 0, 1]])
    ours = encode_message(Message("Image_Reference", Image(pixels, ijk2world, "LPS"), 10.5))
    theirs = pyigtl.ImageMessage(
        pixels, ijk2world, "lps", timestamp=10.5, device_name="Image_Reference"
    )
    assert bytes(ours) == bytes(theirs.pack())


def test_pyigtl_2d_image_is_sent_as_a_one_column_volume() -> None:
    """Why IMAGE is encoded here: pyigtl sends a (rows, cols) array with size (1, cols, rows)."""
    pixels = np.zeros((480, 640), np.uint8)
    theirs = pyigtl.ImageMessage(pixels, device_name="Image_Reference").pack()
    ours = encode_message(Message("Image_Reference", Image(pixels)))
    size = struct.Struct(">HHH")
    assert size.unpack(theirs[HEADER_SIZE + 6 : HEADER_SIZE + 12]) == (1, 640, 480)
    assert size.unpack(ours[HEADER_SIZE + 6 : HEADER_SIZE + 12]) == (640, 480, 1)


def test_pyigtl_reads_our_v2_metadata_and_we_read_pyigtls() -> None:
    pixels = RNG.integers(0, 256, (1, 4, 5), dtype=np.uint8)
    metadata = {"Status": "OK", "Probe": "C5-2"}
    ours = encode_message(Message("Image_Reference", Image(pixels), 2.0, metadata, 2, 9))
    header = pyigtl.MessageBase.parse_header(bytes(ours[:HEADER_SIZE]))
    theirs = pyigtl.ImageMessage()
    theirs.unpack(header, bytes(ours[HEADER_SIZE:]))
    assert theirs.metadata == metadata and theirs.message_id == 9
    np.testing.assert_array_equal(theirs.image, pixels)

    sent = pyigtl.TransformMessage(_rigid(5), timestamp=3.0, device_name="ProbeToReference")
    sent.header_version = 2
    sent.metadata = {"TransformStatus": "OK"}
    sent.message_id = 77
    head, message = decode_frame(sent.pack())
    assert head.version == 2 and message.message_id == 77
    assert dict(message.metadata) == {"TransformStatus": "OK"}
    assert isinstance(message.content, Transform)
    np.testing.assert_allclose(message.content.matrix, _rigid(5), rtol=1e-6, atol=1e-4)


def test_transform_content_is_column_major_like_pyigtl() -> None:
    matrix = np.arange(16, dtype=np.float64).reshape(4, 4)
    matrix[3] = [0, 0, 0, 1]
    frame = encode_message(Message("T", Transform(matrix)))
    values = struct.unpack(">12f", frame[HEADER_SIZE:])
    assert values == (0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11)  # R11 R21 R31 R12 ... TX TY TZ


# --------------------------------------------------------------------- SENSOR units


def test_unit_packing_matches_the_reference_c_library() -> None:
    # Values printed by igtl_unit_pack() of OpenIGTLink 1.11 (Debian libopenigtlink-dev).
    assert UNIT_NEWTON == 0x02C4000000000000
    assert pack_unit(0xB, [(0x0B, 1), (0x01, -2)]) == 0xB2C41E0000000000  # mN / m^2
    assert unpack_unit(0xB2C41E0000000000) == (0xB, ((0x0B, 1), (0x01, -2)))
    assert unpack_unit(UNIT_NEWTON_METER) == (0, ((0x0B, 1), (0x01, 1)))
    assert unpack_unit(0) == (0, ())


@pytest.mark.parametrize(
    ("prefix", "terms", "match"),
    [
        (16, [], "prefix"),
        (0, [(64, 1)], "unit code"),
        (0, [(1, 8)], "exponent"),
        (0, [(1, 1)] * 7, "at most 6"),
    ],
)
def test_unit_packing_rejects(prefix: int, terms: list[tuple[int, int]], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        pack_unit(prefix, terms)


def test_wrench_helpers_validate() -> None:
    with pytest.raises(ValueError, match=r"expected shape \(6,\), got \(3,\)"):
        Sensor.from_wrench([1, 2, 3])
    with pytest.raises(ValueError, match="non-finite"):
        Sensor.from_wrench([1, 2, 3, 4, 5, np.nan])
    with pytest.raises(ValueError, match="expected 6 sensor values, got 2"):
        Sensor([1.0, 2.0], UNIT_NEWTON).as_wrench()
    with pytest.raises(ValueError, match="expected unit newton"):
        Sensor(np.zeros(6), UNIT_NEWTON_METER).as_wrench()
    with pytest.raises(ValueError, match="at most 255 values, got 256"):
        Sensor(np.zeros(256))
    with pytest.raises(ValueError, match="status"):
        Sensor(np.zeros(1), status=256)


# --------------------------------------------------------------- validation on encode


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Message("A" * 21, Transform(np.eye(4))), "at most 20 bytes, got 21"),
        (lambda: Message("Sondé", Transform(np.eye(4))), "expected ASCII"),
        (lambda: Message("T", Transform(np.eye(4)), metadata={"a": "b"}), "header_version=2"),
        (lambda: Message("T", Transform(np.eye(4)), header_version=3), "expected 1 or 2, got 3"),
        (lambda: Message("T", Transform(np.eye(4)), timestamp=-1.0), "timestamp"),
        (lambda: Message("T", object()), "unsupported type object"),  # type: ignore[arg-type]
        (lambda: Transform(np.eye(3)), r"expected shape \(4, 4\), got \(3, 3\)"),
        (lambda: Transform(np.full((4, 4), np.nan)), "non-finite"),
        (lambda: Transform(np.ones((4, 4))), r"last row must be \[0, 0, 0, 1\]"),
        (lambda: Transform(np.diag([1e39, 1, 1, 1])), "float32 range"),
        (lambda: Image(np.zeros(5, np.uint8)), r"got shape \(5,\)"),
        (lambda: Image(np.zeros((2, 2), bool)), "dtype bool"),
        (lambda: Image(np.zeros((0, 2), np.uint8)), "out of range"),
        (lambda: Image(np.zeros((2, 2), np.uint8), np.diag([0.0, 1, 1, 1])), "zero length"),
        (lambda: Image(np.zeros((2, 2), np.uint8), coordinate="XYZ"), "'RAS' or 'LPS'"),  # type: ignore[arg-type]
        (lambda: String("x" * 65536), "at most 65535 bytes"),
        (lambda: String("é", 3), "not US-ASCII"),
        (lambda: String("a", 4), "MIBenum 3 or 106, got 4"),
        (lambda: PointElement("n" * 65), "point name: at most 64 bytes"),
        (lambda: PointElement(owner="o" * 21), "point owner: at most 20 bytes"),
        (lambda: PointElement(position=[1, 2]), "point position"),
        (lambda: PointElement(rgba=(0, 0, 0, 256)), "point rgba"),
        (lambda: Points((1,)), "element 0 is int"),  # type: ignore[arg-type]
    ],
)
def test_validation(build: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()  # type: ignore[operator]


def test_pack_header_rejects_long_type() -> None:
    with pytest.raises(ValueError, match="message type: at most 12 bytes"):
        pack_header(version=1, type="T" * 13, device_name="", timestamp=0, body_size=0, crc=0)


# ----------------------------------------------------------- malformed bytes on decode


def _frame(content: object = None, **kw: object) -> bytearray:
    return encode_message(Message("Dev", content or Transform(np.eye(4)), 1.0, **kw))  # type: ignore[arg-type]


def _with_header(frame: bytearray, **fields: object) -> bytearray:
    header = unpack_header(frame[:HEADER_SIZE])
    values = {
        "version": header.version,
        "type": header.type,
        "device_name": header.device_name,
        "timestamp": header.timestamp,
        "body_size": header.body_size,
        "crc": header.crc,
    }
    values.update(fields)
    out = bytearray(frame)
    out[:HEADER_SIZE] = pack_header(**values)  # type: ignore[arg-type]
    return out


def test_malformed_headers() -> None:
    good = _frame()
    bad_version = bytearray(good)
    bad_version[:2] = b"\x00\x07"
    with pytest.raises(HeaderError, match="header version: expected 1 or 2, got 7"):
        decode_frame(bad_version)
    bad_type = bytearray(good)
    bad_type[2:14] = b"\xffMAGE\0\0\0\0\0\0\0"
    with pytest.raises(HeaderError, match="message type is not ASCII"):
        decode_frame(bad_type)
    empty_type = bytearray(good)
    empty_type[2:14] = bytes(12)
    with pytest.raises(HeaderError, match="empty or not printable"):
        decode_frame(empty_type)
    bad_name = bytearray(good)
    bad_name[14:16] = b"\xc3\xa9"
    with pytest.raises(HeaderError, match="device name is not ASCII"):
        decode_frame(bad_name)
    with pytest.raises(HeaderError, match="expected 58 bytes, got 57"):
        unpack_header(good[:57])
    with pytest.raises(HeaderError, match="version 2 needs a body of at least 12"):
        unpack_header(_with_header(good, version=2, body_size=4)[:HEADER_SIZE])


def test_oversize_body_is_rejected_from_the_header() -> None:
    frame = _with_header(_frame(), body_size=10**12)
    with pytest.raises(BodyTooLargeError, match=r"body of 1000000000000 bytes.*max_body_size=1000"):
        unpack_header(frame[:HEADER_SIZE], max_body_size=1000)


def test_truncated_and_overlong_frames() -> None:
    frame = _frame()
    with pytest.raises(TruncatedMessageError, match="body of 48 bytes announced, 20 present"):
        decode_frame(frame[: HEADER_SIZE + 20])
    with pytest.raises(TruncatedMessageError, match="shorter than the 58-byte header"):
        decode_frame(frame[:10])
    with pytest.raises(DecodeError, match="3 bytes after the end"):
        decode_frame(frame + b"abc")


def test_bad_crc_is_detected() -> None:
    frame = _frame(Image(np.zeros((8, 8), np.uint8)))
    frame[-1] ^= 0x40
    with pytest.raises(
        CrcMismatchError, match=r"IMAGE from device 'Dev': header CRC64 0x[0-9a-f]{16}"
    ):
        decode_frame(frame)
    _, message = decode_frame(frame, check_crc=False)
    assert isinstance(message.content, Image) and message.content.pixels[0, -1, -1, 0] == 0x40


def _raw_frame(content: bytes, type_: str) -> bytearray:
    body = bytes(content)
    header = pack_header(
        version=1,
        type=type_,
        device_name="Dev",
        timestamp=1.0,
        body_size=len(body),
        crc=crc64(body),
    )
    return bytearray(header + body)


def _image_content(**over: int) -> bytes:
    fields = {"ncomp": 1, "scalar": 3, "endian": 2, "coord": 1, "ni": 4, "nj": 2, "nk": 1}
    fields.update(over)
    matrix = [1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0]
    sub = [over.get("di", 0), 0, 0, fields["ni"], fields["nj"], fields["nk"]]
    head = struct.pack(
        ">HBBBBHHH12f6H",
        1,
        fields["ncomp"],
        fields["scalar"],
        fields["endian"],
        fields["coord"],
        fields["ni"],
        fields["nj"],
        fields["nk"],
        *matrix,
        *sub,
    )
    return head + bytes(over.get("pixels", 8))


@pytest.mark.parametrize(
    ("type_", "content", "match"),
    [
        ("IMAGE", b"\x00" * 10, "shorter than the 72-byte image header"),
        ("IMAGE", _image_content(pixels=7), r"needs 8 pixel bytes, got 7"),
        ("IMAGE", _image_content(scalar=9), "unknown scalar type 9"),
        ("IMAGE", _image_content(endian=3), "invalid header"),
        ("IMAGE", _image_content(di=1), "sub-volume transfer"),
        ("TRANSFORM", b"\x00" * 44, "expected 48 content bytes, got 44"),
        ("STRING", b"\x00\x03\x00\x05abc", "length field says 5 bytes, content holds 3"),
        ("STRING", b"\x00\x04\x00\x01a", "unsupported encoding MIBenum 4"),
        ("STRING", b"\x00\x03\x00\x01\xff", "does not decode"),
        ("POINT", b"\x00" * 137, "not a multiple of 136"),
        ("SENSOR", b"\x06\x00" + bytes(8) + bytes(40), r"LARRAY=6 needs 58 content bytes, got 50"),
        ("SENSOR", b"\x01", "shorter than its 10-byte header"),
    ],
)
def test_content_decode_errors(type_: str, content: bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        decode_frame(_raw_frame(content, type_))


def test_metadata_decode_errors() -> None:
    ext, meta = pack_metadata({"k": "v"}, 1)
    content = bytes(48)

    def frame(ext_bytes: bytes, meta_bytes: bytes) -> bytearray:
        body = ext_bytes + content + meta_bytes
        header = pack_header(
            version=2,
            type="TRANSFORM",
            device_name="D",
            timestamp=0,
            body_size=len(body),
            crc=crc64(body),
        )
        return bytearray(header + body)

    _, ok = decode_frame(frame(ext, meta))
    assert dict(ok.metadata) == {"k": "v"}
    too_big = struct.pack(">HHII", 12, 10, 1000, 1)
    with pytest.raises(DecodeError, match="exceed the body"):
        decode_frame(frame(too_big, meta))
    short_ext = struct.pack(">HHII", 8, 10, 2, 1)
    with pytest.raises(DecodeError, match="size field 8 is below 12"):
        decode_frame(frame(short_ext, meta))
    bad_mib = meta[:4] + b"\x07\xd0" + meta[6:]  # MIBenum 2000
    with pytest.raises(DecodeError, match="unsupported value encoding MIBenum 2000"):
        decode_frame(frame(ext, bad_mib))
    wrong_count = b"\x00\x02" + meta[2:]
    with pytest.raises(DecodeError, match="does not hold 2 entries"):
        decode_frame(frame(ext, wrong_count))
