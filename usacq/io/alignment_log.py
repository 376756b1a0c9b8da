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
    "read_alignment_log",
    "write_alignment_log",
]

FORMAT_NAME = "usacq-alignment-log"
FORMAT_VERSION = 1

RotationKind = Literal["free_air", "out_of_plane", "in_plane"]
_KINDS = ("free_air", "out_of_plane", "in_plane")
_AXES = ("x", "y", "z")


class AlignmentLogError(ValueError):
    """A log file or record is invalid; the message names the file and field."""


def _fail(where: str, msg: str) -> AlignmentLogError:
    return AlignmentLogError(f"{where}: {msg}")


@dataclass(frozen=True)
class RotationCommand:
    """The fan rotation the robot was asked to perform.

    Attributes
    ----------
    kind : {"free_air", "out_of_plane", "in_plane"}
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
        if self.angular_velocity <= 0:
            raise _fail(
                "command.angular_velocity", f"expected > 0 rad/s, got {self.angular_velocity}"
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
    probe : ProbeGeometry
    sensor2tcp : (4, 4) float
        Sensor frame to TCP frame (rotation ``tcp_s R`` of the paper, translation = sensor
        origin in the TCP frame).
    tcp2flange : (4, 4) float
        The TCP offset configured on the robot.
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

    probe: ProbeGeometry
    sensor2tcp: NDArray[np.float64]
    tcp2flange: NDArray[np.float64]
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
            try:
                object.__setattr__(self, key, _readonly(as_transform(getattr(self, key), key)))
            except ValueError as exc:
                raise AlignmentLogError(str(exc)) from None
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
            g = f.create_group("probe")
            for k in _PROBE_FIELDS:
                g.attrs[k] = getattr(log.probe, k)
            _dataset(f, "sensor2tcp", log.sensor2tcp, "m")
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


def _attr(group: Any, key: str, where: str) -> Any:
    if key not in group.attrs:
        raise _fail(where, f"missing attribute {key!r}")
    v = group.attrs[key]
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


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


def _read(f: Any, name: str) -> AlignmentLog:
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt != FORMAT_NAME:
        raise _fail("format", f"not a usacq alignment log (format attribute is {fmt!r})")
    ver = int(_attr(f, "format_version", "format_version"))
    if ver > FORMAT_VERSION or ver < 1:
        raise _fail(
            "format_version", f"unsupported version {ver} (this reader knows 1..{FORMAT_VERSION})"
        )
    if "probe" not in f:
        raise _fail("probe", "missing group")
    try:
        probe = ProbeGeometry(**{k: _attr(f["probe"], k, f"probe.{k}") for k in _PROBE_FIELDS})
    except RigError as exc:
        raise AlignmentLogError(str(exc)) from None
    if "rotations" not in f or len(f["rotations"]) == 0:
        raise _fail("rotations", "missing or empty")
    rotations = []
    for key in sorted(f["rotations"].keys()):
        g = f["rotations"][key]
        where = f"rotations/{key}"
        cmd_kw = {k: _attr(g, k, f"{where}.{k}") for k in _CMD_FIELDS}
        try:
            cmd = RotationCommand(**cmd_kw)
        except AlignmentLogError as exc:
            raise _fail(where, str(exc)) from None
        rotations.append(
            RotationRecord(
                command=cmd,
                pose_time=_array(g, "pose_time", where),
                tcp2base=_array(g, "tcp2base", where),
                wrench_time=_array(g, "wrench_time", where),
                wrench=_array(g, "wrench", where),
                where=where,
            )
        )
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
    return AlignmentLog(
        probe=probe,
        sensor2tcp=_array(f, "sensor2tcp", ""),
        tcp2flange=_array(f, "tcp2flange", ""),
        rotations=tuple(rotations),
        sensor_clock_offset=float(_attr(f, "sensor_clock_offset", "sensor_clock_offset")),
        true_normal_base=normal,
        contact_point_base=contact,
        source=str(_attr(f, "source", "source")),
        software_version=str(_attr(f, "software_version", "software_version")),
        created=str(_attr(f, "created", "created")),
        attributes=attrs,
    )
