"""Who may move the robot over the bridge (docs/safety.md, "Threat model / network"): the
motion token, the allowed peers, the authentication timeout, nothing secret logged."""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Iterator
from contextlib import ExitStack

import pytest

from usacq.devices.base import DeviceError
from usacq.devices.igtl_robot import IGTLRobot
from usacq.igtl import Client, Message, String
from usacq.igtl.bridge import CommandSyntaxError, RobotCommand, parse_command
from usacq.security import (
    TOKEN_ENV,
    MotionToken,
    NotAuthorisedError,
    fingerprint,
    new_token,
    redact,
    validate_token,
)
from usacq.sim.robot_peer import RobotPeer
from usacq.sim.world import SimWorld

HOST = "127.0.0.1"
SPEED = 20.0


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as s:
        yield s


@pytest.fixture
def peer(stack: ExitStack) -> RobotPeer:
    world = SimWorld.create("phantom_5", "linear", seed=0)
    return stack.enter_context(RobotPeer(world.robot, speed=SPEED, auth_timeout=0.5))


def _replies(raw: Client, count: int, timeout: float = 5.0) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    deadline = time.monotonic() + timeout
    while len(out) < count:
        rec = raw.receive(max(0.0, deadline - time.monotonic()))
        if isinstance(rec.content, String):
            out.append((rec.device_name, rec.content.text))
    return out


def test_tokens() -> None:
    a, b = new_token(), new_token()
    assert a != b and len(a) >= 32 and validate_token(a) == a
    token = MotionToken(a)
    assert token.check(a) and not token.check(b) and not token.check(None)
    assert a not in repr(token) and fingerprint(a) in repr(token)
    with pytest.raises(NotAuthorisedError, match="move: not authorised"):
        token.require("wrong", "move")
    token.require(a)
    with pytest.raises(ValueError, match="at least 16 characters") as info:
        validate_token("short secret")
    assert "short secret" not in str(info.value)
    assert redact(f"AUTH {a}", a) == f"AUTH <token {fingerprint(a)}>"


def test_token_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    secret = new_token()
    monkeypatch.setenv(TOKEN_ENV, secret)
    assert MotionToken.resolve().secret == secret
    assert MotionToken.resolve(new_token()).secret != secret  # configured wins
    monkeypatch.setenv(TOKEN_ENV, "bad token")
    with pytest.raises(ValueError, match=TOKEN_ENV):
        MotionToken.resolve()


def test_auth_grammar_never_quotes_the_token() -> None:
    cmd = parse_command("AUTH s3cr3t-s3cr3t-s3cr3t")
    assert cmd.token == "s3cr3t-s3cr3t-s3cr3t" and "s3cr3t" not in repr(cmd)
    assert RobotCommand("AUTH", token="abc").encode() == "AUTH abc"
    with pytest.raises(CommandSyntaxError) as info:
        parse_command("AUTH s3cr3t more")
    assert "s3cr3t" not in str(info.value)


def test_motion_without_the_token_is_refused_before_it_moves(peer: RobotPeer) -> None:
    with Client(HOST, peer.port, reconnect=False) as raw:
        assert raw.wait_connected(5.0)
        raw.send(Message("CMD_1", String("MOVE_LINEAR 1 0 0 10")), 1.0)
        ((name, text),) = _replies(raw, 1)
        assert name == "ERROR_1" and "not authorised" in text and "AUTH" in text
        raw.send(Message("CMD_2", String("PING")), 1.0)  # PING and STOP need no token
        assert [n for n, _ in _replies(raw, 2)] == ["ACK_2", "DONE_2"]
        raw.send(Message("CMD_3", String("STOP")), 1.0)
        assert [n for n, _ in _replies(raw, 2)] == ["ACK_3", "DONE_3"]
    stats = peer.stats
    assert stats.unauthorised == 1 and not peer.busy


def test_a_wrong_token_disconnects_and_is_not_logged(
    peer: RobotPeer, caplog: pytest.LogCaptureFixture
) -> None:
    guess = new_token()
    with caplog.at_level(logging.DEBUG):
        with Client(HOST, peer.port, reconnect=False) as raw:
            assert raw.wait_connected(5.0)
            raw.send(Message("CMD_1", String(f"AUTH {guess}")), 1.0)
            ((name, text),) = _replies(raw, 1)
            assert name == "ERROR_1" and "wrong token" in text and guess not in text
            deadline = time.monotonic() + 5.0
            while raw.connected and time.monotonic() < deadline:
                time.sleep(0.02)
            assert not raw.connected
        with IGTLRobot(HOST, peer.port, token=peer.token) as robot:
            robot.move_linear([0.001, 0.0, 0.0], 0.01)  # the right token moves it
    assert peer.stats.auth_failures == 1
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert guess not in logged and peer.token not in logged


def test_igtl_robot_with_a_wrong_token_fails_at_start(peer: RobotPeer) -> None:
    with pytest.raises(DeviceError, match="AUTH.*wrong token"):
        IGTLRobot(HOST, peer.port, token=new_token()).start()


def test_igtl_robot_without_a_token_cannot_move(
    peer: RobotPeer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with IGTLRobot(HOST, peer.port) as robot:
        with pytest.raises(DeviceError, match="not authorised"):
            robot.move_linear([0.001, 0.0, 0.0], 0.01)


def test_silent_connections_cannot_hold_the_command_channel(stack: ExitStack) -> None:
    world = SimWorld.create("phantom_5", "linear", seed=0)
    peer = stack.enter_context(RobotPeer(world.robot, speed=SPEED, auth_timeout=0.3, max_clients=2))
    silent = [
        stack.enter_context(socket.create_connection((HOST, peer.port), timeout=5.0))
        for _ in range(2)
    ]
    for sock in silent:  # read the poses until the peer closes the connection
        while sock.recv(65536):
            pass
    deadline = time.monotonic() + 5.0
    while peer.clients and time.monotonic() < deadline:
        time.sleep(0.02)
    assert peer.stats.auth_timeouts == 2 and not peer.clients
    with IGTLRobot(HOST, peer.port, token=peer.token) as robot:
        robot.wait(0.05)


def test_only_configured_peers_are_served(stack: ExitStack) -> None:
    world = SimWorld.create("phantom_5", "linear", seed=0)
    peer = stack.enter_context(RobotPeer(world.robot, speed=SPEED, allowed_peers=["192.0.2.10"]))
    with pytest.raises(DeviceError, match="refused"):
        IGTLRobot(HOST, peer.port, token=peer.token, connect_timeout=2.0).start()
    with pytest.raises(ValueError, match="allowed_peers"):
        RobotPeer(world.robot, host="0.0.0.0", allow_remote=True)
