"""The live feed: the session's devices behind tees that copy what they deliver to the page.

A device's ``drain()`` hands every sample since the last call to one consumer, the
acquisition (the alignment, the recorder).  To show the same streams live without taking
anything from it, the session's robot, F/T sensor and image source are replaced by tees:
a pump (its own thread on network devices, every ``period`` s) drains the real device
into a buffer kept for the acquisition's next ``drain()`` and publishes the newest
values to :class:`~usacq.gui.state.LiveState` (a downscaled JPEG of the latest frame, the
forces in the TCP frame, the pose, each device's rate).  Everything drained is kept for
the acquisition in order; the page only ever reads a snapshot.

On the in-process simulator motions advance simulated time in the caller's thread and
the devices must not be used by two threads at once: there the pump only runs while no
action holds ``exclusive`` (between actions), and during an action the acquisition's own
drains feed the page.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from usacq.devices.base import ImageFrame, PoseBatch, WrenchBatch
from usacq.gui.state import DeviceStatus, LiveState

__all__ = ["DeviceFeed", "TeeImages", "TeeRobot", "TeeSensor"]

#: Width of the live image sent to the page, pixels (the recording keeps every pixel).
LIVE_WIDTH = 320


class _Rate:
    """Samples per second over the last second, and the age of the latest."""

    def __init__(self) -> None:
        self._events: deque[tuple[float, int]] = deque()
        self._lock = threading.Lock()  # the pump adds, the page's thread reads
        self.last = -np.inf

    def add(self, n: int, now: float) -> None:
        if n:
            with self._lock:
                self._events.append((now, n))
                self.last = now

    def rate(self, now: float) -> float:
        with self._lock:
            while self._events and self._events[0][0] < now - 1.0:
                self._events.popleft()
            return float(sum(n for _, n in self._events))


class _Tee:
    """Forwards everything to the device; ``drain`` returns what the pump kept."""

    def __init__(self, inner: Any, feed: DeviceFeed) -> None:
        self._inner = inner
        self._feed = feed

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __setattr__(self, name: str, value: Any) -> None:
        # own state and properties here; anything else is the device's setting
        if name.startswith("_") or isinstance(getattr(type(self), name, None), property):
            object.__setattr__(self, name, value)
        else:
            setattr(self._inner, name, value)

    @property
    def inner(self) -> Any:
        """The device itself."""
        return self._inner


class TeeRobot(_Tee):
    """The robot: ``drain_poses`` returns every pose since its last call."""

    def drain_poses(self) -> PoseBatch:
        return self._feed.take_poses()


class TeeSensor(_Tee):
    """The F/T sensor: ``drain`` returns every record since its last call."""

    def drain(self) -> WrenchBatch:
        return self._feed.take_wrenches()


class TeeImages(_Tee):
    """The image source: ``drain`` returns every frame since its last call."""

    def drain(self) -> list[ImageFrame]:
        return self._feed.take_frames()

    @property
    def buffering(self) -> bool:
        """Whether frames are kept for :meth:`drain` (a session turns it off while nothing
        is recorded); the device itself keeps buffering so that the page still sees
        every frame, and the tee drops them instead."""
        return self._feed.keep_frames

    @buffering.setter
    def buffering(self, keep: bool) -> None:
        self._feed.set_keep_frames(bool(keep))

    def __getattr__(self, name: str) -> Any:
        if name == "skip" and hasattr(self._inner, "skip"):
            return self._feed.skip_frames
        if name in ("due", "render"):
            # A lazily rendering source is rendered by the pump (every frame while a
            # recording keeps them, the newest otherwise): the acquisition drains the tee.
            raise AttributeError(name)
        return getattr(self._inner, name)


def _encode_jpeg(image: NDArray[np.uint8], width: int = LIVE_WIDTH) -> bytes:
    """The frame downscaled to ``width`` pixels (aspect kept), as JPEG bytes."""
    h, w = image.shape[:2]
    small: Any = image
    if w > width:
        small = cv2.resize(
            image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA
        )
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return bytes(buf) if ok else b""


class DeviceFeed:
    """Tees for a session's three devices and the pump that feeds them (module docstring).

    Parameters
    ----------
    session : usacq.acquisition.Session
        Its ``robot``, ``sensor`` and ``images`` are replaced by tees.
    state : LiveState
    load : callable, optional
        Returns the probe-load model in use (``normal_align``'s calibration) or ``None``;
        with one, the forces shown are the contact force (load compensated).
    period : float, s
        Pump period.
    exclusive : threading.Lock, optional
        Held by whoever uses the devices otherwise (in-process devices): the pump skips
        a turn while it is held.
    """

    def __init__(
        self,
        session: Any,
        state: LiveState,
        load: Callable[[], Any] | None = None,
        period: float = 0.02,
        exclusive: threading.Lock | None = None,
    ) -> None:
        self.session = session
        self.state = state
        self.load = load or (lambda: None)
        self.period = float(period)
        self.robot, self.sensor, self.images = session.robot, session.sensor, session.images
        self._lock = threading.Lock()  # one pump at a time; the buffers below
        self._poses: list[PoseBatch] = []
        self._wrenches: list[WrenchBatch] = []
        self._frames: list[ImageFrame] = []
        self._rates = {"robot": _Rate(), "force_sensor": _Rate(), "image_source": _Rate()}
        self._pose: NDArray[np.float64] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.keep_frames = bool(getattr(self.images, "buffering", True))
        if hasattr(self.images, "buffering"):
            self.images.buffering = True  # the pump drains it; the tee decides what is kept
        session.robot = TeeRobot(self.robot, self)
        session.sensor = TeeSensor(self.sensor, self)
        session.images = TeeImages(self.images, self)
        self.exclusive = exclusive

    # ------------------------------------------------------------------ life cycle
    def start(self) -> DeviceFeed:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="usacq-gui-feed", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the pump and give the session its devices back."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        s = self.session
        s.robot, s.sensor, s.images = self.robot, self.sensor, self.images
        if hasattr(self.images, "buffering"):
            self.images.buffering = self.keep_frames

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            guard = self.exclusive
            if guard is not None and not guard.acquire(blocking=False):
                continue
            try:
                self.pump()
            except Exception as exc:  # noqa: BLE001 - a lost device shows as not connected
                self.state.log(f"live feed: {exc}")
                self._stop.wait(0.5)
            finally:
                if guard is not None:
                    guard.release()

    # ------------------------------------------------------------------ pump
    def pump(self) -> None:
        """Drain the devices into the buffers and publish the newest values."""
        with self._lock:
            poses = self.robot.drain_poses()
            wrenches = self.sensor.drain()
            frames, due = self._drain_images()
            if len(poses):
                self._poses.append(poses)
            if len(wrenches):
                self._wrenches.append(wrenches)
            if self.keep_frames:
                self._frames.extend(frames)
        now = time.monotonic()
        self._rates["robot"].add(len(poses), now)
        self._rates["force_sensor"].add(len(wrenches), now)
        self._rates["image_source"].add(due, now)
        if len(poses):
            self._pose = poses.tcp2base[-1]
            self.state.set_pose(self._pose)
        if len(wrenches):
            self._publish_forces(wrenches, now)
        if frames:
            image = frames[-1].image
            self.state.set_image(_encode_jpeg(image), (int(image.shape[0]), int(image.shape[1])))
        self.state.set_devices(self.status(now))

    def _drain_images(self) -> tuple[list[ImageFrame], int]:
        """The frames since the last drain, and how many were due.  A lazily rendering
        source (the in-process simulator: ``due()``, ``render()``) renders every frame
        only while they are kept for a recording, else only the newest, for the page."""
        due = getattr(self.images, "due", None)
        render = getattr(self.images, "render", None)
        if due is None or render is None:
            frames = self.images.drain()
            return frames, len(frames)
        requests = due()
        if self.keep_frames:
            return [render(r) for r in requests], len(requests)
        return ([render(requests[-1])] if requests else []), len(requests)

    def _publish_forces(self, w: WrenchBatch, now: float) -> None:
        from usacq.devices.force_coupling import CoupledForceSensor

        rig = self.session.rig
        cal = self.load()
        s2t = rig.sensor2tcp
        force = w.wrench[:, :3]
        over = self.session.sensor
        if isinstance(over, CoupledForceSensor) and isinstance(over.sensor, TeeSensor):
            # a coupling applied over the tee (the page's sensor calibration,
            # Session.apply_mounting): the plot shows what the session reads
            force = over.correct(force)
        if cal is not None and self._pose is not None:
            s2t = cal.sensor2tcp if cal.sensor2tcp is not None else s2t
            force = force - cal.load.predict_sensor(self._pose[None], s2t)[0]
        # the reaction on the probe in the TCP frame, negated: the force applied to the
        # tissue (+z_tcp pushes into it, the sign of the setpoint)
        tcp = -(force @ np.asarray(s2t)[:3, :3].T)
        times = now - (w.times[-1] - w.times)
        self.state.push_forces(times, tcp)

    def status(self, now: float | None = None) -> dict[str, DeviceStatus]:
        """Each device's connection, measured rate and counters."""
        now = time.monotonic() if now is None else now
        out = {}
        for role, dev in (
            ("robot", self.robot),
            ("force_sensor", self.sensor),
            ("image_source", self.images),
        ):
            r = self._rates[role]
            out[role] = DeviceStatus(
                role, _connected(dev), r.rate(now), now - r.last, _counters(dev)
            )
        return out

    # ------------------------------------------------------------------ consumers
    def take_poses(self) -> PoseBatch:
        self.pump()
        with self._lock:
            out, self._poses = PoseBatch.concatenate(self._poses), []
        return out

    def take_wrenches(self) -> WrenchBatch:
        self.pump()
        with self._lock:
            out, self._wrenches = WrenchBatch.concatenate(self._wrenches), []
        return out

    def take_frames(self) -> list[ImageFrame]:
        self.pump()
        with self._lock:
            out, self._frames = self._frames, []
        return out

    def set_keep_frames(self, keep: bool) -> None:
        """Keep frames for the acquisition's drains (recording) or drop them."""
        with self._lock:
            self.keep_frames = keep
            if not keep:
                self._frames = []

    def skip_frames(self) -> None:
        """Forget the frames so far (a lazily rendering source renders none of them)."""
        with self._lock:
            self._frames = []
            self.images.skip()


def _connected(dev: Any) -> bool:
    for name in ("connected", "is_running"):
        v = getattr(dev, name, None)
        if isinstance(v, bool):
            return v
    return True  # an in-process device is always there


def _counters(dev: Any) -> str:
    stats = getattr(dev, "stats", None)
    if stats is None or callable(stats):
        return ""
    parts = []
    for name in ("lost", "dropped_overflow"):
        v = getattr(stats, name, None)
        if isinstance(v, int):
            parts.append(f"{name.replace('_', ' ')} {v}")
    link = getattr(stats, "link", None)
    if link is not None and isinstance(getattr(link, "rx_lost", None), int):
        parts.append(f"wire lost {link.rx_lost}")
    return ", ".join(parts)
