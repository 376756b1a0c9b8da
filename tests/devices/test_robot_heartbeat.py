"""The bridge's heartbeat (docs/protocol.md): the robot side stops on its own when the host
that announced a heartbeat falls silent, and never while it keeps beating."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest

from usacq.devices.igtl_robot import IGTLRobot
from usacq.igtl import Client, Message, String
from usacq.sim.robot_peer import RobotPeer
from usacq.sim.world import SimWorld

HOST = "127.0.0.1"


@pytest.fixture
def peer() -> Iterator[RobotPeer]:
    world = SimWorld.create("phantom_5", "linear", seed=0, tilt_in=math.radians(3))
    with RobotPeer(world.robot, speed=20.0) as p:
        yield p


def _strings(raw: Client, count: int, timeout: float = 5.0) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    deadline = time.monotonic() + timeout
    while len(out) < count:
        rec = raw.receive(max(0.0, deadline - time.monotonic()))
        if isinstance(rec.content, String):
            out.append((rec.device_name, rec.content.text))
    return out


def test_a_silent_host_is_stopped_by_the_robot_side(peer: RobotPeer) -> None:
    with Client(HOST, peer.port, reconnect=False) as raw:
        assert raw.wait_connected(5.0)
        raw.send(Message("CMD_0", String(f"AUTH {peer.token}")), 1.0)
        assert [n for n, _ in _strings(raw, 2)] == ["ACK_0", "DONE_0"]
        raw.send(Message("HEARTBEAT", String("0.3")), 1.0)
        t0 = time.monotonic()  # the last the robot side hears of this host
        raw.send(Message("CMD_1", String("MOVE_LINEAR 30 0 0 1")), 1.0)  # 30 s robot time
        assert _strings(raw, 1)[0][0] == "ACK_1"
        # ... and the host says nothing more, its connection open
        name, text = _strings(raw, 1, timeout=5.0)[0]
        waited = time.monotonic() - t0
    assert name == "ERROR_1" and "heartbeat" in text and "robot stopped" in text
    assert 0.3 <= waited < 2.0
    assert peer.stats.heartbeats_lost == 1 and not peer.busy


def test_a_beating_host_keeps_its_motion(peer: RobotPeer) -> None:
    with IGTLRobot(HOST, peer.port, token=peer.token, heartbeat=0.2) as robot:
        t0 = time.monotonic()
        robot.wait(10.0)  # 0.5 s of wall time: beyond the 0.2 s heartbeat timeout
        assert time.monotonic() - t0 > 0.3
    assert peer.stats.heartbeats_lost == 0


def test_a_malformed_heartbeat_is_answered(peer: RobotPeer) -> None:
    with Client(HOST, peer.port, reconnect=False) as raw:
        assert raw.wait_connected(5.0)
        raw.send(Message("HEARTBEAT", String("forever")), 1.0)
        name, text = _strings(raw, 1)[0]
    assert name == "ERROR" and "HEARTBEAT" in text and "timeout" in text


def test_the_heartbeat_timeout_is_checked_by_the_client() -> None:
    with pytest.raises(ValueError, match="heartbeat"):
        IGTLRobot(HOST, 18945, heartbeat=0.0)
    with pytest.raises(ValueError, match="heartbeat"):
        IGTLRobot(HOST, 18945, heartbeat=60.0)


def test_the_heartbeat_is_configured_in_lab_toml() -> None:
    from usacq.acquisition import ConfigError
    from usacq.acquisition.config import parse_config

    assert parse_config({}).robot.heartbeat == 1.0
    assert parse_config({"robot": {"heartbeat_s": 0}}).robot.heartbeat is None
    assert parse_config({"robot": {"heartbeat_s": 2.5}}).robot.heartbeat == 2.5
    with pytest.raises(ConfigError, match=r"robot\.heartbeat_s"):
        parse_config({"robot": {"heartbeat_s": 11}})
