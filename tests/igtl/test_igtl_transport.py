"""Transport: ordering, zero loss, back-pressure, policies, errors that do not kill, reconnects."""

from __future__ import annotations

import signal
import socket
import threading
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pyigtl
import pytest

from usacq.igtl import (
    HEADER_SIZE,
    Client,
    ConnectionClosedError,
    Image,
    Message,
    NotConnectedError,
    PointElement,
    Points,
    RawContent,
    SendTimeoutError,
    Sensor,
    Server,
    String,
    Transform,
    TruncatedMessageError,
    decode_frame,
    encode_message,
)
from usacq.igtl.framing import pack_header

TIMEOUT = 5.0


def _indexed_transform(index: int, device: str = "ProbeToReference") -> Message:
    matrix = np.eye(4)
    matrix[0, 3] = index  # exact in float32 up to 2**24
    return Message(device, Transform(matrix), timestamp=1000.0 + index)


def _index(message: object) -> int:
    content = getattr(message, "content")  # noqa: B009 - ReceivedMessage or Message
    if isinstance(content, Transform):
        return int(content.matrix[0, 3])
    assert isinstance(content, Image)
    return int(content.pixels[0, 0, 0:2, 0].view(np.uint16)[0])


def _indexed_image(index: int, shape: tuple[int, int] = (32, 32)) -> Message:
    pixels = np.zeros(shape, dtype=np.uint8)
    pixels[0, 0:2] = np.array([index], dtype=np.uint16).view(np.uint8)
    return Message("Image_Reference", Image(pixels))


@contextmanager
def _pair(**client_options: object) -> Iterator[tuple[Server, Client]]:
    with Server(port=0) as server:
        with Client(port=server.port, **client_options) as client:  # type: ignore[arg-type]
            assert client.wait_connected(TIMEOUT)
            assert server.wait_for_clients(1, TIMEOUT)
            yield server, client


@contextmanager
def _raw_listener() -> Iterator[socket.socket]:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        listener.settimeout(TIMEOUT)
        yield listener


# ---------------------------------------------------------------------- lifecycle


def test_construction_starts_no_thread_and_installs_no_signal_handler() -> None:
    threads = set(threading.enumerate())
    handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    server = Server(port=0)
    client = Client(port=1)
    assert set(threading.enumerate()) == threads
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers
    server.close()
    client.close()
    server.close()  # idempotent, even never started
    client.close()


def test_close_is_final() -> None:
    with _pair() as (server, client):
        pass
    with pytest.raises(ConnectionClosedError, match="closed"):
        client.receive(timeout=0.1)
    with pytest.raises(ConnectionClosedError):
        client.send(_indexed_transform(0), timeout=0.1)
    with pytest.raises(ConnectionClosedError, match="server closed"):
        server.receive(timeout=0.1)
    with pytest.raises(RuntimeError, match="already started"):
        client.start()


# ------------------------------------------------------------------- round trips


def test_all_types_both_directions_with_metadata() -> None:
    messages = [
        Message("Image_Reference", Image(np.arange(12, dtype=np.uint16).reshape(3, 4)), 1.0),
        Message("ProbeToReference", Transform(np.eye(4)), 2.0, {"TransformStatus": "OK"}, 2, 5),
        Message("CMD", String("MOVE 0 0 10"), 3.0),
        Message("Fiducials", Points((PointElement("A", [1.0, 2.0, 3.0]),)), 4.0),
        Message("ForceSensor", Sensor.from_wrench(np.arange(6.0)), 5.0, {"unit_torque": "N*m"}, 2),
        Message("Status", RawContent("STATUS", b"\x00\x01"), 6.0),
    ]
    with _pair() as (server, client):
        for message in messages:
            client.send(message, timeout=TIMEOUT)
            server.broadcast(message, timeout=TIMEOUT)
        for endpoint in (server, client):
            for sequence, sent in enumerate(messages):
                got = endpoint.receive(timeout=TIMEOUT)
                assert (got.type, got.device_name, got.timestamp) == (
                    sent.type,
                    sent.device_name,
                    sent.timestamp,
                )
                assert (got.header_version, got.message_id) == (
                    sent.header_version,
                    sent.message_id,
                )
                assert dict(got.metadata) == dict(sent.metadata)
                assert got.sequence == sequence
                assert got.peer[0] == "127.0.0.1"
                assert got.receive_time > 0
                assert got.message.type == sent.type
        assert client.stats().rx_messages == len(messages) == server.stats().rx_messages
        assert client.stats().rx_lost == 0 == server.stats().rx_lost


def test_burst_of_1200_in_order_with_zero_loss_under_back_pressure() -> None:
    """More than pyigtl's 100-message deque, through a receive queue of 8 that must block."""
    count = 1200
    messages = [_indexed_image(i) if i % 4 == 0 else _indexed_transform(i) for i in range(count)]
    with _pair(receive_queue_size=8, send_queue_size=4) as (server, client):
        errors: list[BaseException] = []

        def produce() -> None:
            try:
                for message in messages:
                    server.broadcast(message, timeout=TIMEOUT)
            except BaseException as exc:  # surfaced by the assertion below
                errors.append(exc)

        producer = threading.Thread(target=produce)
        producer.start()
        received = [client.receive(timeout=TIMEOUT) for _ in range(count)]
        producer.join(TIMEOUT)
        assert not errors
    assert [_index(r) for r in received] == list(range(count))
    assert [r.sequence for r in received] == list(range(count))
    assert [r.type for r in received] == [m.type for m in messages]
    stats = client.stats()
    assert (stats.rx_messages, stats.rx_lost) == (count, 0)
    assert server.stats().tx_messages == count and server.stats().tx_dropped == 0


def test_pyigtl_queues_would_drop_what_ours_delivers() -> None:
    """The same 150 frames: pyigtl keeps 100 outgoing and 1 incoming; we deliver 150."""
    count = 150
    frames = [encode_message(_indexed_transform(i)) for i in range(count)]

    theirs = pyigtl.OpenIGTLinkClient(start_now=False)  # no thread, no socket
    for i in range(count):
        matrix = np.eye(4)
        matrix[0, 3] = i
        theirs.send_message(
            pyigtl.TransformMessage(matrix, device_name="ProbeToReference"), wait=False
        )
    assert len(theirs.outgoing_messages) == 100  # deque(maxlen=100): the first 50 are gone
    assert theirs.outgoing_messages[0].matrix[0, 3] == 50

    writer, reader = socket.socketpair()
    with writer, reader:
        reader.settimeout(0.05)
        writer.sendall(b"".join(frames))
        while theirs._receive_message_from_socket(reader):
            pass
    assert list(theirs.incoming_messages) == ["ProbeToReference"]  # one per device: the latest
    assert theirs.incoming_messages["ProbeToReference"].matrix[0, 3] == count - 1

    with Server(port=0) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
            sock.sendall(b"".join(frames))
            received = [server.receive(timeout=TIMEOUT) for _ in range(count)]
    assert [_index(r) for r in received] == list(range(count))


# ---------------------------------------------------------- back-pressure, policies


def test_send_blocks_then_raises_when_the_peer_stops_reading() -> None:
    with _pair(receive_queue_size=1) as (server, client):
        sent = 0
        with pytest.raises(SendTimeoutError, match="still full after 0.2 s"):
            for i in range(2000):
                server.broadcast(_indexed_image(i, (480, 640)), timeout=0.2)
                sent += 1
        assert 1 < sent < 2000
        received = [client.receive(timeout=TIMEOUT) for _ in range(sent)]
        assert [_index(r) for r in received] == list(range(sent))
        with pytest.raises(TimeoutError, match="no message within 0.1 s"):
            client.receive(timeout=0.1)


@pytest.mark.parametrize(
    ("policy", "kept"), [("drop_oldest", range(16, 20)), ("drop_newest", range(4))]
)
def test_dropping_receive_policies_count_what_they_drop(
    policy: str, kept: range, eventually: Callable[..., None]
) -> None:
    with _pair(receive_queue_size=4, receive_policy=policy) as (server, client):
        for i in range(20):
            server.broadcast(_indexed_transform(i), timeout=TIMEOUT)
        eventually(lambda: client.stats().rx_messages == 20, TIMEOUT, "20 messages read")
        drained = client.drain()
    assert [_index(r) for r in drained] == list(kept)
    stats = client.stats()
    assert (stats.rx_dropped, stats.rx_lost) == (16, 16)
    assert "policy dropped" in (stats.last_error or "")


def test_messages_queued_when_the_connection_breaks_are_counted(
    eventually: Callable[..., None],
) -> None:
    with _raw_listener() as listener:
        with Client(port=listener.getsockname()[1], reconnect=False, send_queue_size=4) as client:
            peer, _ = listener.accept()
            assert client.wait_connected(TIMEOUT)
            sent = 0
            with pytest.raises(SendTimeoutError):
                for i in range(2000):
                    client.send(_indexed_image(i, (480, 640)), timeout=0.2)
                    sent += 1
            peer.setsockopt(
                socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00"
            )
            peer.close()  # reset: nothing more will be read
            eventually(
                lambda: client.stats().tx_messages + client.stats().tx_dropped == sent,
                TIMEOUT,
                "every queued message written or counted as dropped",
            )
            assert client.stats().tx_dropped >= 1


# --------------------------------------------------- malformed input does not kill


def test_bad_crc_is_counted_and_the_connection_survives(eventually: Callable[..., None]) -> None:
    frames = [encode_message(_indexed_transform(i)) for i in range(4)]
    frames[1][-1] ^= 0xFF
    with Server(port=0) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
            sock.sendall(b"".join(frames[:3]))
            first, second = server.receive(timeout=TIMEOUT), server.receive(timeout=TIMEOUT)
            assert [(_index(m), m.sequence) for m in (first, second)] == [(0, 0), (2, 2)]
            eventually(lambda: server.stats().rx_crc_errors == 1, TIMEOUT, "CRC error counted")
            sock.sendall(frames[3])
            assert server.receive(timeout=TIMEOUT).sequence == 3
        stats = server.stats()
        assert stats.rx_lost == 1 and stats.protocol_errors == 0
        assert "CRC64" in (stats.last_error or "")


def test_garbage_closes_only_that_connection(eventually: Callable[..., None]) -> None:
    with _pair() as (server, client):
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as bad:
            bad.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n" + bytes(40))
            assert bad.recv(1) == b""  # the server hung up on it
        eventually(lambda: server.stats().protocol_errors == 1, TIMEOUT, "protocol error counted")
        assert "header version" in (server.stats().last_error or "")
        client.send(_indexed_transform(7), timeout=TIMEOUT)
        assert _index(server.receive(timeout=TIMEOUT)) == 7
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as good:
            good.sendall(encode_message(_indexed_transform(8)))
            assert _index(server.receive(timeout=TIMEOUT)) == 8


def test_oversize_body_is_refused_without_allocating_it(eventually: Callable[..., None]) -> None:
    header = pack_header(
        version=1, type="IMAGE", device_name="Big", timestamp=0.0, body_size=512 << 20, crc=0
    )
    tracemalloc.start()
    try:
        with Server(port=0, max_body_size=1 << 20) as server:
            with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
                sock.sendall(header + bytes(1000))
                assert sock.recv(1) == b""
            eventually(lambda: server.stats().protocol_errors == 1, TIMEOUT, "refused")
            _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 32 << 20
    assert "536870912 bytes, more than max_body_size=1048576" in (server.stats().last_error or "")


@pytest.mark.parametrize("cut", [HEADER_SIZE // 2, HEADER_SIZE + 20], ids=["in-header", "in-body"])
def test_peer_disconnect_mid_message_keeps_earlier_messages(cut: int) -> None:
    frames = [encode_message(_indexed_transform(i)) for i in range(4)]
    with _raw_listener() as listener:
        with Client(port=listener.getsockname()[1], reconnect=False) as client:
            peer, _ = listener.accept()
            with peer:
                peer.sendall(b"".join(frames[:3]) + frames[3][:cut])
            received = [client.receive(timeout=TIMEOUT) for _ in range(3)]
            with pytest.raises(ConnectionClosedError, match="closed the connection after") as info:
                client.receive(timeout=TIMEOUT)
    assert [_index(r) for r in received] == [0, 1, 2]
    assert isinstance(info.value.reason, TruncatedMessageError)
    assert client.stats().protocol_errors == 1


def test_stalled_message_times_out() -> None:
    frame = encode_message(_indexed_image(0))
    with _raw_listener() as listener:
        with Client(port=listener.getsockname()[1], reconnect=False, stall_timeout=0.2) as client:
            peer, _ = listener.accept()
            with peer:
                peer.sendall(frame[: HEADER_SIZE + 10])
                with pytest.raises(
                    ConnectionClosedError, match="not complete within 0.2 s of its first byte"
                ) as info:
                    client.receive(timeout=TIMEOUT)
    assert isinstance(info.value.reason, TruncatedMessageError)


# --------------------------------------------------------------- reconnect, clients


def test_client_reconnects_with_backoff(
    free_port: Callable[[], int], eventually: Callable[..., None]
) -> None:
    port = free_port()
    with Client(port=port, backoff_initial=0.01, backoff_max=0.05) as client:
        eventually(lambda: "failed" in (client.stats().last_error or ""), TIMEOUT, "refused")
        assert not client.connected
        for round_ in range(2):
            with Server(port=port) as server:
                assert client.wait_connected(TIMEOUT) and server.wait_for_clients(1, TIMEOUT)
                server.broadcast(_indexed_transform(10 * round_), timeout=TIMEOUT)
                assert _index(client.receive(timeout=TIMEOUT)) == 10 * round_
                server.disconnect(server.clients[0])
                eventually(
                    lambda r=round_: client.stats().connects == 2 * r + 2, TIMEOUT, "reconnect"
                )
                assert server.wait_for_clients(1, TIMEOUT)
                client.send(_indexed_transform(10 * round_ + 1), timeout=TIMEOUT)
                assert _index(server.receive(timeout=TIMEOUT)) == 10 * round_ + 1
        stats = client.stats()
        assert stats.connects == 4 and stats.disconnects >= 3 and stats.rx_lost == 0


def test_client_without_reconnect_reports_refusal(free_port: Callable[[], int]) -> None:
    with Client(port=free_port(), reconnect=False) as client:
        with pytest.raises(ConnectionClosedError) as info:
            client.receive(timeout=TIMEOUT)
    assert isinstance(info.value.reason, ConnectionRefusedError)


def test_send_without_connection_times_out(free_port: Callable[[], int]) -> None:
    with Client(port=free_port(), backoff_initial=0.01, backoff_max=0.02) as client:
        with pytest.raises(NotConnectedError, match="not connected to 127.0.0.1:.* within 0.2 s"):
            client.send(_indexed_transform(0), timeout=0.2)


def test_server_serves_several_clients() -> None:
    with Server(port=0) as server:
        clients = [Client(port=server.port).start() for _ in range(3)]
        try:
            assert server.wait_for_clients(3, TIMEOUT)
            for i in range(50):
                for k, client in enumerate(clients):
                    client.send(_indexed_transform(i, f"Client{k}"), timeout=TIMEOUT)
            received = [server.receive(timeout=TIMEOUT) for _ in range(150)]
            by_peer: dict[tuple[str, int], list[tuple[str, int]]] = {}
            for r in received:
                by_peer.setdefault(r.peer, []).append((r.device_name, _index(r)))
            assert len(by_peer) == 3
            for sequence in by_peer.values():
                assert len({name for name, _ in sequence}) == 1  # one device per peer
                assert [i for _, i in sequence] == list(range(50))  # in order per client

            for i in range(30):
                assert server.broadcast(_indexed_transform(i), timeout=TIMEOUT) == 3
            for client in clients:
                assert [_index(client.receive(timeout=TIMEOUT)) for _ in range(30)] == list(
                    range(30)
                )

            target = next(p for p, seq in by_peer.items() if seq[0][0] == "Client0")
            server.send_to(target, _indexed_transform(500), timeout=TIMEOUT)
            server.broadcast(_indexed_transform(600), timeout=TIMEOUT)
            nexts = [_index(client.receive(timeout=TIMEOUT)) for client in clients]
            assert nexts == [500, 600, 600]
            assert _index(clients[0].receive(timeout=TIMEOUT)) == 600
        finally:
            for client in clients:
                client.close()


def test_server_refuses_clients_beyond_max(eventually: Callable[..., None]) -> None:
    with Server(port=0, max_clients=1) as server:
        with Client(port=server.port) as client:
            assert client.wait_connected(TIMEOUT) and server.wait_for_clients(1, TIMEOUT)
            with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as extra:
                data = b""
                while chunk := extra.recv(4096):
                    data += chunk
            header, message = decode_frame(data)  # told why, then closed
            assert header.type == "STATUS" and b"1 clients already connected" in data
            eventually(lambda: server.stats().refused == 1, TIMEOUT, "refusal counted")
            assert len(server.clients) == 1


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"receive_queue_size": 0}, "queue sizes"),
        ({"receive_policy": "latest"}, "receive_policy"),
        ({"max_body_size": -1}, "max_body_size"),
        ({"backoff_initial": 0.0}, "backoff"),
    ],
)
def test_option_validation(options: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Client(**options)  # type: ignore[arg-type]
