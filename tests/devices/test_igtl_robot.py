"""The robot bridge over OpenIGTLink: IGTLRobot against the simulated RobotPeer, on loopback.

The peer runs the simulator paced to the wall clock at 20x (1 s of robot time in
50 ms), so the network path is the real-time one of hardware, just faster.  Every
wait is bounded: blocking commands have their own timeouts, and ``eventually``
polls a predicate until a deadline; nothing sleeps to wait for a condition.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack

import numpy as np
import pytest

from usacq.devices.base import DeviceError, Robot
from usacq.devices.igtl_robot import IGTLRobot
from usacq.igtl import Client, Message, String, Transform
from usacq.igtl.bridge import (
    MAX_ID_LENGTH,
    VERBS,
    CommandSyntaxError,
    RobotCommand,
    format_command,
    parse_command,
    parse_command_id,
)
from usacq.sim.robot_peer import RobotPeer
from usacq.sim.world import SimWorld

HOST = "127.0.0.1"
SPEED = 20.0
PERIOD = 0.01  # s, pose period of the simulated robot


def eventually(predicate: Callable[[], bool], timeout: float = 5.0, what: str = "it") -> None:
    """Poll ``predicate`` until it holds; fail at the deadline."""
    deadline = time.monotonic() + timeout
    tick = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not reached within {timeout} s")
        tick.wait(0.002)


def _closed_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return int(probe.getsockname()[1])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0))))


def _assert_contiguous(times: np.ndarray) -> None:
    """Every pose in order at 100 Hz: no gap, no duplicate, nothing reordered."""
    assert times.size > 1
    assert np.all(np.diff(times) > 0)
    np.testing.assert_allclose(np.diff(times), PERIOD, atol=1e-6)


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as s:
        yield s


@pytest.fixture
def world() -> SimWorld:
    return SimWorld.create(
        "phantom_5", "linear", seed=0, tilt_in=math.radians(3), tilt_out=math.radians(-6)
    )


@pytest.fixture
def peer(world: SimWorld, stack: ExitStack) -> RobotPeer:
    return stack.enter_context(RobotPeer(world.robot, speed=SPEED))


@pytest.fixture
def robot(peer: RobotPeer, stack: ExitStack) -> IGTLRobot:
    return stack.enter_context(IGTLRobot(HOST, peer.port, token=peer.token))


def sim_time(peer: RobotPeer) -> float:
    with peer.hold():
        return peer.robot.now()


# ---------------------------------------------------------------------- grammar
def test_command_grammar_round_trips() -> None:
    pose = np.eye(4)
    pose[:3, 3] = [412.5, -3.25, 180.0]
    cases = [
        RobotCommand("PING"),
        RobotCommand("STOP"),
        RobotCommand("AUTH", token="a-motion-token_0123456789"),
        RobotCommand("POSITION_MODE"),
        RobotCommand("WAIT", (0.25,)),
        RobotCommand("FORCE_MODE", (5.0, 500.0)),
        RobotCommand("FORCE_TRACK", (5.0, 1.0)),
        RobotCommand("ROTATE", (-0.1, 0.025), "y"),
        RobotCommand("MOVE_LINEAR", (1e-3, 0.0, -2.5, 10.0)),
        RobotCommand("MOVE_TO", (*pose.ravel(), 20.0)),
    ]
    assert {c.verb for c in cases} == set(VERBS)
    for command in cases:
        assert parse_command(command.encode()) == command
    assert format_command("ROTATE", 0.5, 0.05, axis="x") == "ROTATE x 0.5 0.05"
    assert parse_command("  WAIT\t1e-3 \n") == RobotCommand("WAIT", (0.001,))
    assert parse_command_id("CMD_42") == "42"
    assert parse_command_id("ACK_7", "ACK_") == "7"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty command"),
        ("JUMP 1", "unknown command 'JUMP'"),
        ("wait 1", "unknown command 'wait'"),
        ("MOVE_LINEAR 1 2", r"MOVE_LINEAR: expected 4 number\(s\), got 2"),
        ("MOVE_TO 1 0 0 0", r"MOVE_TO: expected 17 number\(s\), got 4"),
        ("ROTATE q 0.1 0.1", "axis must be x, y or z, got 'q'"),
        ("ROTATE", "expected an axis"),
        ("WAIT abc", "'abc' is not a number"),
        ("WAIT nan", "non-finite"),
        ("FORCE_MODE 5 inf", "non-finite"),
        ("FORCE_TRACK 5 0.5", "normal tracking must be 0 or 1"),
        ("STOP now", r"STOP: expected 0 number\(s\), got 1"),
    ],
)
def test_malformed_command_texts_are_named(text: str, message: str) -> None:
    with pytest.raises(CommandSyntaxError, match=message):
        parse_command(text)


@pytest.mark.parametrize("name", ["FOO", "CMD_", "CMD_a-b", "CMD_" + "1" * (MAX_ID_LENGTH + 1)])
def test_malformed_command_ids_are_named(name: str) -> None:
    with pytest.raises(CommandSyntaxError, match="device name"):
        parse_command_id(name)


# ---------------------------------------------------------------------- life cycle
def test_constructors_start_nothing_and_close_joins(world: SimWorld) -> None:
    before = threading.active_count()
    peer = RobotPeer(world.robot, speed=SPEED)
    client = IGTLRobot(HOST, 18945)
    assert threading.active_count() == before
    with pytest.raises(DeviceError, match="not started"):
        client.current_pose()
    with peer, IGTLRobot(HOST, peer.port, token=peer.token) as robot:
        assert robot.connected
        assert threading.active_count() > before
    assert not robot.connected
    eventually(lambda: threading.active_count() == before, what="threads joined")
    client.close()  # never started: harmless
    with pytest.raises(ValueError, match="loopback"):
        RobotPeer(world.robot, host="192.0.2.1")


def test_start_without_a_peer_fails_fast_naming_the_address() -> None:
    port = _closed_tcp_port()
    t0 = time.monotonic()
    robot = IGTLRobot(HOST, port, connect_timeout=3.0)
    with pytest.raises(DeviceError, match=f"127.0.0.1:{port}: cannot connect"):
        robot.start()
    assert time.monotonic() - t0 < 2.0
    assert not robot.connected
    with pytest.raises(DeviceError, match="closed"):
        robot.wait(0.1)


# ---------------------------------------------------------------------- a session
def test_session_script_over_the_network(world: SimWorld, peer: RobotPeer, robot: IGTLRobot):
    assert isinstance(robot, Robot)
    start = robot.current_pose()
    with peer.hold():
        assert np.abs(start[:3, 3] - world.robot.true_pose()[:3, 3]).max() < 5e-4
    robot.drain_poses()

    # position-controlled move, 5 mm along x_base
    target = start.copy()
    target[:3, 3] += [0.005, 0.0, 0.0]
    robot.move_to(target, speed=0.02)
    moved = robot.drain_poses()
    assert np.abs(moved.tcp2base[-1][:3, 3] - target[:3, 3]).max() < 5e-4  # noise ~0.05 mm
    assert robot.now() >= moved.times[-1]

    # compliant contact, fan rotation under force, sweep, hold, back to position control
    robot.enter_force_mode(5.0, stiffness=500.0)
    before = robot.current_pose()
    robot.rotate("x", math.radians(5.0), 0.05)
    assert math.degrees(_angle(before, robot.current_pose())) == pytest.approx(5.0, abs=0.3)
    robot.move_linear(np.array([0.004, 0.0, 0.0]), speed=0.01)
    robot.wait(0.2)
    robot.exit_force_mode()
    t_end = robot.now()

    batch = robot.drain_poses()
    _assert_contiguous(np.concatenate([moved.times, batch.times]))  # nothing lost between
    assert batch.times[-1] >= t_end - PERIOD  # the last motion's poses came before its DONE
    assert batch.tcp2base.shape == (len(batch), 4, 4)
    # the wire carries mm; we are back in m, close to the simulator's ground truth
    with peer.hold():
        truth = world.robot.true_pose()
    assert np.abs(robot.current_pose()[:3, 3] - truth[:3, 3]).max() < 5e-4
    stats = robot.stats
    assert stats.link.rx_lost == 0 and stats.unexpected == 0
    assert stats.poses >= len(moved) + len(batch)
    assert peer.stats.failed == 0 and peer.stats.done == 6 + 1  # the commands and AUTH


def test_force_tracking_over_the_network(world: SimWorld, peer: RobotPeer, robot: IGTLRobot):
    robot.enter_force_tracking(5.0, normal_tracking=True)
    with peer.hold():
        assert world.robot.force_control == "tracking" and world.robot.normal_tracking
        assert world.robot.last_contact.normal_force == pytest.approx(5.0, abs=0.1)
    robot.enter_force_mode(5.0)  # back to the spring of eq. 15, as the alignment uses
    with peer.hold():
        assert world.robot.force_control == "spring" and not world.robot.normal_tracking
    robot.exit_force_mode()
    with peer.hold():
        assert world.robot.force_control == "position"


def test_now_tracks_the_robot_clock_while_idle(peer: RobotPeer, robot: IGTLRobot) -> None:
    t0 = robot.now()
    eventually(lambda: robot.now() > t0 + 0.5, what="robot clock advancing while idle")
    t_ping = robot.ping()
    assert t0 + 0.5 < t_ping <= sim_time(peer)
    poses = robot.drain_poses()
    _assert_contiguous(poses.times)
    assert len(poses) >= 50


def test_wrench_stream_in_force_mode(world: SimWorld, stack: ExitStack) -> None:
    peer = stack.enter_context(RobotPeer(world.robot, speed=SPEED, stream_wrench=True))
    robot = stack.enter_context(IGTLRobot(HOST, peer.port, token=peer.token))
    robot.enter_force_mode(5.0)
    robot.wait(0.3)
    robot.drain_wrenches()
    robot.wait(0.2)
    w = robot.drain_wrenches()
    assert len(w) >= 15
    assert np.all(np.diff(w.times) > 0)
    assert np.mean(-w.wrench[:, 2]) == pytest.approx(5.0, abs=0.5)  # contact pushes along -z_tcp


# ---------------------------------------------------------------------- errors
def test_unreachable_target_raises_the_robots_message(robot: IGTLRobot) -> None:
    far = robot.current_pose()
    far[:3, 3] += [2.0, 0.0, 0.0]
    with pytest.raises(DeviceError, match=r"MOVE_TO \(command \d+\) failed: .*unreachable"):
        robot.move_to(far, speed=0.02)
    with pytest.raises(DeviceError, match=r"MOVE_LINEAR \(command \d+\) failed: .*speed"):
        robot.move_linear([0.001, 0.0, 0.0], speed=1.0)  # above the robot's 0.25 m/s
    robot.wait(0.05)  # still usable


def test_invalid_arguments_are_refused_before_sending(robot: IGTLRobot) -> None:
    sent = robot.stats.link.tx_messages
    with pytest.raises(ValueError, match="tcp2base"):
        robot.move_to(np.eye(4) * 2.0)
    with pytest.raises(ValueError, match="axis"):
        robot.rotate("w", 0.1, 0.05)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="speed"):
        robot.move_linear([0.01, 0.0, 0.0], speed=0.0)
    with pytest.raises(ValueError, match="duration"):
        robot.wait(-1.0)
    with pytest.raises(ValueError, match="force"):
        robot.enter_force_mode(float("nan"))
    assert robot.stats.link.tx_messages == sent


def test_peer_disconnect_mid_motion_raises_and_keeps_the_poses(
    world: SimWorld, peer: RobotPeer, robot: IGTLRobot
) -> None:
    robot.drain_poses()
    errors: list[DeviceError] = []

    def sweep() -> None:
        try:
            robot.move_linear([0.03, 0.0, 0.0], speed=0.002)  # 15 s of robot time
        except DeviceError as exc:
            errors.append(exc)

    worker = threading.Thread(target=sweep)
    worker.start()
    eventually(lambda: peer.busy, what="motion accepted")
    with peer.hold():
        t_cut = world.robot.now() + 0.5
        peer.schedule_disconnect(t_cut)  # the cable is pulled 0.5 s into the motion
    worker.join(10.0)
    assert not worker.is_alive() and len(errors) == 1
    assert re.search(r"connection lost .* during MOVE_LINEAR \(command \d+\)", str(errors[0]))
    kept = robot.drain_poses()
    _assert_contiguous(kept.times)
    assert t_cut - 2 * PERIOD <= kept.times[-1] < t_cut + 0.5
    moved = np.linalg.norm(kept.tcp2base[-1][:3, 3] - kept.tcp2base[0][:3, 3])
    assert 0.0005 < moved < 0.01  # it was moving when the cable was pulled
    with pytest.raises(DeviceError, match="connection lost"):
        robot.drain_poses()
    with pytest.raises(DeviceError, match="connection lost"):
        robot.current_pose()
    # the robot side stopped the motion: the pose is held
    eventually(lambda: not peer.busy, what="motion interrupted")
    assert peer.stats.interrupted == 1
    with peer.hold():
        held, t_held = world.robot.true_pose(), world.robot.now()
    eventually(lambda: sim_time(peer) > t_held + 0.2, what="simulation running on")
    with peer.hold():
        assert np.abs(world.robot.true_pose()[:3, 3] - held[:3, 3]).max() < 1e-5


def test_client_disconnect_mid_motion_stops_the_robot(peer: RobotPeer) -> None:
    with Client(HOST, peer.port, reconnect=False) as raw:
        assert raw.wait_connected(5.0)
        _authenticate(raw, peer)
        raw.send(Message("CMD_1", String("MOVE_LINEAR 30 0 0 1")), 1.0)  # 30 s of robot time
        _replies(raw, 1)
        assert peer.busy
    eventually(lambda: peer.stats.interrupted == 1, what="motion interrupted")
    assert not peer.busy


def test_command_timeout_sends_stop(world: SimWorld, stack: ExitStack) -> None:
    peer = stack.enter_context(RobotPeer(world.robot, speed=1.0))
    robot = stack.enter_context(
        IGTLRobot(HOST, peer.port, timeout_factor=0.0, timeout_margin=0.3, token=peer.token)
    )
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=r"WAIT \(command \d+\): no DONE or ERROR in time; STOP"):
        robot.wait(5.0)
    assert time.monotonic() - t0 < 2.0
    eventually(lambda: peer.stats.interrupted == 1, what="WAIT stopped on the robot side")
    robot.wait(0.05)  # the late ERROR of the WAIT was discarded; the link is fine
    assert robot.stats.link.rx_lost == 0


def test_stop_from_another_thread_interrupts_a_motion(peer: RobotPeer, robot: IGTLRobot):
    errors: list[DeviceError] = []

    def sweep() -> None:
        try:
            robot.move_linear([0.03, 0.0, 0.0], speed=0.001)  # 30 s of robot time
        except DeviceError as exc:
            errors.append(exc)

    worker = threading.Thread(target=sweep)
    worker.start()
    eventually(lambda: peer.busy, what="motion running")
    robot.stop()
    worker.join(5.0)
    assert not worker.is_alive()
    assert len(errors) == 1
    assert "MOVE_LINEAR" in str(errors[0]) and "stopped by STOP" in str(errors[0])
    robot.wait(0.05)


# ---------------------------------------------------------------------- raw protocol
def _replies(raw: Client, count: int, timeout: float = 5.0) -> list[tuple[str, str]]:
    """The next ``count`` STRING messages (poses skipped)."""
    out: list[tuple[str, str]] = []
    deadline = time.monotonic() + timeout
    while len(out) < count:
        rec = raw.receive(max(0.0, deadline - time.monotonic()))
        if isinstance(rec.content, String):
            out.append((rec.device_name, rec.content.text))
    return out


def _authenticate(raw: Client, peer: RobotPeer) -> None:
    raw.send(Message("CMD_0", String(f"AUTH {peer.token}")), 1.0)
    assert [n for n, _ in _replies(raw, 2)] == ["ACK_0", "DONE_0"]


def test_malformed_commands_are_answered_with_error(peer: RobotPeer) -> None:
    with Client(HOST, peer.port, reconnect=False) as raw:
        assert raw.wait_connected(5.0)
        _authenticate(raw, peer)

        def ask(name: str, text: str, count: int = 1) -> list[tuple[str, str]]:
            raw.send(Message(name, String(text)), 1.0)
            return _replies(raw, count)

        ((name, text),) = ask("CMD_1", "JUMP 1")
        assert name == "ERROR_1" and "unknown command 'JUMP'" in text
        ((name, text),) = ask("CMD_2", "MOVE_LINEAR 1 2")
        assert name == "ERROR_2" and "expected 4 number(s), got 2" in text
        ((name, text),) = ask("CMD_3", "ROTATE q 0.1 0.1")
        assert name == "ERROR_3" and "axis" in text
        ((name, text),) = ask("CMD_4", "WAIT nan")
        assert name == "ERROR_4" and "non-finite" in text
        ((name, text),) = ask("FOO", "PING")
        assert name == "ERROR" and "'FOO'" in text
        ((name, text),) = ask("CMD_a-b", "PING")
        assert name == "ERROR" and "letters or digits" in text
        raw.send(Message("CMD_5", Transform(np.eye(4))), 1.0)
        ((name, text),) = _replies(raw, 1)
        assert name == "ERROR_5" and "expected a STRING command, got TRANSFORM" in text
        # well formed, but the simulator refuses it: ACK, then ERROR with its reason
        (ack, (name, text)) = ask("CMD_6", "MOVE_LINEAR 1 0 0 1000", 2)
        assert ack[0] == "ACK_6" and name == "ERROR_6" and "speed" in text
        (ack, (name, text)) = ask("CMD_7", "PING", 2)
        assert ack[0] == "ACK_7" and name == "DONE_7" and text.startswith("PING ")
        # one motion at a time; STOP ends it
        ((name, _),) = ask("CMD_8", "WAIT 600")  # 30 s of wall time at 20x
        assert name == "ACK_8"
        ((name, text),) = ask("CMD_9", "WAIT 1")
        assert name == "ERROR_9" and "busy: WAIT (command 8) is running" in text
        replies = ask("CMD_10", "STOP", 3)
        assert [n for n, _ in replies] == ["ACK_10", "ERROR_8", "DONE_10"]
        assert "stopped by STOP (command 10)" in replies[1][1]
    assert peer.stats.refused == 8
