"""Fuzzing the OpenIGTLink decoders and the robot bridge's command parser (docs/safety.md,
"Threat model / network"): whatever a peer sends, the decoders raise only our error types
(``ProtocolError``, ``CommandSyntaxError``), never hang, and allocate only what the bytes
given can justify; a server fed garbage keeps serving its other clients."""

from __future__ import annotations

import socket
import time
import tracemalloc

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usacq.igtl import (
    Client,
    Image,
    Message,
    Points,
    Server,
    String,
    Transform,
    decode_frame,
    encode_message,
)
from usacq.igtl.bridge import CommandSyntaxError, parse_command, parse_command_id
from usacq.igtl.codec import PointElement
from usacq.igtl.framing import HEADER_SIZE, ProtocolError, pack_header

FUZZ = settings(
    max_examples=300, deadline=2000, database=None, suppress_health_check=[HealthCheck.too_slow]
)
MB = 1 << 20


def _samples() -> list[bytes]:
    """One valid frame of every content type we decode, header versions 1 and 2."""
    image = Image(np.arange(12 * 16, dtype=np.uint8).reshape(12, 16))
    contents = [
        image,
        Transform(np.eye(4)),
        String("MOVE_LINEAR 1 2 3 4"),
        Points((PointElement("p", np.array([1.0, 2.0, 3.0])),)),
    ]
    frames = []
    for version in (1, 2):
        for c in contents:
            meta = {"k": "v"} if version == 2 else {}
            frames.append(
                bytes(
                    encode_message(
                        Message("Dev", c, timestamp=1.5, header_version=version, metadata=meta)
                    )
                )
            )
    return frames


SAMPLES = _samples()


def _decode(frame: bytes) -> None:
    tracemalloc.start()
    try:
        t0 = time.monotonic()
        try:
            decode_frame(frame, max_body_size=64 * MB, check_crc=False)
        except ProtocolError:
            pass
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.monotonic() - t0 < 1.0
    # what a decode holds is a small multiple of the bytes given, never the header's word
    assert peak < 4 * len(frame) + MB


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    _decode(data)


@FUZZ
@given(
    st.sampled_from(SAMPLES),
    st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 255)), max_size=8),
    st.integers(0, 1 << 16),
)
def test_mutated_frames_decode_or_raise_protocol_error(
    frame: bytes, flips: list[tuple[int, int]], cut: int
) -> None:
    # bytes changed anywhere (the CRC not checked, so the content decoders see them)
    data = bytearray(frame)
    for pos, value in flips:
        data[pos % len(data)] = value
    _decode(bytes(data))
    _decode(bytes(data[: cut % (len(data) + 1)]))  # and truncated


@FUZZ
@given(
    st.sampled_from(["IMAGE", "TRANSFORM", "STRING", "POINT", "STATUS", "X"]),
    st.integers(0, (1 << 64) - 1),
    st.binary(max_size=512),
    st.integers(1, 3),
)
def test_headers_announcing_any_size_cost_only_what_was_sent(
    kind: str, size: int, body: bytes, version: int
) -> None:
    header = bytearray(
        pack_header(version=1, type=kind, device_name="d", timestamp=0.0, body_size=size, crc=0)
    )
    header[:2] = version.to_bytes(2, "big")  # 3: a version we do not speak
    _decode(bytes(header) + body)


@FUZZ
@given(st.text(max_size=200))
def test_command_text_parses_or_raises_command_syntax_error(text: str) -> None:
    try:
        parse_command(text)
    except CommandSyntaxError:
        pass
    try:
        parse_command_id(text[:20])
    except CommandSyntaxError:
        pass


@settings(
    max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(st.lists(st.binary(min_size=1, max_size=2048), min_size=1, max_size=4))
def test_a_server_fed_garbage_keeps_serving(chunks: list[bytes]) -> None:
    with Server(port=0, stall_timeout=0.5) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=2.0) as bad:
            for chunk in chunks:
                try:
                    bad.sendall(chunk)
                except OSError:
                    break  # closed on a malformed header: what should happen
            with Client(port=server.port, reconnect=False) as good:
                assert good.wait_connected(5.0)
                good.send(Message("Good", String("ok")), 5.0)
                deadline = time.monotonic() + 5.0
                names = []
                while "Good" not in names and time.monotonic() < deadline:
                    names += [r.device_name for r in server.drain()]
                    time.sleep(0.01)
                assert "Good" in names


def test_the_samples_are_valid() -> None:
    for frame in SAMPLES:
        header, _ = decode_frame(frame)
        assert header.body_size == len(frame) - HEADER_SIZE
