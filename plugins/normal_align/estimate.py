"""Normal estimation from an alignment log: calibration, both rotations, composition.

``estimate_normal(log, method=...)`` runs one of

``"paper"``          the faithful chain of Jiang et al. 2021 (PSO load identification,
                     Kalman, FIR + group delay, eq. 19, FCRF, sine fit, eq. 14), with
                     ``t_f`` at the zero of the fitted force curve;
``"paper-phase"``    the same with eq. 14 read literally: ``t_f`` where the sine's phase
                     is zero (biased by several degrees on asymmetric ranges, see
                     docs/normal_align.md);
``"improved"``       ours (``normal_align.improved``);
``"reaction-force"`` N = F / |F| (Table II baseline);
``"min-force"``      the pose of minimum lateral force (the earlier force-deviation
                     approach).

and composes the out-of-plane and in-plane results into the surface normal.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from normal_align.baselines import estimate_rotation_min_force, estimate_rotation_reaction_force
from normal_align.calibration import (
    CalibrationData,
    LoadIdentification,
    LoadModel,
    calibration_data,
    identify_load_lstsq,
    identify_load_pso,
)
from normal_align.improved import (
    SENSOR_LATERAL_CALIBRATED,
    ImprovedConfig,
    calibrate_load_and_latency,
    estimate_rotation_improved,
    rotation_samples,
)
from normal_align.moments import TorqueLoad
from normal_align.paper import PaperConfig, estimate_rotation_paper
from normal_align.result import NormalEstimate, RotationEstimate
from normal_align.threads import single_blas_thread
from usacq.geometry import angle_between, as_transform, as_unit_vector, make_transform
from usacq.io.alignment_log import AlignmentLog, RotationRecord, check_rotation_motion

__all__ = [
    "LOAD_IDENTIFICATIONS",
    "METHODS",
    "Calibration",
    "aligned_pose",
    "calibrate",
    "check_axial_reaction",
    "compose_normal",
    "estimate_normal",
    "estimate_rotation",
    "partial_normal_error",
    "pso_stalled",
    "refresh_offset",
    "true_zero_crossing_angle",
]

METHODS = ("paper", "paper-phase", "improved", "reaction-force", "min-force")
#: Load identifications (eq. 16/17) of the methods other than ``"improved"``.
LOAD_IDENTIFICATIONS = ("lstsq", "pso")
#: Largest sensor-offset change a static free-air reading may explain, N; more is contact.
MAX_OFFSET_REFRESH = 0.5


@dataclass(frozen=True)
class Calibration:
    """What a contact rotation needs from the free-air calibration.

    Attributes
    ----------
    load : LoadModel
    latency : float, s
        Force-stream lag behind the pose stream (0 for methods that do not model it).
    method : str
        ``"lstsq+latency"``, ``"pso"`` or ``"lstsq"``.
    fitness : float, N
        The eq. (17) fitness of the identification.
    sensor2tcp : (4, 4) float or None
        The mounting as identified (its rotation error estimated); ``None``: the
        nominal one of the log or configuration.
    torque_load : TorqueLoad or None
        Centre of mass and torque offset (eq. 16 for moments, ``normal_align.moments``)
        when the free-air rotations have torques (the improved method's calibration).
    """

    load: LoadModel
    latency: float
    method: str
    fitness: float
    sensor2tcp: NDArray[np.float64] | None = None
    torque_load: TorqueLoad | None = None


@single_blas_thread
def calibrate(
    log: AlignmentLog,
    method: str = "improved",
    seed: int = 0,
    load_identification: str | None = None,
) -> Calibration:
    """Identify the load (and latency) from the log's free-air rotations.

    ``"improved"`` uses the closed-form least squares with the latency search.  The
    other methods use ``load_identification``: ``"lstsq"`` or ``"pso"``; ``None``
    takes the one the log was recorded with (its ``calibration_method`` attribute,
    so that an offline estimate reproduces the online one), else the method's own
    (PSO for the paper's, as published; least squares for the baselines).
    """
    records = [r for r in log.rotations if r.command.kind == "free_air"]
    if not records:
        raise ValueError(
            "log has no free_air rotation: calibrate from a free-air log instead "
            "(usacq align-offline LOG --calibration FREE_AIR_LOG)"
        )
    if method == "improved":
        cal = calibrate_load_and_latency(records, log.sensor2tcp, log.sensor_clock_offset)
        return Calibration(
            cal.load, cal.latency, "lstsq+latency", cal.fitness, cal.sensor2tcp, cal.torque_load
        )
    if load_identification is None:
        recorded = log.attributes.get("calibration_method")
        if recorded in LOAD_IDENTIFICATIONS:
            load_identification = recorded
        else:
            load_identification = "pso" if method in ("paper", "paper-phase") else "lstsq"
    if load_identification not in LOAD_IDENTIFICATIONS:
        raise ValueError(
            f"load_identification: expected one of {LOAD_IDENTIFICATIONS}, "
            f"got {load_identification!r}"
        )
    data = calibration_data(records, log.sensor_clock_offset)
    res_l = identify_load_lstsq(data.tcp2base, data.forces_sensor, log.sensor2tcp)
    if load_identification == "pso":
        res = _pso_checked(data, log.sensor2tcp, seed, res_l.fitness)
        return Calibration(res.load, 0.0, "pso", res.fitness)
    return Calibration(res_l.load, 0.0, "lstsq", res_l.fitness)


#: PSO runs (seeds ``seed``, ``seed + 1``, ...) before a stalled swarm is an error.
PSO_RUNS = 3


def pso_stalled(fitness: float, optimum: float) -> bool:
    """Whether a PSO run's eq. (17) fitness (N) is a stall: above 1.5 times the
    least-squares fitness ``optimum`` of the same data plus 0.01 N."""
    return fitness > 1.5 * optimum + 0.01


def _pso_checked(
    data: CalibrationData, sensor2tcp: NDArray[np.float64], seed: int, optimum: float
) -> LoadIdentification:
    """The paper's PSO (eq. 17), checked against the optimum of the same problem.

    Eq. (16) is linear in the unknowns, so least squares gives the fitness a converged
    swarm reaches (``optimum``; PSO, minimising the mean norm instead of the squares,
    may end a little below it).  A swarm can stall in the long valley along which a
    weight component and the offset trade off over a +-20 deg rotation (one trial of
    the alignment benchmark before this check: 3.5 N where 0.03 N was reachable, the
    weight at the search bound), and every estimate from that load is wrong.  Such a run is
    repeated from the next seed; after :data:`PSO_RUNS` stalled runs a ValueError says
    so instead of handing on a wrong load.
    """
    fits = []
    for k in range(PSO_RUNS):
        res = identify_load_pso(data.tcp2base, data.forces_sensor, sensor2tcp, seed=seed + k)
        if not pso_stalled(res.fitness, optimum):
            return res
        fits.append(res.fitness)
    raise ValueError(
        f"free-air load identification: PSO stalled in {PSO_RUNS} runs (seeds {seed} to "
        f"{seed + PSO_RUNS - 1}; eq. 17 fitness {', '.join(f'{f:.3f}' for f in fits)} N where "
        f"least squares reaches {optimum:.3f} N); use load_identification='lstsq'"
    )


def refresh_offset(
    calibration: Calibration, record: RotationRecord, sensor2tcp: NDArray[np.float64]
) -> tuple[Calibration, str]:
    """The calibration with its sensor offset re-estimated from a static free-air reading.

    F/T sensors drift; the paper re-biases with the probe pointing down.  With the
    weight known from the calibration, ``F_off = mean(F_m - s_bR bW)`` (eq. 16 with
    ``F_r = 0``) at whatever orientation the probe has (the middle pose of the
    reading); the torque offset likewise when the calibration has a torque load
    (``tau_off = mean(tau_m - s_c x s_bR bW)``).  The calibration is returned
    unchanged when more than :data:`MAX_OFFSET_REFRESH` is unexplained (contact).
    Used online by the procedure and replayed offline by :func:`estimate_normal` on
    the log's ``static_free_air`` records.

    Returns
    -------
    Calibration, str
        The calibration and a line saying what was done.
    """
    pose = record.tcp2base[record.tcp2base.shape[0] // 2]
    s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else sensor2tcp
    pred = calibration.load.predict_sensor(pose[None], s2t)[0]
    resid = np.mean(record.wrench[:, :3], axis=0) - pred
    if float(np.linalg.norm(resid)) > MAX_OFFSET_REFRESH:
        return calibration, (
            f"offset refresh skipped: {np.linalg.norm(resid):.2f} N unexplained (contact?)"
        )
    load = LoadModel(calibration.load.weight_base, calibration.load.offset_sensor + resid)
    torque = calibration.torque_load
    if torque is not None:
        # Eq. (16) for moments with tau_r = 0 (normal_align.moments, M1): the torque
        # offset drifts with the force offset.
        weight_s = pred - calibration.load.offset_sensor
        tau_pred = np.cross(torque.com_sensor, weight_s) + torque.offset_sensor
        shift = np.mean(record.wrench[:, 3:], axis=0) - tau_pred
        torque = replace(torque, offset_sensor=torque.offset_sensor + shift)
    return replace(calibration, load=load, torque_load=torque), (
        f"sensor offset refreshed by {np.linalg.norm(resid) * 1e3:.0f} mN"
    )


def check_axial_reaction(
    record: RotationRecord,
    calibration: Calibration,
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
) -> None:
    """Refuse a contact rotation whose compensated reaction pushes along ``+z_tcp``.

    The tissue pushes the probe back along ``-z_tcp`` (``tcp F_z ~ -F_c``, eq. 15);
    a median of ``tcp F_z`` above ``+0.3 F_c`` means that ``z_tcp`` points out of the
    tissue (or the mounting is inverted), and every estimator would answer a normal
    pointing into it.  Raises ValueError naming the rotation.
    """
    fc = record.command.force_setpoint
    if fc <= 0:
        return
    s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else sensor2tcp
    s = rotation_samples(record, calibration.load, s2t, sensor_clock_offset, calibration.latency)
    fz = float(np.median(s.reaction_tcp[:, 2]))
    if fz > 0.3 * fc:
        raise ValueError(
            f"{record.where}: the compensated axial reaction pushes along +z_tcp "
            f"(median {fz:+.2f} N, expected about {-fc:.2f} N): z_tcp must point into the "
            "tissue (docs/frames.md)"
        )


@single_blas_thread
def estimate_rotation(
    record: RotationRecord,
    calibration: Calibration,
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
    method: str = "improved",
    sensor_calibrated: bool = False,
) -> RotationEstimate:
    """One contact rotation with the chosen method.

    Parameters
    ----------
    record : RotationRecord
    calibration : Calibration
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + offset``.
    method : {"paper", "paper-phase", "improved", "reaction-force", "min-force"}
    sensor_calibrated : bool
        The sensor was read through its measured mounting and coupling (``usacq
        calibrate-sensor``): the improved estimator's verdict then counts the lateral
        error such a sensor leaves (:data:`SENSOR_LATERAL_CALIBRATED`) instead of the
        prior for the nominal mounting.
    """
    s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else sensor2tcp
    args = (record, calibration.load, s2t, sensor_clock_offset)
    if method == "improved":
        cfg = (
            ImprovedConfig(verdict_sensor_lateral=SENSOR_LATERAL_CALIBRATED)
            if sensor_calibrated
            else ImprovedConfig()
        )
        return estimate_rotation_improved(*args, calibration.latency, cfg, calibration.torque_load)
    if method == "paper":
        return estimate_rotation_paper(*args, PaperConfig())
    if method == "paper-phase":
        est = estimate_rotation_paper(*args, PaperConfig(zero_crossing="phase"))
        return replace(est, method="paper-phase")
    if method == "reaction-force":
        return estimate_rotation_reaction_force(*args)
    if method == "min-force":
        return estimate_rotation_min_force(*args)
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")


def compose_normal(
    out_of_plane: RotationEstimate | None, in_plane: RotationEstimate | None, method: str
) -> NDArray[np.float64]:
    """Surface normal from the two rotations, (3,) unit, in {base}.

    The paper (eq. 14 applied twice) takes the probe axis at the in-plane zero
    crossing.  The improved method intersects both constraints instead: ``N`` is
    orthogonal to ``y_tcp`` at the out-of-plane crossing and to ``x_tcp`` at the
    in-plane crossing, so ``N ~ y_o x x_i``; this stays right when the in-plane
    rotation did not start exactly on the out-of-plane estimate.
    """
    if out_of_plane is None and in_plane is None:
        raise ValueError("compose_normal: need at least one rotation estimate")
    if in_plane is None:
        assert out_of_plane is not None
        return out_of_plane.normal_base
    if out_of_plane is None or method != "improved":
        return in_plane.normal_base
    y_o = out_of_plane.tcp2base[:3, 1]
    x_i = in_plane.tcp2base[:3, 0]
    n = np.cross(y_o, x_i)
    norm = float(np.linalg.norm(n))
    if norm < 1e-6:  # degenerate: axes parallel; fall back on the paper's rule
        return in_plane.normal_base
    n /= norm
    if float(n @ in_plane.normal_base) < 0:
        n = -n
    return n


def aligned_pose(
    tcp2base: ArrayLike,
    normal_base: ArrayLike,
    tilt: float = 0.0,
    tilt_axis: str = "x",
) -> NDArray[np.float64]:
    """Pose with the probe axis on ``-normal`` (optionally tilted), about the TCP.

    Parameters
    ----------
    tcp2base : (4, 4) array_like
        Current pose; the TCP (the contact point) stays where it is and the probe
        turns by the smallest rotation, so its x axis keeps its heading.
    normal_base : (3,) array_like
        Outward surface normal.
    tilt : float, rad
        Requested tilt ``theta_t`` from the normal.
    tilt_axis : {"x", "y"}
        TCP axis of the tilt: ``"x"`` tilts out of the image plane, ``"y"`` in it.
    """
    pose = as_transform(tcp2base, "tcp2base")
    n = as_unit_vector(normal_base, "normal_base")
    if tilt_axis not in ("x", "y"):
        raise ValueError(f"tilt_axis: expected 'x' or 'y', got {tilt_axis!r}")
    if not math.isfinite(tilt) or abs(tilt) > math.radians(45.0):
        raise ValueError(f"tilt: expected |tilt| <= 45 deg, got {math.degrees(tilt):.1f} deg")
    z_now = pose[:3, 2]
    target = -n
    axis = np.cross(z_now, target)
    s = float(np.linalg.norm(axis))
    ang = float(angle_between(z_now, target))
    turn = Rotation.from_rotvec(axis / s * ang) if s > 1e-12 else Rotation.identity()
    rot = turn.as_matrix() @ pose[:3, :3]
    unit = [1.0, 0.0, 0.0] if tilt_axis == "x" else [0.0, 1.0, 0.0]
    rot = rot @ Rotation.from_rotvec(tilt * np.asarray(unit)).as_matrix()
    return make_transform(rot, pose[:3, 3])


def partial_normal_error(estimate: RotationEstimate, true_normal_base: ArrayLike) -> float:
    """Error of one rotation against its own target, rad.

    The out-of-plane rotation (about ``x_tcp``) can only find ``N_o``, the
    projection of ``N`` onto the plane orthogonal to the rotation axis; the error
    is the angle between the estimated probe axis and ``N_o`` (the paper's e_out),
    and likewise ``N_i`` for the in-plane rotation (e_in).
    """
    n = as_unit_vector(true_normal_base, "true_normal_base")
    col = 0 if estimate.kind == "out_of_plane" else 1
    a = estimate.tcp2base[:3, col]
    proj = n - (n @ a) * a
    return float(angle_between(estimate.normal_base, proj))


def true_zero_crossing_angle(
    first_pose: ArrayLike, axis: str, true_normal_base: ArrayLike
) -> float:
    """Rotation angle (rad, from ``first_pose``) at which the true lateral force vanishes.

    For a rotation about ``x_tcp`` the normal in {tcp} is ``Rx(phi)^T v`` with
    ``v = R_0^T N``; its y component vanishes at ``tan(phi) = -v_y / v_z``; about
    ``y_tcp`` the x component vanishes at ``tan(phi) = v_x / v_z``.
    """
    pose = as_transform(first_pose, "first_pose")
    v = pose[:3, :3].T @ as_unit_vector(true_normal_base, "true_normal_base")
    if axis == "x":
        return float(math.atan(-v[1] / v[2]))
    if axis == "y":
        return float(math.atan(v[0] / v[2]))
    raise ValueError(f"axis: expected 'x' or 'y', got {axis!r}")


@single_blas_thread
def estimate_normal(
    log: AlignmentLog,
    method: str = "improved",
    calibration: Calibration | None = None,
    tilt: float = 0.0,
    tilt_axis: str = "x",
    seed: int = 0,
    on_progress: Callable[[str], None] | None = None,
) -> NormalEstimate:
    """Estimate the surface normal from a log's rotations.

    Parameters
    ----------
    log : AlignmentLog
        Must hold an ``out_of_plane`` and/or an ``in_plane`` rotation, and either
        free-air rotations or an explicit ``calibration``.
    method : {"paper", "improved", "reaction-force", "min-force"}
    calibration : Calibration, optional
        Overrides the log's free-air rotations.
    tilt, tilt_axis
        Requested tilt of the target pose, see :func:`aligned_pose`.
    seed : int
        Seeds the PSO of the paper's method.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    say = on_progress or (lambda _msg: None)
    cal = calibration
    if cal is None:
        say("calibrating load from free-air rotations")
        cal = calibrate(log, method, seed)
    # Replay the log in order: each static free-air reading refreshes the sensor
    # offset as it did online (procedure.align), and the last rotation of each kind
    # (the final pass; a repeat replaces its attempt) is estimated with the
    # calibration in force when it was recorded.
    current = cal
    # Recorded by procedure.align since log format 3 (older logs: the nominal mounting).
    calibrated = log.attributes.get("sensor_calibrated") == "true"
    last: dict[str, tuple[RotationRecord, Calibration]] = {}
    for rec in log.rotations:
        if rec.command.kind == "static_free_air":
            current, message = refresh_offset(current, rec, log.sensor2tcp)
            say(message)
        elif rec.command.kind in ("out_of_plane", "in_plane"):
            last[rec.command.kind] = (rec, current)
    estimates: dict[str, RotationEstimate] = {}
    for kind in ("out_of_plane", "in_plane"):
        if kind in last:
            say(f"estimating {kind} rotation")
            rec, rec_cal = last[kind]
            check_rotation_motion(rec)
            check_axial_reaction(rec, rec_cal, log.sensor2tcp, log.sensor_clock_offset)
            estimates[kind] = estimate_rotation(
                rec, rec_cal, log.sensor2tcp, log.sensor_clock_offset, method, calibrated
            )
    if not estimates:
        raise ValueError("log has no out_of_plane or in_plane rotation to estimate from")
    normal = compose_normal(estimates.get("out_of_plane"), estimates.get("in_plane"), method)
    final = estimates.get("in_plane") or estimates["out_of_plane"]
    target = aligned_pose(final.tcp2base, normal, tilt, tilt_axis)
    err = None
    if log.true_normal_base is not None:
        err = float(angle_between(normal, log.true_normal_base))
    return NormalEstimate(
        normal_base=normal,
        method=method,
        rotations=tuple(estimates.values()),
        target_tcp2base=target,
        error=err,
    )
