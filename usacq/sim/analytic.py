"""Alignment logs synthesised from the paper's own force model.

This is *not* the physical simulator (see ``usacq.sim.world``): it produces the
signals that the mechanical model of Jiang et al. (2021) predicts, with the
measurement effects that the method's signal chain is designed for, so that each
estimator can be checked against analytic truth:

* reaction force along the true normal with the axial component held at the
  force setpoint (eqs. 9-11), optionally scaled laterally (``lateral_gain``, the
  paper's ``F_a / F_c``) and with a direction-dependent lateral bias (friction);
* a slow fluctuation of the axial force (what FCRF, eq. 20, compensates);
* probe weight acting in {base} and a constant sensor offset (eq. 16);
* Gaussian noise, a servo vibration line, quantisation;
* sensor samples at 83 Hz with jitter on a clock offset from the robot's, robot
  poses at 100 Hz; a latency of the force stream behind the pose stream;
* acceleration-limited starts and stops of each rotation.

Angles: the probe orientation is ``aligned2base @ Ry(theta_in) @ Rx(theta_out)``
where ``aligned2base`` has ``z = -N`` and ``x`` along the projection of the base
x axis: the out-of-plane rotation (about ``x_tcp``) changes ``theta_out`` and its
lateral force ``F_y`` crosses zero at ``theta_out = 0`` for any ``theta_in``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from usacq.geometry import (
    SENSOR2TCP_ROTATION_PAPER,
    as_unit_vector,
    invert_transform,
    make_transform,
)
from usacq.io.alignment_log import AlignmentLog, RotationCommand, RotationRecord
from usacq.rig import ProbeGeometry

__all__ = [
    "SyntheticLogConfig",
    "aligned_frame",
    "probe_orientation",
    "synthesize_log",
    "tilted_normal",
]

GRAVITY = 9.80665


def tilted_normal(alpha_t: float, azimuth: float = 0.0) -> NDArray[np.float64]:
    """Outward normal of a plane tilted by ``alpha_t`` (rad) from ``+z_base``.

    The tilt is about the base axis at ``azimuth`` from ``x_base`` (0: about x,
    so the normal leans towards ``-y``).
    """
    axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    return Rotation.from_rotvec(alpha_t * axis).apply([0.0, 0.0, 1.0])


def aligned_frame(normal_base: ArrayLike) -> NDArray[np.float64]:
    """Rotation (3, 3) of the aligned probe: ``z = -N``, ``x`` along base x projected."""
    n = as_unit_vector(normal_base, "normal_base")
    z = -n
    x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z * z[1]
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def probe_orientation(
    normal_base: ArrayLike, theta_in: float, theta_out: float
) -> NDArray[np.float64]:
    """``aligned @ Ry(theta_in) @ Rx(theta_out)``, (3, 3)."""
    return (
        aligned_frame(normal_base)
        @ Rotation.from_euler("y", theta_in).as_matrix()
        @ Rotation.from_euler("x", theta_out).as_matrix()
    )


@dataclass(frozen=True)
class SyntheticLogConfig:
    """Parameters of a synthetic log (SI units; angles rad).

    The defaults reproduce the paper's Fig. 5 case: 5 deg phantom, linear probe,
    out-of-plane range [-15, 10] deg from the normal at ``theta_in = -10`` deg,
    in-plane range [-13, 8] deg, 5 N, 0.025 rad/s.
    """

    probe: str = "linear"
    normal_base: tuple[float, float, float] = tuple(tilted_normal(math.radians(5.0)))  # type: ignore[assignment]
    contact_point_base: tuple[float, float, float] = (0.55, 0.0, 0.12)
    force_setpoint: float = 5.0
    angular_velocity: float = 0.025
    angular_acceleration: float = 0.1
    out_of_plane_range: tuple[float, float] = (math.radians(-15.0), math.radians(10.0))
    in_plane_range: tuple[float, float] = (math.radians(-13.0), math.radians(8.0))
    theta_in: float = math.radians(-10.0)
    theta_out_initial: float = 0.0
    theta_out_residual: float = 0.0
    back_and_forth: bool = False
    lateral_gain: float = 1.0
    friction_bias: float = 0.0
    force_fluctuation: float = 0.15
    noise_std: float = 0.05
    vibration_amplitude: float = 0.04
    vibration_frequency: float = 14.0
    quantisation: float = 1.0 / 80.0
    weight_base: tuple[float, float, float] = (0.0, 0.0, -3.05)
    offset_sensor: tuple[float, float, float] = (-0.03, -0.05, -3.06)
    latency: float = 0.0
    sensor_clock_offset: float = 1000.0
    sensor_rate: float = 83.0
    robot_rate: float = 100.0
    sensor_jitter: float = 0.001
    free_air_range: float = math.radians(30.0)
    free_air_velocity: float = 0.1
    rotations: tuple[Literal["free_air", "out_of_plane", "in_plane"], ...] = (
        "free_air",
        "out_of_plane",
        "in_plane",
    )
    extra: dict[str, str] = field(default_factory=dict)

    def with_(self, **changes: object) -> SyntheticLogConfig:
        return replace(self, **changes)  # type: ignore[arg-type]


def _angle_profile(
    start: float, end: float, velocity: float, accel: float, rate: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Trapezoidal angle profile from ``start`` to ``end``; returns (t, angle)."""
    dist = abs(end - start)
    sign = 1.0 if end >= start else -1.0
    t_acc = velocity / accel
    if accel * t_acc**2 > dist:  # triangular profile
        t_acc = math.sqrt(dist / accel)
        v_peak = accel * t_acc
        t_flat = 0.0
    else:
        v_peak = velocity
        t_flat = (dist - accel * t_acc**2) / velocity
    total = 2 * t_acc + t_flat
    t = np.arange(0.0, total + 0.5 / rate, 1.0 / rate)
    s = np.where(
        t < t_acc,
        0.5 * accel * t**2,
        np.where(
            t < t_acc + t_flat,
            0.5 * accel * t_acc**2 + v_peak * (t - t_acc),
            dist - 0.5 * accel * np.clip(total - t, 0.0, None) ** 2,
        ),
    )
    return t, start + sign * np.clip(s, 0.0, dist)


def _segments(lo: float, hi: float, back_and_forth: bool) -> list[tuple[float, float]]:
    return [(lo, hi), (hi, lo)] if back_and_forth else [(lo, hi)]


def synthesize_log(config: SyntheticLogConfig | None = None, seed: int = 0) -> AlignmentLog:
    """Synthesise a complete alignment log.

    Parameters
    ----------
    config : SyntheticLogConfig, optional
    seed : int
        Seeds every noise source.

    Returns
    -------
    AlignmentLog
        With the rotations listed in ``config.rotations`` and the ground-truth normal.
    """
    cfg = config or SyntheticLogConfig()
    rng = np.random.default_rng(seed)
    probe = ProbeGeometry.by_name(cfg.probe)
    normal = as_unit_vector(cfg.normal_base, "normal_base")
    contact = np.asarray(cfg.contact_point_base, dtype=np.float64)
    sensor2tcp = make_transform(SENSOR2TCP_ROTATION_PAPER, [0.0, 0.0, -probe.length])
    tcp2flange = make_transform(None, [0.0, 0.0, probe.length + 0.03])

    records: list[RotationRecord] = []
    t_cursor = 10.0
    for kind in cfg.rotations:
        if kind == "free_air":
            base_rot = Rotation.from_euler("x", math.pi).as_matrix()  # probe pointing down
            position = contact + np.array([0.0, 0.0, 0.15])
            for axis in ("x", "y"):
                a = cfg.free_air_range
                rec, t_cursor = _record(
                    cfg,
                    rng,
                    probe,
                    sensor2tcp,
                    normal,
                    base_rot,
                    position,
                    axis,
                    [(-a, a)],
                    cfg.free_air_velocity,
                    t_cursor,
                    "free_air",
                    contact=False,
                )
                records.append(rec)
        elif kind in ("out_of_plane", "in_plane"):
            # Out-of-plane: about x_tcp from theta_in, range relative to the normal.
            # In-plane: about y_tcp from the out-of-plane-aligned pose plus a residual.
            if kind == "out_of_plane":
                base_rot = probe_orientation(normal, cfg.theta_in, cfg.theta_out_initial)
                lo, hi = (a - cfg.theta_out_initial for a in cfg.out_of_plane_range)
                axis = "x"
            else:
                base_rot = (
                    probe_orientation(normal, 0.0, 0.0)
                    @ Rotation.from_euler("x", cfg.theta_out_residual).as_matrix()
                )
                lo, hi = cfg.in_plane_range
                axis = "y"
            rec, t_cursor = _record(
                cfg,
                rng,
                probe,
                sensor2tcp,
                normal,
                base_rot,
                contact,
                axis,
                _segments(lo, hi, cfg.back_and_forth),
                cfg.angular_velocity,
                t_cursor,
                kind,
                contact=True,
            )
            records.append(rec)
        else:  # pragma: no cover - guarded by the Literal type
            raise ValueError(f"rotations: unknown kind {kind!r}")

    attrs = {"generator": "usacq.sim.analytic", "seed": str(seed)}
    attrs.update({k: str(v) for k, v in cfg.extra.items()})
    return AlignmentLog(
        probe=probe,
        sensor2tcp=sensor2tcp,
        tcp2flange=tcp2flange,
        rotations=tuple(records),
        sensor_clock_offset=cfg.sensor_clock_offset,
        true_normal_base=normal,
        contact_point_base=contact,
        source=f"analytic seed={seed}",
        attributes=attrs,
    )


def _record(
    cfg: SyntheticLogConfig,
    rng: np.random.Generator,
    probe: ProbeGeometry,
    sensor2tcp: NDArray[np.float64],
    normal: NDArray[np.float64],
    base_rot: NDArray[np.float64],
    position: NDArray[np.float64],
    axis: str,
    segments: list[tuple[float, float]],
    velocity: float,
    t0: float,
    kind: str,
    contact: bool,
) -> tuple[RotationRecord, float]:
    """One rotation record; the angle is about ``axis`` of the pose ``base_rot``."""
    # True-time angle profile at a fine rate, concatenating segments.
    fine = 1000.0
    ts, angles, directions = [], [], []
    t_off = 0.0
    for lo, hi in segments:
        t, ang = _angle_profile(lo, hi, velocity, cfg.angular_acceleration, fine)
        ts.append(t + t_off)
        angles.append(ang)
        directions.append(np.full(t.shape, 1.0 if hi >= lo else -1.0))
        t_off += float(t[-1]) + 1.0 / fine
    t_fine = np.concatenate(ts) + t0
    a_fine = np.concatenate(angles)
    d_fine = np.concatenate(directions)
    t_end = float(t_fine[-1])
    unit = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}[axis]

    def rot_at(angle: NDArray[np.float64]) -> NDArray[np.float64]:
        return base_rot @ Rotation.from_rotvec(np.outer(angle, unit)).as_matrix()

    # Robot poses at robot_rate (robot clock == true time).
    t_pose = np.arange(t0, t_end, 1.0 / cfg.robot_rate)
    a_pose = np.interp(t_pose, t_fine, a_fine)
    poses = np.tile(np.eye(4), (t_pose.shape[0], 1, 1))
    # Commanded orientation starts at the first angle of the first segment:
    # the rotation is relative to the pose where the command was issued
    # (base_rot), so record angles relative to it.
    poses[:, :3, :3] = rot_at(a_pose)
    poses[:, :3, 3] = position

    # Sensor samples: nominal 83 Hz with jitter, on a clock offset from the robot's.
    n_s = int((t_end - t0) * cfg.sensor_rate)
    t_true = t0 + (np.arange(n_s) + 0.5) / cfg.sensor_rate
    t_true = t_true + rng.normal(0.0, cfg.sensor_jitter, n_s)
    t_true = np.sort(np.clip(t_true, t0, t_end))
    t_true = t_true[np.concatenate([[True], np.diff(t_true) > 1e-6])]
    # The physical state a sample reports happened ``latency`` before its stamp.
    t_phys = t_true - cfg.latency
    a_phys = np.interp(t_phys, t_fine, a_fine)
    d_phys = np.interp(t_phys, t_fine, d_fine)
    rot_phys = rot_at(a_phys)  # tcp2base rotations, (m, 3, 3)

    s2t = sensor2tcp[:3, :3]
    m = t_true.shape[0]
    f_tcp = np.zeros((m, 3))
    if contact:
        n_tcp = np.einsum("mji,j->mi", rot_phys, normal)  # R^T N
        fz = cfg.force_setpoint * (
            1.0 + cfg.force_fluctuation / cfg.force_setpoint * np.sin(2 * np.pi * 0.3 * t_phys)
        )
        scale = -fz / n_tcp[:, 2]  # reaction magnitude F_n, with f_z = -F_c (eqs. 9-11)
        f_tcp = scale[:, None] * n_tcp
        f_tcp[:, :2] *= cfg.lateral_gain
        lat = 1 if axis == "x" else 0
        f_tcp[:, lat] += -cfg.friction_bias * d_phys
    # eq. (16): F_m = s_tcp R F_r + s_b R W_b + F_off  (sensor frame)
    f_sensor = f_tcp @ s2t  # (s2t^T f) row-wise
    w_sensor = np.einsum("ij,mkj,k->mi", s2t.T, rot_phys, np.asarray(cfg.weight_base))
    f_meas = f_sensor + w_sensor + np.asarray(cfg.offset_sensor)
    f_meas += rng.normal(0.0, cfg.noise_std, f_meas.shape)
    phase = rng.uniform(0, 2 * np.pi, 3)
    f_meas += cfg.vibration_amplitude * np.sin(
        2 * np.pi * cfg.vibration_frequency * t_true[:, None] + phase
    )
    # Torques about the sensor origin: contact force at the TCP, weight at ~half length.
    tcp2sensor = invert_transform(sensor2tcp)
    r_tcp = tcp2sensor[:3, 3]
    r_com = 0.5 * r_tcp
    tau = np.cross(r_tcp, f_sensor) + np.cross(r_com, w_sensor)
    tau += rng.normal(0.0, cfg.noise_std * 0.01, tau.shape)
    wrench = np.concatenate([f_meas, tau], axis=1)
    if cfg.quantisation > 0:
        wrench[:, :3] = np.round(wrench[:, :3] / cfg.quantisation) * cfg.quantisation
        wrench[:, 3:] = np.round(wrench[:, 3:] / (cfg.quantisation / 50)) * (cfg.quantisation / 50)

    lo = segments[0][0]
    hi = segments[0][1]
    cmd = RotationCommand(
        kind=kind,
        axis=axis,
        start_angle=lo,
        end_angle=hi,
        angular_velocity=velocity,
        force_setpoint=cfg.force_setpoint if contact else 0.0,
        back_and_forth=len(segments) > 1,
    )
    rec = RotationRecord(
        command=cmd,
        pose_time=t_pose,
        tcp2base=poses,
        wrench_time=t_true - cfg.sensor_clock_offset,
        wrench=wrench,
    )
    return rec, t_end + 2.0
