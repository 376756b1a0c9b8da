"""B-mode frames over OpenIGTLink: IGTLImageSource, UltrasoundPeer, SlicerLink, on loopback.

Every wait is bounded: ``IGTLImageSource.wait`` and ``wait_for_clients`` block on a
condition with a deadline, and ``eventually`` polls a predicate until a deadline.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from functools import partial
from typing import Any, cast

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from usacq.acquisition.live import IMAGE_DEVICE, SlicerLink
from usacq.devices.base import ImageFrame, ImageSource
from usacq.devices.igtl_images import IGTLImageSource, frame_of_device
from usacq.igtl import HEADER_SIZE, Client, Image, Message, Server, Transform, unpack_header
from usacq.igtl.image_geometry import ijk2world_to_pose, pose_to_ijk2world
from usacq.sim.ultrasound_peer import UNPOSED_DEVICE, UltrasoundPeer

HOST = "127.0.0.1"
SPACING = (0.0008, 0.000625)  # m
T0 = 1.7e9  # s since 1970: header timestamps as a real sender writes them
_IMAGE_HEADER = struct.Struct(">HBBBBHHH12f6H")


def eventually(predicate: Callable[[], bool], timeout: float = 5.0, what: str = "it") -> None:
    """Poll ``predicate`` until it holds; fail at the deadline."""
    deadline = time.monotonic() + timeout
    tick = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not reached within {timeout} s")
        tick.wait(0.002)


def random_pose(rng: np.random.Generator) -> NDArray[np.float64]:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    return pose


class ListSource:
    """An ImageSource returning the frames put in it (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: list[ImageFrame] = []
        self.returned: list[ImageFrame] = []

    def put(self, frames: list[ImageFrame]) -> None:
        with self._lock:
            self._frames.extend(frames)

    def drain(self) -> list[ImageFrame]:
        with self._lock:
            frames, self._frames = self._frames, []
            self.returned.extend(frames)
            return frames


class Tee:
    """Wraps an ImageSource and remembers what it returned."""

    def __init__(self, source: ImageSource) -> None:
        self.source = source
        self.returned: list[ImageFrame] = []

    def drain(self) -> list[ImageFrame]:
        frames = self.source.drain()
        self.returned.extend(frames)
        return frames


def synthetic_frames(n: int, seed: int = 0, shape: tuple[int, int] = (24, 16)) -> list[ImageFrame]:
    rng = np.random.default_rng(seed)
    return [
        ImageFrame(
            image=rng.integers(0, 256, shape, dtype=np.uint8),
            timestamp=T0 + k / 30.0,
            spacing=SPACING,
            image2probe=random_pose(rng),
            frame_number=k + 1,
            device="Image_Probe",
        )
        for k in range(n)
    ]


def pose_in(frame: ImageFrame, key: str) -> NDArray[np.float64]:
    return cast(NDArray[np.float64], frame.extras[key])


def assert_same_frame(got: ImageFrame, sent: ImageFrame) -> None:
    np.testing.assert_array_equal(got.image, sent.image)
    assert got.image.dtype == np.uint8 and got.image.shape == sent.image.shape
    np.testing.assert_allclose(got.spacing, sent.spacing, rtol=1e-7)  # float32 on the wire
    assert got.image2probe is not None and sent.image2probe is not None
    np.testing.assert_allclose(got.image2probe, sent.image2probe, rtol=0, atol=1e-7)
    assert got.timestamp == pytest.approx(sent.timestamp, abs=1e-6)


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as s:
        yield s


@pytest.fixture
def connect(stack: ExitStack) -> Callable[..., IGTLImageSource]:
    def make(port: int, **kwargs: Any) -> IGTLImageSource:
        source = stack.enter_context(IGTLImageSource(HOST, port, **kwargs))
        assert source.wait_connected(5.0)
        return source

    return make


@pytest.fixture
def raw_server(stack: ExitStack) -> Server:
    return stack.enter_context(Server(HOST, 0))


def image_message(device: str, pixels: Any, spacing: tuple[float, float] = SPACING) -> Message:
    pose = np.eye(4)
    pose[:3, 3] = [0.01, 0.02, 0.03]
    return Message(device, Image(pixels, pose_to_ijk2world(pose, spacing)), timestamp=T0)


def read_all(source: IGTLImageSource, count: int) -> bool:
    stats = source.stats()
    return stats.received + stats.ignored == count


def serve(server: Server, messages: list[Message]) -> None:
    assert server.wait_for_clients(1, 5.0)
    for message in messages:
        server.broadcast(message, timeout=5.0)


# --------------------------------------------------------------------------- geometry


def test_pose_and_matrix_round_trip() -> None:
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    m = pose_to_ijk2world(pose, SPACING)
    np.testing.assert_allclose(np.linalg.norm(m[:3, :3], axis=0), [0.8, 0.625, 1.0])
    np.testing.assert_allclose(m[:3, 3], pose[:3, 3] * 1000.0)
    back, spacing = ijk2world_to_pose(m)
    np.testing.assert_allclose(back, pose, atol=1e-12)
    assert spacing == pytest.approx(SPACING, rel=1e-12)
    # The k column's length and sign do not matter for one slice.
    m[:3, 2] *= -3.0
    np.testing.assert_allclose(ijk2world_to_pose(m)[0], pose, atol=1e-12)


def test_geometry_errors_are_clear() -> None:
    skewed = np.eye(4)
    skewed[:3, 1] = [0.1, 1.0, 0.0]
    with pytest.raises(ValueError, match="not perpendicular"):
        ijk2world_to_pose(skewed)
    scaled = np.diag([0.5, 0.5, 0.5, 1.0])
    with pytest.raises(ValueError, match="not a rotation"):
        pose_to_ijk2world(scaled, SPACING)
    with pytest.raises(ValueError, match="spacing"):
        pose_to_ijk2world(np.eye(4), (0.001, 0.0))
    assert frame_of_device("Image_Probe") == "Probe"
    assert frame_of_device("Image_Reference") == "Reference"
    assert frame_of_device("Image") == frame_of_device("USImage") == "Image"


def test_constructors_start_nothing_and_validate() -> None:
    before = threading.active_count()
    source = IGTLImageSource(HOST, 18944, device="Image_Probe")
    peer = UltrasoundPeer(ListSource())
    link = SlicerLink(port=0)
    assert threading.active_count() == before
    assert source.drain() == [] and source.stats().received == 0
    with pytest.raises(RuntimeError, match="start"):
        peer.pump()
    with pytest.raises(RuntimeError, match="start"):
        link.send_transform("ProbeToReference", np.eye(4))
    for kwargs in (
        {"orientation": "XX"},
        {"clock": "robot"},
        {"uint16_bits": 7},
        {"buffer_size": 0},
    ):
        with pytest.raises(ValueError):
            IGTLImageSource(HOST, 18944, **kwargs)
    with pytest.raises(ValueError, match="device"):
        UltrasoundPeer(ListSource(), device="A" * 21)
    with pytest.raises(ValueError, match="rate"):
        UltrasoundPeer(ListSource(), rate=0.0)
    source.close()
    source.close()  # idempotent, never started


# --------------------------------------------------------------------------- peer -> source


def test_burst_recovered_exactly_in_order_without_loss(
    stack: ExitStack, connect: Callable[..., IGTLImageSource]
) -> None:
    frames = synthetic_frames(400)
    feed = ListSource()
    peer = stack.enter_context(UltrasoundPeer(feed))
    # A transport queue of 4 between the socket and our buffer: back-pressure, no loss.
    source = connect(peer.port, device="Image_Probe", receive_queue_size=4)
    assert peer.wait_for_clients(1, 5.0)
    feed.put(frames)
    assert peer.pump() == len(frames)
    assert source.wait(len(frames), 10.0) == len(frames)
    got = source.drain()
    assert [f.frame_number for f in got] == list(range(1, len(frames) + 1))
    for g, s in zip(got, frames, strict=True):
        assert_same_frame(g, s)
        assert g.device == "Image_Probe" and g.extras["image_frame"] == "Probe"
        assert not g.image.flags.writeable
    stats = source.stats()
    assert (stats.received, stats.accepted, stats.lost, stats.ignored) == (400, 400, 0, 0)
    assert peer.stats().sent == 400 and peer.stats().no_client == 0
    assert source.drain() == []


def test_sim_image_source_end_to_end(
    stack: ExitStack, connect: Callable[..., IGTLImageSource]
) -> None:
    from usacq.sim.bmode import BModeConfig
    from usacq.sim.image_source import SimImageSource
    from usacq.sim.world import SimWorld

    world = SimWorld.create("phantom_5", "linear", seed=0, clearance=0.002)
    sim = Tee(SimImageSource(world, frame_rate=20.0, seed=0, config=BModeConfig(48, 32)))
    peer = stack.enter_context(UltrasoundPeer(sim))
    source = connect(peer.port)
    assert peer.wait_for_clients(1, 5.0)
    world.robot.wait(0.2)  # the session server's loop: advance, then pump
    sent = peer.pump()
    assert sent == len(sim.returned) >= 4
    assert source.wait(sent, 10.0) == sent
    got = source.drain()
    for g, s in zip(got, sim.returned, strict=True):
        assert_same_frame(g, s)
        assert g.frame_number == s.frame_number  # both count from 1
    assert got[0].timestamp == 0.0  # simulated time; 0 reads as "unused" but travels as is
    assert source.stats().lost == 0


def test_device_filtering_and_frames_other_than_the_probe(
    raw_server: Server, connect: Callable[..., IGTLImageSource]
) -> None:
    img = np.full((6, 5), 7, dtype=np.uint8)
    messages = [
        image_message("Image_Probe", img),
        image_message("Image_Reference", img),
        Message("ProbeToReference", Transform(np.eye(4))),
        image_message("Image_Probe", img + 1),
    ]
    only_probe = connect(raw_server.port, device="Image_Probe")
    both = connect(raw_server.port, device=("Image_Probe", "Image_Reference"))
    every = connect(raw_server.port)
    assert raw_server.wait_for_clients(3, 5.0)
    serve(raw_server, messages)
    for source, n in ((only_probe, 2), (both, 3), (every, 3)):
        eventually(partial(read_all, source, 4), what="all read")
        assert source.stats().received == n and source.stats().ignored == 4 - n
    probe = only_probe.drain()
    assert [int(f.image[0, 0]) for f in probe] == [7, 8]
    assert [f.frame_number for f in probe] == [1, 2]
    ref = [f for f in both.drain() if f.device == "Image_Reference"]
    assert len(ref) == 1 and ref[0].image2probe is None
    assert ref[0].extras["image_frame"] == "Reference"
    expected = np.eye(4)
    expected[:3, 3] = [0.01, 0.02, 0.03]
    np.testing.assert_allclose(pose_in(ref[0], "image2reference"), expected, atol=1e-9)


def test_unsupported_images_counted_and_skipped(
    raw_server: Server, connect: Callable[..., IGTLImageSource]
) -> None:
    ok = np.arange(30, dtype=np.uint8).reshape(6, 5)
    messages = [
        image_message("Image_Probe", ok),
        image_message("Image_Probe", ok.astype(np.float32)),  # scalar type
        image_message("Image_Probe", np.zeros((1, 6, 5, 3), np.uint8)),  # RGB
        image_message("Image_Probe", np.zeros((2, 6, 5), np.uint8)),  # a volume
        image_message("Image_Probe", ok),
    ]
    source = connect(raw_server.port)
    serve(raw_server, messages)
    eventually(lambda: source.stats().received == 5, what="5 images read")
    got = source.drain()
    assert [f.frame_number for f in got] == [1, 5]  # the gaps show the rejected ones
    stats = source.stats()
    assert stats.invalid == 3 and stats.accepted == 2 and stats.lost == 3
    assert stats.last_error is not None and "IMAGE 4" in stats.last_error
    assert "slices" in stats.last_error


def test_uint16_is_scaled_to_uint8(
    raw_server: Server, connect: Callable[..., IGTLImageSource]
) -> None:
    pixels = np.array([[0, 255, 256, 4095, 5000, 65535]], dtype=np.uint16)
    full = connect(raw_server.port)
    twelve = connect(raw_server.port, uint16_bits=12)
    assert raw_server.wait_for_clients(2, 5.0)
    serve(raw_server, [image_message("Image_Probe", pixels.astype(">u2"))])
    assert full.wait(1, 5.0) == 1 and twelve.wait(1, 5.0) == 1
    assert full.drain()[0].image.tolist() == [[0, 0, 1, 15, 19, 255]]
    assert twelve.drain()[0].image.tolist() == [[0, 15, 16, 255, 255, 255]]


def test_orientation_flipped_to_mf_with_the_pose(
    raw_server: Server, connect: Callable[..., IGTLImageSource]
) -> None:
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (7, 9), dtype=np.uint8)
    pose = random_pose(rng)
    dx, dy = SPACING
    h, w = img.shape
    # The same image as a "UN" sender (unmarked side left, near field at the bottom)
    # would send it: both axes reversed, voxel 0 at the MF image's last pixel.
    un = pose_to_ijk2world(pose, SPACING)
    un[:3, 3] = (un @ [w - 1, h - 1, 0, 1])[:3]
    un[:3, :2] *= -1.0
    source = connect(raw_server.port, orientation="UN")
    plain = connect(raw_server.port)
    assert raw_server.wait_for_clients(2, 5.0)
    serve(raw_server, [Message("Image_Probe", Image(img[::-1, ::-1], un), timestamp=T0)])
    assert source.wait(1, 5.0) == 1 and plain.wait(1, 5.0) == 1
    assert_same_frame(source.drain()[0], ImageFrame(img, T0, (dx, dy), pose))
    np.testing.assert_array_equal(plain.drain()[0].image, img[::-1, ::-1])


def test_overflow_drops_the_oldest_and_counts(
    stack: ExitStack, connect: Callable[..., IGTLImageSource]
) -> None:
    frames = synthetic_frames(20)
    feed = ListSource()
    peer = stack.enter_context(UltrasoundPeer(feed))
    source = connect(peer.port, buffer_size=5)
    assert peer.wait_for_clients(1, 5.0)
    feed.put(frames)
    peer.pump()
    eventually(lambda: source.stats().accepted == 20, what="20 frames read")
    got = source.drain()
    assert [f.frame_number for f in got] == [16, 17, 18, 19, 20]
    stats = source.stats()
    assert stats.dropped_overflow == 15 and stats.lost == 15 and "full" in (stats.last_error or "")


def test_reconnects_across_peer_restarts(stack: ExitStack) -> None:
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        port = int(probe.getsockname()[1])
    source = stack.enter_context(IGTLImageSource(HOST, port))  # nobody listens yet
    frames = synthetic_frames(4)
    for round_ in range(2):
        feed = ListSource()
        with UltrasoundPeer(feed, port=port) as peer:
            assert source.wait_connected(5.0) and peer.wait_for_clients(1, 5.0)
            feed.put(frames[2 * round_ : 2 * round_ + 2])
            assert peer.pump() == 2
            assert source.wait(2, 5.0) == 2
            peer.flush(2.0)
        eventually(lambda: not source.connected, what="disconnect seen")
        got = source.drain()
        for g, s in zip(got, frames[2 * round_ : 2 * round_ + 2], strict=True):
            assert_same_frame(g, s)
        assert [f.frame_number for f in got] == [2 * round_ + 1, 2 * round_ + 2]
    assert source.stats().link.connects == 2


# --------------------------------------------------------------------------- the peer itself


def test_peer_rate_no_client_and_unposed(
    stack: ExitStack, connect: Callable[..., IGTLImageSource]
) -> None:
    feed = ListSource()
    peer = stack.enter_context(UltrasoundPeer(feed, rate=10.0))
    twenty_hz = [
        ImageFrame(np.zeros((4, 4), np.uint8), 100.0 + k / 20.0, SPACING, np.eye(4), k)
        for k in range(10)
    ]
    feed.put(twenty_hz)
    assert peer.pump() == 0  # nobody connected: a scanner streams the present
    assert peer.stats().no_client == 5 and peer.stats().skipped_rate == 5
    source = connect(peer.port)
    assert peer.wait_for_clients(1, 5.0)
    feed.put([ImageFrame(f.image, f.timestamp + 1.0, SPACING, np.eye(4)) for f in twenty_hz])
    feed.put([ImageFrame(np.ones((4, 4), np.uint8), 200.0, SPACING, None)])
    assert peer.pump() == 6
    assert source.wait(6, 5.0) == 6
    got = source.drain()
    assert [f.timestamp for f in got[:5]] == pytest.approx([101.0, 101.1, 101.2, 101.3, 101.4])
    assert got[5].device == UNPOSED_DEVICE and got[5].image2probe is None
    assert peer.stats().unposed == 1 and peer.stats().sent == 6


def test_peer_pump_thread(stack: ExitStack, connect: Callable[..., IGTLImageSource]) -> None:
    feed = ListSource()
    peer = stack.enter_context(UltrasoundPeer(feed))
    source = connect(peer.port)
    assert peer.wait_for_clients(1, 5.0)
    peer.start_thread(0.005)
    frames = synthetic_frames(10)
    feed.put(frames)
    assert source.wait(10, 5.0) == 10
    for g, s in zip(source.drain(), frames, strict=True):
        assert_same_frame(g, s)
    with pytest.raises(RuntimeError, match="already"):
        peer.start_thread(0.005)
    peer.close()
    assert peer.error is None


# --------------------------------------------------------------------------- SlicerLink


def _read_message(sock: socket.socket) -> tuple[Any, bytes]:
    def exact(n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = sock.recv(n - len(data))
            assert chunk, "connection closed"
            data += chunk
        return data

    header = unpack_header(exact(HEADER_SIZE))
    return header, exact(header.body_size)


def test_slicer_link_delivers_image_and_transform(stack: ExitStack) -> None:
    link = stack.enter_context(SlicerLink(port=0))
    client = stack.enter_context(Client(HOST, link.port))
    raw = stack.enter_context(socket.create_connection((HOST, link.port), timeout=5.0))
    assert client.wait_connected(5.0) and link.wait_for_clients(2, 5.0)
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (10, 8), dtype=np.uint8)
    image2reference = random_pose(rng)
    probe2reference = random_pose(rng)
    assert link.send_frame(img, SPACING, image2reference, timestamp=T0) == 2
    assert link.send_transform("ProbeToReference", probe2reference, timestamp=T0) == 2

    first, second = client.receive(5.0), client.receive(5.0)
    assert (first.type, first.device_name) == ("IMAGE", IMAGE_DEVICE)
    assert first.timestamp == pytest.approx(T0, abs=1e-6)
    image = first.content
    assert isinstance(image, Image)
    np.testing.assert_array_equal(image.frame, img)
    voxel0 = image2reference[:3, 3] * 1000.0
    np.testing.assert_allclose(image.ijk2world[:3, 3], voxel0, atol=1e-4)  # mm, float32
    np.testing.assert_allclose(image.spacing[:2], np.array(SPACING) * 1000.0, rtol=1e-6)
    assert (second.type, second.device_name) == ("TRANSFORM", "ProbeToReference")
    expected = probe2reference.copy()
    expected[:3, 3] *= 1000.0
    assert isinstance(second.content, Transform)
    np.testing.assert_allclose(second.content.matrix, expected, atol=1e-4)

    # On the wire: RAS, and the position is the image centre, not voxel (0, 0, 0).
    header, body = _read_message(raw)
    assert (header.type, header.device_name) == ("IMAGE", IMAGE_DEVICE)
    fields = _IMAGE_HEADER.unpack(body[: _IMAGE_HEADER.size])
    assert fields[4] == 1 and fields[5:8] == (8, 10, 1)  # RAS; size (i = columns, j = rows, k)
    ijk2world = pose_to_ijk2world(image2reference, SPACING)
    centre = (ijk2world @ [3.5, 4.5, 0.0, 1.0])[:3]
    np.testing.assert_allclose(fields[17:20], centre, atol=1e-4)
    assert np.linalg.norm(np.array(fields[17:20]) - voxel0) > 1.0
    header, _ = _read_message(raw)
    assert header.type == "TRANSFORM"
    assert link.stats().sent == 4 and link.stats().dropped == 0


def test_slicer_link_round_trip_into_image_source(
    stack: ExitStack, connect: Callable[..., IGTLImageSource]
) -> None:
    link = stack.enter_context(SlicerLink(port=0))
    source = connect(link.port, device=IMAGE_DEVICE)
    assert link.wait_for_clients(1, 5.0)
    frame = synthetic_frames(1)[0]
    assert frame.image2probe is not None
    link.send_frame(frame.image, frame.spacing, frame.image2probe, frame.timestamp)
    assert source.wait(1, 5.0) == 1
    got = source.drain()[0]
    assert got.image2probe is None
    np.testing.assert_array_equal(got.image, frame.image)
    np.testing.assert_allclose(pose_in(got, "image2reference"), frame.image2probe, atol=1e-7)


def test_slicer_link_drops_without_error(stack: ExitStack) -> None:
    link = stack.enter_context(SlicerLink(port=0, queue_size=1))
    img = np.zeros((512, 512), np.uint8)
    for _ in range(3):
        assert link.send_frame(img, SPACING, np.eye(4)) == 0
        assert link.send_transform("ProbeToReference", np.eye(4)) == 0
    assert link.stats().dropped_no_client == 6
    # Bad arguments fail at once, not only once Slicer connects.
    with pytest.raises(ValueError, match="timestamp"):
        link.send_transform("ProbeToReference", np.eye(4), timestamp=-1.0)
    with pytest.raises(ValueError, match="device name"):
        link.send_transform("P" * 21, np.eye(4))
    with pytest.raises(ValueError, match="uint8"):
        link.send_frame(img.astype(np.uint16), SPACING, np.eye(4))
    # A Slicer that connects and stops reading: the loop never waits, frames are dropped.
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stack.enter_context(stalled)
    stalled.connect((HOST, link.port))
    assert link.wait_for_clients(1, 5.0)
    deadline = time.monotonic() + 10.0
    while link.stats().dropped_full == 0:
        assert time.monotonic() < deadline, "the send queue never filled"
        start = time.monotonic()
        link.send_frame(img, SPACING, np.eye(4))
        assert time.monotonic() - start < 0.5
    assert link.stats().sent >= 1
