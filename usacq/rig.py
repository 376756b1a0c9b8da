"""The lab's rig: probe, sensor mounting and TCP, image calibration, clocks, force limits.

One frozen :class:`Rig` record describes the physical set-up a session works with, built
from the configuration (``[probe]``, ``[mounting]``, ``[image_calibration]``, the clock
offsets, the Net F/T calibration file) and handed to the alignment, the sweeps and the
recording, on hardware and on the simulator alike.  The contact force setpoint has one
source, the sweep's (``[sweep] force_n``, :class:`usacq.acquisition.SweepConfig`), which
the alignment uses too, and one range check, :func:`check_force_setpoint`.  Its named
transforms live in one place, a
:class:`pytransform3d.transform_manager.TransformManager` over the frames
``sensor``, ``tcp``, ``flange`` and ``image`` (:meth:`Rig.transform` chains them):

>>> rig = Rig.nominal("linear")
>>> rig.transform("sensor", "tcp")[:3, 3]          # the sensor 200 mm behind the TCP
array([ 0. ,  0. , -0.2])

Frames (``docs/frames.md``): ``tcp`` at the centre of the probe face, ``z_tcp`` into the
tissue; ``sensor`` the F/T sensor's measurement frame; ``flange`` the robot's flange;
``image`` the B-mode image (PLUS ``Image``).  ``A2B`` maps coordinates in ``A`` to
coordinates in ``B``.

The nominal mounting is the paper's set-up (:func:`nominal_mounting`): the sensor on
the flange with its axes along the flange's, 35 mm out (ATI Gamma 33.3 mm plus an
adapter), the TCP ``ProbeGeometry.length`` further along the probe axis, and
``sensor2tcp`` with the paper's rotation ``[0 1 0; -1 0 0; 0 0 1]``.  A real rig
states its own in ``[mounting]`` (identified with ``usacq calibrate-sensor``,
``docs/acquisition.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pytransform3d.transform_manager import TransformManager

from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, as_transform, invert_transform

__all__ = [
    "FORCE_SETPOINT_MAX",
    "FRAMES",
    "MAX_COUPLING",
    "SENSOR_MOUNT_HEIGHT",
    "ProbeGeometry",
    "Rig",
    "RigError",
    "check_force_coupling",
    "check_force_setpoint",
    "nominal_mounting",
]

#: Flange to F/T sensor origin along ``z_flange`` of the nominal mounting (ATI Gamma
#: 33.3 mm + adapter), m.
SENSOR_MOUNT_HEIGHT = 0.035

#: The largest contact force setpoint, N (0 < F <= this): one limit for the alignment
#: and the sweep, below the simulated robot's 25 N safety stop.
FORCE_SETPOINT_MAX = 20.0

#: The named frames of a rig.
FRAMES = ("sensor", "tcp", "flange", "image")

_PROBE_KINDS = ("linear", "convex")


class RigError(ValueError):
    """An invalid rig description; the message names the field."""


def check_force_setpoint(value: object, where: str = "force") -> float:
    """The one range check of the contact force setpoint: ``0 < F <= 20`` N.

    Raises
    ------
    RigError
        Naming ``where`` and the value.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RigError(f"{where}: expected a force in N, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0.0 < v <= FORCE_SETPOINT_MAX):
        raise RigError(f"{where}: expected 0 < force <= {FORCE_SETPOINT_MAX:g} N, got {value!r}")
    return v


@dataclass(frozen=True)
class ProbeGeometry:
    """Geometry of the probe face in the TCP frame.

    Attributes
    ----------
    name : str
        Model, e.g. ``"L14-5/38"``.
    kind : {"linear", "convex"}
    face_length : float, m
        Extent of the face along ``x_tcp`` (the array, in-plane).
    face_width : float, m
        Extent along ``y_tcp`` (elevation, out-of-plane).
    face_radius : float, m
        Radius of curvature of the face in the x-z plane; ``inf`` for a flat face.
    edge_radius : float, m
        Radius of the rounded edges around the face.
    length : float, m
        Distance from the F/T sensor origin to the TCP along the probe axis (``|C|``).
    """

    name: str
    kind: str
    face_length: float
    face_width: float
    face_radius: float
    edge_radius: float
    length: float

    def __post_init__(self) -> None:
        if self.kind not in _PROBE_KINDS:
            raise RigError(f"probe.kind: expected one of {_PROBE_KINDS}, got {self.kind!r}")
        for key in ("face_length", "face_width", "edge_radius", "length"):
            v = float(getattr(self, key))
            if not (math.isfinite(v) and v >= 0):
                raise RigError(f"probe.{key}: expected a finite length >= 0 m, got {v}")
            object.__setattr__(self, key, v)
        r = float(self.face_radius)
        if not (r > 0):
            raise RigError(f"probe.face_radius: expected > 0 m (inf for flat), got {r}")
        object.__setattr__(self, "face_radius", r)

    @classmethod
    def linear_l14_5(cls) -> ProbeGeometry:
        """BK L14-5/38-like linear probe: flat 50 x 13 mm face."""
        return cls("L14-5/38", "linear", 0.050, 0.013, math.inf, 0.002, 0.20)

    @classmethod
    def convex_c5_2(cls) -> ProbeGeometry:
        """BK C5-2/60-like convex probe: 60 mm radius arc, about 56 mm chord."""
        return cls("C5-2/60", "convex", 0.056, 0.018, 0.060, 0.003, 0.22)

    @classmethod
    def by_name(cls, name: str) -> ProbeGeometry:
        """``"linear"`` or ``"convex"`` (the two probes of the paper)."""
        if name == "linear":
            return cls.linear_l14_5()
        if name == "convex":
            return cls.convex_c5_2()
        raise RigError(f"probe: expected 'linear' or 'convex', got {name!r}")


#: Largest plausible deviation of a coupling entry from the identity: a sensor whose
#: axes couple by more than 5 % is miscalibrated, not something to correct for.
MAX_COUPLING = 0.05


def check_force_coupling(value: ArrayLike, name: str = "force_coupling") -> NDArray[np.float64]:
    """``value`` as a (3, 3) symmetric coupling near the identity (RigError otherwise).

    The rig's force coupling ``P`` (``usacq.devices.force_coupling``): the sensor reads
    ``P f`` for a force ``f`` along its own axes.
    """
    try:
        p = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigError(f"{name}: expected a 3 x 3 matrix of numbers, got {value!r}") from None
    if p.shape != (3, 3) or not np.all(np.isfinite(p)):
        raise RigError(f"{name}: expected a finite 3 x 3 matrix, got shape {p.shape}")
    if not np.allclose(p, p.T, atol=1e-9):
        raise RigError(f"{name}: expected a symmetric matrix (the rotation is in sensor2tcp)")
    dev = float(np.abs(p - np.eye(3)).max())
    if dev > MAX_COUPLING:
        raise RigError(
            f"{name}: an entry is {dev:.3f} off the identity (at most {MAX_COUPLING}): "
            "not a coupling of a calibrated sensor"
        )
    return p


def nominal_mounting(probe: ProbeGeometry) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``sensor2tcp`` and ``tcp2flange`` of the paper's set-up (module docstring), (4, 4)."""
    s2t = np.eye(4)
    s2t[:3, :3] = SENSOR2TCP_ROTATION_PAPER
    s2t[:3, 3] = [0.0, 0.0, -probe.length]  # sensor origin behind the TCP on the probe axis
    s2f = np.eye(4)
    s2f[:3, 3] = [0.0, 0.0, SENSOR_MOUNT_HEIGHT]
    return s2t, s2f @ invert_transform(s2t)


def _rigid(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        out = as_transform(value, name)
    except ValueError as exc:
        raise RigError(str(exc)) from None
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Rig:
    """The physical set-up of a session (module docstring).

    Attributes
    ----------
    probe : ProbeGeometry
    sensor2tcp : (4, 4) float
        F/T sensor frame to TCP frame.
    tcp2flange : (4, 4) float
        TCP frame to flange frame (the robot's tool).
    image2probe : (4, 4) float or None
        Image (pixels scaled to m, PLUS ``Image``) to TCP; ``None`` when the image
        source gives the pose of each frame.
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + sensor_clock_offset``.
    image_temporal_calibration : float, s
        ``robot_time = image_time + image_temporal_calibration``.
    netft_calibration_file : str or None
        A ``netftapi2.xml`` to read the Net F/T calibration from instead of the sensor.
    force_coupling : (3, 3) float or None
        The sensor's identified axis coupling (:func:`check_force_coupling`,
        ``usacq calibrate-sensor``); the session reads the sensor through it.
    """

    probe: ProbeGeometry
    sensor2tcp: NDArray[np.float64]
    tcp2flange: NDArray[np.float64]
    image2probe: NDArray[np.float64] | None = None
    sensor_clock_offset: float = 0.0
    image_temporal_calibration: float = 0.0
    netft_calibration_file: str | None = None
    force_coupling: NDArray[np.float64] | None = None
    _tm: TransformManager = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.probe, ProbeGeometry):
            raise RigError(f"probe: expected a ProbeGeometry, got {type(self.probe).__name__}")
        object.__setattr__(self, "sensor2tcp", _rigid(self.sensor2tcp, "sensor2tcp"))
        object.__setattr__(self, "tcp2flange", _rigid(self.tcp2flange, "tcp2flange"))
        if self.image2probe is not None:
            object.__setattr__(self, "image2probe", _rigid(self.image2probe, "image2probe"))
        if self.force_coupling is not None:
            p = check_force_coupling(self.force_coupling)
            p.setflags(write=False)
            object.__setattr__(self, "force_coupling", p)
        for key in ("sensor_clock_offset", "image_temporal_calibration"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise RigError(f"{key}: expected a finite time in s, got {v!r}")
            object.__setattr__(self, key, float(v))
        tm = TransformManager(strict_check=True, check=True)
        tm.add_transform("sensor", "tcp", np.array(self.sensor2tcp))
        tm.add_transform("tcp", "flange", np.array(self.tcp2flange))
        if self.image2probe is not None:
            tm.add_transform("image", "tcp", np.array(self.image2probe))
        object.__setattr__(self, "_tm", tm)

    @classmethod
    def nominal(cls, probe: str | ProbeGeometry = "linear", **changes: object) -> Rig:
        """The paper's set-up for a probe (:func:`nominal_mounting`), with ``changes``."""
        pr = ProbeGeometry.by_name(probe) if isinstance(probe, str) else probe
        s2t, t2f = nominal_mounting(pr)
        kw: dict[str, object] = {"sensor2tcp": s2t, "tcp2flange": t2f}
        kw.update(changes)
        return cls(pr, **kw)  # type: ignore[arg-type]

    @property
    def frames(self) -> tuple[str, ...]:
        """The frames this rig knows (``image`` only with an image calibration)."""
        return tuple(f for f in FRAMES if f != "image" or self.image2probe is not None)

    def transform(self, source: str, target: str) -> NDArray[np.float64]:
        """``source2target``, (4, 4), chained through the rig's transforms.

        Raises
        ------
        RigError
            For a frame the rig does not know.
        """
        for name in (source, target):
            if name not in self.frames:
                raise RigError(f"frame {name!r}: this rig knows {', '.join(self.frames)}")
        return np.asarray(self._tm.get_transform(source, target), dtype=np.float64)
