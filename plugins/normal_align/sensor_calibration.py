"""The F/T sensor's mounting and axis coupling, identified from static poses in free air.

The contact rotations read the lateral force, and a sensor leaks a share ``beta`` of
the axial force into it: its holder turns its axes by up to a degree (``F_c sin(e)``)
and its calibration matrix couples them by a few tenths of a percent.  The zero
crossing moves by ``beta / a`` for every estimator, and the centre of pressure's by
``t_z beta / r`` through the 0.2 m lever (``normal_align.moments``, M6): 2.5 times more
for the linear probe's long face.  The free-air rotations of the alignment (+-20 deg
from probe-down) cannot tell the leak of the axial load from the sensor's offset: the
axial share of the weight changes by 6 % over them.  This routine is run once per
mounting (``usacq calibrate-sensor``): the probe, lifted clear of everything, is
held still at orientations 45 and 90 deg from probe-down about its two lateral axes,
and the mean reading at each is fitted to gravity (``docs/normal_align.md``,
"Sensor calibration"):

**(S1)** With ``g_i`` the direction of the base's ``+z`` in the nominal sensor frame at
pose ``i`` (``s_bR(i) [0, 0, 1]``, eq. 16's rotation with the nominal ``tcp_s R``), the
probe's weight ``W = -m g`` along it and ``t_i`` the time of the reading:

    f_i = K g_i + f_off + d (t_i - t_0),        K = W C R_e^T,

linear in ``K`` (9), the offset (3) and its drift (3): closed-form least squares.
``R_e`` is the mounting's rotation error and ``C`` the coupling; gravity cannot tell a
rotation from the antisymmetric part of ``C``, and ``K``'s scale from the weight.

**(S2)** The polar decomposition ``-K = (m g P) U`` (``P`` symmetric positive
definite, ``U`` a rotation), with ``P`` scaled to trace 3, gives the identified mounting
``tcp_s R R_e = tcp_s R U^T`` and the coupling ``P``: a reading corrected by ``P^-1``
and rotated by the identified mounting is the nominal-frame force exactly
(``P^-1 C R_e^T = U``).

Every pose that the arm cannot reach is skipped (the motion is refused before it
starts) and said; too few left, or a fit whose leak is not determined to
:data:`MAX_LEAK_STD`, is an error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from normal_align.calibration import base2sensor_rotations
from normal_align.estimate import aligned_pose
from normal_align.procedure import rotate_to
from usacq.devices.base import DeviceError, ForceSensor, Robot
from usacq.geometry import as_transform, as_transforms

__all__ = [
    "CALIBRATION_TILTS",
    "MAX_LEAK_STD",
    "SensorCalibration",
    "SensorCalibrationError",
    "StaticReading",
    "calibrate_sensor",
    "identify_sensor",
    "record_static_readings",
]

DEG = math.pi / 180
#: Orientations of the routine, from probe-down: tilts (rad) about ``y_tcp``, then, with
#: the probe spun 90 deg about ``z_tcp`` (so that the arm turns in the same plane),
#: about ``x_tcp``; gravity then sweeps both of the sensor's lateral axes.
CALIBRATION_TILTS: tuple[float, ...] = tuple(a * DEG for a in (45, 90, -45, -90))
#: Largest standard deviation of the identified axial-to-lateral leak (the entries
#: ``(x, z)`` and ``(y, z)`` of ``P U``, a ratio): 2e-3 moves the force's zero crossing
#: by 0.1 deg and the centre of pressure's by about 0.3 deg (the default poses and
#: dwell reach 0.6-1e-3 on the simulator's sensor).
MAX_LEAK_STD = 2e-3
#: Fewest readings the fit needs (15 unknowns, 3 equations per reading, and tilts in
#: two directions at least).
MIN_READINGS = 7


class SensorCalibrationError(RuntimeError):
    """The sensor calibration cannot be made (poses unreachable, leak undetermined)."""


@dataclass(frozen=True)
class StaticReading:
    """Mean F/T reading of the probe held still in free air.

    Attributes
    ----------
    tcp2base : (4, 4) float
        Pose during the reading.
    time : float, s
        Mid time of the reading (robot clock).
    wrench : (6,) float
        Mean ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the sensor frame, N and N m.
    wrench_std : (6,) float
        Standard deviation of the samples.
    samples : int
    """

    tcp2base: NDArray[np.float64]
    time: float
    wrench: NDArray[np.float64]
    wrench_std: NDArray[np.float64]
    samples: int


@dataclass(frozen=True)
class SensorCalibration:
    """The sensor's mounting and coupling, identified (S1, S2).

    Attributes
    ----------
    sensor2tcp : (4, 4) float
        The mounting with its rotation identified (translation as given).
    force_coupling : (3, 3) float
        ``P``: the sensor reads ``P`` times the force in its own axes; a reading is
        corrected by ``P^-1`` (``usacq.devices.force_coupling.CoupledForceSensor``).
    weight : float, N
        ``m g`` of probe and holder.
    rotation_change_deg : float
        Angle between the nominal and the identified mounting.
    leak : (2,) float
        Axial-to-lateral leak of the nominal mounting before correction
        (``x`` and ``y`` components of ``P U e_z``): what the paper's chain reads.
    leak_std : (2,) float
        Its standard deviation from the fit.
    residual_rms : float, N
    readings : int
    skipped : tuple of str
        Poses the arm could not reach.
    """

    sensor2tcp: NDArray[np.float64]
    force_coupling: NDArray[np.float64]
    weight: float
    rotation_change_deg: float
    leak: NDArray[np.float64]
    leak_std: NDArray[np.float64]
    residual_rms: float
    readings: int
    skipped: tuple[str, ...] = ()


def identify_sensor(
    readings: Sequence[StaticReading], sensor2tcp: ArrayLike
) -> SensorCalibration:
    """Fit (S1) and decompose (S2) the static readings.

    Parameters
    ----------
    readings : sequence of StaticReading
        At least :data:`MIN_READINGS`, at orientations tilted in two directions.
    sensor2tcp : (4, 4) float
        The nominal mounting.

    Raises
    ------
    SensorCalibrationError
        Too few readings, or the leak not determined to :data:`MAX_LEAK_STD`.
    """
    s2t = as_transform(sensor2tcp, "sensor2tcp")
    n = len(readings)
    if n < MIN_READINGS:
        raise SensorCalibrationError(
            f"sensor calibration: {n} static readings, need at least {MIN_READINGS}"
        )
    poses = as_transforms(np.stack([r.tcp2base for r in readings]), "readings tcp2base")
    forces = np.stack([np.asarray(r.wrench, dtype=np.float64)[:3] for r in readings])
    t = np.array([r.time for r in readings], dtype=np.float64)
    g = base2sensor_rotations(poses, s2t)[:, :, 2]  # base +z in the nominal sensor frame
    span = max(float(np.ptp(t)), 1e-9)
    u = (t - t.mean()) / span
    x = np.column_stack([g, np.ones(n), u])  # (n, 5): K rows, offset, drift
    coef, *_ = np.linalg.lstsq(x, forces, rcond=None)
    k = coef[:3].T  # f = K g + off + d u
    resid = forces - x @ coef
    dof = max(1, 3 * n - 15)
    sigma2 = float(np.sum(resid**2) / dof)
    try:
        cov = np.linalg.inv(x.T @ x) * sigma2  # same for every force component
    except np.linalg.LinAlgError:
        raise SensorCalibrationError(
            "sensor calibration: the poses do not span the gravity directions "
            "(tilt about two horizontal axes)"
        ) from None
    u_rot, p_scaled = scipy.linalg.polar(-k, side="left")
    if np.linalg.det(u_rot) < 0:
        raise SensorCalibrationError(
            "sensor calibration: the readings do not follow gravity (a sensor axis "
            "inverted, or the probe touched something)"
        )
    weight = float(np.trace(p_scaled) / 3.0)
    p = p_scaled / weight
    # Leak of the axial load into the lateral reading, nominal mounting: the (x, z) and
    # (y, z) entries of -K / W; K[:, 2] is column 2 of the fitted rows.
    leak = -k[:2, 2] / weight
    leak_std = np.sqrt(np.full(2, cov[2, 2])) / weight
    if not np.all(leak_std <= MAX_LEAK_STD):
        raise SensorCalibrationError(
            f"sensor calibration: leak determined to {leak_std.max():.1e} only (need "
            f"{MAX_LEAK_STD:.0e}): tilt further from probe-down or hold each pose longer"
        )
    identified = s2t.copy()
    identified[:3, :3] = s2t[:3, :3] @ u_rot.T
    change = float(np.linalg.norm(Rotation.from_matrix(u_rot).as_rotvec()))
    return SensorCalibration(
        sensor2tcp=identified,
        force_coupling=p,
        weight=weight,
        rotation_change_deg=math.degrees(change),
        leak=leak,
        leak_std=leak_std,
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        readings=n,
    )


def _read_still(
    robot: Robot, sensor: ForceSensor, dwell: float, settle: float
) -> StaticReading | None:
    robot.wait(settle)
    robot.drain_poses()
    sensor.drain()
    t0 = robot.now()
    robot.wait(dwell)
    w = sensor.drain()
    if len(w) < 5:
        return None
    return StaticReading(
        tcp2base=robot.current_pose(),
        time=0.5 * (t0 + robot.now()),
        wrench=np.mean(w.wrench, axis=0),
        wrench_std=np.std(w.wrench, axis=0),
        samples=len(w),
    )


def record_static_readings(
    robot: Robot,
    sensor: ForceSensor,
    tilts: Sequence[float] = CALIBRATION_TILTS,
    dwell: float = 3.0,
    settle: float = 0.5,
    angular_velocity: float = 0.3,
    on_progress: Callable[[str], None] | None = None,
) -> tuple[list[StaticReading], list[str]]:
    """Hold the probe still at each tilt about ``y_tcp`` and ``x_tcp`` and read.

    The probe must be in free air, pointing down, with room to turn about the TCP.
    Probe-down is read first, between the two axes and last (for the drift).  For the
    tilts about ``x_tcp`` the probe is first spun 90 deg about ``z_tcp``, so that the
    arm turns in the plane of the first set.  A pose the arm refuses (``DeviceError``
    before the motion) is skipped.  Returns the readings and the skipped poses.
    """
    say = on_progress or (lambda _m: None)
    readings: list[StaticReading] = []
    skipped: list[str] = []

    def read(label: str) -> None:
        r = _read_still(robot, sensor, dwell, settle)
        if r is None:
            skipped.append(f"{label}: no sensor samples")
        else:
            readings.append(r)

    total = 2 * len(tilts)
    k = 0
    read("probe down")
    for axis, spin in (("y", 0.0), ("x", math.pi / 2)):
        if spin:
            try:
                robot.rotate("z", spin, angular_velocity)
            except DeviceError as exc:
                skipped += [f"tilts about x_tcp: spin about z_tcp refused: {exc}"]
                continue
            read("probe down, spun")
        for tilt in tilts:
            k += 1
            label = f"{math.degrees(tilt):+.0f} deg about {axis}_tcp"
            say(f"  pose {k}/{total}: {label}")
            try:
                robot.rotate(axis, tilt, angular_velocity)  # type: ignore[arg-type]
            except DeviceError as exc:
                skipped.append(f"{label}: {exc}")
                continue
            read(label)
            robot.rotate(axis, -tilt, angular_velocity)  # type: ignore[arg-type]
        if spin:
            robot.rotate("z", -spin, angular_velocity)
    read("probe down again")
    return readings, skipped


def calibrate_sensor(
    robot: Robot,
    sensor: ForceSensor,
    sensor2tcp: ArrayLike,
    tilts: Sequence[float] = CALIBRATION_TILTS,
    dwell: float = 3.0,
    on_progress: Callable[[str], None] | None = None,
    lift: float = 0.0,
) -> SensorCalibration:
    """Record the static readings (:func:`record_static_readings`) and identify the sensor.

    The probe must hang in free air, clear of everything for the turns about the TCP
    (90 deg); it is turned to point down first and back to its pose at the end.
    ``lift`` (m): first raise it this far along the base's ``z`` (and lower it back
    after), for a start just above the skin.  Raises :class:`SensorCalibrationError`.
    """
    start = robot.current_pose()
    if lift:
        lifted = start.copy()
        lifted[2, 3] += lift
        robot.move_to(lifted, 0.05)
    rotate_to(robot, aligned_pose(start, np.array([0.0, 0.0, 1.0]))[:3, :3], 0.3)
    try:
        readings, skipped = record_static_readings(
            robot, sensor, tilts, dwell, on_progress=on_progress
        )
    finally:
        rotate_to(robot, start[:3, :3], 0.3)
        if lift:
            robot.move_to(start, 0.05)
    return replace(identify_sensor(readings, sensor2tcp), skipped=tuple(skipped))
