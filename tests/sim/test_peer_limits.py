"""Limits of the servers other than the bare OpenIGTLink server (docs/safety.md, "Threat
model / network"): the live output and the simulated scanner (viewer servers), the
simulated Net F/T's HTTP page."""

from __future__ import annotations

import http.client
import socket
import time

import numpy as np
import pytest

from usacq.acquisition.live import SlicerLink
from usacq.igtl import Client
from usacq.igtl.framing import pack_header
from usacq.sim.netft_peer import NetFTPeer

TIMEOUT = 5.0


def _get(port: int) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
    try:
        conn.request("GET", "/netftapi2.xml")
        return conn.getresponse().status
    finally:
        conn.close()


def test_netft_http_page_is_not_held_by_silent_or_trickling_clients() -> None:
    with NetFTPeer(lambda t: np.zeros(6), http_timeout=0.3) as peer:
        assert peer.http_port is not None
        with socket.create_connection(("127.0.0.1", peer.http_port)) as silent:
            t0 = time.monotonic()
            assert _get(peer.http_port) == 200  # served once the silent one is cut
            assert time.monotonic() - t0 < 2.0
            assert silent.recv(1) == b""
        with socket.create_connection(("127.0.0.1", peer.http_port)) as trickle:
            t0 = time.monotonic()
            closed = False
            for byte in b"GET /netftapi2.xml HTTP/1.0\r\n":
                try:
                    trickle.sendall(bytes([byte]))
                except OSError:
                    closed = True
                    break
                time.sleep(0.05)
                if time.monotonic() - t0 > 1.0:
                    break
            trickle.settimeout(TIMEOUT)
            assert closed or trickle.recv(1) == b""
            assert time.monotonic() - t0 < 1.5
        assert _get(peer.http_port) == 200
    assert peer.stats.http_timeouts == 2


def test_live_output_keeps_silent_viewers_and_refuses_big_bodies() -> None:
    with SlicerLink(port=0) as link:
        with Client(port=link.port) as viewer:  # a Slicer that only listens
            assert viewer.wait_connected(TIMEOUT) and link.wait_for_clients(1, TIMEOUT)
            with socket.create_connection(("127.0.0.1", link.port), timeout=TIMEOUT) as bad:
                header = pack_header(
                    version=1,
                    type="STRING",
                    device_name="x",
                    timestamp=0.0,
                    body_size=1 << 20,
                    crc=0,
                )
                bad.sendall(header)
                assert bad.recv(1) == b""  # refused at the header, nothing allocated
            time.sleep(0.3)
            link.send_transform("ProbeToReference", np.eye(4))
            assert viewer.receive(timeout=TIMEOUT).device_name == "ProbeToReference"
        stats = link.stats().link
        assert stats.protocol_errors == 1 and stats.idle_timeouts == 0


def test_sim_peers_refuse_remote_binds_without_permission() -> None:
    with pytest.raises(ValueError, match="loopback"):
        NetFTPeer(lambda t: np.zeros(6), host="0.0.0.0")


def test_every_server_binds_loopback_by_default_and_warns_beyond_it(caplog) -> None:
    import logging

    from usacq.igtl import Server
    from usacq.sim.robot_peer import RobotPeer
    from usacq.sim.world import SimWorld

    world = SimWorld.create("phantom_0", "linear", seed=0)
    defaults = [
        Server(port=0),
        SlicerLink(port=0),
        RobotPeer(world.robot, port=0),
        NetFTPeer(lambda t: np.zeros(6)),
    ]
    for server in defaults:
        with caplog.at_level(logging.WARNING), server:
            listener = getattr(server, "_server", server)
            if isinstance(listener, Server):
                assert listener._listener.getsockname()[0] == "127.0.0.1"
            else:  # the F/T box: its UDP and HTTP sockets
                assert server._udp.getsockname()[0] == "127.0.0.1"
                assert server._http.server_address[0] == "127.0.0.1"
    assert "reachable from other machines" not in caplog.text
    remote = [
        Server("0.0.0.0", 0),
        SlicerLink(port=0, host="0.0.0.0"),
        RobotPeer(world.robot, "0.0.0.0", 0, allow_remote=True, allowed_peers=["127.0.0.1"]),
        NetFTPeer(lambda t: np.zeros(6), host="0.0.0.0", allow_remote=True),
    ]
    for server in remote:
        caplog.clear()
        with caplog.at_level(logging.WARNING), server:
            pass
        assert "reachable from other machines" in caplog.text, type(server).__name__


def test_live_output_refuses_a_fifth_viewer_visibly() -> None:
    from contextlib import ExitStack

    with SlicerLink(port=0) as link, ExitStack() as stack:  # 4 viewers by default
        viewers = [stack.enter_context(Client(port=link.port)) for _ in range(4)]
        assert all(v.wait_connected(TIMEOUT) for v in viewers)
        assert link.wait_for_clients(4, TIMEOUT)
        extra = stack.enter_context(Client(port=link.port, reconnect=False))
        deadline = time.monotonic() + TIMEOUT
        while not extra.stats().refused and time.monotonic() < deadline:
            time.sleep(0.02)
        assert extra.stats().refused == 1 and "4 clients already connected" in (
            extra.stats().last_error or ""
        )
        assert link.stats().link.refused == 1 and link.stats().clients == 4
