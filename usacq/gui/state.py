"""What the page shows, as one thread-safe latest-value snapshot.

The acquisition writes here from its own threads (the device pump, the worker running an
action); the page reads a copy on its timers.  Nothing here waits for the page: a busy
or absent browser never slows the acquisition, it only sees an older snapshot.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DeviceStatus", "LiveState", "RotationCurve"]


@dataclass(frozen=True)
class DeviceStatus:
    """One device as the page shows it.

    Attributes
    ----------
    role : {"robot", "force_sensor", "image_source"}
    connected : bool
    rate : float, Hz
        Samples (poses, F/T records, frames) received over the last second.
    age : float, s
        Since the latest sample (``inf`` before the first).
    detail : str
        The device's own counters (lost, dropped), one line.
    """

    role: str
    connected: bool
    rate: float
    age: float
    detail: str = ""

    @property
    def fresh(self) -> bool:
        """Connected, and a sample within the last half second."""
        return self.connected and self.age < 0.5


@dataclass(frozen=True)
class RotationCurve:
    """One contact rotation of an alignment, ready to draw.

    Attributes
    ----------
    kind : {"out_of_plane", "in_plane"}
    label : str
        The lateral force drawn (``F_y`` for a rotation about ``x_tcp``).
    angle_deg : (n,) float
        Measured rotation angle from the first pose.
    force : (n,) float, N
        Compensated lateral reaction force in the TCP frame.
    fit_angle_deg, fit_force : (m,) float
        The estimator's model over the range (empty when it has none).
    zero_deg : float
        The estimated zero crossing.
    verdict : str
    true_zero_deg : float or None
        Where the true normal's zero crossing is (simulator).
    """

    kind: str
    label: str
    angle_deg: NDArray[np.float64]
    force: NDArray[np.float64]
    fit_angle_deg: NDArray[np.float64]
    fit_force: NDArray[np.float64]
    zero_deg: float
    verdict: str
    true_zero_deg: float | None = None


@dataclass
class _Forces:
    times: deque[float] = field(default_factory=lambda: deque(maxlen=3000))
    tcp: deque[NDArray[np.float64]] = field(default_factory=lambda: deque(maxlen=3000))


class LiveState:
    """The latest of everything, under one lock (see the module docstring).

    Writers call the ``set_*`` / ``push_*`` methods; readers call :meth:`snapshot`.
    """

    def __init__(self, force_window: float = 10.0) -> None:
        self._lock = threading.Lock()
        self.force_window = float(force_window)
        self._image: bytes | None = None  # JPEG of the latest frame, downscaled
        self._image_number = 0
        self._image_shape: tuple[int, int] = (0, 0)
        self._forces = _Forces()
        self._setpoint: float | None = None
        self._pose: NDArray[np.float64] | None = None
        self._devices: dict[str, DeviceStatus] = {}
        self._rotations: dict[str, RotationCurve] = {}
        self._values: dict[str, Any] = {}
        self._progress: dict[str, tuple[int, int]] = {}
        self._log: deque[str] = deque(maxlen=200)
        self._files: dict[str, str] = {}
        self.version = 0  # bumped on every change the page redraws slowly (results)

    # ------------------------------------------------------------------ writers
    def set_image(self, jpeg: bytes, shape: tuple[int, int]) -> None:
        with self._lock:
            self._image = jpeg
            self._image_shape = shape
            self._image_number += 1

    def push_forces(self, times: NDArray[np.float64], tcp: NDArray[np.float64]) -> None:
        """F/T samples as ``(n,)`` host seconds and ``(n, 3)`` forces in the TCP frame, N."""
        with self._lock:
            self._forces.times.extend(times.tolist())
            self._forces.tcp.extend(tcp)

    def set_setpoint(self, force: float | None) -> None:
        with self._lock:
            self._setpoint = force

    def set_pose(self, tcp2base: NDArray[np.float64]) -> None:
        with self._lock:
            self._pose = np.array(tcp2base, dtype=np.float64)

    def set_devices(self, devices: dict[str, DeviceStatus]) -> None:
        with self._lock:
            self._devices = dict(devices)

    def set_rotation(self, curve: RotationCurve) -> None:
        with self._lock:
            self._rotations[curve.kind] = curve
            self.version += 1

    def clear_rotations(self) -> None:
        with self._lock:
            self._rotations.clear()
            self.version += 1

    def set_value(self, key: str, value: Any) -> None:
        """A result the page shows (``estimate``, ``lambda``, ``slices``, ``busy``...)."""
        with self._lock:
            self._values[key] = value
            self.version += 1

    def set_progress(self, name: str, done: int, total: int) -> None:
        with self._lock:
            self._progress[name] = (int(done), int(total))

    def set_file(self, role: str, path: str) -> None:
        with self._lock:
            self._files[role] = path
            self.version += 1

    def log(self, line: str) -> None:
        with self._lock:
            self._log.append(line)

    # ------------------------------------------------------------------ reader
    def snapshot(self) -> dict[str, Any]:
        """A copy of everything; the force history as arrays over the last window."""
        with self._lock:
            t = np.fromiter(self._forces.times, dtype=np.float64)
            f = np.array(self._forces.tcp, dtype=np.float64).reshape(-1, 3)
            now = time.monotonic()
            keep = t >= now - self.force_window
            return {
                "image": self._image,
                "image_number": self._image_number,
                "image_shape": self._image_shape,
                "force_t": t[keep] - now,
                "force_tcp": f[keep],
                "setpoint": self._setpoint,
                "pose": None if self._pose is None else self._pose.copy(),
                "devices": dict(self._devices),
                "rotations": dict(self._rotations),
                "values": dict(self._values),
                "progress": dict(self._progress),
                "log": list(self._log),
                "files": dict(self._files),
                "version": self.version,
            }
