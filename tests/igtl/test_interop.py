"""Interoperability with the reference C++ OpenIGTLink implementation (Debian 1.11).

Runs the example programs built by ``.ci/openigtlink_examples.sh`` on 127.0.0.1:
their servers into our client, our server into their clients, IMAGE and
TRANSFORM in both directions, and SENSOR through a small probe program.  Skipped,
with the reason, only when the binaries have not been built, and failed instead when
``CI`` is set (a CI run that could not build them must not pass).
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from usacq.igtl import (
    Client,
    Image,
    Message,
    Sensor,
    Server,
    Transform,
    decode_frame,
    encode_message,
)
from usacq.igtl.sensor import UNIT_NEWTON

pytestmark = pytest.mark.interop

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = Path(os.environ.get("USACQ_IGTL_EXAMPLES", ROOT / "build" / "openigtlink-examples"))
IMAGES = EXAMPLES / "img"
TIMEOUT = 10.0


def _binary(name: str) -> Path:
    path = EXAMPLES / "bin" / name
    if not path.is_file():
        why = (
            f"reference OpenIGTLink program {path} not built; run .ci/openigtlink_examples.sh "
            "(or set USACQ_IGTL_EXAMPLES)"
        )
        if os.environ.get("CI"):  # a CI run must not pass without the interop tests
            pytest.fail(f"CI is set: {why}", pytrace=False)
        pytest.skip(why)
    return path


@contextmanager
def _peer(args: list[str | Path], tmp_path: Path, name: str) -> Iterator[subprocess.Popen[bytes]]:
    """Run a reference program with stdout/stderr in files; always killed at the end."""
    with open(tmp_path / f"{name}.out", "wb") as out, open(tmp_path / f"{name}.err", "wb") as err:
        proc = subprocess.Popen([str(a) for a in args], stdout=out, stderr=err)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=TIMEOUT)


def _printed_matrices(text: str) -> list[np.ndarray]:
    """Matrices printed by ``igtl::PrintMatrix`` (4 comma-separated rows between ``=====``)."""
    blocks = re.findall(r"=+\n((?:[^=\n]+\n){4})=+", text)
    return [
        np.array([[float(v) for v in row.split(",")] for row in b.splitlines()]) for b in blocks
    ]


def _test_images() -> list[np.ndarray]:
    return [
        np.fromfile(IMAGES / f"igtlTestImage{i}.raw", dtype=np.uint8).reshape(256, 256)
        for i in range(1, 6)
    ]


def _check_reference_image(image: Image, index: int) -> None:
    # ImagerServer/ImagerClient: 256 x 256 x 1 uint8, spacing (1, 1, 5) mm, matrix with
    # directions diag(1, -1, 1) and position 0 -- the centre of the image, so voxel
    # (0, 0, 0) lies half the field of view away.
    assert image.size == (256, 256, 1)
    assert image.pixels.dtype == np.uint8
    np.testing.assert_allclose(image.spacing, [1.0, 1.0, 5.0])
    np.testing.assert_allclose(image.center, [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(image.ijk2world[:3, :3], np.diag([1.0, -1.0, 5.0]))
    np.testing.assert_allclose(image.ijk2world[:3, 3], [-127.5, 127.5, 0.0])
    assert image.coordinate == "RAS"
    np.testing.assert_array_equal(image.frame, _test_images()[index % 5])


def test_tracker_server_to_our_client(tmp_path: Path, free_port: Callable[[], int]) -> None:
    port = free_port()
    with _peer([_binary("TrackerServer"), port, 200], tmp_path, "tracker"):
        with Client(port=port, backoff_initial=0.02, backoff_max=0.2) as client:
            assert client.wait_connected(TIMEOUT)
            received = [client.receive(timeout=TIMEOUT) for _ in range(100)]
    assert [r.sequence for r in received] == list(range(100))
    assert {(r.type, r.device_name) for r in received} == {("TRANSFORM", "Tracker")}
    printed = _printed_matrices((tmp_path / "tracker.out").read_text())
    assert len(printed) >= 100
    for record, expected in zip(received, printed, strict=False):
        assert isinstance(record.content, Transform)
        np.testing.assert_allclose(record.content.matrix, expected, rtol=2e-5, atol=2e-6)
        rotation = record.content.matrix[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-5)


def test_imager_server_to_our_client(tmp_path: Path, free_port: Callable[[], int]) -> None:
    port = free_port()
    with _peer([_binary("ImagerServer"), port, 200, IMAGES], tmp_path, "imager"):
        with Client(port=port, backoff_initial=0.02, backoff_max=0.2) as client:
            assert client.wait_connected(TIMEOUT)
            received = [client.receive(timeout=TIMEOUT) for _ in range(100)]
    assert [r.sequence for r in received] == list(range(100))
    assert {(r.type, r.device_name) for r in received} == {("IMAGE", "ImagerClient")}
    for index, record in enumerate(received):
        assert isinstance(record.content, Image)
        _check_reference_image(record.content, index)


def test_tracker_client_to_our_server(tmp_path: Path) -> None:
    with Server(port=0) as server:
        with _peer([_binary("TrackerClient"), "127.0.0.1", server.port, 200], tmp_path, "tc"):
            received = [server.receive(timeout=TIMEOUT) for _ in range(20)]
    printed = _printed_matrices((tmp_path / "tc.out").read_text())
    assert len(printed) >= len(received)
    for record, expected in zip(received, printed, strict=False):
        assert (record.type, record.device_name) == ("TRANSFORM", "Tracker")
        assert isinstance(record.content, Transform)
        np.testing.assert_allclose(record.content.matrix, expected, rtol=2e-5, atol=2e-6)
        # TrackerClient stamps each message with igtl::TimeStamp::GetTime(): our
        # 32.32 fixed-point decoding must give the current time.
        assert abs(record.timestamp - time.time()) < 60.0
    assert [r.sequence for r in received] == list(range(20))


def test_imager_client_to_our_server(tmp_path: Path) -> None:
    with Server(port=0) as server:
        args = [_binary("ImagerClient"), "127.0.0.1", server.port, 200, IMAGES]
        with _peer(args, tmp_path, "ic") as proc:
            received = [server.receive(timeout=TIMEOUT) for _ in range(100)]
            assert proc.wait(timeout=TIMEOUT) == 0
    for index, record in enumerate(received):
        assert isinstance(record.content, Image)
        _check_reference_image(record.content, index)


def _our_transforms() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    out = []
    for _ in range(4):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = np.eye(4)
        m[:3, :3] = q * np.sign(np.linalg.det(q))
        m[:3, 3] = rng.uniform(-100, 100, 3)
        out.append(m)
    return out


def _our_image(index: int) -> Image:
    pixels = np.full((48, 64), index, dtype=np.uint8)
    ijk2world = np.diag([0.2, 0.3, 1.0, 1.0])
    return Image(pixels, ijk2world)


def _check_receiver_output(tmp_path: Path, name: str) -> None:
    """What ReceiveServer/ReceiveClient print only for messages whose CRC checked out."""
    matrices = _printed_matrices((tmp_path / f"{name}.out").read_text())
    assert len(matrices) == 4
    for got, sent in zip(matrices, _our_transforms(), strict=True):
        np.testing.assert_allclose(got, sent, rtol=1e-5, atol=1e-4)
    err = (tmp_path / f"{name}.err").read_text()
    assert err.count("Device Name           : Image_Reference") == 3
    assert err.count("Dimensions            : (64, 48, 1)") == 3
    assert err.count("Spacing               : (0.2, 0.3, 1)") == 3


def _send_our_messages(send: Callable[[Message], object]) -> None:
    for index, matrix in enumerate(_our_transforms()):
        send(Message("ProbeToReference", Transform(matrix)))
        if index < 3:
            send(Message("Image_Reference", _our_image(index)))


def test_our_server_to_receive_client(tmp_path: Path) -> None:
    with Server(port=0) as server:
        args = [_binary("ReceiveClient"), "127.0.0.1", server.port]
        with _peer(args, tmp_path, "rc") as proc:
            assert server.wait_for_clients(1, TIMEOUT)
            _send_our_messages(lambda m: server.broadcast(m, timeout=TIMEOUT))
            assert server.flush(TIMEOUT)
            server.close()  # ReceiveClient exits when the server closes the connection
            assert proc.wait(timeout=TIMEOUT) == 0
    _check_receiver_output(tmp_path, "rc")


def test_our_client_to_receive_server(
    tmp_path: Path, free_port: Callable[[], int], eventually: Callable[..., None]
) -> None:
    port = free_port()
    with _peer([_binary("ReceiveServer"), port], tmp_path, "rs"):
        with Client(port=port, backoff_initial=0.02, backoff_max=0.2) as client:
            assert client.wait_connected(TIMEOUT)
            _send_our_messages(lambda m: client.send(m, timeout=TIMEOUT))
            assert client.flush(TIMEOUT)
            err = tmp_path / "rs.err"
            eventually(lambda: err.read_text().count("Sub-Volume offset") == 3, TIMEOUT, "3 images")
    _check_receiver_output(tmp_path, "rs")


def test_reference_rejects_our_corrupted_crc(
    tmp_path: Path, free_port: Callable[[], int], eventually: Callable[..., None]
) -> None:
    """Their CRC check accepts our good frames and rejects one with a flipped body byte."""
    port = free_port()
    frames = [encode_message(Message("ProbeToReference", Transform(m))) for m in _our_transforms()]
    frames[1][-1] ^= 0x01
    with _peer([_binary("ReceiveServer"), port], tmp_path, "crc"):
        eventually(lambda: _connectable(port), TIMEOUT, "ReceiveServer listening")
        with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as sock:
            sock.sendall(b"".join(frames))
            out = tmp_path / "crc.out"
            eventually(lambda: len(_printed_matrices(out.read_text())) == 3, TIMEOUT, "3 matrices")
    printed = _printed_matrices((tmp_path / "crc.out").read_text())
    expected = [m for i, m in enumerate(_our_transforms()) if i != 1]
    for got, sent in zip(printed, expected, strict=True):
        np.testing.assert_allclose(got, sent, rtol=1e-5, atol=1e-4)


def _connectable(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def test_sensor_both_ways() -> None:
    probe = _binary("usacq_sensor_probe")
    written = subprocess.run([probe, "write"], capture_output=True, timeout=TIMEOUT, check=True)
    header, message = decode_frame(written.stdout)
    assert (header.type, header.device_name) == ("SENSOR", "ForceSensor")
    assert isinstance(message.content, Sensor)
    assert message.content.unit == UNIT_NEWTON  # igtl_unit_pack's layout is ours
    np.testing.assert_array_equal(message.content.as_wrench(), 0.5 * np.arange(1, 7))

    wrench = np.array([1.0, -2.0, 3.25, 0.125, -0.5, 6e-3])
    frame = encode_message(Message("ForceSensor", Sensor.from_wrench(wrench)))
    read = subprocess.run(
        [probe, "read"], input=bytes(frame), capture_output=True, timeout=TIMEOUT, check=True
    )
    lines = read.stdout.decode().splitlines()
    assert lines[:3] == ["device ForceSensor", f"unit {UNIT_NEWTON:016x}", "length 6"]
    np.testing.assert_array_equal([float(v.split()[1]) for v in lines[3:]], wrench)
