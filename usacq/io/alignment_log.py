"""Alignment logs: what a fan rotation records, in a versioned HDF5 file.

A log holds one or more rotations (a free-air calibration rotation, the
out-of-plane rotation about ``x_tcp``, the in-plane rotation about ``y_tcp``),
each with

* ``tcp2base`` poses on the robot clock (about 100 Hz),
* the raw wrench in the sensor frame on the sensor clock (about 83 Hz),
* the command that produced it (axis, range, angular velocity, force setpoint),

plus the probe geometry, the ``sensor2tcp`` mounting, the TCP offset, the clock
offset estimate between the streams, and an optional ground-truth normal.

The layout is documented in ``docs/formats.md``; HDF5 was chosen so that a lab
can open a log with HDFView, MATLAB (``h5read``), or pandas/h5py without usacq.
Writes are atomic (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq import __version__
from usacq.geometry import as_transform, as_transforms, as_unit_vector, as_vector3
from usacq.rig import ProbeGeometry, RigError

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "AlignmentLog",
    "AlignmentLogError",
    "RotationCommand",
    "RotationRecord",
    "check_rotation_motion",
    "read_alignment_log",
    "write_alignment_log",
]

FORMAT_NAME = "usacq-alignment-log"
FORMAT_VERSION = 3

RotationKind = Literal["free_air", "static_free_air", "static_contact", "out_of_plane", "in_plane"]
#: ``static_free_air`` (version 2): a reading held still in free air, from which the
#: sensor offset is refreshed before a contact.  ``static_contact`` (version 3): held
#: still in contact on the estimated normal, from which the centre of pressure is read.
_KINDS = ("free_air", "static_free_air", "static_contact", "out_of_plane", "in_plane")
_STATIC_KINDS = ("static_free_air", "static_contact")
_AXES = ("x", "y", "z")
#: Fastest plausible fan rotation, rad/s (a protocol allows 0.5): a larger command is
#: almost always deg/s written as rad/s.
MAX_ANGULAR_VELOCITY = 2.0
#: Commanded and measured rotation speeds must agree within this factor.
_SPEED_FACTOR = 4.0
#: Least part of a rotation's pose time span its force samples must cover (robot clock).
MIN_STREAM_OVERLAP = 0.5
#: Least angle a contact rotation sweeps about its axis, rad (the protocols sweep 6 deg
#: and more): less leaves the estimators' fits without a lever (static poses).
MIN_CONTACT_SWEEP = math.radians(1.0)
#: Least share of a rotation about its declared axis (squared rotation vectors).
MIN_AXIS_SHARE = 0.5
_CONTACT_ROTATIONS = ("out_of_plane", "in_plane")
_FREE_AIR_KINDS = ("free_air", "static_free_air")
# Plausibility bounds, generous against what a fan rotation with an ultrasound probe on
# an F/T sensor sees (a few N of weight, 2-20 N of contact, a probe 0.2 m long): a value
# beyond them is almost surely in another unit (mN, N mm, mm).
#: Largest contact force setpoint, N.
MAX_FORCE_SETPOINT = 100.0
#: Largest median force magnitude of a free-air record (weight + sensor offset), N.
MAX_FREE_AIR_FORCE = 200.0
#: Largest median force magnitude of a contact record, N.
MAX_CONTACT_FORCE = 1000.0
#: Largest median torque magnitude of any record, N m.
MAX_TORQUE = 30.0
#: Largest translation of ``sensor2tcp`` and ``tcp2flange``, m.
MAX_MOUNTING_OFFSET = 1.0
#: Largest TCP distance from the base origin, m.
MAX_TCP_POSITION = 10.0


class AlignmentLogError(ValueError):
    """A log file or record is invalid; the message names the file and field."""


def _fail(where: str, msg: str) -> AlignmentLogError:
    return AlignmentLogError(f"{where}: {msg}")


@dataclass(frozen=True)
class RotationCommand:
    """The fan rotation the robot was asked to perform.

    Attributes
    ----------
    kind : {"free_air", "static_free_air", "static_contact", "out_of_plane", "in_plane"}
        ``static_free_air``: held still in free air (angles and speed 0);
        ``static_contact``: held still in contact (angles and speed 0, the force set).
    axis : {"x", "y", "z"}
        TCP axis of the rotation (``x`` for out-of-plane, ``y`` for in-plane).
    start_angle, end_angle : float, rad
        Relative to the orientation at which the command was issued.
    angular_velocity : float, rad/s
        Commanded speed, > 0.
    force_setpoint : float, N
        Contact force held along ``z_tcp`` (0 for a free-air rotation).
    back_and_forth : bool
        The rotation went from start to end and back to start in one record.
    """

    kind: str
    axis: str
    start_angle: float
    end_angle: float
    angular_velocity: float
    force_setpoint: float
    back_and_forth: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise _fail("command.kind", f"expected one of {_KINDS}, got {self.kind!r}")
        if self.axis not in _AXES:
            raise _fail("command.axis", f"expected one of {_AXES}, got {self.axis!r}")
        for key in ("start_angle", "end_angle", "angular_velocity", "force_setpoint"):
            v = float(getattr(self, key))
            if not math.isfinite(v):
                raise _fail(f"command.{key}", f"not finite: {v}")
            object.__setattr__(self, key, v)
        static = self.kind in _STATIC_KINDS
        if self.angular_velocity < 0 or (self.angular_velocity == 0 and not static):
            raise _fail(
                "command.angular_velocity", f"expected > 0 rad/s, got {self.angular_velocity}"
            )
        if self.angular_velocity > MAX_ANGULAR_VELOCITY:
            raise _fail(
                "command.angular_velocity",
                f"{self.angular_velocity:g} rad/s is implausible for a fan rotation "
                f"(at most {MAX_ANGULAR_VELOCITY:g}; deg/s given as rad/s?)",
            )
        object.__setattr__(self, "back_and_forth", bool(self.back_and_forth))
        if self.force_setpoint < 0:
            raise _fail("command.force_setpoint", f"expected >= 0 N, got {self.force_setpoint}")


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.setflags(write=False)
    return a


def _times(value: ArrayLike, where: str, minimum: int) -> NDArray[np.float64]:
    t = np.asarray(value, dtype=np.float64)
    if t.ndim != 1:
        raise _fail(where, f"expected shape (n,), got {t.shape}")
    if t.shape[0] < minimum:
        raise _fail(where, f"expected at least {minimum} samples, got {t.shape[0]}")
    if not np.all(np.isfinite(t)):
        raise _fail(where, f"{int(np.count_nonzero(~np.isfinite(t)))} non-finite timestamp(s)")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise _fail(where, f"timestamps not strictly increasing at sample {i}")
    return _readonly(t.copy())


def rotation_angle(tcp2base: NDArray[np.float64], axis: str) -> NDArray[np.float64]:
    """Rotation angle about a TCP axis from the first pose, (n,) rad (rotation vector
    component of ``R_0^T R``)."""
    from scipy.spatial.transform import Rotation

    rel = np.einsum("ji,njk->nik", tcp2base[0, :3, :3], tcp2base[:, :3, :3])
    return np.asarray(Rotation.from_matrix(rel).as_rotvec()[:, _AXES.index(axis)])


def _check_speed(
    cmd: RotationCommand, t: NDArray[np.float64], poses: NDArray[np.float64], where: str
) -> None:
    """The commanded speed against the one the poses show (units: deg/s vs rad/s).

    The measured speed is the 90th percentile of ``|d phi / dt|`` over 0.1 s steps; a
    record that hardly rotates (< 0.5 deg) is not checked.
    """
    phi = rotation_angle(poses, cmd.axis)
    if cmd.angular_velocity == 0 or float(np.ptp(phi)) < math.radians(0.5) or t[-1] - t[0] < 0.2:
        return
    grid = np.arange(t[0], t[-1], 0.1)
    v = np.abs(np.diff(np.interp(grid, t, phi))) / 0.1
    measured = float(np.percentile(v, 90))
    ratio = cmd.angular_velocity / max(measured, 1e-9)
    if not 1.0 / _SPEED_FACTOR <= ratio <= _SPEED_FACTOR:
        hint = " (deg/s given as rad/s?)" if 30 < ratio < 120 else ""
        raise _fail(
            f"{where}.angular_velocity",
            f"commanded {cmd.angular_velocity:.4g} rad/s but the poses rotate at "
            f"{measured:.4g} rad/s about {cmd.axis}_tcp{hint}",
        )


def _check_units(rec: RotationRecord) -> None:
    """Setpoint, wrench and positions in SI units (the bounds above)."""
    w, cmd = rec.where, rec.command
    fc = cmd.force_setpoint
    if cmd.kind in _FREE_AIR_KINDS:
        if fc != 0.0:
            raise _fail(
                f"{w}.force_setpoint",
                f"expected 0 N for a {cmd.kind} rotation (no contact), got {fc:g} N",
            )
    elif not 0.0 < fc <= MAX_FORCE_SETPOINT:
        hint = " (mN given as N?)" if fc > MAX_FORCE_SETPOINT else ""
        raise _fail(
            f"{w}.force_setpoint",
            f"{fc:g} N, but a contact rotation ({cmd.kind}) holds a force > 0 and at most "
            f"{MAX_FORCE_SETPOINT:g} N{hint}",
        )
    force = float(np.median(np.linalg.norm(rec.wrench[:, :3], axis=1)))
    if cmd.kind in _FREE_AIR_KINDS:
        limit, what = MAX_FREE_AIR_FORCE, "in free air (weight and sensor offset)"
    else:
        limit, what = MAX_CONTACT_FORCE, "in contact"
    if force > limit:
        raise _fail(
            f"{w}/wrench",
            f"median force {force:.4g} N {what} is implausible for an F/T sensor on an "
            f"ultrasound probe (at most {limit:g} N; mN given as N?)",
        )
    torque = float(np.median(np.linalg.norm(rec.wrench[:, 3:], axis=1)))
    if torque > MAX_TORQUE:
        raise _fail(
            f"{w}/wrench",
            f"median torque {torque:.4g} N m is implausible for an F/T sensor on an "
            f"ultrasound probe (at most {MAX_TORQUE:g} N m; N mm given as N m?)",
        )
    far = float(np.max(np.linalg.norm(rec.tcp2base[:, :3, 3], axis=1)))
    if far > MAX_TCP_POSITION:
        raise _fail(
            f"{w}/tcp2base",
            f"the TCP lies up to {far:.4g} m from the base origin; translations are in "
            f"metres (at most {MAX_TCP_POSITION:g} m expected; mm given as m?)",
        )


def check_rotation_motion(record: RotationRecord) -> None:
    """Refuse a rotation that does not rotate about its declared axis.

    For ``free_air``, ``out_of_plane`` and ``in_plane`` records that turn by more than
    :data:`MIN_CONTACT_SWEEP`, at least :data:`MIN_AXIS_SHARE` of the rotation (the
    squared rotation vectors of ``R_0^T R`` summed over the poses) must be about the
    declared axis: a wrong ``axis`` makes every estimator read the wrong lateral force.
    An ``out_of_plane`` or ``in_plane`` record must moreover sweep at least
    :data:`MIN_CONTACT_SWEEP` about its axis: static poses leave every estimator's fit
    against the angle singular.  Raises AlignmentLogError naming the record
    (``record.where``).
    """
    from scipy.spatial.transform import Rotation

    cmd = record.command
    if cmd.kind in _STATIC_KINDS:
        return
    r = record.tcp2base[:, :3, :3]
    rv = Rotation.from_matrix(np.einsum("ji,njk->nik", r[0], r)).as_rotvec()
    a = _AXES.index(cmd.axis)
    if float(np.max(np.linalg.norm(rv, axis=1))) >= MIN_CONTACT_SWEEP:
        share = np.sum(rv**2, axis=0) / float(np.sum(rv**2))
        if share[a] < MIN_AXIS_SHARE:
            main = _AXES[int(np.argmax(share))]
            parts = "/".join(f"{100 * v:.0f}%" for v in share)
            raise _fail(
                f"{record.where}.axis",
                f"the poses rotate mainly about {main}_tcp, not the declared {cmd.axis}_tcp "
                f"(share of the rotation about x/y/z_tcp: {parts}; at least "
                f"{MIN_AXIS_SHARE:.0%} expected about the axis)",
            )
    if cmd.kind not in _CONTACT_ROTATIONS:
        return
    sweep = float(np.ptp(rv[:, a]))
    if sweep < MIN_CONTACT_SWEEP:
        raise _fail(
            record.where,
            f"the {cmd.kind} rotation sweeps {math.degrees(sweep):.3g} deg about "
            f"{cmd.axis}_tcp; a contact rotation must turn at least "
            f"{math.degrees(MIN_CONTACT_SWEEP):g} deg (static poses?)",
        )


@dataclass(frozen=True)
class RotationRecord:
    """One recorded rotation.

    Attributes
    ----------
    command : RotationCommand
    pose_time : (n,) float, s, robot clock
    tcp2base : (n, 4, 4) float
    wrench_time : (m,) float, s, sensor clock
    wrench : (m, 6) float, raw ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the sensor frame, N and N m
    """

    command: RotationCommand
    pose_time: NDArray[np.float64]
    tcp2base: NDArray[np.float64]
    wrench_time: NDArray[np.float64]
    wrench: NDArray[np.float64]
    where: str = field(default="rotation", compare=False, repr=False)

    def __post_init__(self) -> None:
        w = self.where
        pt = _times(self.pose_time, f"{w}/pose_time", 2)
        try:
            poses = as_transforms(self.tcp2base, f"{w}/tcp2base")
        except AlignmentLogError:
            raise
        except ValueError as exc:
            raise AlignmentLogError(str(exc)) from None
        if poses.shape[0] != pt.shape[0]:
            raise _fail(
                f"{w}/tcp2base", f"{poses.shape[0]} poses but {pt.shape[0]} pose_time samples"
            )
        wt = _times(self.wrench_time, f"{w}/wrench_time", 2)
        wr = np.asarray(self.wrench, dtype=np.float64)
        if wr.ndim != 2 or wr.shape[1] != 6:
            raise _fail(f"{w}/wrench", f"expected shape (m, 6), got {wr.shape}")
        if wr.shape[0] != wt.shape[0]:
            raise _fail(
                f"{w}/wrench", f"{wr.shape[0]} samples but {wt.shape[0]} wrench_time samples"
            )
        if not np.all(np.isfinite(wr)):
            bad = np.argwhere(~np.isfinite(wr))[0]
            raise _fail(f"{w}/wrench", f"non-finite value at sample {bad[0]}, column {bad[1]}")
        _check_speed(self.command, pt, poses, w)
        object.__setattr__(self, "pose_time", pt)
        object.__setattr__(self, "tcp2base", _readonly(poses))
        object.__setattr__(self, "wrench_time", wt)
        object.__setattr__(self, "wrench", _readonly(wr.copy()))

    @property
    def forces(self) -> NDArray[np.float64]:
        """(m, 3) raw forces in the sensor frame, N."""
        return self.wrench[:, :3]


@dataclass(frozen=True)
class AlignmentLog:
    """A complete alignment log.

    Attributes
    ----------
    probe : ProbeGeometry or None
        ``None`` when unknown (no estimator reads it).
    sensor2tcp : (4, 4) float
        Sensor frame to TCP frame (rotation ``tcp_s R`` of the paper, translation = sensor
        origin in the TCP frame, which lies behind the face: ``z <= 0``).
    tcp2flange : (4, 4) float or None
        The TCP offset configured on the robot (``None`` when unknown; no estimator
        reads it).
    rotations : tuple of RotationRecord
        In the order they were performed.
    sensor_clock_offset : float, s
        Best estimate at recording time: ``robot_time = sensor_time + offset``.
    true_normal_base : (3,) float or None
        Ground-truth surface normal in the base frame (unit), if known.
    contact_point_base : (3,) float or None, m
    source : str
        Where the data came from (``"hardware"``, ``"sim:<scene> seed=<n>"``...).
    software_version : str
    created : str
        ISO 8601 timestamp.
    attributes : mapping of str to str
        Free-form extra metadata.
    """

    probe: ProbeGeometry | None
    sensor2tcp: NDArray[np.float64]
    tcp2flange: NDArray[np.float64] | None
    rotations: tuple[RotationRecord, ...]
    sensor_clock_offset: float = 0.0
    true_normal_base: NDArray[np.float64] | None = None
    contact_point_base: NDArray[np.float64] | None = None
    source: str = "unknown"
    software_version: str = __version__
    created: str = ""
    attributes: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("sensor2tcp", "tcp2flange"):
            if key == "tcp2flange" and self.tcp2flange is None:
                continue
            try:
                object.__setattr__(self, key, _readonly(as_transform(getattr(self, key), key)))
            except ValueError as exc:
                raise AlignmentLogError(str(exc)) from None
        for key in ("sensor2tcp", "tcp2flange"):
            t = getattr(self, key)
            d = 0.0 if t is None else float(np.linalg.norm(t[:3, 3]))
            if d > MAX_MOUNTING_OFFSET:
                raise _fail(
                    key,
                    f"translation {d:.4g} m long; translations are in metres (at most "
                    f"{MAX_MOUNTING_OFFSET:g} m expected for a probe mounting; mm given as m?)",
                )
        z = float(self.sensor2tcp[2, 3])
        if z > 0.0:
            raise _fail(
                "sensor2tcp",
                f"the sensor origin lies at z = {z:+.4f} m in {{tcp}}, in front of the face; "
                "z_tcp points into the tissue, so the sensor sits at z < 0 "
                "(is this tcp2sensor?)",
            )
        rots = tuple(self.rotations)
        if not rots:
            raise _fail("rotations", "a log needs at least one rotation")
        for i, r in enumerate(rots):
            if not isinstance(r, RotationRecord):
                raise _fail(f"rotations[{i}]", f"expected RotationRecord, got {type(r).__name__}")
        object.__setattr__(self, "rotations", rots)
        off = float(self.sensor_clock_offset)
        if not math.isfinite(off):
            raise _fail("sensor_clock_offset", f"not finite: {off}")
        object.__setattr__(self, "sensor_clock_offset", off)
        try:
            if self.true_normal_base is not None:
                n = as_unit_vector(self.true_normal_base, "true_normal_base")
                object.__setattr__(self, "true_normal_base", _readonly(n))
            if self.contact_point_base is not None:
                p = as_vector3(self.contact_point_base, "contact_point_base")
                object.__setattr__(self, "contact_point_base", _readonly(p))
        except ValueError as exc:
            raise AlignmentLogError(str(exc)) from None
        if not self.created:
            import datetime as _dt

            object.__setattr__(
                self, "created", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            )
        object.__setattr__(self, "attributes", dict(self.attributes))

    def rotation(self, kind: str) -> RotationRecord:
        """The last rotation of a kind (``"free_air"``, ``"out_of_plane"``, ``"in_plane"``)."""
        for r in reversed(self.rotations):
            if r.command.kind == kind:
                return r
        raise KeyError(
            f"log has no {kind!r} rotation (has {[r.command.kind for r in self.rotations]})"
        )

    def has(self, kind: str) -> bool:
        return any(r.command.kind == kind for r in self.rotations)


def _check_axial_reaction(log: AlignmentLog) -> None:
    """Refuse a log whose ``z_tcp`` points out of the tissue.

    The tissue pushes the probe back along ``-z_tcp``: against the free-air reading
    at a similar orientation, a contact rotation's force along ``z_tcp`` (sensor
    reading turned into {tcp}) is about ``-F_c``.  Weight and offset cancel in the
    difference up to ``m g (1 - cos tilt)``.  Needs a free-air rotation in the log
    (``normal_align.estimate`` checks the compensated reaction otherwise).
    """
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    if not free:
        return
    r_s2t = log.sensor2tcp[:3, :3]
    ref = float(np.median(np.concatenate([r.forces @ r_s2t[2] for r in free])))
    for i, r in enumerate(log.rotations):
        fc = r.command.force_setpoint
        if r.command.kind == "free_air" or fc <= 0:
            continue
        dz = float(np.median(r.forces @ r_s2t[2])) - ref
        if dz > 0.3 * fc:
            raise _fail(
                r.where if r.where.startswith("rotations/") else f"rotations/{i:03d}",
                f"the axial reaction pushes along +z_tcp ({dz:+.2f} N against the free-air "
                f"reading, expected about {-fc:.2f} N): z_tcp must point into the tissue "
                "(docs/frames.md)",
            )


# --------------------------------------------------------------------------- files

_PROBE_FIELDS = (
    "name",
    "kind",
    "face_length",
    "face_width",
    "face_radius",
    "edge_radius",
    "length",
)
_OPTIONAL = ("start_angle", "end_angle", "back_and_forth")
_CMD_FIELDS = (
    "kind",
    "axis",
    "start_angle",
    "end_angle",
    "angular_velocity",
    "force_setpoint",
    "back_and_forth",
)


def write_alignment_log(path: str | os.PathLike[str], log: AlignmentLog) -> Path:
    """Write ``log`` to ``path`` (HDF5) atomically.

    The file is written to a temporary file in the destination folder and moved
    into place, so a reader never sees a half-written log.
    """
    import h5py

    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    try:
        with h5py.File(tmp_name, "w") as f:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["software_version"] = log.software_version
            f.attrs["created"] = log.created
            f.attrs["source"] = log.source
            f.attrs["sensor_clock_offset"] = log.sensor_clock_offset
            if log.probe is not None:
                g = f.create_group("probe")
                for k in _PROBE_FIELDS:
                    g.attrs[k] = getattr(log.probe, k)
            _dataset(f, "sensor2tcp", log.sensor2tcp, "m")
            if log.tcp2flange is not None:
                _dataset(f, "tcp2flange", log.tcp2flange, "m")
            gt = f.create_group("ground_truth")
            if log.true_normal_base is not None:
                _dataset(gt, "normal_base", log.true_normal_base, "1")
            if log.contact_point_base is not None:
                _dataset(gt, "contact_point_base", log.contact_point_base, "m")
            a = f.create_group("attributes")
            for k, v in log.attributes.items():
                a.attrs[str(k)] = str(v)
            rg = f.create_group("rotations")
            for i, r in enumerate(log.rotations):
                g = rg.create_group(f"{i:03d}")
                for k in _CMD_FIELDS:
                    g.attrs[k] = getattr(r.command, k)
                _dataset(g, "pose_time", r.pose_time, "s (robot clock)")
                _dataset(g, "tcp2base", r.tcp2base, "m")
                _dataset(g, "wrench_time", r.wrench_time, "s (sensor clock)")
                _dataset(g, "wrench", r.wrench, "N, N m (sensor frame)")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, dest)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    return dest


def _dataset(group: Any, name: str, data: NDArray[np.float64], unit: str) -> None:
    arr = np.asarray(data, dtype=np.float64)
    opts: dict[str, Any] = {"compression": "gzip", "shuffle": True} if arr.size > 256 else {}
    ds = group.create_dataset(name, data=arr, **opts)
    ds.attrs["unit"] = unit


_MISSING: Any = object()


def _raw_attr(group: Any, key: str, where: str, default: Any = _MISSING) -> Any:
    """An attribute as stored, with bytes decoded and numpy scalars (and 0-d or
    one-element arrays, as MATLAB writes scalars) turned into Python values."""
    if key not in group.attrs:
        if default is _MISSING:
            raise _fail(where, f"missing attribute {key!r}")
        return default
    try:
        v = group.attrs[key]
    except (OSError, TypeError, ValueError) as exc:
        raise _fail(where, f"unreadable ({exc})") from None
    if isinstance(v, np.ndarray) and v.size == 1 and v.ndim <= 1:
        v = v.reshape(())[()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        try:
            v = v.decode()
        except UnicodeDecodeError:
            raise _fail(where, "not valid UTF-8 text") from None
    return v


def _describe(v: Any) -> str:
    if isinstance(v, np.ndarray):
        return f"an array of shape {v.shape}"
    return f"{type(v).__name__} {v!r}"


def _float_attr(group: Any, key: str, where: str, default: Any = _MISSING) -> float:
    """A real number (int or float, not bool nor text); ``inf`` and ``nan`` pass (the
    caller decides)."""
    v = _raw_attr(group, key, where, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _fail(where, f"expected a number, got {_describe(v)}")
    return float(v)


def _int_attr(group: Any, key: str, where: str) -> int:
    """An integer (a float with an integral value passes: MATLAB writes doubles)."""
    v = _raw_attr(group, key, where)
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(where, f"expected an integer, got {_describe(v)}")
    return v


def _str_attr(
    group: Any,
    key: str,
    where: str,
    choices: tuple[str, ...] | None = None,
    default: Any = _MISSING,
) -> str:
    v = _raw_attr(group, key, where, default)
    if not isinstance(v, str):
        raise _fail(where, f"expected text, got {_describe(v)}")
    if choices is not None and v not in choices:
        raise _fail(where, f"expected one of {choices}, got {v!r}")
    return v


def _bool_attr(group: Any, key: str, where: str, default: Any = _MISSING) -> bool:
    """A boolean as the writer stores it (HDF5 enum FALSE/TRUE); the integers 0 and 1
    pass too."""
    v = _raw_attr(group, key, where, default)
    if isinstance(v, bool):
        return v
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    raise _fail(where, f"expected a boolean (true/false, or 0/1), got {_describe(v)}")


def _array(group: Any, key: str, where: str) -> NDArray[np.float64]:
    if key not in group:
        raise _fail(f"{where}/{key}", "missing dataset")
    try:
        return np.asarray(group[key][()], dtype=np.float64)
    except (OSError, TypeError, ValueError) as exc:
        raise _fail(f"{where}/{key}", f"unreadable ({exc})") from None


def read_alignment_log(path: str | os.PathLike[str]) -> AlignmentLog:
    """Read and validate an alignment log.

    Raises
    ------
    AlignmentLogError
        If the file is missing, truncated, not a usacq log, of an unknown version, or
        any field is mis-shaped, non-finite or has non-monotonic time; the message names
        the file and the field.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise AlignmentLogError(f"{p}: no such file")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise AlignmentLogError(
            f"{p}: not a readable HDF5 file (truncated or corrupt?): {exc}"
        ) from None
    try:
        with f:
            return _read(f, str(p))
    except AlignmentLogError as exc:
        msg = str(exc)
        raise AlignmentLogError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None
    except (OSError, KeyError, RuntimeError) as exc:
        raise AlignmentLogError(f"{p}: file is damaged ({exc})") from None


_GROUP_NAME = re.compile(r"\d{3,}")
#: Values of the ``sensor_calibrated`` attribute (``/attributes``) the writer writes.
_SENSOR_CALIBRATED = ("true", "false")


def _rotation_groups(f: Any) -> list[tuple[str, Any]]:
    """The ``rotations/NNN`` groups in numeric order; any other name is refused."""
    import h5py

    if "rotations" not in f or not isinstance(f["rotations"], h5py.Group):
        raise _fail("rotations", "missing (expected a group)")
    rg = f["rotations"]
    if len(rg) == 0:
        raise _fail("rotations", "empty: a log needs at least one rotation")
    out = []
    for key in rg.keys():
        where = f"rotations/{key}"
        if not (_GROUP_NAME.fullmatch(key) and key == f"{int(key):03d}"):
            raise _fail(where, "expected a group named NNN (000, 001, ... in order)")
        if not isinstance(rg[key], h5py.Group):
            raise _fail(where, "expected a group")
        out.append((key, rg[key]))
    return sorted(out, key=lambda kv: int(kv[0]))


def _read_probe(g: Any) -> ProbeGeometry:
    kw: dict[str, Any] = {}
    for k in _PROBE_FIELDS:
        if k in ("name", "kind"):
            kw[k] = _str_attr(g, k, f"probe.{k}")
        else:
            kw[k] = _float_attr(g, k, f"probe.{k}")
    try:
        return ProbeGeometry(**kw)
    except RigError as exc:
        raise AlignmentLogError(str(exc)) from None


def _read_command(g: Any, where: str, poses: NDArray[np.float64]) -> RotationCommand:
    kind = _str_attr(g, "kind", f"{where}.kind", _KINDS)
    axis = _str_attr(g, "axis", f"{where}.axis", _AXES)
    # start_angle, end_angle and back_and_forth are optional (no estimator reads
    # them): the range defaults to the one the poses show.
    start = _float_attr(g, "start_angle", f"{where}.start_angle", 0.0)
    if "end_angle" in g.attrs:
        end = _float_attr(g, "end_angle", f"{where}.end_angle")
    else:
        try:
            phi = rotation_angle(as_transforms(poses, f"{where}/tcp2base"), axis)
        except ValueError as exc:
            raise _fail(where, str(exc)) from None
        end = float(phi[int(np.argmax(np.abs(phi)))])
    speed = _float_attr(g, "angular_velocity", f"{where}.angular_velocity")
    force = _float_attr(g, "force_setpoint", f"{where}.force_setpoint")
    back = _bool_attr(g, "back_and_forth", f"{where}.back_and_forth", False)
    try:
        return RotationCommand(kind, axis, start, end, speed, force, back)
    except AlignmentLogError as exc:
        # RotationCommand names its fields command.<attr>; the file's name is
        # rotations/NNN.<attr>.
        msg = str(exc)
        if msg.startswith("command."):
            raise AlignmentLogError(f"{where}.{msg[len('command.'):]}") from None
        raise _fail(where, msg) from None


def _check_overlap(rec: RotationRecord, sensor_clock_offset: float) -> None:
    """A rotation's force samples must cover its pose time span (on the robot clock,
    ``wrench_time + sensor_clock_offset``), at least :data:`MIN_STREAM_OVERLAP` of it:
    the estimators interpolate the poses at the force times and drop the samples
    outside.  Static readings (averaged, not interpolated) are not checked."""
    if rec.command.kind in _STATIC_KINDS:
        return
    t = rec.wrench_time + sensor_clock_offset
    t0, t1 = float(rec.pose_time[0]), float(rec.pose_time[-1])
    n = int(np.count_nonzero((t >= t0) & (t <= t1)))
    cover = max(0.0, min(t1, float(t[-1])) - max(t0, float(t[0]))) / (t1 - t0)
    if n < 2 or cover < MIN_STREAM_OVERLAP:
        raise _fail(
            f"{rec.where}/wrench_time",
            f"the force samples cover {cover:.0%} of the pose time span "
            f"[{t0:.3f}, {t1:.3f}] s ({n} inside; at least {MIN_STREAM_OVERLAP:.0%} "
            f"expected): on the robot clock they span [{t[0]:.3f}, {t[-1]:.3f}] s with "
            f"sensor_clock_offset = {sensor_clock_offset:g} s "
            "(robot_time = sensor_time + offset)",
        )


def _read(f: Any, name: str) -> AlignmentLog:
    fmt = _raw_attr(f, "format", "format", None)
    if not (isinstance(fmt, str) and fmt == FORMAT_NAME):
        shown = fmt if isinstance(fmt, (str, type(None))) else _describe(fmt)
        raise _fail("format", f"not a usacq alignment log (format attribute is {shown!r})")
    ver = _int_attr(f, "format_version", "format_version")
    if ver > FORMAT_VERSION or ver < 1:
        raise _fail(
            "format_version", f"unsupported version {ver} (this reader knows 1..{FORMAT_VERSION})"
        )
    probe = _read_probe(f["probe"]) if "probe" in f else None  # optional: no estimator reads it
    offset = _float_attr(f, "sensor_clock_offset", "sensor_clock_offset")
    rotations = []
    for key, g in _rotation_groups(f):
        where = f"rotations/{key}"
        poses = _array(g, "tcp2base", where)
        cmd = _read_command(g, where, poses)
        rec = RotationRecord(
            command=cmd,
            pose_time=_array(g, "pose_time", where),
            tcp2base=poses,
            wrench_time=_array(g, "wrench_time", where),
            wrench=_array(g, "wrench", where),
            where=where,
        )
        _check_units(rec)
        _check_overlap(rec, offset)
        check_rotation_motion(rec)
        rotations.append(rec)
    gt = f.get("ground_truth")
    normal = (
        _array(gt, "normal_base", "ground_truth")
        if gt is not None and "normal_base" in gt
        else None
    )
    contact = (
        _array(gt, "contact_point_base", "ground_truth")
        if gt is not None and "contact_point_base" in gt
        else None
    )
    attrs = {}
    if "attributes" in f:
        for k, v in f["attributes"].attrs.items():
            attrs[str(k)] = v.decode() if isinstance(v, bytes) else str(v)
        if "sensor_calibrated" in attrs:
            _str_attr(
                f["attributes"],
                "sensor_calibrated",
                "attributes.sensor_calibrated",
                _SENSOR_CALIBRATED,
            )
    log = AlignmentLog(
        probe=probe,
        sensor2tcp=_array(f, "sensor2tcp", ""),
        tcp2flange=_array(f, "tcp2flange", "") if "tcp2flange" in f else None,
        rotations=tuple(rotations),
        sensor_clock_offset=offset,
        true_normal_base=normal,
        contact_point_base=contact,
        source=_text(f, "source", "unknown"),
        software_version=_text(f, "software_version", "unknown"),
        created=_text(f, "created", ""),
        attributes=attrs,
    )
    _check_axial_reaction(log)
    return log


def _text(f: Any, key: str, default: str) -> str:
    """A free-form root attribute (no estimator reads it): any value, as text."""
    v = _raw_attr(f, key, key, default)
    return v if isinstance(v, str) else str(v)
