"""Our estimator: fit against the measured rotation angle, with latency calibrated.

What it changes relative to the paper's chain (``normal_align.paper``) and why:

1. **Latency calibrated in free air.**  The force and pose streams come from
   different devices; a lag ``tau`` of the forces behind the poses shifts the
   zero crossing by ``omega * tau`` (the paper's error grows about linearly with
   speed, METHOD_NOTES).  During the free-air rotation the weight vector rotates
   in the sensor frame with the pose, so ``tau`` is identifiable there: we solve
   the eq. (16) least squares for each candidate ``tau`` and keep the ``tau``
   with the smallest residual (:func:`calibrate_load_and_latency`).
2. **No causal filters.**  The Kalman/FIR chain only adds lag that must then be
   undone; a least-squares fit over ~1,500 samples already averages the noise.
3. **Fit against the measured angle, not time.**  The robot reports its pose at
   100 Hz; the rotation angle ``phi`` about the commanded axis is read off the
   poses (Slerp-interpolated to each force sample), so acceleration phases,
   pauses and speed errors do not bias the fit.
4. **Force ratio instead of FCRF.**  For frictionless contact the reaction is
   along ``N``; with the axial force held at ``F_c`` the lateral-to-axial ratio
   is ``tan(phi - phi_0)`` exactly (eqs. 9-11).  Dividing by the measured axial
   force removes the force fluctuations that eq. (20) scales away.
5. **Robust tangent model.**  ``r = a tan(phi - phi_0) + b d`` with a soft-L1
   loss; ``a`` absorbs the effective lateral stiffness (``F_a / F_c`` < 1 when
   the tissue sticks), ``d = +-1`` is the direction of rotation and ``b`` a
   direction-dependent bias (friction, residual latency), fitted only when the
   rotation goes forth *and back* so that it is identifiable.  A constant bias
   is not fitted: with a single direction it is confounded with ``phi_0``.
6. **Both constraints composed.**  The out-of-plane rotation says ``N`` is
   orthogonal to ``y_tcp`` at its zero crossing, the in-plane rotation that
   ``N`` is orthogonal to ``x_tcp`` at its zero crossing; the normal is their
   cross product (see ``normal_align.estimate``), whichever pose the second
   rotation started from.

Every estimate carries a :class:`~normal_align.result.FitQuality` with a verdict.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize_scalar
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from normal_align.calibration import (
    LoadModel,
    base2sensor_rotations,
    calibration_data,
    identify_load_lstsq,
    load_fitness,
)
from normal_align.moments import (
    TorqueLoad,
    combine,
    contact_moment_tcp,
    fit_cop,
    flat_band,
    has_torques,
    identify_torque_load,
    merge_variances,
    merged_std,
    moment_weight,
    stored_shear_bias,
)
from normal_align.result import FitQuality, RotationEstimate
from usacq.geometry import make_transform
from usacq.io.alignment_log import RotationCommand, RotationRecord

__all__ = [
    "SENSOR_LATERAL_CALIBRATED",
    "SENSOR_LATERAL_NOMINAL",
    "ImprovedConfig",
    "LatencyCalibration",
    "RotationSamples",
    "calibrate_load_and_latency",
    "estimate_rotation_improved",
    "rotation_samples",
]

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
#: Lateral force component that crosses zero for a rotation about each TCP axis.
_LATERAL_INDEX = {"x": 1, "y": 0}


#: The lateral error a sensor read through its measured mounting and coupling (``usacq
#: calibrate-sensor``) is taken to leave, as a ratio to the axial force: three times the
#: uncertainty of the leak that calibration reaches on the simulator's seeds (0.06 %).
#: An assumption a rig should confirm (``docs/normal_align.md``, "The verdict").
SENSOR_LATERAL_CALIBRATED = 0.002

#: The lateral error the verdict counts for a sensor read through its nominal mounting:
#: a holder good to about a degree (sin 1 deg) and an ATI calibration matrix that couples
#: the axes by about 0.5 %, one sigma each.  The merge's prior (``sensor_lateral``,
#: 0.0075) trusts the free-air mounting estimate more; the verdict does not: on the
#: independent contact simulator a sensor 0.8 deg off left a rotation 2.5 deg off with
#: 0.22 deg of merged uncertainty at that prior (``docs/results/estimator.md``).
SENSOR_LATERAL_NOMINAL = round(math.hypot(math.sin(math.radians(1.0)), 0.005), 4)


@dataclass(frozen=True)
class ImprovedConfig:
    """Settings of the improved estimator (SI units).

    Attributes
    ----------
    f_scale : float
        Soft-L1 scale of the ratio residual (dimensionless, ~ noise / F_c).
    fit_direction_bias : {"auto", "never", "always"}
        Fit the direction-dependent bias ``b``; ``"auto"`` when both directions
        were swept.
    min_axial_force : float, N
        Samples with less axial force are dropped (contact lost).
    min_speed_fraction : float
        Samples where the measured angular speed is below this fraction of the
        commanded one are dropped when fitting the direction bias (the friction
        state is undefined while the probe stands still).
    min_samples : int
    max_zero_crossing_std : float, rad
    min_r_squared : float
        Only gross failures: R^2 depends on the swept range and the noise, the
        zero-crossing uncertainty is what decides.
    edge_margin : float, rad
        The zero crossing must lie at least this far inside the swept range.
    use_moments : bool
        Also fit the centre of pressure from the compensated moments
        (``normal_align.moments``) when the log has torques and the calibration a
        torque load, and merge the two zero crossings.
    tcp_placement : float, m
        How well the TCP is known on the face (the centre of pressure's zero moves
        by ``tcp_placement / r``).
    force_bias : float
        Lateral-to-axial bias a one-way rotation cannot tell from a tilt (friction,
        stored shear from the touch): the force's zero moves by ``force_bias / a``
        (``normal_align.moments``, M5).
    force_bias_both_ways : float
        The same when the rotation goes forth and back (the direction bias is fitted,
        only the stored shear is left).
    sensor_lateral : float
        One-sigma lateral error of the sensor as a ratio to the axial force
        (cross-talk, what the mounting estimate leaves): it moves the force's zero by
        ``beta / a`` and, through the 0.2 m lever of M2, the centre of pressure's by
        ``t_z beta / r`` (``normal_align.moments``, M6).  0.0075 by default: a few
        tenths of a degree left by the free-air mounting estimate and about 0.5 % of
        coupling in a calibrated ATI sensor (an assumption to replace by the rig's
        measured values; ``docs/normal_align.md``, "The lever").
    max_total_std : float, rad
        Largest uncertainty of the verdict's error model (M8: this rotation's own
        systematic terms, propagated through the merge's weights) an ``"ok"`` may have:
        0.5 deg, so that "ok" means an error below 1 deg at two sigma.  What that is
        worth is measured, not assumed: precision and recall per protocol in
        ``docs/results/alignment_calibrated.md`` and per rotation in
        ``docs/results/estimator.md``.  A repeat cannot shrink the systematic terms:
        when this is the only reason, ``details["repeat_helps"]`` is False and the
        closed loop keeps the estimate.
    max_moment_placement : float, rad
        The centre of pressure's crossing is used only when the TCP's placement alone
        leaves it within this (``tcp_placement / |r| <=`` it; 2 deg: 8.6 mm/rad with
        0.3 mm).  Across a narrow face (a linear probe's 13 mm elevation width) the
        centre of pressure moves ``w^2 / (12 d)``, a few mm/rad: its sine fit is then
        noise, and a nonsense crossing reached the merge through the covariance weights
        (a flat band made it decide alone: 8-11 deg misses on the forearm).
    max_disagreement : float
        Force and moment crossings further apart than this many combined sigmas
        (systematic terms included): a model that does not fit this contact, repeat.
    touch_shear : float
        ``kappa`` of the verdict's stored-shear term (``normal_align.moments``, M8): the
        share of the touch's lateral force the skin still holds while a back-and-forth
        rotation sweeps through the normal, which pulls the crossing ``kappa delta``
        towards the orientation it touched at, ``delta`` away.  0.5: on our simulator a
        pass's error is about 0.55 of its correction on the phantoms
        (``docs/results/refine_passes.md``); the independent contact simulator shows
        none.  Only the verdict uses it; the merge keeps ``force_bias_both_ways``.
    shear_floor : float
        What the verdict's stored-shear term leaves when the probe touched on the normal
        (a ratio to the axial force).
    verdict_sensor_lateral : float
        The sensor's lateral error the verdict counts (a ratio to the axial force):
        :data:`SENSOR_LATERAL_NOMINAL` for a sensor read through its nominal mounting,
        :data:`SENSOR_LATERAL_CALIBRATED` for a calibrated one
        (``normal_align.estimate.estimate_rotation``).  The merge keeps
        ``sensor_lateral`` in its weights either way: the estimates do not depend on
        what the verdict assumes.
    """

    f_scale: float = 0.01
    fit_direction_bias: str = "auto"
    min_axial_force: float = 0.5
    min_speed_fraction: float = 0.3
    min_samples: int = 50
    max_zero_crossing_std: float = math.radians(0.3)
    min_r_squared: float = 0.5
    edge_margin: float = math.radians(1.0)
    use_moments: bool = True
    tcp_placement: float = 0.3e-3
    force_bias: float = 0.05
    force_bias_both_ways: float = 0.01
    sensor_lateral: float = 0.0075
    max_total_std: float = math.radians(0.5)
    max_disagreement: float = 3.0
    max_moment_placement: float = math.radians(2.0)
    touch_shear: float = 0.5
    shear_floor: float = 0.002
    verdict_sensor_lateral: float = SENSOR_LATERAL_NOMINAL

    def __post_init__(self) -> None:
        if self.fit_direction_bias not in ("auto", "never", "always"):
            raise ValueError(
                "fit_direction_bias: expected 'auto', 'never' or 'always', "
                f"got {self.fit_direction_bias!r}"
            )
        if not self.f_scale > 0:
            raise ValueError(f"f_scale: expected > 0, got {self.f_scale}")
        if not self.max_moment_placement > 0:
            raise ValueError(
                f"max_moment_placement: expected > 0 rad, got {self.max_moment_placement}"
            )
        for name in ("touch_shear", "shear_floor", "verdict_sensor_lateral"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")


@dataclass(frozen=True)
class LatencyCalibration:
    """Load model and force-stream latency from free-air rotations.

    Attributes
    ----------
    load : LoadModel
    latency : float, s
        Forces lag the poses by this much: the sample stamped ``t`` (robot clock)
        reports the state at ``t - latency``.
    rms_residual : float, N
        RMS of the eq. (16) residual components at the chosen latency.
    fitness : float, N
        The eq. (17) fitness at the chosen latency.
    sensor2tcp : (4, 4) float
        The mounting with its rotation error estimated (``estimate_mounting``), or the
        nominal one; use it instead of the nominal one for the contact rotations.
    samples_used : int
    seconds : float
        Wall time of the calibration.
    """

    load: LoadModel
    latency: float
    rms_residual: float
    fitness: float
    samples_used: int
    seconds: float
    sensor2tcp: NDArray[np.float64]
    torque_load: TorqueLoad | None = None


def calibrate_load_and_latency(
    records: list[RotationRecord],
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
    max_latency: float = 0.5,
    estimate_mounting: bool = True,
) -> LatencyCalibration:
    """Identify probe weight, sensor offset and stream latency (eq. 16 + latency).

    Parameters
    ----------
    records : list of RotationRecord
        Free-air rotations (no contact), ideally about two axes.
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + offset``.
    max_latency : float, s
        Search interval ``[-max_latency, max_latency]``.
    estimate_mounting : bool
        Also estimate the rotation error of the sensor mounting (see
        :func:`_refine_mounting`): a degree of error leaks ``F_c sin(1 deg)`` of the
        axial force into the lateral reading, which shifts the zero crossing by that
        degree.
    """
    if not records:
        raise ValueError("records: need at least one free-air rotation")
    t0 = time.perf_counter()

    def cost(tau: float) -> float:
        # A sample stamped t reports the state at t - tau: shift the clock by -tau.
        data = calibration_data(records, sensor_clock_offset - tau)
        fit = identify_load_lstsq(data.tcp2base, data.forces_sensor, sensor2tcp)
        return fit.rms

    grid = np.linspace(-max_latency, max_latency, 21)
    costs = np.array([cost(float(g)) for g in grid])
    k = int(np.argmin(costs))
    step = grid[1] - grid[0]
    lo, hi = max(grid[0], grid[k] - step), min(grid[-1], grid[k] + step)
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-4})
    tau = float(res.x)
    data = calibration_data(records, sensor_clock_offset - tau)
    fit = identify_load_lstsq(data.tcp2base, data.forces_sensor, sensor2tcp)
    load, s2t, rms = fit.load, np.asarray(sensor2tcp, dtype=np.float64), fit.rms
    if estimate_mounting:
        load, s2t, rms = _refine_mounting(data.tcp2base, data.forces_sensor, s2t, load)
    torque_load = None
    if all(has_torques(r) for r in records):
        samples = []
        for r in records:
            smp = rotation_samples(r, load, s2t, sensor_clock_offset, tau)
            samples.append((smp.tcp2base[:, :3, :3], smp.torque_sensor))
        torque_load = identify_torque_load(samples, load.weight_base, s2t)
    return LatencyCalibration(
        load=load,
        latency=tau,
        rms_residual=rms,
        fitness=load_fitness(load, data.tcp2base, data.forces_sensor, s2t),
        samples_used=fit.n_samples,
        seconds=time.perf_counter() - t0,
        sensor2tcp=s2t,
        torque_load=torque_load,
    )


def _refine_mounting(
    tcp2base: NDArray[np.float64],
    forces: NDArray[np.float64],
    sensor2tcp: NDArray[np.float64],
    load: LoadModel,
) -> tuple[LoadModel, NDArray[np.float64], float]:
    """Estimate the sensor's true mounting rotation from free-air gravity directions.

    The weight seen in the sensor frame is ``R_e^T s_bR W`` where ``s_bR`` uses the
    nominal mounting and ``R_e`` is its small error.  Gravity is vertical in {base}
    (a robot is mounted level to a fraction of a degree), so ``W = [0, 0, -m g]``:
    leaving W free would let a tilt of W trade off against ``R_e`` over the modest
    orientation range of a free-air rotation.  With rotations about two tcp axes
    ``R_e`` is then identifiable.  Solved by nonlinear least squares over
    ``(rotvec of R_e, W_z, F_off, drift)`` from the linear solution; the drift (a
    linear trend of the offset over the calibration) is estimated so that it does
    not pose as a mounting error; the offset returned is the one at the end of the
    calibration, the latest known.  Returns the load, the
    corrected ``sensor2tcp`` and the RMS residual.
    """
    r_sb = base2sensor_rotations(tcp2base, sensor2tcp)  # nominal, (n, 3, 3)

    # Sample index as a proxy of time for a linear offset drift (thermal).
    u = np.linspace(-0.5, 0.5, forces.shape[0])[:, None]

    def resid(p: NDArray[np.float64]) -> NDArray[np.float64]:
        r_e = Rotation.from_rotvec(p[:3]).as_matrix()
        w = np.array([0.0, 0.0, p[3]])
        pred = np.einsum("ji,njk,k->ni", r_e, r_sb, w) + p[4:7] + u * p[7:10]
        return (pred - forces).ravel()

    x0 = np.concatenate([np.zeros(3), [load.weight_base[2]], load.offset_sensor, np.zeros(3)])
    sol = least_squares(resid, x0, method="lm")
    # Keep the rotation only where the data show it: its norm must exceed three of
    # its standard deviations (Jacobian covariance; the serial correlation of the
    # vibration and drift makes it optimistic, which errs towards estimating).
    # Otherwise the nominal mounting stands and only W_z, the offset and the drift
    # are refitted.
    sigma2 = float(np.sum(sol.fun**2) / max(1, sol.fun.size - sol.x.size))
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
        std = float(np.sqrt(np.trace(cov[:3, :3])))
    except np.linalg.LinAlgError:
        std = math.inf
    if not float(np.linalg.norm(sol.x[:3])) > 3.0 * std:

        def resid_nominal(p: NDArray[np.float64]) -> NDArray[np.float64]:
            return resid(np.concatenate([np.zeros(3), p]))

        sol_n = least_squares(resid_nominal, x0[3:], method="lm")
        sol.x = np.concatenate([np.zeros(3), sol_n.x])
        sol.fun = sol_n.fun
    r_e = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    s2t = np.asarray(sensor2tcp, dtype=np.float64).copy()
    s2t[:3, :3] = s2t[:3, :3] @ r_e
    refined = LoadModel(np.array([0.0, 0.0, sol.x[3]]), sol.x[4:7] + 0.5 * sol.x[7:10])
    return refined, s2t, float(np.sqrt(np.mean(sol.fun**2)))


@dataclass(frozen=True)
class RotationSamples:
    """One rotation's force samples, aligned to the robot clock and compensated.

    Attributes
    ----------
    time : (m,) float, s, robot clock (latency removed)
    angle : (m,) float, rad, rotation about the commanded axis from the first pose
    speed : (m,) float, rad/s, d angle / dt
    reaction_tcp : (m, 3) float, N, eq. (19)
    tcp2base : (m, 4, 4) float, interpolated poses
    first_pose : (4, 4) float
    torque_sensor : (m, 3) float, N m, raw torques in the sensor frame
    """

    time: NDArray[np.float64]
    angle: NDArray[np.float64]
    speed: NDArray[np.float64]
    reaction_tcp: NDArray[np.float64]
    tcp2base: NDArray[np.float64]
    first_pose: NDArray[np.float64]
    torque_sensor: NDArray[np.float64]


def _log_so3(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vectors of rotation matrices, (n, 3, 3) -> (n, 3), for angles < pi.

    ``w = vee(R - R^T) / 2 = sin(theta) k`` and ``cos(theta) = (tr R - 1) / 2``.
    """
    w = 0.5 * np.stack(
        [r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1
    )
    sin = np.linalg.norm(w, axis=1)
    cos = 0.5 * (r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1.0)
    theta = np.arctan2(sin, cos)
    scale = np.where(sin > 1e-12, theta / np.where(sin > 1e-12, sin, 1.0), 1.0)
    return w * scale[:, None]


def _exp_so3(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices of rotation vectors (Rodrigues), (n, 3) -> (n, 3, 3)."""
    theta = np.linalg.norm(v, axis=1)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(theta) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(theta)) / safe**2)
    k = np.zeros((v.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)


def rotation_samples(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
    latency: float = 0.0,
) -> RotationSamples:
    """Put a rotation's wrench samples on the robot clock and into {tcp}.

    Samples outside the pose time span are dropped.
    """
    axis = record.command.axis
    t = record.wrench_time + sensor_clock_offset - latency
    keep = (t >= record.pose_time[0]) & (t <= record.pose_time[-1])
    t = t[keep]
    if t.shape[0] < 2:
        raise ValueError(
            f"{record.command.kind}: only {t.shape[0]} force samples overlap the pose stream "
            "(check sensor_clock_offset)"
        )
    # Slerp (geodesic interpolation, R_i exp(u log(R_i^T R_i+1))) in plain numpy: the
    # record's poses are validated already, and scipy's Rotation objects cost more in
    # overhead than the arithmetic of ~1,500 samples.
    r_all = record.tcp2base[:, :3, :3]
    step = _log_so3(np.einsum("nji,njk->nik", r_all[:-1], r_all[1:]))
    i = np.clip(np.searchsorted(record.pose_time, t, side="right") - 1, 0, r_all.shape[0] - 2)
    u = (t - record.pose_time[i]) / (record.pose_time[i + 1] - record.pose_time[i])
    r_mat = np.einsum("nij,njk->nik", r_all[i], _exp_so3(u[:, None] * step[i]))
    poses = np.zeros((t.shape[0], 4, 4))
    poses[:, :3, :3] = r_mat
    poses[:, 3, 3] = 1.0
    for k in range(3):
        poses[:, k, 3] = np.interp(t, record.pose_time, record.tcp2base[:, k, 3])
    # Eq. (19): tcp_sR (sF_m - s_bR bW - sF_off) = tcp_sR (sF_m - sF_off) - R^T bW.
    r_s2t = np.asarray(sensor2tcp, dtype=np.float64)[:3, :3]
    reaction = (record.wrench[keep, :3] - load.offset_sensor) @ r_s2t.T - load.weight_base @ r_mat
    first = record.tcp2base[0]
    col = _AXIS_INDEX[axis]
    angle = _log_so3(np.einsum("ji,njk->nik", first[:3, :3], r_mat))[:, col]
    # Pose-stream speed (smooth, 100 Hz) evaluated at the sample times.
    pose_angle = _log_so3(np.einsum("ji,njk->nik", first[:3, :3], r_all))[:, col]
    # Smoothed over ~0.25 s: pose noise (0.01 deg at 100 Hz) would otherwise make a
    # standing probe look as if it moved both ways.
    dt = float(np.median(np.diff(record.pose_time)))
    window = int(max(5, (0.25 / dt) // 2 * 2 + 1))
    if pose_angle.shape[0] > window:
        pose_speed = savgol_filter(pose_angle, window, 2, deriv=1) / dt
    else:
        pose_speed = np.gradient(pose_angle, record.pose_time)
    speed = np.interp(t, record.pose_time, pose_speed)
    return RotationSamples(t, angle, speed, reaction, poses, first.copy(), record.wrench[keep, 3:])


def _first_pose_angle(command: RotationCommand, angle: NDArray[np.float64]) -> float:
    """Angle (rad) of a rotation's first recorded pose from the pose where it was
    commanded, where the probe touched (M8).

    A recording that starts at one end of its range (all its angles on one side of the
    first pose) started at ``start_angle``: the closed loop's one-way sweeps and the
    sweeps whose range does not hold the commanded pose.  One centred on the commanded
    pose (``normal_align.procedure.record_rotation``, forth and back) started there.
    """
    tol = math.radians(0.5)
    one_sided = float(np.min(angle)) > -tol or float(np.max(angle)) < tol
    return float(command.start_angle) if one_sided else 0.0


def _model(params: NDArray[np.float64], angle: NDArray[np.float64], d: NDArray[np.float64]):
    a, phi0, b = params
    return a * np.tan(angle - phi0) + b * d


def estimate_rotation_improved(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
    latency: float = 0.0,
    config: ImprovedConfig | None = None,
    torque_load: TorqueLoad | None = None,
) -> RotationEstimate:
    """Estimate the zero crossing of one contact rotation (see module docstring).

    Parameters
    ----------
    record : RotationRecord
        An ``out_of_plane`` (about ``x_tcp``) or ``in_plane`` (about ``y_tcp``) rotation.
    load : LoadModel
        From :func:`calibrate_load_and_latency` or ``normal_align.calibration``.
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
    latency : float, s
    config : ImprovedConfig, optional
    torque_load : TorqueLoad, optional
        From the free-air calibration (``normal_align.moments``, M1): with it, and
        torques in the record, the centre of pressure's zero crossing is merged with
        the lateral force's.

    Returns
    -------
    RotationEstimate
        ``method="improved"``; ``details`` holds ``a``, ``b``, the latency used,
        whether the direction bias was fitted, both zero crossings, which
        signal decided (``"force"``, ``"moment"`` or ``"both"``) and ``wrong_shape``:
        the data do not have the model's shape (an unresolved flat band, a crossing
        outside the swept range, force and moment in conflict), so the closed loop
        repeats the rotation differently (``normal_align.procedure``).
    """
    cfg = config or ImprovedConfig()
    axis = record.command.axis
    if axis not in _LATERAL_INDEX:
        raise ValueError(f"{record.command.kind}: rotation axis must be 'x' or 'y', got {axis!r}")
    s = rotation_samples(record, load, sensor2tcp, sensor_clock_offset, latency)
    axial = -s.reaction_tcp[:, 2]
    lateral = s.reaction_tcp[:, _LATERAL_INDEX[axis]]
    use = axial > cfg.min_axial_force
    reasons: list[str] = []
    if np.count_nonzero(use) < cfg.min_samples:
        reasons.append(
            f"only {int(np.count_nonzero(use))} samples in contact (need {cfg.min_samples})"
        )
        use = axial > 1e-3
    if np.count_nonzero(use) < 3:
        raise ValueError(
            f"{record.where}: no force sample pushes back along -z_tcp "
            f"(median tcp F_z {float(np.median(-axial)):+.2f} N): the probe never touched, "
            "or z_tcp points out of the tissue"
        )
    ratio = lateral[use] / axial[use]
    moments = cfg.use_moments and torque_load is not None and has_torques(record)
    cop = np.zeros_like(ratio)
    if moments:
        assert torque_load is not None
        m_tcp = contact_moment_tcp(
            s.torque_sensor,
            s.tcp2base[:, :3, :3],
            s.reaction_tcp,
            torque_load,
            load.weight_base,
            sensor2tcp,
        )
        # (M3): y_c = M_x / F_z about x_tcp, x_c = -M_y / F_z about y_tcp.
        f_z = s.reaction_tcp[:, 2]
        cop = (m_tcp[:, 0] / f_z if axis == "x" else -m_tcp[:, 1] / f_z)[use]
    angle = s.angle[use]
    speed = s.speed[use]
    moving = np.abs(speed) >= cfg.min_speed_fraction * record.command.angular_velocity
    direction = np.sign(speed) * moving
    both_ways = bool(
        np.count_nonzero(direction > 0) >= cfg.min_samples
        and np.count_nonzero(direction < 0) >= cfg.min_samples
    )
    fit_bias = cfg.fit_direction_bias == "always" or (
        cfg.fit_direction_bias == "auto" and both_ways
    )
    if fit_bias:
        # Stationary samples carry an undefined friction state: leave them out.
        angle, ratio, direction = angle[moving], ratio[moving], direction[moving]
        cop = cop[moving]
    else:
        direction = np.zeros_like(angle)

    # Initial guess from a straight line r = a (phi - phi0).
    slope, icpt = np.polyfit(angle, ratio, 1)
    a0 = slope if abs(slope) > 1e-6 else 1.0
    phi0 = float(np.clip(-icpt / a0, angle.min(), angle.max()))
    x0 = np.array([a0, phi0, 0.0])
    mask = np.array([True, True, fit_bias])

    def resid(p: NDArray[np.float64]) -> NDArray[np.float64]:
        full = x0.copy()
        full[mask] = p
        return _model(full, angle, direction) - ratio

    def jac(p: NDArray[np.float64]) -> NDArray[np.float64]:
        full = x0.copy()
        full[mask] = p
        tn = np.tan(angle - full[1])
        cols = np.column_stack([tn, -full[0] * (1.0 + tn**2), direction])
        return cols[:, mask]

    sol = least_squares(resid, x0[mask], jac=jac, loss="soft_l1", f_scale=cfg.f_scale, method="trf")
    params = x0.copy()
    params[mask] = sol.x
    a, phi_f, b = (float(v) for v in params)
    r = resid(sol.x)
    dof = max(1, r.shape[0] - int(mask.sum()))
    sigma2 = float(np.sum(r**2) / dof)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
        phi_std = float(math.sqrt(max(cov[1, 1], 0.0)))
    except np.linalg.LinAlgError:
        phi_std = math.inf
    ss_tot = float(np.sum((ratio - ratio.mean()) ** 2))
    r2 = 1.0 - float(np.sum(r**2)) / ss_tot if ss_tot > 0 else 0.0
    phi_force, std_force = phi_f, phi_std
    band = flat_band(angle, ratio, phi_f, a)
    cop_fit = fit_cop(angle, cop, direction, fit_bias) if moments else None
    if cop_fit is not None and cfg.tcp_placement > cfg.max_moment_placement * abs(cop_fit.slope):
        cop_fit = None  # the centre of pressure barely moves (a narrow face): no information
    wrong_shape = False
    fb = (cfg.force_bias_both_ways if fit_bias else cfg.force_bias) if cop_fit is not None else 0.0
    lever = float(np.asarray(sensor2tcp, dtype=np.float64)[2, 3])
    sl = cfg.sensor_lateral if cop_fit is not None else 0.0
    phi_f, merge_std, source = combine(
        phi_f, phi_std, cop_fit, band, cfg.tcp_placement, fb, a, lever, sl
    )
    # The merge's prior variances of the two crossings (M5, M6), for its weight and the
    # disagreement test.
    priors = (
        merge_variances(std_force, cop_fit, cfg.tcp_placement, fb, a, lever, sl)
        if cop_fit is not None
        else None
    )
    # The verdict's uncertainty (M8): this rotation's own error model, propagated
    # through the weights the merge used.  Back and forth, the stored shear is what
    # the touch left (it grows with how far from the crossing the rotation started);
    # one way, the prior force bias (friction is not cancelled); the sensor's lateral
    # error counts for the force alone too.
    offset = phi_f + _first_pose_angle(record.command, s.angle)
    fb_v = (
        stored_shear_bias(cfg.touch_shear, a, offset, cfg.shear_floor)
        if fit_bias
        else cfg.force_bias
    )
    sl_v = cfg.verdict_sensor_lateral
    if source == "force" or cop_fit is None or priors is None:
        w_m, var_mv, cov_v = 0.0, 0.0, 0.0
        var_fv = std_force**2 + ((fb_v**2 + sl_v**2) / max(abs(a), 1e-6) ** 2)
    else:
        var_fv, var_mv, cov_v = merge_variances(
            std_force, cop_fit, cfg.tcp_placement, fb_v, a, lever, sl_v
        )
        w_m = 1.0 if source == "moment" else (moment_weight(*priors) or 0.0)
    # The merge removes the sensor's error the two crossings share by the covariance of
    # M6 (a negative w_m); the verdict does not rely on that cancellation, which no
    # rotation can check: it takes the larger of the spread with and without it.
    phi_std = (
        max(merged_std(w_m, var_fv, var_mv, cov_v), merged_std(w_m, var_fv, var_mv, 0.0))
        if math.isfinite(merge_std)
        else math.inf
    )
    if not band and cop_fit is not None and priors is not None and math.isfinite(cop_fit.std):
        var_f, var_m, cov_fm = priors
        gap = abs(phi_force - cop_fit.phi0)
        if gap > cfg.max_disagreement * math.sqrt(max(var_f + var_m - 2.0 * cov_fm, 0.0)):
            wrong_shape = True
            reasons.append(
                f"force and moment disagree: zero crossings {math.degrees(phi_force):.2f} and "
                f"{math.degrees(cop_fit.phi0):.2f} deg (the contact is not the model's)"
            )
    if source == "moment" and cop_fit is not None:
        r2 = cop_fit.r_squared  # the model that decided
    if band and source == "force":
        wrong_shape = True
        reasons.append(
            "flat band: the lateral force is flatter about its crossing than the tangent "
            "model (a flat face rolling on a curved surface); no moments to place it"
        )

    lo, hi = float(s.angle.min()), float(s.angle.max())
    if not sol.success:
        reasons.append(f"fit did not converge ({sol.message})")
    if not (lo + cfg.edge_margin <= phi_f <= hi - cfg.edge_margin):
        wrong_shape = True  # a clipped sweep: the crossing is not seen from both sides
        reasons.append(
            f"zero crossing at {math.degrees(phi_f):.2f} deg is not inside the swept range "
            f"[{math.degrees(lo):.2f}, {math.degrees(hi):.2f}] deg "
            f"by {math.degrees(cfg.edge_margin):.1f} deg"
        )
    stat_std = {
        "force": std_force,
        "moment": cop_fit.std if cop_fit is not None else math.inf,
        "both": min(std_force, cop_fit.std if cop_fit is not None else math.inf),
    }[source]
    if stat_std > cfg.max_zero_crossing_std:
        reasons.append(
            f"zero-crossing uncertainty {math.degrees(stat_std):.2f} deg exceeds "
            f"{math.degrees(cfg.max_zero_crossing_std):.2f} deg"
        )
    n_before = len(reasons)
    if phi_std > cfg.max_total_std:
        # Name the largest systematic term of the force's crossing, and what shrinks it.
        if sl_v >= fb_v:
            hint = "the sensor's lateral error; usacq calibrate-sensor measures it"
        elif fit_bias:
            hint = (
                f"the shear stored where the rotation started, {abs(math.degrees(offset)):.1f} "
                "deg from its crossing; a re-contact nearer the normal leaves less"
            )
        else:
            hint = "one-way friction, which a rotation forth and back cancels"
        reasons.append(
            f"zero-crossing uncertainty with the systematic terms {math.degrees(phi_std):.2f} "
            f"deg exceeds {math.degrees(cfg.max_total_std):.2f} deg (mostly {hint})"
        )
    if r2 < cfg.min_r_squared:
        reasons.append(f"R^2 = {r2:.3f} below {cfg.min_r_squared}")
    if abs(a) < 0.1 and source != "moment":
        reasons.append(f"lateral gain a = {a:.3f}: the contact barely responds to the rotation")

    # Pose at the zero crossing: rotate the first pose about its own axis (exact for a
    # fan rotation about the TCP); position: where the TCP was at that angle.
    unit = np.zeros(3)
    unit[_AXIS_INDEX[axis]] = 1.0
    rot = s.first_pose[:3, :3] @ Rotation.from_rotvec(phi_f * unit).as_matrix()
    k = int(np.argmin(np.abs(s.angle - phi_f)))
    pose = make_transform(rot, s.tcp2base[k, :3, 3])
    t_f = float(s.time[k])
    quality = FitQuality(
        residual_rms=float(np.sqrt(np.mean(r**2)) * np.mean(axial[use])),
        r_squared=r2,
        zero_crossing_std=phi_std,
        samples_used=int(ratio.shape[0]),
        verdict="repeat" if reasons else "ok",
        reasons=tuple(reasons),
    )
    return RotationEstimate(
        kind=record.command.kind,
        method="improved",
        tcp2base=pose,
        t_f=t_f,
        angle=phi_f,
        quality=quality,
        details={
            "lateral_gain_a": a,
            "direction_bias_b": b,
            "direction_bias_fitted": fit_bias,
            "latency_s": latency,
            "zero_crossing_force_deg": math.degrees(phi_force),
            "zero_crossing_force_std_deg": math.degrees(std_force),
            "zero_crossing_moment_deg": (
                math.degrees(cop_fit.phi0) if cop_fit is not None else None
            ),
            "cop_slope_m_per_rad": cop_fit.slope if cop_fit is not None else None,
            "flat_band": band,
            "decided_by": source,
            "moment_weight": w_m,
            "start_offset_deg": math.degrees(offset),
            "zero_crossing_moment_std_deg": (
                math.degrees(cop_fit.std) if cop_fit is not None else None
            ),
            "wrong_shape": wrong_shape,
            "repeat_helps": not (
                len(reasons) == 1 and n_before == 0 and phi_std > cfg.max_total_std
            ),
        },
    )
