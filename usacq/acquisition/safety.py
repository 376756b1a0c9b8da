"""The host's safety monitor: limits checked at the control rate, watchdogs, e-stop.

A :class:`SafetyMonitor` watches the three streams of a session without consuming them
(each device's ``latest_pose`` / ``latest_wrench`` / ``latest_frame_time``, read-only
peeks that leave ``drain()`` untouched) every ``period`` (10 ms, the pose rate):

* contact force and torque: the F/T reading minus the one at the start of the session
  (free air), each beyond its limit on ``force_samples`` consecutive samples (one
  spike is counted, not acted on);
* Cartesian and angular speed of the TCP, from poses at least 30 ms apart;
* the TCP inside a workspace box (configured, or a cube about the start);
* during an alignment, the tilt of the probe axis in contact from where it touched (each
  ``enter_force_mode`` / ``enter_force_tracking`` takes the reference, leaving force mode
  drops it: the free-air calibration's turns are bounded by the speeds and the box);
* watchdogs: no new pose, no new finite F/T sample, or (while recording) no new image
  for longer than its timeout; a robot clock going back, or the robot and F/T clocks
  drifting apart (a clock jump).

A violation, or :meth:`SafetyMonitor.trip` (e-stop from a GUI, a signal handler, a
script), stops the robot (``Robot.stop``: the pose is held, force mode off) and tells
the listeners (the session tells its plugins and closes the recording); every motion
commanded through :class:`GuardedRobot` then raises :class:`SafetyStop` until
:meth:`SafetyMonitor.reset`.

Where it runs: with network devices a thread polls at ``period`` of the host's
``time.monotonic``; with the in-process simulator, which advances simulated time in
the caller's thread, the robot calls the monitor after each servo step (a step
listener) on the robot clock, so that a limit ends the running motion at once.

:meth:`SafetyMonitor.trip` never blocks and does no I/O (safe from a signal handler or
a GUI thread): the thread that polls carries the stop out within one period.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from usacq.devices.base import DeviceError

__all__ = [
    "GuardedRobot",
    "PreflightError",
    "SafetyLimits",
    "SafetyMonitor",
    "SafetyStop",
    "stop_on_signals",
]

logger = logging.getLogger(__name__)

#: Fastest drift of the robot clock against the F/T clock that is followed, s per s
#: (a lag growing with the host's load); a faster change is a clock jump.
CLOCK_DRIFT = 0.25

#: Robot methods that command motion (refused after a stop, interrupted by one).
MOTIONS = (
    "move_to",
    "move_linear",
    "rotate",
    "enter_force_mode",
    "enter_force_tracking",
    "exit_force_mode",
    "wait",
)


_WATCHDOGS = ("watchdog", "clock jump", "stream lost")


class SafetyStop(DeviceError):
    """The safety monitor stopped the robot; ``reason`` says why, ``source`` who
    (``"limit"``, ``"watchdog"``, ``"api"``, ``"SIGINT"``, ``"gui"``...)."""

    def __init__(self, reason: str, source: str = "limit") -> None:
        super().__init__(f"safety stop ({source}): {reason}; robot holding its pose")
        self.reason = reason
        self.source = source


class PreflightError(DeviceError):
    """A device delivers no fresh data before any motion (the message names it)."""


@dataclass(frozen=True)
class SafetyLimits:
    """What the monitor enforces (SI units; ``[safety]`` in the lab.toml, mm / deg / ms).

    Attributes
    ----------
    max_force : float, N
        Contact force: ``|F - F_start|`` of the F/T reading (``F_start``: the reading
        when the session started, in free air).  15 N fits 5 N scanning (3x).
    max_torque : float, N m
        Same for the torque about the sensor origin.
    force_samples : int
        Consecutive samples beyond a limit that stop the robot (1: any sample).
    max_speed : float, m/s
        TCP speed.
    max_angular_speed : float, rad/s
    workspace_min, workspace_max : (3,) float or None, m, robot base
        The box the TCP stays in; ``None``: a cube of ``workspace_margin`` about the TCP
        position at the start.
    workspace_margin : float, m
    max_tilt : float, rad
        Largest angle of the probe axis, during an alignment and in contact, from where
        it touched.
    pose_timeout, force_timeout, image_timeout : float, s
        Watchdogs: the longest gap between two new samples (images: while recording).
    clock_tolerance : float, s
        Largest step between the robot clock and the F/T clock mapped onto it
        (``robot_time = sensor_time + offset``; a drift up to :data:`CLOCK_DRIFT` is
        followed), and the largest backward step of the robot clock.
    preflight_timeout : float, s
        Before any motion every stream must deliver fresh data within this.
    period : float, s
        The control rate of the checks.
    """

    max_force: float = 15.0
    max_torque: float = 1.5
    force_samples: int = 2
    max_speed: float = 0.1
    max_angular_speed: float = math.radians(40.0)
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    workspace_margin: float = 0.25
    max_tilt: float = math.radians(40.0)
    pose_timeout: float = 0.05
    force_timeout: float = 0.05
    image_timeout: float = 0.25
    clock_tolerance: float = 0.5
    preflight_timeout: float = 2.0
    period: float = 0.01

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if name in ("workspace_min", "workspace_max"):
                finite = v is None or all(
                    isinstance(x, int | float) and math.isfinite(x) for x in v
                )
                if v is not None and (len(v) != 3 or not finite):
                    raise ValueError(f"SafetyLimits.{name}: expected 3 finite numbers, got {v!r}")
                continue
            if name == "force_samples":
                if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
                    raise ValueError(f"SafetyLimits.force_samples: expected 1..100, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                math.isfinite(v) and v > 0
            ):
                raise ValueError(f"SafetyLimits.{name}: expected a finite value > 0, got {v!r}")
        if (self.workspace_min is None) != (self.workspace_max is None):
            raise ValueError("SafetyLimits: give workspace_min and workspace_max together")
        if self.workspace_min is not None and self.workspace_max is not None and not all(
            lo < hi for lo, hi in zip(self.workspace_min, self.workspace_max, strict=True)
        ):
            raise ValueError(
                f"SafetyLimits: workspace_min {self.workspace_min} must be below "
                f"workspace_max {self.workspace_max} on every axis"
            )


def _address(device: Any, role: str) -> str:
    addr = getattr(device, "address", None)
    if not isinstance(addr, str):
        host, port = getattr(device, "host", None), getattr(device, "port", None)
        addr = f"{host}:{port}" if host is not None and port is not None else None
    return f"{role} {addr}" if addr else f"{role} ({type(device).__name__})"


def _angle(rot: NDArray[np.float64]) -> float:
    return math.acos(max(-1.0, min(1.0, 0.5 * (float(np.trace(rot)) - 1.0))))


@dataclass
class _Stream:
    """Freshness of one stream: its latest stamp and when (monitor clock) it changed."""

    stamp: float | None = None
    arrival: float | None = None
    gap: float = 0.0  # longest age seen

    def update(self, stamp: float | None, now: float) -> bool:
        if stamp is None or stamp == self.stamp:
            return False
        self.stamp, self.arrival = stamp, now
        return True

    def age(self, now: float) -> float:
        return math.inf if self.arrival is None else now - self.arrival


@dataclass
class _Peaks:
    force: float = 0.0
    torque: float = 0.0
    speed: float = 0.0
    angular_speed: float = 0.0
    tilt: float = 0.0
    spikes: int = 0
    non_finite: int = 0
    polls: int = 0
    gaps: dict[str, float] = field(default_factory=dict)


class SafetyMonitor:
    """Watches a robot, an F/T sensor and an image source (module docstring).

    Parameters
    ----------
    limits : SafetyLimits
    robot, sensor, images
        The raw devices (not a :class:`GuardedRobot`).
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + offset`` (the rig's).
    in_process : bool
        The devices advance simulated time in the caller's thread: poll from the
        robot's step listener on the robot clock instead of a thread.
    """

    def __init__(
        self,
        limits: SafetyLimits,
        robot: Any,
        sensor: Any,
        images: Any,
        *,
        sensor_clock_offset: float = 0.0,
        in_process: bool = False,
    ) -> None:
        self.limits = limits
        self.robot, self.sensor, self.images = robot, sensor, images
        self.sensor_clock_offset = float(sensor_clock_offset)
        self.in_process = in_process
        self._clock: Callable[[], float] = robot.now if in_process else time.monotonic
        self._request: tuple[str, str] | None = None  # set by trip(), carried out by poll
        self._stopped = threading.Event()
        self._raised = False
        self.reason: str | None = None
        self.source: str | None = None
        self.phase = "idle"
        self._listeners: list[Callable[[SafetyStop], None]] = []
        self._poll_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._started = False
        self._next_poll = -math.inf
        self._pose = _Stream()
        self._wrench = _Stream()
        self._image = _Stream()
        self._history: deque[tuple[float, NDArray[np.float64]]] = deque(maxlen=16)
        self._force_ref: NDArray[np.float64] | None = None
        self._over = 0
        self._tilt_ref: NDArray[np.float64] | None = None
        self._box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._last_wrench_time: float | None = None
        self._skew_ref: float | None = 0.0  # the configured mapping, at the start
        self._skew_at = self._clock()
        self.peaks = _Peaks()
        self._peek_pose = getattr(robot, "latest_pose", None)
        self._peek_wrench = getattr(sensor, "latest_wrench", None)
        self._peek_image = getattr(images, "latest_frame_time", None)
        for peek, what in (
            (self._peek_pose, "robot"),
            (self._peek_wrench, "force sensor"),
            (self._peek_image, "image source"),
        ):
            if peek is None:
                logger.warning("safety: the %s cannot be watched (no latest sample to read)", what)

    # ------------------------------------------------------------------ life cycle
    def start(self) -> SafetyMonitor:
        """Take the references (start pose, free-air wrench) and begin polling."""
        if self._started:
            return self
        self._started = True
        now = self._clock()
        self._poll_streams(now)
        lim = self.limits
        if lim.workspace_min is not None and lim.workspace_max is not None:
            self._box = (np.asarray(lim.workspace_min), np.asarray(lim.workspace_max))
        elif self._history:
            p = self._history[-1][1][:3, 3]
            m = lim.workspace_margin
            self._box = (p - m, p + m)
        if self.in_process:
            add = getattr(self.robot, "add_step_listener", None)
            if add is None:
                logger.warning("safety: the in-process robot has no step listener; "
                               "limits are checked between motions only")
            else:
                add(self._on_step)
        else:
            self._thread = threading.Thread(target=self._run, name="usacq-safety", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop polling (the robot is left as it is)."""
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        remove = getattr(self.robot, "remove_step_listener", None)
        if self.in_process and remove is not None:
            remove(self._on_step)

    def add_listener(self, listener: Callable[[SafetyStop], None]) -> None:
        """Call ``listener(stop)`` once when the robot has been stopped (in the thread
        that stopped it); quick work only."""
        self._listeners.append(listener)

    # ------------------------------------------------------------------ e-stop
    def trip(self, reason: str, source: str = "api") -> None:
        """Emergency stop: request that the robot be stopped now, from any thread.

        Never blocks and does no I/O (a signal handler or a GUI button may call it); the
        monitor's polling carries the stop out within one period (network devices), or
        at the next servo step (in-process simulator; a motion commanded afterwards is
        refused).  The first reason is kept.  :meth:`wait_stopped` waits for it.
        """
        if self._request is None:
            self._request = (str(reason), str(source))

    @property
    def tripped(self) -> bool:
        """A stop was requested or carried out (until :meth:`reset`)."""
        return self._request is not None

    @property
    def stopped(self) -> bool:
        """The robot has been commanded to stop."""
        return self._stopped.is_set()

    def wait_stopped(self, timeout: float | None = None) -> bool:
        """Block until the stop has been commanded (True) or ``timeout`` s passed."""
        return self._stopped.wait(timeout)

    def reset(self) -> None:
        """Clear a stop (the operator checked the situation); motions are accepted again.
        The workspace and force references stay those of the start."""
        with self._poll_lock:
            self._request = None
            self._stopped.clear()
            self._raised = False
            self.reason = self.source = None
            self._over = 0
            now = self._clock()
            for s in (self._pose, self._wrench, self._image):
                # a new start: the streams' next samples are taken as they come (after
                # a clock jump the stamps may well be earlier than the last ones seen)
                s.stamp = None
                if s.arrival is not None:
                    s.arrival = now
            self._history.clear()
            self._last_wrench_time = None
            self._skew_ref, self._skew_at = None, now
            self._poll_streams(now)

    def error(self) -> SafetyStop:
        """The :class:`SafetyStop` of the current stop."""
        req = self._request
        reason, source = req if req is not None else ("no stop", "api")
        return SafetyStop(self.reason or reason, self.source or source)

    def check(self) -> None:
        """Raise :class:`SafetyStop` when stopped (a pending request is carried out
        first: the caller is about to command motion)."""
        if self._request is not None:
            self._carry_out()
            raise self.error()

    # ------------------------------------------------------------------ phases
    def begin(self, phase: str) -> None:
        """``"alignment"`` (the tilt limit is on in contact), ``"sweep"`` (the image
        watchdog is on) or ``"idle"``."""
        if phase not in ("idle", "alignment", "sweep"):
            raise ValueError(f"phase: expected 'idle', 'alignment' or 'sweep', got {phase!r}")
        with self._poll_lock:
            now = self._clock()
            self._poll_streams(now)
            if phase != "alignment":
                self._tilt_ref = None
            if phase == "sweep" and self._image.arrival is not None:
                # frames not buffered before the sweep still count as arriving
                self._image.update(self._image_stamp(), now)
            self.phase = phase

    def touched(self, in_contact: bool) -> None:
        """Force mode entered (``True``: the tilt is referred to the pose now) or left."""
        with self._poll_lock:
            self._poll_streams(self._clock())
            self._tilt_ref = (
                self._history[-1][1][:3, 2].copy() if in_contact and self._history else None
            )

    def rebase_force(self) -> None:
        """Refer the force limits to the reading now (e.g. after a sensor bias)."""
        with self._poll_lock:
            w = self._wrench_sample()
            if w is not None and np.all(np.isfinite(w[1])):
                self._force_ref = w[1].copy()

    # ------------------------------------------------------------------ preflight
    def preflight(self) -> None:
        """Before any motion: every stream delivers fresh data (within its timeout).

        Raises
        ------
        DeviceError
            Naming each device (and its address) that is silent, e.g. an ultrasound
            port that is closed, before the robot moves.
        """
        lim = self.limits
        deadline = time.monotonic() + lim.preflight_timeout
        while True:
            with self._poll_lock:
                now = self._clock()
                self._poll_streams(now)
                silent = []
                for peek, stream, timeout, dev, role in (
                    (self._peek_pose, self._pose, lim.pose_timeout, self.robot, "robot"),
                    (self._peek_wrench, self._wrench, lim.force_timeout, self.sensor,
                     "force sensor"),
                    (self._peek_image, self._image, lim.image_timeout, self.images,
                     "image source"),
                ):
                    if peek is not None and stream.age(now) > timeout:
                        silent.append((dev, role, stream))
            if not silent:
                return
            if self.in_process or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        parts = []
        for dev, role, stream in silent:
            what = "no data" if stream.arrival is None else "no fresh data"
            parts.append(f"{_address(dev, role)}: {what} within {lim.preflight_timeout:g} s")
        raise PreflightError("; ".join(parts) + " (nothing was moved)")

    # ------------------------------------------------------------------ polling
    def _run(self) -> None:
        period = self.limits.period
        next_t = time.monotonic()
        while not self._closing.is_set():
            try:
                self.poll()
            except Exception:  # the monitor must keep running whatever a device does
                logger.exception("safety: poll failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -1.0:
                next_t = time.monotonic()
            self._closing.wait(max(0.0, delay))

    def _on_step(self, t: float) -> None:
        """The in-process robot's step listener: poll every period of robot time; raise
        the stop once, so that the running motion ends."""
        if t >= self._next_poll or self._request is not None:
            self._next_poll = t + self.limits.period
            self.poll()
        if self._stopped.is_set() and not self._raised:
            self._raised = True
            raise self.error()

    def poll(self) -> None:
        """One round of checks; a violation stops the robot (see :meth:`trip`)."""
        with self._poll_lock:
            if self._request is None:
                now = self._clock()
                self._poll_streams(now)
                reason = None if self._request is not None else self._check(now)
                self.peaks.polls += 1
                if reason is not None:
                    kind = reason.split(":", 1)[0]
                    self._request = (reason, "watchdog" if kind in _WATCHDOGS else "limit")
        if self._request is not None:
            self._carry_out()

    def _carry_out(self) -> None:
        with self._poll_lock:
            if self._stopped.is_set() or self._request is None:
                return
            self.reason, self.source = self._request
            self._stopped.set()
        logger.error("safety stop (%s): %s", self.source, self.reason)
        try:
            self.robot.stop()
        except Exception as exc:  # noqa: BLE001 - reported; the listeners still run
            logger.error("safety: robot.stop() failed: %s", exc)
        stop = self.error()
        for listener in list(self._listeners):
            try:
                listener(stop)
            except Exception:
                logger.exception("safety: stop listener %r failed", listener)

    # ------------------------------------------------------------------ checks
    def _wrench_sample(self) -> tuple[float, NDArray[np.float64]] | None:
        if self._peek_wrench is None:
            return None
        sample = self._peek_wrench()
        return None if sample is None else (float(sample[0]), np.asarray(sample[1], float))

    def _image_stamp(self) -> float | None:
        if self._peek_image is None:
            return None
        t = self._peek_image()
        return None if t is None else float(t)

    def _poll_streams(self, now: float) -> None:
        """Read the latest sample of each stream; note what is new.  A device whose
        connection is lost requests a stop (no data will come)."""
        try:
            self._read_streams(now)
        except DeviceError as exc:
            self._request = self._request or (f"stream lost: {exc}", "watchdog")

    def _read_streams(self, now: float) -> None:
        lim = self.limits
        if self._peek_pose is not None:
            t, pose = self._peek_pose()
            t = float(t)
            if self._pose.stamp is not None and t < self._pose.stamp - lim.clock_tolerance:
                self._request = self._request or (
                    f"robot clock went back by {self._pose.stamp - t:.3f} s (clock jump)",
                    "watchdog",
                )
            if self._pose.update(t, now):
                self._history.append((t, np.asarray(pose, dtype=np.float64)))
        sample = self._wrench_sample()
        if sample is not None and sample[0] != self._last_wrench_time:
            self._last_wrench_time = sample[0]
            if np.all(np.isfinite(sample[1])):
                self._wrench.update(sample[0], now)
                if self._force_ref is None:
                    self._force_ref = sample[1].copy()
                self._check_wrench(sample[1])
            else:
                self.peaks.non_finite += 1  # counts as missing: the watchdog decides
        self._image.update(self._image_stamp(), now)

    def _check_wrench(self, w: NDArray[np.float64]) -> None:
        lim = self.limits
        assert self._force_ref is not None
        d = w - self._force_ref
        f, m = float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
        self.peaks.force = max(self.peaks.force, f)
        self.peaks.torque = max(self.peaks.torque, m)
        if f > lim.max_force or m > lim.max_torque:
            self._over += 1
            if self._over == 1:
                self.peaks.spikes += 1
            if self._over >= lim.force_samples:
                what = (
                    f"contact force {f:.1f} N above {lim.max_force:g} N"
                    if f > lim.max_force
                    else f"contact torque {m:.2f} N m above {lim.max_torque:g} N m"
                )
                self._request = self._request or (
                    f"{what} on {self._over} consecutive F/T samples",
                    "limit",
                )
        else:
            if self._over == 1:
                logger.warning("safety: one F/T sample beyond the limits ignored (a spike)")
            self._over = 0

    def _check(self, now: float) -> str | None:
        lim = self.limits
        gaps = self.peaks.gaps
        streams = [
            ("pose", self._peek_pose, self._pose, lim.pose_timeout, "no robot pose"),
            ("force", self._peek_wrench, self._wrench, lim.force_timeout, "no finite F/T sample"),
        ]
        if self.phase == "sweep":
            streams.append(
                ("image", self._peek_image, self._image, lim.image_timeout, "no image frame")
            )
        for name, peek, stream, timeout, what in streams:
            if peek is None:
                continue
            age = stream.age(now)
            if stream.arrival is not None:
                gaps[name] = max(gaps.get(name, 0.0), age)
            if age > timeout:
                return (
                    f"watchdog: {what} for {min(age, 1e6) * 1e3:.0f} ms "
                    f"(limit {timeout * 1e3:.0f} ms)"
                )
        if self._pose.stamp is not None and self._wrench.stamp is not None:
            # The robot clock against the F/T clock mapped onto it: a slow drift (a lag
            # that grows with the load, up to CLOCK_DRIFT) is followed, a step is a jump.
            skew = self._pose.stamp - (self._wrench.stamp + self.sensor_clock_offset)
            if self._skew_ref is None:
                self._skew_ref = skew
            step = CLOCK_DRIFT * max(0.0, now - self._skew_at)
            self._skew_ref += min(max(skew - self._skew_ref, -step), step)
            self._skew_at = now
            if abs(skew - self._skew_ref) > lim.clock_tolerance:
                return (
                    f"clock jump: the robot clock and the F/T clock moved "
                    f"{skew - self._skew_ref:+.3f} s apart (tolerance {lim.clock_tolerance:g} s)"
                )
        if not self._history:
            return None
        t, pose = self._history[-1]
        p = pose[:3, 3]
        if self._box is not None:
            lo, hi = self._box
            if np.any(p < lo) or np.any(p > hi):
                mm = np.round(p * 1e3, 1).tolist()
                return (
                    f"workspace: TCP at {mm} mm left the box "
                    f"{np.round(lo * 1e3, 1).tolist()} .. {np.round(hi * 1e3, 1).tolist()} mm"
                )
        older = [h for h in self._history if h[0] <= t - 0.03]
        if older:
            t0, pose0 = older[-1]
            dt = t - t0
            v = float(np.linalg.norm(p - pose0[:3, 3])) / dt
            w = _angle(pose[:3, :3] @ pose0[:3, :3].T) / dt
            self.peaks.speed = max(self.peaks.speed, v)
            self.peaks.angular_speed = max(self.peaks.angular_speed, w)
            if v > lim.max_speed:
                return f"TCP speed {v * 1e3:.0f} mm/s above {lim.max_speed * 1e3:g} mm/s"
            if w > lim.max_angular_speed:
                return (
                    f"angular speed {math.degrees(w):.0f} deg/s above "
                    f"{math.degrees(lim.max_angular_speed):g} deg/s"
                )
        if self.phase == "alignment" and self._tilt_ref is not None:
            tilt = math.acos(max(-1.0, min(1.0, float(pose[:3, 2] @ self._tilt_ref))))
            self.peaks.tilt = max(self.peaks.tilt, tilt)
            if tilt > lim.max_tilt:
                return (
                    f"tilt {math.degrees(tilt):.1f} deg from where the probe touched, above "
                    f"{math.degrees(lim.max_tilt):g} deg"
                )
        return None


class GuardedRobot:
    """A robot whose motion commands go through a :class:`SafetyMonitor`.

    A motion is refused while the monitor is stopped, and a motion that fails because
    the monitor stopped the robot raises :class:`SafetyStop` (with the device's error
    as its cause).  Everything else is the robot's own (attribute access passes on).
    """

    def __init__(self, robot: Any, monitor: SafetyMonitor) -> None:
        self._robot = robot
        self._monitor = monitor

    @property
    def device(self) -> Any:
        """The robot itself."""
        return self._robot

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._robot, name)
        if name not in MOTIONS:
            return attr
        monitor = self._monitor

        def guarded(*args: Any, **kwargs: Any) -> Any:
            monitor.check()
            try:
                out = attr(*args, **kwargs)
                if name in ("enter_force_mode", "enter_force_tracking", "exit_force_mode"):
                    monitor.touched(name != "exit_force_mode")
                return out
            except SafetyStop:
                raise
            except DeviceError as exc:
                # a STOP from the monitor's thread ends the motion with the robot's error
                if monitor.tripped or monitor.wait_stopped(0.05):
                    raise monitor.error() from exc
                raise

        guarded.__name__ = name
        guarded.__doc__ = attr.__doc__
        return guarded

    def stop(self) -> None:
        """Stop now (always allowed)."""
        self._robot.stop()


@contextmanager
def stop_on_signals(
    trip: Callable[[str, str], None], signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
) -> Iterator[list[int]]:
    """While the block runs, SIGINT (Ctrl-C) and SIGTERM call ``trip(reason, source)``
    (e.g. ``session.emergency_stop``) instead of raising in the middle of a motion; the
    motion then ends with :class:`SafetyStop`.  A second signal of the same kind restores
    the handler from before and calls it (Ctrl-C twice: ``KeyboardInterrupt``).  Yields
    the list of signals received.  Outside the main thread it installs nothing.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, frame: Any) -> None:
        received.append(signum)
        name = signal.Signals(signum).name
        trip(f"{name} received", name)
        if received.count(signum) > 1:
            before = previous[signum]
            signal.signal(signum, before)
            if callable(before):  # Ctrl-C twice: KeyboardInterrupt, now
                before(signum, frame)

    for s in signals:
        signal.signal(s, handler)
    try:
        yield received
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
