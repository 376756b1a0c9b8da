"""The OpenIGTLink server against hostile or broken clients (docs/safety.md, "Threat model
/ network"): silent clients, trickling clients, huge headers, floods of clients, clients
that stop reading, addresses not allowed.  Timeouts are scaled down; the behaviour is the
defaults' (each test says which default it stands for)."""

from __future__ import annotations

import contextlib
import gc
import logging
import socket
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

import numpy as np
import pytest

from usacq.igtl import (
    Client,
    ConnectionClosedError,
    Image,
    Message,
    NotConnectedError,
    SendTimeoutError,
    Server,
    String,
    encode_message,
)
from usacq.igtl.framing import pack_header

TIMEOUT = 5.0
MB = 1 << 20


def _header(body_size: int) -> bytes:
    return pack_header(
        version=1,
        type="IMAGE",
        device_name="Image_Probe",
        timestamp=0.0,
        body_size=body_size,
        crc=0,
    )


@contextmanager
def _raw_clients(port: int, count: int) -> Iterator[list[socket.socket]]:
    socks = [socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) for _ in range(count)]
    try:
        yield socks
    finally:
        for s in socks:
            s.close()


def _wait(predicate: Callable[[], bool], timeout: float, what: str) -> float:
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout:
            raise AssertionError(f"{what} did not happen within {timeout} s")
        time.sleep(0.01)
    return time.monotonic() - start


def test_silent_clients_do_not_lock_out_a_real_one() -> None:
    # 16 connections that send nothing fill every slot; the idle timeout (default 60 s,
    # 0.5 s here) frees them, and a real client gets in and is heard.
    with Server(port=0, max_clients=16, idle_timeout=0.5) as server:
        with _raw_clients(server.port, 16):
            _wait(lambda: len(server.clients) == 16, TIMEOUT, "16 silent clients connected")
            start = time.monotonic()
            with Client(port=server.port, backoff_initial=0.05, backoff_max=0.2) as real:
                while time.monotonic() - start < TIMEOUT:
                    try:
                        real.send(Message("Real", String("hello")), timeout=TIMEOUT)
                        got = server.receive(timeout=0.3)
                        break
                    except (TimeoutError, ConnectionClosedError):
                        # refused while the slots were held: the client knows, and
                        # what it sent then is counted as never read
                        stats = real.stats()
                        assert stats.refused >= 1 and stats.tx_dropped >= 1
                assert got.device_name == "Real"
            assert time.monotonic() - start < 2.0
        stats = server.stats()
        assert stats.idle_timeouts == 16
        assert stats.refused == real.stats().refused


def test_a_trickling_client_is_dropped() -> None:
    # One byte every 0.2 s (the finding: every 4 s against the 10 s stall_timeout) used
    # to reset the stall timer forever; the whole message must now arrive within
    # stall_timeout of its first byte.
    with Server(port=0, stall_timeout=0.6, idle_timeout=None) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
            sock.sendall(_header(1000))
            start = time.monotonic()
            closed_after = None
            for _ in range(20):
                try:
                    sock.sendall(b"x")
                    sock.settimeout(0.2)
                    if sock.recv(1) == b"":
                        closed_after = time.monotonic() - start
                        break
                except TimeoutError:
                    continue
                except OSError:
                    closed_after = time.monotonic() - start
                    break
        assert closed_after is not None and closed_after < 1.5
        _wait(lambda: server.stats().protocol_errors == 1, TIMEOUT, "the stall counted")
        assert "stall_timeout" in (server.stats().last_error or "")


def test_huge_headers_cost_what_was_sent_and_memory_comes_back() -> None:
    # 16 headers announcing 60 MiB each (928 bytes in all) used to allocate 1 GB that
    # stayed allocated after the clients left (kept alive by the stored exception).
    # The cycle collector is off: the memory must come back by reference counting.
    gc.collect()
    gc.disable()
    tracemalloc.start()
    try:
        with Server(port=0, max_clients=16, idle_timeout=None) as server:
            base, _ = tracemalloc.get_traced_memory()
            peaks = []
            for _round in range(5):
                with _raw_clients(server.port, 16 if _round == 0 else 8) as socks:
                    n = len(socks)
                    for s in socks:
                        s.sendall(_header(60 * MB) + b"partial body")
                    _wait(lambda n=n: len(server.clients) == n, TIMEOUT, "clients connected")
                    time.sleep(0.2)  # the readers are in the bodies now
                    peaks.append(tracemalloc.get_traced_memory()[0] - base)
                _wait(lambda: not server.clients, TIMEOUT, "clients gone")
                time.sleep(0.05)
            after, _ = tracemalloc.get_traced_memory()
            assert server.stats().protocol_errors == 16 + 4 * 8  # truncated bodies
    finally:
        tracemalloc.stop()
        gc.enable()
    assert max(peaks) < 4 * MB, peaks  # 64 KiB per connection, not 60 MiB
    assert after - base < 1 * MB, after - base


def test_fifty_clients_at_once_lose_nothing_silently() -> None:
    # max_clients 16: every client's message is received, or the client was told it
    # was refused (the finding: 18 clients' messages vanished although sent).
    with Server(port=0, max_clients=16, idle_timeout=None) as server, ExitStack() as stack:
        clients = [
            stack.enter_context(Client(port=server.port, reconnect=False)) for _ in range(50)
        ]
        for i, c in enumerate(clients):
            try:
                c.send(Message(f"C{i}", String(str(i))), timeout=TIMEOUT)
            except (ConnectionClosedError, NotConnectedError):
                pass  # refused before or during the send: visible in its stats
        heard: set[str] = set()
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            for rec in server.drain():
                heard.add(rec.device_name)
            undecided = [
                i for i, c in enumerate(clients) if f"C{i}" not in heard and not c.stats().refused
            ]
            if not undecided:
                break
            time.sleep(0.05)
        assert not undecided, f"clients neither heard nor told they were refused: {undecided}"
        refused = sum(c.stats().refused for c in clients)
        assert len(heard) >= 16 and len(heard) + refused == 50
        assert server.stats().refused == refused
        assert all(
            "16 clients already connected" in (c.stats().last_error or "")
            for c in clients
            if c.stats().refused
        )


def test_receive_budget_stops_reading_and_loses_nothing() -> None:
    # A client streaming faster than the server's user takes: the connection stops
    # reading at its budget (back-pressure) instead of queueing without bound.
    frame = np.zeros((480, 640), np.uint8)
    size = len(encode_message(Message("Image_Probe", Image(frame))))
    with Server(port=0, receive_budget=1 * MB, receive_queue_size=128) as server:
        with Client(port=server.port) as client:
            sender = threading.Thread(
                target=lambda: [
                    client.send(Message("Image_Probe", Image(frame), timestamp=float(i)), TIMEOUT)
                    for i in range(30)
                ],
                daemon=True,
            )
            sender.start()
            time.sleep(0.5)
            queued = server.pending()
            assert queued * size <= 1 * MB + size  # the budget, plus the one that crossed it
            got = [server.receive(timeout=TIMEOUT).timestamp for _ in range(30)]
            sender.join(TIMEOUT)
    assert got == [float(i) for i in range(30)]
    assert server.stats().rx_lost == 0


def test_a_client_that_stops_reading_is_closed() -> None:
    frame = Message("Image_Probe", Image(np.zeros((480, 640), np.uint8)))
    with Server(port=0, write_timeout=0.5, idle_timeout=None, send_queue_size=4) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            _wait(lambda: len(server.clients) == 1, TIMEOUT, "connected")
            deadline = time.monotonic() + TIMEOUT
            while server.clients and time.monotonic() < deadline:
                try:
                    server.broadcast(frame, timeout=0.1)
                except SendTimeoutError:
                    pass  # its queue is full: the writer is stuck in the socket
                time.sleep(0.01)
            assert not server.clients
    stats = server.stats()
    assert stats.write_timeouts == 1 and "write_timeout" in (stats.last_error or "")


def test_addresses_not_allowed_are_refused_visibly() -> None:
    with Server(port=0, allowed_hosts=["192.0.2.7"]) as server:
        with Client(port=server.port, reconnect=False) as client:
            _wait(lambda: client.stats().refused == 1, TIMEOUT, "refusal seen by the client")
            assert "address not allowed" in (client.stats().last_error or "")
        assert server.stats().refused == 1 and not server.clients
    with Server(port=0, allowed_hosts=["127.0.0.1"]) as server:
        with Client(port=server.port) as client:
            client.send(Message("Ok", String("x")), timeout=TIMEOUT)
            assert server.receive(timeout=TIMEOUT).device_name == "Ok"


def test_listening_beyond_loopback_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, "usacq.igtl.transport"):
        with Server("127.0.0.1", port=0):
            pass
        assert not caplog.records
        with Server("0.0.0.0", port=0):
            pass
    assert any("reachable from other machines" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("reconnect", [False, True])
def test_image_source_wait_wakes_when_the_connection_ends(reconnect: bool) -> None:
    from usacq.devices.igtl_images import IGTLImageSource

    with Server(port=0) as server:
        source = IGTLImageSource("127.0.0.1", server.port, reconnect=reconnect)
        with source:
            assert source.wait_connected(TIMEOUT) and server.wait_for_clients(1, TIMEOUT)
            ended = threading.Event()
            result: list[int] = []

            def waiter() -> None:
                result.append(source.wait(1, timeout=None if not reconnect else 30.0))
                ended.set()

            threading.Thread(target=waiter, daemon=True).start()
            time.sleep(0.1)
            start = time.monotonic()
            server.disconnect(server.clients[0])
            assert ended.wait(TIMEOUT), "wait() did not wake when the connection ended"
            assert time.monotonic() - start < 2.0 and result == [0]


def test_a_client_refused_while_others_hold_their_refusals_is_told_why() -> None:
    # The flaky finding behind it: with 8 refusals answered at once, 34 refused clients of
    # a loaded host that read their refusals late left the 35th with a reset and no word.
    # Here 20 refused raw connections never read nor close (each holds its answer 1 s).
    with Server(port=0, max_clients=1, idle_timeout=None) as server, ExitStack() as stack:
        stack.enter_context(Client(port=server.port, reconnect=False))
        assert server.wait_for_clients(1, TIMEOUT)
        for _ in range(20):
            raw = stack.enter_context(socket.create_connection(("127.0.0.1", server.port)))
            raw.sendall(b"x")  # unread: its close would reset, so the answer waits
        deadline = time.monotonic() + TIMEOUT
        while server.stats().refused < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        late = stack.enter_context(Client(port=server.port, reconnect=False))
        with contextlib.suppress(ConnectionClosedError, NotConnectedError):
            late.send(Message("late", String("late")), timeout=TIMEOUT)
        deadline = time.monotonic() + TIMEOUT
        while not late.stats().refused and time.monotonic() < deadline:
            time.sleep(0.02)
        assert late.stats().refused == 1, late.stats()
        assert "1 clients already connected" in (late.stats().last_error or "")


def test_a_message_that_goes_out_as_the_refusal_is_read_counts_as_dropped(monkeypatch) -> None:
    # The race behind a flaky CI run: the writer put a message on the wire, the reader then
    # read the server's refusal and counted as dropped what had been sent *so far* (0), and
    # only then did the writer count its message as sent: sent, never read by the server,
    # and not counted as dropped. Forced here: the server's refusal goes out once the
    # client's message is on the wire, and the client's send returns only after the refusal.
    with Server(port=0, max_clients=1, idle_timeout=None) as server, ExitStack() as stack:
        stack.enter_context(Client(port=server.port, reconnect=False))
        assert server.wait_for_clients(1, TIMEOUT)
        late: list[Client] = []
        sent = threading.Event()
        real_sendall = socket.socket.sendall

        def gated_sendall(sock, data, *args):  # type: ignore[no-untyped-def]
            name = threading.current_thread().name
            if name.startswith("igtl-refuse"):
                sent.wait(TIMEOUT)  # the client's message first
                return real_sendall(sock, data, *args)
            real_sendall(sock, data, *args)
            if name.startswith("igtl-write") and late:
                sent.set()
                deadline = time.monotonic() + TIMEOUT
                while not late[0].stats().refused and time.monotonic() < deadline:
                    time.sleep(0.005)
            return None

        monkeypatch.setattr(socket.socket, "sendall", gated_sendall)
        client = Client(port=server.port, reconnect=False)
        late.append(client)
        stack.enter_context(client)
        client.send(Message("late", String("late")), timeout=TIMEOUT)
        deadline = time.monotonic() + TIMEOUT
        while not client.stats().refused and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # the writer's accounting after its send
        s = client.stats()
        assert s.refused == 1 and s.tx_messages == 1, s
        assert s.tx_dropped == 1, s  # sent on a refused connection: never read
