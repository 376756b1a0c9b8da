"""The simulated robot on the network: :class:`RobotPeer` serves a SimRobot over the bridge
protocol of ``docs/protocol.md`` (what :class:`usacq.devices.igtl_robot.IGTLRobot`, or
any OpenIGTLink client speaking it, connects to).

* **Paced to the wall clock.**  One simulation thread owns the robot.  It runs the
  SimRobot's blocking calls (commands) and, between commands, holds the current
  command (``wait`` in small steps), so simulated time always flows, and after
  every servo step it sleeps until ``wall = start + robot_time / speed``
  (``realtime=True``; ``speed`` > 1 runs faster, for tests).  A simulation that
  falls behind catches up (it runs unpaced until it is on time again), so the robot
  clock stays on the wall clock as a real robot's does and a sensor-clock offset
  estimated once at connect stays valid; only a stall beyond ``max_lag`` (2 s)
  re-anchors instead of bursting (counted in ``late``). Re-anchoring at every 0.1 s
  lag, as before, let the robot clock drift on a loaded host until the Net F/T
  samples no longer overlapped the poses.  While it sleeps between two steps the
  thread lets go of the world, so :meth:`RobotPeer.hold` gets in at once.
* **Streams** every pose report of the SimRobot (100 Hz) as TRANSFORM ``TCPToBase``
  (mm) stamped with the robot clock, and with ``stream_wrench`` the true contact
  wrench ({tcp} about the TCP) as SENSOR ``TCPWrench`` once per pose period; to
  every connected client, while commands run and in between.  With
  ``stream_delay`` > 0 what the simulation thread sends (poses, and the DONE /
  ERROR replies and scheduled disconnects after them, in order) is handed to a
  sender thread that puts each on the wire ``stream_delay`` after the wall-clock
  instant of its robot time: a servo step made up to that much late (a busy host)
  does not show as a gap in the stream; the receive thread's answers (ACK, PING,
  refusals) go out at once.
* **Commands** (STRING ``CMD_<id>``) are parsed by a receive thread: malformed ones,
  and motions arriving while another runs, are answered ``ERROR_<id>`` at once;
  PING is answered there; others are acknowledged (``ACK_<id>``) and handed to the
  simulation thread, which replies ``DONE_<id>`` after flushing the poses up to the
  end, or ``ERROR_<id> <VERB>: <message>`` when the SimRobot raises
  (:class:`~usacq.devices.base.DeviceError`: unreachable, force limit, no contact;
  or ``ValueError``: a speed above its limit).  STOP interrupts the running command,
  or cancels one accepted before it and not started yet (its ERROR says so), the
  robot holds its pose with force mode off, then STOP is DONE.  When the client of
  the running command disconnects, the command is interrupted the same way; when
  the last client leaves, force mode is left.
* **Heartbeat** (``docs/protocol.md``): a client that sent STRING ``HEARTBEAT <timeout>``
  and then stays silent longer than its timeout has its running command interrupted
  (or, idle in force mode, the robot stopped): the robot side stops on its own when
  the host falls silent.
* **Fault injection** for tests: :meth:`RobotPeer.disconnect_clients` and
  :meth:`RobotPeer.schedule_disconnect` (a cable pulled at a given robot time).

Stepping hook: the SimRobot has no public per-step callback yet, so :meth:`start`
wraps the robot instance's ``_step`` (restored by :meth:`close`); a hook
``SimRobot.step_callback`` would replace this.  While served, the robot belongs to
the simulation thread: what must follow every step (the served F/T samples, the
image frames due) runs in that thread through :meth:`RobotPeer.add_step_listener`
(quick work only); other threads reading the same world (ground truth) do it inside
``with peer.hold():``, which pauses the simulation between two servo steps.

* **Who may move it** (``docs/safety.md``, "Threat model / network"): only clients
  from ``allowed_peers`` (loopback by default) are served, others are refused at
  connect; motion commands are carried out only on a connection that presented the
  motion token (``AUTH <token>``, :mod:`usacq.security`): without it they are answered
  ``ERROR_<id> ... not authorised``; a wrong token closes the connection; a
  connection that has not authenticated within ``auth_timeout`` is closed, so
  silent connections cannot hold the slots.  PING and STOP need no token.  The token
  is :attr:`RobotPeer.token` (given, else ``USACQ_TOKEN``, else random); it is never
  logged.

Nothing starts in the constructor; :meth:`RobotPeer.start` binds (loopback only
unless ``allow_remote``) and starts the threads, :meth:`RobotPeer.close` joins them.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from usacq.devices.base import DeviceError
from usacq.igtl import (
    ConnectionClosedError,
    Message,
    ReceivedMessage,
    SendTimeoutError,
    Sensor,
    Server,
    String,
    Transform,
)
from usacq.igtl.bridge import (
    ACK_PREFIX,
    AUTH_VERB,
    DONE_PREFIX,
    ERROR_DEVICE,
    ERROR_PREFIX,
    HEARTBEAT_DEVICE,
    MAX_HEARTBEAT,
    OPEN_VERBS,
    POSE_DEVICE,
    WRENCH_DEVICE,
    CommandSyntaxError,
    RobotCommand,
    parse_command,
    parse_command_id,
)
from usacq.igtl.transport import is_loopback
from usacq.security import MotionToken
from usacq.sim.robot import SimRobot

__all__ = ["RobotPeer", "RobotPeerStats"]

logger = logging.getLogger(__name__)

Peer = tuple[str, int]
Axis = Literal["x", "y", "z"]
_MM = 1000.0


class _Interrupted(Exception):
    """Internal: raised from the step hook to end the running SimRobot call."""


@dataclass(frozen=True)
class _Job:
    cid: str
    command: RobotCommand
    peer: Peer


@dataclass(frozen=True)
class RobotPeerStats:
    """What the peer has done since :meth:`RobotPeer.start`.

    Attributes
    ----------
    accepted : int
        Commands acknowledged (PING and STOP included).
    refused : int
        Commands answered ERROR without ACK (malformed, busy, not STRING).
    done, failed : int
        Accepted commands that ended DONE / ERROR (interrupted ones included in failed).
    interrupted : int
        Commands ended by STOP, a disconnect or closing.
    poses_sent : int
        Pose reports queued for at least one client (once each, whatever the number
        of clients; reports made while nobody is connected are not counted).
    send_failures : int
        Messages that could not be queued for a client (gone, or its queue stayed full).
    late : int
        Times the simulation fell more than ``max_lag`` behind the wall clock.
    unauthorised : int
        Motion commands refused because their connection had not presented the token.
    auth_failures : int
        AUTH commands with a wrong token (each closes its connection).
    auth_timeouts : int
        Connections closed for not authenticating within ``auth_timeout``.
    heartbeats_lost : int
        Times a client that sent a heartbeat fell silent beyond its timeout (the robot
        stopped on its own).
    """

    accepted: int = 0
    refused: int = 0
    done: int = 0
    failed: int = 0
    interrupted: int = 0
    poses_sent: int = 0
    send_failures: int = 0
    late: int = 0
    unauthorised: int = 0
    auth_failures: int = 0
    auth_timeouts: int = 0
    heartbeats_lost: int = 0


class RobotPeer:
    """Serves a :class:`~usacq.sim.robot.SimRobot` over the robot bridge protocol.

    Parameters
    ----------
    robot : SimRobot
        ``world.robot``; owned by the peer's simulation thread while it runs.
    host : str
        Address to listen on (loopback unless ``allow_remote``).
    port : int
        0 picks a free port (read :attr:`port` after :meth:`start`); the bridge's
        default is 18945.
    realtime : bool
        Pace simulated time to the wall clock; False runs as fast as it can.
    speed : float
        Simulated seconds per wall second when ``realtime``.
    stream_wrench : bool
        Also stream the contact wrench as SENSOR ``TCPWrench``.
    max_lag : float, s (wall)
        Falling further behind re-anchors the pacing.
    stream_delay : float, s
        Send the poses (and the replies after them) this long after their robot
        time's wall-clock instant (``realtime`` only); 0 sends them as they are made.
    send_timeout : float, s
        Longest wait for room in a client's send queue.
    allow_remote : bool
        Permit a non-loopback ``host`` (then ``allowed_peers`` must name the hosts).
    token : str, optional
        The motion token; default ``USACQ_TOKEN`` from the environment, else a fresh
        random one (read it from :attr:`token`, print it for the operator).
    allowed_peers : collection of str, optional
        Addresses served; default loopback only (127.0.0.1, ::1).
    auth_timeout : float or None, s
        A connection that has not presented the token within this long is closed;
        None lets unauthenticated watchers (poses only) stay.
    max_clients : int
    """

    def __init__(
        self,
        robot: SimRobot,
        host: str = "127.0.0.1",
        port: int = 0,
        realtime: bool = True,
        speed: float = 1.0,
        *,
        stream_wrench: bool = False,
        max_lag: float = 2.0,
        send_timeout: float = 2.0,
        stream_delay: float = 0.0,
        allow_remote: bool = False,
        token: str | None = None,
        allowed_peers: Collection[str] | None = None,
        auth_timeout: float | None = 10.0,
        max_clients: int = 8,
    ) -> None:
        if not allow_remote and not is_loopback(host):
            raise ValueError(
                f"host: {host!r} is not a loopback address (pass allow_remote=True to serve it)"
            )
        if allowed_peers is None:
            if not is_loopback(host):
                raise ValueError(
                    f"allowed_peers: serving {host!r} needs the addresses of the hosts that "
                    "may command the robot"
                )
            allowed_peers = ("127.0.0.1", "::1")
        if isinstance(allowed_peers, str) or not allowed_peers:
            raise ValueError(f"allowed_peers: expected addresses, got {allowed_peers!r}")
        if auth_timeout is not None and not (
            isinstance(auth_timeout, int | float) and auth_timeout > 0
        ):
            raise ValueError(f"auth_timeout: expected seconds > 0 or None, got {auth_timeout!r}")
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port < 65536:
            raise ValueError(f"port: expected an integer in 0..65535, got {port!r}")
        for name, value in (("speed", speed), ("max_lag", max_lag), ("send_timeout", send_timeout)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")
        if not (isinstance(stream_delay, int | float) and 0 <= stream_delay < 1):
            raise ValueError(f"stream_delay: expected 0 <= delay < 1 s, got {stream_delay!r}")
        self.robot = robot
        self.host = host
        self.realtime = bool(realtime)
        self.speed = float(speed)
        self.stream_wrench = bool(stream_wrench)
        self.max_lag = float(max_lag)
        self.send_timeout = float(send_timeout)
        self.stream_delay = float(stream_delay)
        self._lock = threading.Lock()  # held by the simulation thread except in hold()
        self._holds = 0  # threads waiting in or running hold()
        self._hold_cond = threading.Condition()
        self._token = MotionToken.resolve(token)
        self.allowed_peers = tuple(allowed_peers)
        self.auth_timeout = None if auth_timeout is None else float(auth_timeout)
        self._authorised: set[Peer] = set()  # connections that presented the token
        self._first_seen: dict[Peer, float] = {}  # simulation thread: connect times
        # Under _state: each client's heartbeat timeout and when it was last heard.
        self._heartbeat: dict[Peer, float] = {}
        self._heard: dict[Peer, float] = {}
        # Commands are short STRINGs: a body above 64 KiB is no command.  Watchers
        # (and an idle commander) send nothing for long: the token, not an idle
        # timeout, keeps silent connections from holding the slots.
        self._server = Server(
            host,
            port,
            max_clients=max_clients,
            allowed_hosts=self.allowed_peers,
            send_queue_size=256,
            max_body_size=64 * 1024,
            receive_budget=1 << 20,
            idle_timeout=None,
        )
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False
        self._state = threading.Lock()  # guards the fields below
        self._busy: _Job | None = None  # the accepted motion not finished yet
        self._jobs: queue.Queue[_Job] = queue.Queue()  # motions and STOPs, in arrival order
        self._stops: list[_Job] = []  # STOPs queued and not executed yet
        self._stop_requested = threading.Event()
        self._disconnect_at: float | None = None
        self._sim_time = robot.now()
        self._counts = dict.fromkeys(RobotPeerStats.__dataclass_fields__, 0)
        # Owned by the simulation thread:
        self._period = robot.config.servo_rate / robot.config.pose_rate * robot.servo_period
        self._next_emit = 0.0
        self._anchor_pair = (0.0, time.monotonic())  # (robot time, wall time), set at once
        # What the simulation thread sends, due stream_delay after its robot time.
        self._outbox: collections.deque[tuple[float, Callable[[], object]]] = collections.deque()
        self._outbox_cond = threading.Condition()
        self._outbox_stop = False
        self._sim_ident: int | None = None
        self._had_clients = False
        self._original_step: Callable[[], None] | None = None
        self._listeners: list[Callable[[float], None]] = []

    # ------------------------------------------------------------------ life cycle
    @property
    def port(self) -> int:
        """The TCP port listened on."""
        return self._server.port

    @property
    def token(self) -> str:
        """The motion token a client presents with ``AUTH <token>`` (never logged)."""
        return self._token.secret

    @property
    def clients(self) -> list[Peer]:
        """Addresses of the connected clients."""
        return self._server.clients

    @property
    def busy(self) -> bool:
        """True while a command (other than PING / STOP) is accepted and not finished."""
        with self._state:
            return self._busy is not None

    @property
    def stats(self) -> RobotPeerStats:
        with self._state:
            return RobotPeerStats(**self._counts)

    @contextmanager
    def hold(self) -> Iterator[None]:
        """Pause the simulation between two servo steps while the block runs.

        For reading or changing the served world from another thread (the F/T
        sensor, ground truth).  The simulation thread yields within one servo step.
        """
        with self._hold_cond:
            self._holds += 1
        try:
            with self._lock:
                yield
        finally:
            with self._hold_cond:
                self._holds -= 1
                self._hold_cond.notify_all()

    def add_step_listener(self, listener: Callable[[float], None]) -> None:
        """Call ``listener(t)`` after every servo step, in the simulation thread.

        ``t`` is the robot time (s) just reached.  The listener runs between two
        steps, so it may read the world (e.g. drain the F/T sensor) without
        :meth:`hold`; it must be quick (it delays the servo loop) and must not call
        :meth:`hold`.  Add listeners before :meth:`start`.
        """
        if self._started:
            raise RuntimeError("RobotPeer.add_step_listener: add listeners before start()")
        if not callable(listener):
            raise ValueError(f"listener: expected a callable listener(t), got {listener!r}")
        self._listeners.append(listener)

    def _yield_to_holders(self) -> None:
        """Simulation thread: let threads waiting in :meth:`hold` run."""
        self._lock.release()
        try:
            with self._hold_cond:
                self._hold_cond.wait_for(lambda: self._holds == 0)
        finally:
            self._lock.acquire()

    def start(self) -> RobotPeer:
        """Listen, hook the robot's servo step and start the two threads."""
        if self._started:
            raise RuntimeError("RobotPeer: already started")
        self._started = True
        self._server.start()
        original = self.robot._step
        self._original_step = original

        def step() -> None:
            original()
            self._after_step()

        self.robot._step = step  # type: ignore[method-assign]
        self.robot.drain_poses()  # a robot streams the present: drop older reports
        self._threads = [
            threading.Thread(
                target=self._sim_loop, name=f"robot-peer-sim-{self.port}", daemon=True
            ),
            threading.Thread(target=self._rx_loop, name=f"robot-peer-rx-{self.port}", daemon=True),
            threading.Thread(target=self._tx_loop, name=f"robot-peer-tx-{self.port}", daemon=True),
        ]
        for th in self._threads:
            th.start()
        return self

    def close(self) -> None:
        """Interrupt any command, stop both threads, close the server; idempotent.

        The robot is left stopped (pose held, force mode off) and its step unhooked.
        """
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        self._closing.set()
        for th in self._threads:
            if th.name.startswith("robot-peer-sim"):
                th.join(10.0)
        with self._outbox_cond:  # send what is still due, now
            self._outbox_stop = True
            self._outbox_cond.notify_all()
        for th in self._threads:
            if th.name.startswith("robot-peer-tx"):
                th.join(10.0)
        self._server.close(1.0)
        for th in self._threads:
            th.join(5.0)
        if self._original_step is not None:
            del self.robot._step  # the class's method again

    def __enter__(self) -> RobotPeer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ fault injection
    def disconnect_clients(self) -> None:
        """Close every client connection now (after flushing what is queued)."""
        for peer in self._server.clients:
            self._server.disconnect(peer, 1.0)

    def schedule_disconnect(self, robot_time: float) -> None:
        """Close every client connection once the robot clock reaches ``robot_time`` s
        (a cable pulled mid-motion: poses up to then are delivered)."""
        with self._state:
            self._disconnect_at = float(robot_time)

    # ------------------------------------------------------------------ sending
    def _count(self, name: str, amount: int = 1) -> None:
        with self._state:
            self._counts[name] += amount

    def wall_time(self, robot_time: float | NDArray[np.float64]) -> Any:
        """When the pacing puts ``robot_time`` (s) on ``time.monotonic()`` (s); same shape."""
        anchor_t, anchor_wall = self._anchor_pair
        return anchor_wall + (np.asarray(robot_time, dtype=np.float64) - anchor_t) / self.speed

    def _later(self, action: Callable[[], object]) -> None:
        """Run ``action`` (a send) ``stream_delay`` after the robot time reached, in order.

        Only what the simulation thread sends is delayed (poses and what follows
        them: DONE, ERROR, a scheduled disconnect), so that a late servo step within
        ``stream_delay`` does not show on the wire; the receive thread's answers go
        out at once.
        """
        if self.stream_delay == 0 or not self.realtime or threading.get_ident() != self._sim_ident:
            action()
            return
        due = float(self.wall_time(self._sim_time)) + self.stream_delay
        with self._outbox_cond:
            self._outbox.append((due, action))
            self._outbox_cond.notify()

    def _tx_loop(self) -> None:
        """Send the simulation thread's messages when they are due."""
        while True:
            with self._outbox_cond:
                while True:
                    if self._outbox:
                        wait = self._outbox[0][0] - time.monotonic()
                        if wait <= 0 or self._outbox_stop:
                            action = self._outbox.popleft()[1]
                            break
                        self._outbox_cond.wait(wait)
                    elif self._outbox_stop:
                        return
                    else:
                        self._outbox_cond.wait(0.5)
            try:
                action()
            except Exception:  # keep streaming: one failed send must not end the stream
                logger.exception("robot peer: a delayed send failed")

    def _reply(self, peer: Peer, prefix: str, cid: str | None, text: str) -> None:
        name = ERROR_DEVICE if cid is None else f"{prefix}{cid}"
        message = Message(name, String(text), timestamp=max(0.0, self._sim_time))
        self._later(lambda: self._send_to(peer, message))

    def _send_to(self, peer: Peer, message: Message) -> None:
        try:
            self._server.send_to(peer, message, self.send_timeout)
        except (ConnectionClosedError, SendTimeoutError) as exc:
            self._count("send_failures")
            logger.info("robot peer: %s to %s not sent: %s", message.device_name, peer, exc)

    def _broadcast(self, message: Message) -> None:
        """Queue ``message`` for every client (after the poses before it)."""
        self._later(lambda: self._broadcast_now(message))

    def _broadcast_now(self, message: Message) -> int:
        """Queue ``message`` for every client now; return for how many."""
        try:
            return self._server.broadcast(message, self.send_timeout)
        except SendTimeoutError as exc:
            self._count("send_failures")
            logger.warning("robot peer: %s not sent to every client: %s", message.device_name, exc)
            return 0

    # ------------------------------------------------------------------ receive thread
    def _rx_loop(self) -> None:
        while True:
            try:
                record = self._server.receive(None)
            except ConnectionClosedError:
                break
            try:
                self._on_message(record)
            except Exception:  # keep serving: one bad message must not end the peer
                logger.exception("robot peer: handling %r failed", record.device_name)

    def _on_message(self, rec: ReceivedMessage) -> None:
        with self._state:
            self._heard[rec.peer] = time.monotonic()  # any message is a sign of life
        if rec.device_name == HEARTBEAT_DEVICE:
            self._on_heartbeat(rec)
            return
        try:
            cid = parse_command_id(rec.device_name)
        except CommandSyntaxError as exc:
            self._count("refused")
            self._reply(rec.peer, ERROR_PREFIX, None, f"{rec.type} {exc}")
            return
        if not isinstance(rec.content, String):
            self._count("refused")
            self._reply(rec.peer, ERROR_PREFIX, cid, f"expected a STRING command, got {rec.type}")
            return
        try:
            command = parse_command(rec.content.text)
        except CommandSyntaxError as exc:
            self._count("refused")
            self._reply(rec.peer, ERROR_PREFIX, cid, str(exc))
            return
        job = _Job(cid, command, rec.peer)
        t = f"{command.verb} {self._sim_time!r}"
        if command.verb == AUTH_VERB:
            self._authenticate(rec.peer, cid, command.token, t)
            return
        if command.verb not in OPEN_VERBS:
            with self._state:
                authorised = rec.peer in self._authorised
                if not authorised:
                    self._counts["unauthorised"] += 1
                    self._counts["refused"] += 1
            if not authorised:
                self._reply(
                    rec.peer,
                    ERROR_PREFIX,
                    cid,
                    f"{command.verb}: not authorised: send AUTH <token> first "
                    "(the motion token printed at start; docs/protocol.md)",
                )
                return
        if command.verb == "PING":
            self._count("accepted")
            self._reply(rec.peer, ACK_PREFIX, cid, t)
            self._count("done")
            self._reply(rec.peer, DONE_PREFIX, cid, t)
            return
        if command.verb == "STOP":
            self._count("accepted")
            self._reply(rec.peer, ACK_PREFIX, cid, t)  # before the DONE the sim thread sends
            with self._state:
                self._stops.append(job)
                self._stop_requested.set()  # interrupts the running command at its next step
            self._jobs.put(job)  # in arrival order with the motions
            return
        with self._state:
            busy = self._busy
            if busy is None:
                self._busy = job
            self._counts["accepted" if busy is None else "refused"] += 1
        if busy is not None:
            refusal = f"busy: {busy.command.verb} (command {busy.cid}) is running"
            self._reply(rec.peer, ERROR_PREFIX, cid, refusal)
            return
        self._reply(rec.peer, ACK_PREFIX, cid, t)  # before the job can send its DONE
        self._jobs.put(job)

    def _on_heartbeat(self, rec: ReceivedMessage) -> None:
        """``HEARTBEAT <timeout s>``: from now on, stop when this client falls silent."""
        text = rec.content.text if isinstance(rec.content, String) else ""
        try:
            timeout = float(text)
        except ValueError:
            timeout = math.nan
        if not 0 < timeout <= MAX_HEARTBEAT:
            self._reply(
                rec.peer,
                ERROR_PREFIX,
                None,
                f"{HEARTBEAT_DEVICE}: expected a STRING timeout in (0, {MAX_HEARTBEAT:g}] s, "
                f"got {text[:40]!r}",
            )
            return
        with self._state:
            self._heartbeat[rec.peer] = timeout

    def _check_heartbeats(self, clients: list[Peer]) -> None:
        """Simulation thread: a client whose heartbeat stopped stops the robot."""
        now = time.monotonic()
        with self._state:
            for gone in set(self._heard) - set(clients):
                del self._heard[gone]
                self._heartbeat.pop(gone, None)
            silent = [
                (p, now - self._heard.get(p, now))
                for p, timeout in self._heartbeat.items()
                if now - self._heard.get(p, now) > timeout
            ]
            for p, _ in silent:
                del self._heartbeat[p]  # stopped once; a new heartbeat re-arms it
            busy = self._busy
        for p, quiet in silent:
            self._count("heartbeats_lost")
            what = f"heartbeat of {p[0]}:{p[1]} lost ({quiet:.2f} s silent)"
            logger.error("robot peer: %s; robot stopped, force mode off", what)
            moving = self.robot.in_force_mode or (busy is not None and busy.peer == p)
            if busy is not None and busy.peer == p:
                raise _Interrupted(what)
            if moving:
                self.robot.stop()
                self._broadcast(
                    Message(
                        ERROR_DEVICE,
                        String(f"{what}; robot stopped, force mode off"),
                        timestamp=self._sim_time,
                    )
                )

    def _authenticate(self, peer: Peer, cid: str, offered: str | None, t: str) -> None:
        if self._token.check(offered):
            with self._state:
                self._authorised.add(peer)
                self._counts["accepted"] += 1
                self._counts["done"] += 1
            self._reply(peer, ACK_PREFIX, cid, t)
            self._reply(peer, DONE_PREFIX, cid, t)
            return
        with self._state:
            self._counts["auth_failures"] += 1
            self._counts["refused"] += 1
        logger.warning("robot peer: wrong motion token from %s:%d; disconnecting it", *peer)
        self._reply(peer, ERROR_PREFIX, cid, "AUTH: wrong token; disconnecting")
        self._later(lambda: self._server.disconnect(peer, 0.5))

    # ------------------------------------------------------------------ simulation thread
    def _sim_loop(self) -> None:
        self._sim_ident = threading.get_ident()
        with self._lock:
            self._anchor(self.robot.now())
            self._next_emit = self.robot.now()
            while not self._closing.is_set():
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    self._idle()
                    continue
                with self._state:
                    stop = self._stops[0] if self._stops else None
                if job.command.verb == "STOP":
                    self._stop(job)
                elif stop is not None:  # a STOP arrived after this motion: never start it
                    self._count("interrupted")
                    self._finish(
                        job, "ERROR", f"{job.command.verb}: stopped by STOP (command {stop.cid})"
                    )
                else:
                    self._execute(job)
            # closing: leave the robot stopped, answer what is pending
            self.robot.stop()
            while not self._jobs.empty():
                job = self._jobs.get_nowait()
                if job.command.verb == "STOP":
                    self._stop(job)
                else:
                    self._finish(job, "ERROR", f"{job.command.verb}: robot peer closing")

    def _idle(self) -> None:
        try:
            self.robot.wait(self._period)
        except _Interrupted:  # a STOP (answered next), a disconnect or closing
            self.robot.stop()
            self._flush()
        except DeviceError as exc:  # a safety stop while holding (e.g. force limit)
            self._flush()
            logger.error("robot peer: %s", exc)
            self._broadcast(Message(ERROR_DEVICE, String(str(exc)), timestamp=self._sim_time))

    def _execute(self, job: _Job) -> None:
        verb = job.command.verb
        try:
            self._run(job.command)
        except _Interrupted as exc:
            self.robot.stop()
            self._flush()
            self._count("interrupted")
            self._finish(job, "ERROR", f"{verb}: {exc}; robot stopped, force mode off")
        except (DeviceError, ValueError) as exc:
            self._flush()
            self._finish(job, "ERROR", f"{verb}: {exc}")
        except Exception as exc:
            logger.exception("robot peer: %s failed", verb)
            self.robot.stop()
            self._flush()
            self._finish(job, "ERROR", f"{verb}: internal error of the simulator: {exc!r}")
        else:
            self._flush()
            self._finish(job, "DONE", f"{verb} {self._sim_time!r}")

    def _finish(self, job: _Job, kind: str, text: str) -> None:
        with self._state:
            if self._busy is job:
                self._busy = None
            self._counts["done" if kind == "DONE" else "failed"] += 1
        self._reply(job.peer, DONE_PREFIX if kind == "DONE" else ERROR_PREFIX, job.cid, text)

    def _stop(self, job: _Job) -> None:
        """Execute a STOP: hold the pose, force mode off; DONE."""
        self.robot.stop()
        self._flush()
        with self._state:
            self._stops.remove(job)
            if not self._stops:
                self._stop_requested.clear()
        self._finish(job, "DONE", f"STOP {self._sim_time!r}")

    def _run(self, command: RobotCommand) -> None:
        r, n = self.robot, command.numbers
        if command.verb == "MOVE_TO":
            target = np.array(n[:16]).reshape(4, 4)
            target[:3, 3] /= _MM
            r.move_to(target, n[16] / _MM)
        elif command.verb == "MOVE_LINEAR":
            r.move_linear(np.array(n[:3]) / _MM, n[3] / _MM)
        elif command.verb == "ROTATE":
            r.rotate(cast(Axis, command.axis), n[0], n[1])
        elif command.verb == "FORCE_MODE":
            r.enter_force_mode(n[0], n[1])
        elif command.verb == "FORCE_TRACK":
            r.enter_force_tracking(n[0], normal_tracking=n[1] == 1.0)
        elif command.verb == "POSITION_MODE":
            r.exit_force_mode()
        elif command.verb == "WAIT":
            r.wait(n[0])
        else:  # parse_command admits nothing else here
            raise ValueError(f"unexpected command {command.verb}")

    # ------------------------------------------------------------------ step hook
    def _after_step(self) -> None:
        """After every servo step (simulation thread, holding ``_lock``)."""
        if self._holds:
            self._yield_to_holders()
        t = self.robot.now()
        self._sim_time = t
        for listener in list(self._listeners):
            try:
                listener(t)
            except Exception:  # a broken reader of the world must not stop the robot
                logger.exception("robot peer: step listener %r failed; removed", listener)
                self._listeners.remove(listener)
        if t + 1e-9 >= self._next_emit:
            self._next_emit = t + self._period
            self._flush()
            with self._state:
                cut = self._disconnect_at is not None and t >= self._disconnect_at
                if cut:
                    self._disconnect_at = None
            if cut:
                logger.info("robot peer: scheduled disconnect at t = %.3f s", t)
                self._later(self.disconnect_clients)
            self._watch_clients()
        self._interrupt_if_needed()
        self._pace(t)

    def _interrupt_if_needed(self) -> None:
        if self._closing.is_set():
            raise _Interrupted("robot peer closing")
        if self._stop_requested.is_set():
            with self._state:
                stop = self._stops[0] if self._stops else None
            raise _Interrupted(f"stopped by STOP (command {stop.cid if stop else '?'})")

    def _watch_clients(self) -> None:
        clients = self._server.clients
        now = time.monotonic()
        with self._state:
            busy = self._busy
            self._authorised.intersection_update(clients)  # a new connection must AUTH again
            authorised = set(self._authorised)
        seen = self._first_seen
        for gone in set(seen) - set(clients):
            del seen[gone]
        for peer in clients:
            since = seen.setdefault(peer, now)
            if (
                self.auth_timeout is not None
                and peer not in authorised
                and now - since > self.auth_timeout
            ):
                del seen[peer]
                self._count("auth_timeouts")
                logger.warning(
                    "robot peer: %s:%d sent no motion token within %.3g s; disconnecting it",
                    *peer,
                    self.auth_timeout,
                )
                threading.Thread(
                    target=self._server.disconnect, args=(peer, 0.5), daemon=True
                ).start()
        if busy is not None and busy.peer not in clients:
            raise _Interrupted(f"client {busy.peer[0]}:{busy.peer[1]} disconnected")
        self._check_heartbeats(clients)
        if self._had_clients and not clients and self.robot.in_force_mode:
            logger.warning("robot peer: last client gone; leaving force mode")
            self.robot.stop()
        self._had_clients = bool(clients)

    def _flush(self) -> None:
        """Broadcast every pose report not sent yet (and the wrench)."""
        batch = self.robot.drain_poses()
        if not len(batch):
            return
        messages = []
        for i in range(len(batch)):
            pose = batch.tcp2base[i].copy()
            pose[:3, 3] *= _MM
            messages.append(Message(POSE_DEVICE, Transform(pose), timestamp=float(batch.times[i])))
        wrench = None
        if self.stream_wrench:
            w = Sensor.from_wrench(self.robot.last_contact.wrench)
            wrench = Message(WRENCH_DEVICE, w, timestamp=float(batch.times[-1]))
        self._later(lambda: self._send_poses(messages, wrench))

    def _send_poses(self, messages: list[Message], wrench: Message | None) -> None:
        sent = sum(self._broadcast_now(m) > 0 for m in messages)
        if sent:
            self._count("poses_sent", sent)
            if wrench is not None:
                self._broadcast_now(wrench)

    def _anchor(self, t: float) -> None:
        self._anchor_pair = (t, time.monotonic())

    def _pace(self, t: float) -> None:
        if not self.realtime:
            return
        anchor_t, anchor_wall = self._anchor_pair
        delay = anchor_wall + (t - anchor_t) / self.speed - time.monotonic()
        if delay > 0:
            # Between two servo steps: the world is consistent, so holders run now
            # instead of waiting for the next step.
            self._lock.release()
            try:
                self._closing.wait(delay)
            finally:
                self._lock.acquire()
        elif delay < -self.max_lag:
            self._count("late")
            self._anchor(t)
