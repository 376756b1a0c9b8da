"""``usacq sim serve``: the simulator as network peers on 127.0.0.1.

One simulated world, paced to the wall clock, served the way the lab's hardware
is reached, so that the acquisition path exercised with the simulator is the
real network path:

* the robot over the OpenIGTLink bridge (``docs/protocol.md``,
  :class:`~usacq.sim.robot_peer.RobotPeer`);
* the F/T sensor as an ATI Net F/T (RDT over UDP + ``netftapi2.xml`` over HTTP,
  :class:`~usacq.sim.netft_peer.NetFTPeer`);
* the ultrasound machine as an OpenIGTLink IMAGE server
  (:class:`~usacq.sim.ultrasound_peer.UltrasoundPeer`).

How it keeps time (``docs/simulator.md``, "The served simulator"): the robot peer
owns the simulation thread, paced to the wall clock.  After every servo step that
thread itself hands the new F/T samples to the Net F/T peer (a
:class:`~usacq.sim.netft_peer.WrenchFeed`, which wakes the peer's UDP thread at
once) and queues the image frames due (time and true pose only) to a
:class:`~usacq.sim.render_pool.RenderPool`: the B-mode rendering runs in a worker
process at a lower priority, never between two servo steps and never under this
process's interpreter lock.  When rendering falls behind, images are dropped (the
newest kept); the servo loop, the poses and the F/T samples are not.  The poses (and
the replies after them) and the F/T records go out ``stream_delay`` after the
wall-clock instant of their robot time, each at its own instant, so that a servo step
made a little late on a busy host does not show as a gap on the wire.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from usacq.sim.image_source import SimImageSource
from usacq.sim.netft_peer import NetFTPeer, WrenchFeed
from usacq.sim.render_pool import PooledImageSource, RenderPool
from usacq.sim.robot_peer import RobotPeer
from usacq.sim.ultrasound_peer import UltrasoundPeer
from usacq.sim.world import SimWorld

logger = logging.getLogger(__name__)

__all__ = ["FRAME_RATE_RANGE", "SimServer", "SimServerPorts", "frame_rate_problem"]

#: The B-mode frame rates (Hz) the served ultrasound machine streams at: clinical machines
#: stream 10-60 frames/s depending on depth and beams; a lower rate leaves the host's CPU to
#: the other programs beside the simulator (the GUI's page, its computations).
FRAME_RATE_RANGE = (1.0, 100.0)


def frame_rate_problem(frame_rate: float) -> str | None:
    """What is wrong with a ``--frame-rate`` (the command lines' one-line error), or None."""
    lo, hi = FRAME_RATE_RANGE
    if lo <= frame_rate <= hi:  # nan fails both
        return None
    return f"--frame-rate: expected {lo:g}-{hi:g} Hz, got {frame_rate:g}"


@dataclass(frozen=True)
class SimServerPorts:
    """Where the peers listen (all on ``host``), and the robot's motion token."""

    host: str
    robot: int
    netft: int
    netft_http: int
    images: int
    token: str = field(default="", repr=False)

    def as_config(self) -> dict[str, Any]:
        """The ``lab.toml`` tables that point a session at these peers."""
        return {
            "robot": {
                "backend": "igtl",
                "host": self.host,
                "port": self.robot,
                "token": self.token,
            },
            "force_sensor": {
                "backend": "netft",
                "host": self.host,
                "port": self.netft,
                "http_port": self.netft_http,
            },
            "image_source": {
                "backend": "igtl",
                "host": self.host,
                "port": self.images,
                "device": "Image_Probe",
            },
        }


def _set_niceness(value: int) -> bool:
    """Ask for niceness ``value`` for this process; False (logged once) when not permitted.

    The process's own priority only: on Linux with autogroup scheduling, work started from
    another session (terminal) weighs as its own group, and renicing the server's group
    would renice the user's whole session with it."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(value))
    except (PermissionError, OSError) as exc:
        logger.warning(
            "usacq sim serve: could not raise the scheduling priority to nice %d (%s); the "
            "peers run at the default priority and may lag behind CPU-bound work",
            value,
            exc,
        )
        return False
    return True


def _set_realtime(priority: int) -> bool:
    """Ask for the FIFO real-time policy at ``priority`` for this process's threads and
    those started after (they inherit it); False (logged once) when not permitted.

    Render workers started later (a restarted worker inherits the policy) go back to the
    normal policy first thing (:mod:`usacq.sim.render_pool`). The kernel keeps 5 % of
    each second for normal work (``sched_rt_runtime_us``), so a runaway loop cannot take
    the host."""
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None:  # not Linux
        logger.warning("usacq sim serve: no real-time scheduling on this platform")
        return False
    # Every thread of this process, those already running included (the render pool's
    # result handlers): a normal-priority thread holding the interpreter lock while
    # CPU-bound work runs would otherwise hold the real-time ones up.
    tids = [0]
    try:
        tids += [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        pass
    try:
        for tid in tids:
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(int(priority)))
            except ProcessLookupError:  # a thread that ended meanwhile
                pass
    except (PermissionError, OSError) as exc:
        logger.warning(
            "usacq sim serve: could not get real-time priority %d (%s); falling back to "
            "niceness",
            priority,
            exc,
        )
        return False
    return True


class SimServer:
    """A simulated world served as network peers.

    Parameters
    ----------
    scene, probe, seed
        As for :meth:`SimWorld.create`.
    host : str
        Loopback by default.
    ports : (robot, netft, netft_http, images), optional
        0 lets the OS choose (see :attr:`ports` after :meth:`start`).
    speed : float
        Simulated seconds per wall second (1 = real time, like hardware).
    frame_rate : float, Hz
        B-mode frames streamed per simulated second, within :data:`FRAME_RATE_RANGE`.
    clearance : float, m
        Start of the probe above the skin.
    render_workers : int
        Processes rendering the images.
    render_nice : int
        Niceness added to those processes (0: the same priority as the servo loop).
    stream_delay : float, s
        The poses (with the replies after them) and the F/T records go out this long
        after the robot time they belong to, each at its own instant: a servo step
        made up to this much late does not show on the wire (0: sent as made).
    niceness : int or None
        Scheduling niceness the serving process asks for at :meth:`start` (``usacq sim
        serve`` asks for -10: it stands in for a robot controller and a sensor, which are
        real-time devices, so CPU-bound work beside it on the host waits rather than its
        servo loop and streams); where the host does not permit it (no CAP_SYS_NICE) it
        runs at its own and says so once (:attr:`niceness_applied`). ``None`` (default,
        for a server inside another program) leaves the process as it is.
    realtime_priority : int or None
        FIFO real-time priority (1-99) for the peers' threads, asked for at :meth:`start`
        after the render workers are up (they stay at the normal policy). Niceness weighs
        only within the server's own scheduling group: on Linux with autogroup scheduling,
        CPU-bound work started from another terminal is a group of its own and still
        takes its share first; the real-time policy runs the servo loop and the streams
        ahead of all normal work (``usacq sim serve`` asks for 10 and falls back to
        ``niceness`` where the host refuses; :attr:`realtime_applied`). ``None``
        (default) leaves the policy as it is.
    """

    def __init__(
        self,
        scene: str = "forearm",
        probe: str = "linear",
        seed: int = 0,
        host: str = "127.0.0.1",
        ports: tuple[int, int, int, int] = (0, 0, 0, 0),
        speed: float = 1.0,
        frame_rate: float = 20.0,
        clearance: float = 0.03,
        *,
        render_workers: int = 1,
        render_nice: int = 10,
        stream_delay: float = 0.04,
        niceness: int | None = None,
        realtime_priority: int | None = None,
    ) -> None:
        lo, hi = FRAME_RATE_RANGE
        if not (isinstance(frame_rate, int | float) and lo <= frame_rate <= hi):
            raise ValueError(f"SimServer: frame_rate must be {lo:g}-{hi:g} Hz, got {frame_rate!r}")
        if realtime_priority is not None and not 1 <= int(realtime_priority) <= 99:
            raise ValueError(
                f"SimServer: realtime_priority must be 1-99 (FIFO priority), got "
                f"{realtime_priority}"
            )
        self.niceness = niceness
        self.niceness_applied: bool | None = None
        self.realtime_priority = realtime_priority
        self.realtime_applied: bool | None = None
        self.world = SimWorld.create(scene, probe, seed=seed, clearance=clearance)
        self.robot_peer = RobotPeer(
            self.world.robot, host, ports[0], realtime=True, speed=speed, stream_delay=stream_delay
        )
        self.stream_delay = float(stream_delay)
        self.images = SimImageSource(self.world, frame_rate=frame_rate, seed=seed, lazy=True)
        self.render_pool = RenderPool(
            self.images.spec(), render_workers, nice=render_nice, ground_truth=False
        )
        self.pooled_images = PooledImageSource(self.images, self.render_pool)
        sensor = self.world.sensor.config
        # samples per robot second (the sensor clock's rate error included)
        self._ft_rate = sensor.rate * (1.0 + self.world.sensor.effects.ft_rate_error)
        self.ft_feed = WrenchFeed(rate=sensor.rate)
        self.netft_peer = NetFTPeer(
            self.ft_feed,
            host,
            ports[1],
            ports[2],
            stream_rate=sensor.rate,
            max_rating=sensor.force_range + sensor.torque_range,
        )
        self.image_peer = UltrasoundPeer(self.pooled_images, host, ports[3])
        self.robot_peer.add_step_listener(self._after_step)
        self.host = host
        self._pump_period = min(0.01, 0.2 / frame_rate)
        self._stopped = threading.Event()
        self._switch_interval: float | None = None
        self._gc_frozen = False

    def _after_step(self, t: float) -> None:
        """Simulation thread, between two servo steps: hand over what the step made."""
        batch = self.world.sensor.drain()
        if len(batch):
            # Each record goes out at its acquisition instant (on the sample grid: the
            # stamps' jitter is the sensor clock's, not the box's output timing).
            t_acq = self.world.sensor.sensor_to_robot_time(batch.times)
            t_acq = np.round(t_acq * self._ft_rate) / self._ft_rate
            self.ft_feed.push(batch, self.robot_peer.wall_time(t_acq) + self.stream_delay)
        self.pooled_images.request(t)

    @property
    def ports(self) -> SimServerPorts:
        return SimServerPorts(
            self.host,
            self.robot_peer.port,
            self.netft_peer.port,
            int(self.netft_peer.http_port or 0),
            self.image_peer.port,
            self.robot_peer.token,
        )

    def start(self) -> SimServer:
        """Start the render workers (blocks until they are ready), then the peers.

        While served, the interpreter hands the lock between threads every 1 ms
        (instead of 5 ms), so a sender waiting for its instant waits at most that.
        """
        if self.niceness is not None:
            self.niceness_applied = _set_niceness(self.niceness)
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, 0.001))
        try:
            self.pooled_images.start()
        except BaseException:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
            raise
        if self.realtime_priority is not None:
            # after the render workers: they are started at the normal policy
            self.realtime_applied = _set_realtime(self.realtime_priority)
        self.robot_peer.start()
        self.netft_peer.start()
        self.image_peer.start()
        self.image_peer.start_thread(self._pump_period)
        # What exists now (the world, its meshes, the peers) lives as long as the server:
        # moved out of the collector's reach, a full collection scans only what the
        # streams make (under 0.2 ms) instead of every object (70-90 ms holding the
        # interpreter lock, every thread stalled; benchmarks/served_gc.py)
        gc.collect()
        gc.freeze()
        self._gc_frozen = True
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`close` (or ``timeout``); True when closed."""
        return self._stopped.wait(timeout)

    def close(self) -> None:
        self._stopped.set()
        for peer in (self.image_peer, self.netft_peer, self.robot_peer):
            peer.close()
        self.pooled_images.close()
        self.ft_feed.close()
        if self._gc_frozen:
            gc.unfreeze()
            self._gc_frozen = False
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None

    def __enter__(self) -> SimServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
