"""Device interfaces: what normal_align, control and acquisition may rely on.

Both the real backends (OpenIGTLink robot bridge, ATI Net F/T over UDP, an
ultrasound machine over OpenIGTLink) and the simulator implement these
protocols, so one code path runs on hardware and on the simulator.

Motion commands *block* until the motion has finished (or failed).  On hardware
that takes real time while the streams are collected in the background; on the
simulator it advances simulated time.  Measurements are *drained*: each call to
``drain()`` returns every sample received since the previous call, in order, so
nothing is lost between calls.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from usacq.rig import Rig

__all__ = [
    "DeviceSet",
    "DeviceError",
    "ForceSensor",
    "ImageFrame",
    "ImageSource",
    "PoseBatch",
    "Robot",
    "WrenchBatch",
]


class DeviceError(RuntimeError):
    """A device refused a command, lost its connection, or hit a safety limit."""


@dataclass(frozen=True)
class PoseBatch:
    """Robot poses in arrival order.

    Attributes
    ----------
    times : (n,) float, s, robot clock
    tcp2base : (n, 4, 4) float
    """

    times: NDArray[np.float64]
    tcp2base: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @staticmethod
    def concatenate(batches: list[PoseBatch]) -> PoseBatch:
        if not batches:
            return PoseBatch(np.zeros(0), np.zeros((0, 4, 4)))
        return PoseBatch(
            np.concatenate([b.times for b in batches]),
            np.concatenate([b.tcp2base for b in batches]),
        )


@dataclass(frozen=True)
class WrenchBatch:
    """F/T samples in arrival order.

    Attributes
    ----------
    times : (m,) float, s, on the source's clock (the simulator's sensor clock;
        host ``time.monotonic`` receive time for a Net F/T)
    wrench : (m, 6) float, ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the sensor frame, N and N m
    """

    times: NDArray[np.float64]
    wrench: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @staticmethod
    def concatenate(batches: list[WrenchBatch]) -> WrenchBatch:
        if not batches:
            return WrenchBatch(np.zeros(0), np.zeros((0, 6)))
        return WrenchBatch(
            np.concatenate([b.times for b in batches]),
            np.concatenate([b.wrench for b in batches]),
        )


@dataclass(frozen=True)
class ImageFrame:
    """One B-mode frame as a source delivers it.

    Attributes
    ----------
    image : (H, W) uint8
        Row 0 is the shallowest row (near the transducer), column 0 the marked side
        (PLUS ``MF`` orientation).
    timestamp : float, s
        On the source's clock (acquisition time when the source reports it).
    spacing : (2,) float, m
        Pixel size along columns (x, lateral) and rows (y, depth).
    image2probe : (4, 4) float or None
        Where the source places the image relative to the probe (an IGTL IMAGE's
        embedded matrix, or the simulator's geometry); the session's calibration
        applies when ``None``.
    frame_number : int
        Source's own counter (gaps mean dropped frames).
    device : str
        Source device name (``Image_Probe``, ``Image_Reference``...).
    extras : dict
        Anything else the source knows (simulator ground truth, metadata).
    """

    image: NDArray[np.uint8]
    timestamp: float
    spacing: tuple[float, float]
    image2probe: NDArray[np.float64] | None = None
    frame_number: int = 0
    device: str = "Image"
    extras: dict[str, object] = field(default_factory=dict)


@runtime_checkable
class ImageSource(Protocol):
    """An ultrasound machine (or PLUS server, or the simulator) streaming B-mode frames."""

    def drain(self) -> list[ImageFrame]:
        """All frames since the previous call, oldest first."""
        ...


@runtime_checkable
class ForceSensor(Protocol):
    """A 6-axis force/torque sensor streaming on its own clock."""

    def drain(self) -> WrenchBatch:
        """All samples since the previous call, oldest first."""
        ...

    def bias(self) -> None:
        """Zero the sensor at its current reading (hardware bias / tare)."""
        ...


@runtime_checkable
class Robot(Protocol):
    """A 7-DOF arm holding the probe, commanded in the TCP frame.

    Angles are radians, lengths metres, forces newtons.
    """

    def current_pose(self) -> NDArray[np.float64]:
        """Latest measured ``tcp2base``, (4, 4)."""
        ...

    def drain_poses(self) -> PoseBatch:
        """All pose samples since the previous call, oldest first."""
        ...

    def now(self) -> float:
        """Current time on the robot clock, s."""
        ...

    def move_to(self, tcp2base: NDArray[np.float64], speed: float = 0.02) -> None:
        """Position-controlled Cartesian move to ``tcp2base`` (linear speed, m/s). Blocks."""
        ...

    def enter_force_mode(self, force: float, stiffness: float = 500.0) -> None:
        """1-DOF compliant control along ``z_tcp`` holding ``force`` (N), eq. (15).

        The other five degrees of freedom stay position-controlled.  Blocks until the
        contact force has settled.
        """
        ...

    def enter_force_tracking(self, force: float, normal_tracking: bool = False) -> None:
        """Force tracking along ``z_tcp`` holding ``force`` (N), the sweeps' default.

        Unlike eq. (15) there is no spring about a fixed ``P_0``: an outer force loop
        moves the reference along ``z_tcp`` (bounded rate, bounded travel) until the
        measured contact force equals ``force``, wherever the surface goes; the other
        five degrees of freedom stay position-controlled.  With ``normal_tracking``,
        small rotations about ``x_tcp`` / ``y_tcp`` through the TCP during linear
        motions keep the lateral-force ratio at its value at the start of the motion,
        so the probe keeps its angle to the local normal.  Blocks until the contact
        force has settled (``docs/protocol.md``, ``FORCE_TRACK``).
        """
        ...

    def exit_force_mode(self) -> None:
        """Back to pure position control at the current pose."""
        ...

    def rotate(
        self,
        axis: Literal["x", "y", "z"],
        angle: float,
        angular_velocity: float,
    ) -> None:
        """Fan rotation about a TCP axis through the TCP (the contact point). Blocks.

        ``angle`` is relative to the current orientation; under force mode the contact
        force is held during the rotation.
        """
        ...

    def move_linear(self, displacement_tcp: NDArray[np.float64], speed: float) -> None:
        """Straight-line move of the TCP by ``displacement_tcp`` (m, in the TCP frame at
        the start of the move), orientation held; force mode, if active, stays active. Blocks.
        """
        ...

    def wait(self, duration: float) -> None:
        """Hold the current command for ``duration`` seconds (streams keep flowing)."""
        ...

    def stop(self) -> None:
        """Stop all motion now."""
        ...


@dataclass(frozen=True, eq=False)
class DeviceSet:
    """What a backend that owns every role (the simulator) hands to a session.

    Attributes
    ----------
    robot : Robot
    force_sensor : ForceSensor
    image_source : ImageSource
    rig : usacq.rig.Rig
        The set-up these devices are (for the simulator: its own mounting).
    extras : dict
        Passed to plugin hooks (e.g. the simulator's ground truth).
    closers : list of callables
        Called when the session closes.
    in_process : bool
        The devices advance simulated time in the caller's thread.
    config_changes : dict
        Fields of the session configuration the backend settles (e.g. the probe).
    """

    robot: Robot
    force_sensor: ForceSensor
    image_source: ImageSource
    rig: Rig
    extras: dict[str, Any] = field(default_factory=dict)
    closers: list[Callable[[], None]] = field(default_factory=list)
    in_process: bool = False
    config_changes: dict[str, Any] = field(default_factory=dict)
