"""The robot bridge over OpenIGTLink: :class:`IGTLRobot`, a :class:`~usacq.devices.base.Robot`.

The protocol is specified in ``docs/protocol.md``; in short:

* The robot side is an OpenIGTLink **server** (port :data:`DEFAULT_ROBOT_PORT`,
  18945; 18944 stays Slicer's).  It streams its TCP pose as TRANSFORM
  :data:`POSE_DEVICE` (``TCPToBase``, translation in mm) at ~100 Hz, each stamped
  with the **robot clock** in the header timestamp, and optionally its estimate of
  the external wrench as SENSOR :data:`WRENCH_DEVICE` (``TCPWrench``, 6 values, N
  and N m, in {tcp} about the TCP).
* Commands are STRING messages named ``CMD_<id>`` whose text follows the grammar of
  :func:`usacq.igtl.bridge.parse_command`, the protocol module both ends import
  (``MOVE_TO``, ``MOVE_LINEAR``, ``ROTATE``, ``FORCE_MODE``,
  ``FORCE_TRACK``, ``POSITION_MODE``, ``WAIT``, ``STOP``, ``PING``); lengths are mm on
  the wire.
* Each command is answered by STRING replies: ``ACK_<id>`` when accepted, then
  exactly one of ``DONE_<id>`` or ``ERROR_<id>``; or ``ERROR_<id>`` alone when
  refused (malformed, or another command is running).  Every pose up to the end of
  a command is sent before its ``DONE``.

:class:`IGTLRobot` keeps every pose in arrival order for :meth:`~IGTLRobot.drain_poses`
(the transport is lossless and counts any loss, see :attr:`IGTLRobot.stats`), blocks
in each motion until ``DONE`` / ``ERROR`` with a timeout derived from the motion,
and raises :class:`~usacq.devices.base.DeviceError` naming the command on an error,
a timeout or a lost connection.  Nothing starts in the constructor:
:meth:`IGTLRobot.start` connects and starts one receive thread (plus the
transport's), :meth:`IGTLRobot.close` stops them.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.devices.base import DeviceError, PoseBatch, WrenchBatch
from usacq.geometry import as_transform, as_vector3, transform_from_mm, transform_to_mm
from usacq.igtl import (
    Client,
    ConnectionClosedError,
    LinkStats,
    Message,
    ReceivedMessage,
    SendTimeoutError,
    Sensor,
    String,
    Transform,
)
from usacq.igtl.bridge import (
    AUTH_VERB,
    COMMAND_PREFIX,
    DEFAULT_ROBOT_PORT,
    ERROR_DEVICE,
    HEARTBEAT_DEVICE,
    MAX_HEARTBEAT,
    POSE_DEVICE,
    WRENCH_DEVICE,
    RobotCommand,
)
from usacq.security import token_from_environment, validate_token

__all__ = ["DEFAULT_ROBOT_PORT", "IGTLRobot", "IGTLRobotStats"]

logger = logging.getLogger(__name__)

_AXES = ("x", "y", "z")
_M_TO_MM = 1000.0


@dataclass(frozen=True)
class IGTLRobotStats:
    """Counters of an :class:`IGTLRobot` (a snapshot).

    Attributes
    ----------
    poses : int
        TRANSFORM ``TCPToBase`` messages received (all kept for ``drain_poses``).
    wrenches : int
        SENSOR ``TCPWrench`` messages received.
    replies : int
        ACK / DONE / ERROR replies received.
    unexpected : int
        Other messages (other device names or types), logged and ignored.
    link : LinkStats
        The transport's counters: ``link.rx_lost`` counts messages lost on the way in
        (CRC or decode errors; zero under the lossless policy used here).
    """

    poses: int
    wrenches: int
    replies: int
    unexpected: int
    link: LinkStats


def _mm_to_m(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    return transform_from_mm(matrix)


def _rotation_angle(rot: NDArray[np.float64]) -> float:
    return math.acos(max(-1.0, min(1.0, 0.5 * (float(np.trace(rot)) - 1.0))))


def _positive(value: float, name: str, unit: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: expected a finite value > 0 {unit}, got {value!r}")
    return v


class IGTLRobot:
    """A robot behind the OpenIGTLink bridge of ``docs/protocol.md``; implements ``Robot``.

    Parameters
    ----------
    host : str
        Address of the robot side (a Sunrise or ROS bridge, or the simulator's
        :class:`~usacq.sim.robot_peer.RobotPeer`).
    port : int
        18945 by default.
    connect_timeout : float, s
        :meth:`start` waits this long for the connection and then for the first pose.
    ack_timeout : float, s
        Longest wait for ``ACK`` (or a refusing ``ERROR``) after sending a command;
        also the wait for ``DONE`` of commands that take no time (STOP, PING,
        POSITION_MODE) beyond ``timeout_margin``.
    timeout_factor : float
    timeout_margin : float, s
        After ``ACK`` a command must finish within
        ``timeout_factor * nominal + timeout_margin`` s, ``nominal`` being its duration
        at the commanded speeds (see :meth:`nominal_duration`).  On timeout the client
        sends STOP and raises.
    force_mode_time : float, s
        Nominal duration of FORCE_MODE (approach and settling; the robot bounds both).
    angular_speed : float, rad/s
        Rotation speed the robot uses for the orientation part of MOVE_TO (the
        simulator and its default: 0.5 rad/s), for the nominal duration only.
    receive_queue_size : int
        Transport receive queue (lossless: a full queue back-pressures the robot side).
    token : str, optional
        The motion token (:mod:`usacq.security`), presented with ``AUTH`` right after
        connecting; default ``USACQ_TOKEN`` from the environment; without one no AUTH
        is sent and a robot side that requires it refuses every motion.
    heartbeat : float or None, s
        Announce this timeout with a STRING ``HEARTBEAT`` (``docs/protocol.md``) and
        send one every fifth of it from a thread of its own: a robot side stops on its
        own when this host falls silent longer (a hung process, a pulled cable that TCP
        does not notice).  ``None`` sends none.

    Notes
    -----
    ``now()`` is the robot clock of the latest pose (or reply) received: it lags the
    robot's own clock by the network latency plus at most one pose period (10 ms).
    Poses are kept until drained, about 130 bytes each (47 MB per undrained hour at
    100 Hz).  The connection is not re-established: after a disconnect every call
    raises :class:`DeviceError` (``drain_poses`` first returns what had arrived);
    create a new ``IGTLRobot`` to reconnect.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_ROBOT_PORT,
        *,
        connect_timeout: float = 5.0,
        ack_timeout: float = 2.0,
        timeout_factor: float = 2.0,
        timeout_margin: float = 5.0,
        force_mode_time: float = 6.0,
        angular_speed: float = 0.5,
        receive_queue_size: int = 1024,
        token: str | None = None,
        heartbeat: float | None = 1.0,
    ) -> None:
        if not isinstance(port, int) or isinstance(port, bool) or not 0 < port < 65536:
            raise ValueError(f"port: expected an integer in 1..65535, got {port!r}")
        self._token = token_from_environment() if token is None else validate_token(token)
        if heartbeat is not None and not (
            isinstance(heartbeat, int | float) and 0 < heartbeat <= MAX_HEARTBEAT
        ):
            raise ValueError(
                f"heartbeat: expected 0 < timeout <= {MAX_HEARTBEAT:g} s or None, got {heartbeat!r}"
            )
        self.heartbeat = None if heartbeat is None else float(heartbeat)
        self._beats = threading.Event()  # set: stop beating
        self._beat_thread: threading.Thread | None = None
        for name, value in (
            ("connect_timeout", connect_timeout),
            ("ack_timeout", ack_timeout),
            ("force_mode_time", force_mode_time),
            ("angular_speed", angular_speed),
        ):
            _positive(value, name, "")
        for name, value in (("timeout_factor", timeout_factor), ("timeout_margin", timeout_margin)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value!r}")
        self.host = host
        self.port = port
        self.connect_timeout = float(connect_timeout)
        self.ack_timeout = float(ack_timeout)
        self.timeout_factor = float(timeout_factor)
        self.timeout_margin = float(timeout_margin)
        self.force_mode_time = float(force_mode_time)
        self.angular_speed = float(angular_speed)
        self._client = Client(
            host,
            port,
            reconnect=False,
            connect_timeout=self.connect_timeout,
            receive_queue_size=receive_queue_size,
        )
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._command_lock = threading.Lock()  # one motion at a time (STOP bypasses it)
        self._ids = itertools.count(1)
        self._thread: threading.Thread | None = None
        self._started = False
        self._closing = False
        self._lost: str | None = None  # why the connection ended (None while alive)
        # Under _lock:
        self._pose_times: list[float] = []
        self._poses: list[NDArray[np.float64]] = []
        self._wrench_times: list[float] = []
        self._wrenches: list[NDArray[np.float64]] = []
        self._latest: NDArray[np.float64] | None = None
        self._latest_time = -math.inf
        self._latest_pose_time = -math.inf
        self._acked: set[str] = set()
        self._final: dict[str, tuple[str, str]] = {}  # id -> ("DONE" | "ERROR", text)
        self._abandoned: set[str] = set()
        self._faults: list[str] = []
        self._counts = {"poses": 0, "wrenches": 0, "replies": 0, "unexpected": 0}

    # ------------------------------------------------------------------ life cycle
    @property
    def address(self) -> str:
        """``host:port`` of the robot side (for messages)."""
        return f"{self.host}:{self.port}"

    def start(self) -> IGTLRobot:
        """Connect, start the receive thread and wait for the first pose.

        Raises
        ------
        DeviceError
            If no connection or no pose comes within ``connect_timeout`` (the robot is
            closed again).
        """
        if self._started:
            raise DeviceError(f"IGTL robot {self.address}: already started")
        self._started = True
        self._client.start()
        deadline = time.monotonic() + self.connect_timeout
        while not self._client.wait_connected(0.02):
            error = self._client.stats().last_error
            if time.monotonic() > deadline or (error or "").startswith("connect to"):
                self.close()
                raise DeviceError(
                    f"IGTL robot {self.address}: cannot connect within "
                    f"{self.connect_timeout:.3g} s ({error or 'no answer'})"
                )
        self._thread = threading.Thread(
            target=self._receive_loop, name=f"igtl-robot-{self.address}", daemon=True
        )
        self._thread.start()
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._latest is not None or self._lost is not None,
                max(0.0, deadline - time.monotonic()),
            )
            lost = self._lost
        if not ok or lost is not None:
            self.close()
            what = lost or f"no {POSE_DEVICE} pose within {self.connect_timeout:.3g} s"
            raise DeviceError(f"IGTL robot {self.address}: {what}")
        if self._token is not None:
            try:
                self.execute(RobotCommand(AUTH_VERB, token=self._token))
            except DeviceError:
                self.close()
                raise
        if self.heartbeat is not None:
            self._beat_thread = threading.Thread(
                target=self._beat, name=f"igtl-robot-heartbeat-{self.address}", daemon=True
            )
            self._beat_thread.start()
        return self

    def _beat(self) -> None:
        """Send ``HEARTBEAT <timeout>`` every fifth of the timeout until closed."""
        assert self.heartbeat is not None
        beat = Message(HEARTBEAT_DEVICE, String(repr(self.heartbeat)))
        while not self._beats.wait(self.heartbeat / 5.0):
            try:
                self._client.send(beat, self.heartbeat)
            except (ConnectionError, SendTimeoutError):
                if self._lost is not None or self._closing:
                    return

    def close(self) -> None:
        """Disconnect and join the receive thread; idempotent.

        Poses already received stay available to :meth:`drain_poses`.  A motion still
        running on the robot side is stopped by the robot when the connection closes.
        """
        self._closing = True
        self._beats.set()
        self._client.close(1.0)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        with self._cond:
            if self._lost is None:
                self._lost = "closed"
            self._cond.notify_all()

    def __enter__(self) -> IGTLRobot:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while the connection is up."""
        return self._started and self._lost is None

    @property
    def stats(self) -> IGTLRobotStats:
        """Counters since :meth:`start`."""
        with self._lock:
            counts = dict(self._counts)
        return IGTLRobotStats(**counts, link=self._client.stats())

    # ------------------------------------------------------------------ receiving
    def _receive_loop(self) -> None:
        reason = "closed"
        try:
            while True:
                try:
                    record = self._client.receive(None)
                except ConnectionClosedError as exc:
                    reason = str(exc)
                    break
                self._handle(record)
        except Exception as exc:  # a bug here must end the link loudly
            logger.exception("IGTL robot %s: receive loop failed", self.address)
            reason = f"receive loop failed: {exc!r}"
            self._client.close(0.0)  # nobody reads any more: end the link (the robot stops)
        with self._cond:
            if self._lost is None:
                self._lost = "closed" if self._closing else f"connection lost ({reason})"
            self._cond.notify_all()

    def _handle(self, rec: ReceivedMessage) -> None:
        content = rec.content
        name = rec.device_name
        with self._cond:
            if isinstance(content, Transform) and name == POSE_DEVICE:
                pose = _mm_to_m(content.matrix)
                self._pose_times.append(rec.timestamp)
                self._poses.append(pose)
                self._latest = pose
                self._latest_pose_time = rec.timestamp
                self._latest_time = max(self._latest_time, rec.timestamp)
                self._counts["poses"] += 1
                if self._counts["poses"] == 1:
                    self._cond.notify_all()
                return
            if isinstance(content, Sensor) and name == WRENCH_DEVICE:
                try:
                    wrench = content.as_wrench()
                except ValueError as exc:
                    self._counts["unexpected"] += 1
                    logger.warning("IGTL robot %s: bad %s: %s", self.address, name, exc)
                    return
                self._wrench_times.append(rec.timestamp)
                self._wrenches.append(wrench)
                self._counts["wrenches"] += 1
                return
            if isinstance(content, String):
                if self._reply(name, content.text, rec.timestamp):
                    self._counts["replies"] += 1
                    self._cond.notify_all()
                    return
            self._counts["unexpected"] += 1
        logger.warning("IGTL robot %s: ignored %s %r", self.address, rec.type, name)

    def _reply(self, name: str, text: str, timestamp: float) -> bool:
        """Record a reply (under _lock); False if ``name`` is no reply."""
        if name == ERROR_DEVICE:
            logger.error("IGTL robot %s reports: %s", self.address, text)
            self._faults.append(text)
            return True
        kind, _, cid = name.partition("_")
        if kind not in ("ACK", "DONE", "ERROR") or not cid:
            return False
        self._latest_time = max(self._latest_time, timestamp)
        if cid in self._abandoned:
            if kind != "ACK":
                self._abandoned.discard(cid)
            logger.info("IGTL robot %s: late %s_%s: %s", self.address, kind, cid, text)
        elif kind == "ACK":
            self._acked.add(cid)
        else:
            self._final[cid] = (kind, text)
        return True

    # ------------------------------------------------------------------ commands
    def nominal_duration(self, command: RobotCommand) -> float:
        """Duration of ``command`` at its commanded speeds, s (no acceleration phases)."""
        n = command.numbers
        if command.verb == "WAIT":
            return n[0]
        if command.verb in ("FORCE_MODE", "FORCE_TRACK"):
            return self.force_mode_time
        if command.verb == "ROTATE":
            return abs(n[0]) / n[1]
        if command.verb == "MOVE_LINEAR":
            return math.hypot(n[0], n[1], n[2]) / n[3]
        if command.verb == "MOVE_TO":
            target = np.array(n[:16]).reshape(4, 4)
            with self._lock:
                here = None if self._latest is None else self._latest.copy()
            if here is None:
                return 0.0
            distance = float(np.linalg.norm(target[:3, 3] - here[:3, 3] * _M_TO_MM))
            angle = _rotation_angle(target[:3, :3] @ here[:3, :3].T)
            return distance / n[16] + angle / self.angular_speed
        return 0.0

    def execute(self, command: RobotCommand) -> str:
        """Send ``command``, block until it is done; return the ``DONE`` text.

        Raises
        ------
        DeviceError
            The robot refused it or reported an error (its message is quoted), no
            reply came in time (STOP is then sent), or the connection was lost.
        """
        if command.verb == "STOP":
            return self._transact(command)
        with self._command_lock:
            return self._transact(command)

    def _transact(self, command: RobotCommand) -> str:
        self._check_alive()
        with self._lock:
            faults, self._faults = self._faults, []
        if faults:
            raise DeviceError(f"IGTL robot {self.address} reported: {'; '.join(faults)}")
        cid = str(next(self._ids))
        what = f"{command.verb} (command {cid})"
        try:
            self._client.send(
                Message(f"{COMMAND_PREFIX}{cid}", String(command.encode())), self.ack_timeout
            )
        except (ConnectionError, SendTimeoutError) as exc:
            raise DeviceError(f"IGTL robot {self.address}: cannot send {what}: {exc}") from exc
        deadline = time.monotonic() + self.ack_timeout
        kind, text = self._await(cid, what, deadline, "ACK", command.verb != "STOP")
        if kind == "ERROR":
            raise DeviceError(f"IGTL robot {self.address} refused {what}: {text}")
        nominal = self.nominal_duration(command)
        limit = self.timeout_factor * nominal + self.timeout_margin
        if nominal == 0.0:
            limit += self.ack_timeout
        kind, text = self._await(
            cid, what, time.monotonic() + limit, "DONE", command.verb != "STOP"
        )
        if kind == "ERROR":
            raise DeviceError(f"IGTL robot {self.address}: {what} failed: {text}")
        return text

    def _await(
        self, cid: str, what: str, deadline: float, stage: str, stop_on_timeout: bool
    ) -> tuple[str, str]:
        """Wait for the ACK (``stage="ACK"``) or the final reply of ``cid``."""
        with self._cond:
            while True:
                if cid in self._final:
                    if stage == "DONE" or cid not in self._acked:
                        self._acked.discard(cid)
                        return self._final.pop(cid)
                if stage == "ACK" and cid in self._acked:
                    return "ACK", ""
                if self._lost is not None:
                    raise DeviceError(f"IGTL robot {self.address}: {self._lost} during {what}")
                left = deadline - time.monotonic()
                if left <= 0:
                    self._acked.discard(cid)
                    self._abandoned.add(cid)
                    break
                self._cond.wait(left)
        note = ""
        if stop_on_timeout:
            note = "; STOP sent" if self._stop_quietly() else "; STOP failed"
        waited = "ACK" if stage == "ACK" else "DONE or ERROR"
        raise DeviceError(f"IGTL robot {self.address}: {what}: no {waited} in time{note}")

    def _stop_quietly(self) -> bool:
        try:
            self._transact(RobotCommand("STOP"))
            return True
        except DeviceError as exc:
            logger.error("IGTL robot %s: STOP after a timeout failed: %s", self.address, exc)
            return False

    def _check_alive(self) -> None:
        if not self._started:
            raise DeviceError(f"IGTL robot {self.address}: not started")
        lost = self._lost
        if lost is not None:
            raise DeviceError(f"IGTL robot {self.address}: {lost}")

    def ping(self) -> float:
        """Round trip PING; returns the robot time in the ``DONE`` reply, s."""
        text = self.execute(RobotCommand("PING"))
        try:
            return float(text.split()[-1])
        except (IndexError, ValueError):
            return self.now()

    # ------------------------------------------------------------------ Robot protocol
    def current_pose(self) -> NDArray[np.float64]:
        """Latest measured ``tcp2base``, (4, 4), m (float32 on the wire: ~0.1 um)."""
        self._check_alive()
        with self._lock:
            assert self._latest is not None  # start() waited for it
            return self._latest.copy()

    def latest_pose(self) -> tuple[float, NDArray[np.float64]]:
        """The latest pose received without draining it: (robot time s, ``tcp2base``)."""
        self._check_alive()
        with self._lock:
            assert self._latest is not None  # start() waited for it
            return self._latest_pose_time, self._latest.copy()

    def drain_poses(self) -> PoseBatch:
        """Every pose received since the previous call, oldest first, robot clock.

        Raises
        ------
        DeviceError
            When nothing is left and the connection is lost (or not started).
        """
        with self._lock:
            times, poses = self._pose_times, self._poses
            self._pose_times, self._poses = [], []
        if not times:
            self._check_alive()
            return PoseBatch(np.zeros(0), np.zeros((0, 4, 4)))
        return PoseBatch(np.array(times), np.stack(poses))

    def drain_wrenches(self) -> WrenchBatch:
        """Every ``TCPWrench`` received since the previous call (robot clock; empty
        when the robot side does not stream it)."""
        with self._lock:
            times, wrenches = self._wrench_times, self._wrenches
            self._wrench_times, self._wrenches = [], []
        if not times:
            return WrenchBatch(np.zeros(0), np.zeros((0, 6)))
        return WrenchBatch(np.array(times), np.stack(wrenches))

    def now(self) -> float:
        """Robot clock of the latest pose or reply received, s."""
        self._check_alive()
        with self._lock:
            return self._latest_time

    def move_to(self, tcp2base: ArrayLike, speed: float = 0.02) -> None:
        """Cartesian move to ``tcp2base`` ((4, 4), m) at ``speed`` m/s. Blocks."""
        target = as_transform(tcp2base, "tcp2base")
        v = _positive(speed, "speed", "m/s")
        mm = transform_to_mm(target)
        self.execute(RobotCommand("MOVE_TO", (*mm.ravel(), v * _M_TO_MM)))

    def enter_force_mode(self, force: float, stiffness: float = 500.0) -> None:
        """Compliant control along ``z_tcp`` holding ``force`` N; blocks until settled."""
        f = _positive(force, "force", "N")
        k = float(stiffness)
        if not (math.isfinite(k) and k >= 0):
            raise ValueError(f"stiffness: expected a finite value >= 0 N/m, got {stiffness!r}")
        self.execute(RobotCommand("FORCE_MODE", (f, k)))

    def enter_force_tracking(self, force: float, normal_tracking: bool = False) -> None:
        """Force tracking along ``z_tcp`` holding ``force`` N (``FORCE_TRACK``), optionally
        with normal tracking; blocks until settled."""
        f = _positive(force, "force", "N")
        if not isinstance(normal_tracking, bool):
            raise ValueError(f"normal_tracking: expected a bool, got {normal_tracking!r}")
        self.execute(RobotCommand("FORCE_TRACK", (f, 1.0 if normal_tracking else 0.0)))

    def exit_force_mode(self) -> None:
        """Back to position control at the current pose."""
        self.execute(RobotCommand("POSITION_MODE"))

    def rotate(self, axis: Literal["x", "y", "z"], angle: float, angular_velocity: float) -> None:
        """Fan rotation by ``angle`` rad about TCP axis ``axis`` at ``angular_velocity``
        rad/s. Blocks."""
        if axis not in _AXES:
            raise ValueError(f"axis: expected 'x', 'y' or 'z', got {axis!r}")
        a = float(angle)
        if not math.isfinite(a):
            raise ValueError(f"angle: expected a finite angle in rad, got {angle!r}")
        w = _positive(angular_velocity, "angular_velocity", "rad/s")
        self.execute(RobotCommand("ROTATE", (a, w), axis))

    def move_linear(self, displacement_tcp: ArrayLike, speed: float) -> None:
        """Straight-line move by ``displacement_tcp`` ((3,), m, TCP frame at the start)
        at ``speed`` m/s. Blocks."""
        d = as_vector3(displacement_tcp, "displacement_tcp") * _M_TO_MM
        v = _positive(speed, "speed", "m/s")
        self.execute(RobotCommand("MOVE_LINEAR", (*d, v * _M_TO_MM)))

    def wait(self, duration: float) -> None:
        """Hold the current command for ``duration`` s of robot time (streams keep flowing)."""
        d = float(duration)
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"duration: expected a finite value >= 0 s, got {duration!r}")
        self.execute(RobotCommand("WAIT", (d,)))

    def stop(self) -> None:
        """Stop all motion now (from any thread: a blocked motion then raises)."""
        self.execute(RobotCommand("STOP"))
