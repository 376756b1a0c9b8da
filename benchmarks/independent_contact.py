"""Rotations from an independent distributed-contact simulator, as alignment logs.

A second ground truth for the estimators (``benchmarks/estimator.py --independent``).
It shares nothing with ``usacq.sim`` (no elastic foundation, no pressure law, no
stick/slip anchors, no scenes) and nothing with the estimators' force models (no
tangent law, no centre-of-pressure law): the reaction comes out of a contact problem.

* **Tissue**: a plane (any tilt) or a limb, an elliptic cylinder of 30-60 mm
  horizontal semi-axis, optionally a soft layer of given thickness over bone.  The
  tissue is an elastic body whose surface deflection couples the contact points
  (non-local, unlike a foundation): ``u_i = sum_j C_ij P_j`` with the Boussinesq
  kernel ``(1 - nu^2) / (pi E) (1/r - 1/sqrt(r^2 + (2h)^2))`` (the second term
  makes a layer of thickness ``h`` over a rigid base stiffer at long range; for
  ``r -> 0`` the self-compliance of a uniformly loaded rectangle).  The contact
  forces solve the linear complementarity problem ``P >= 0``, ``C P >= delta``,
  ``P (C P - delta) = 0`` (``delta`` the rigid penetration of each face point along
  the tissue's normal) by an active set.
* **Probe faces**: the scenes' probes (``usacq.rig.ProbeGeometry``): the linear probe's
  flat 50 x 13 mm face with 2 mm rounded edges, the convex probe's 60 mm arc; sampled
  at 2 mm.  The TCP the robot reports is off the face's centre by ``tcp_error`` (a
  calibration error of the tool, 0.3 mm per axis in the benchmark).
* **Friction**: a Dahl bristle per face point in the tissue's tangent plane,
  ``ds = (v dt - |v dt| s) / delta_s``, traction ``-mu P s`` (stores shear when the
  face stops, saturates at Coulomb ``mu P`` when it slides).
* **Force control** (eq. 15): an admittance moves the TCP along ``z_tcp`` by
  ``k (F_c - F_axial) dt`` with a 60 ms time constant, so the axial force
  fluctuates while the contact changes.
* **Sensor**: eq. (16) for forces *and* moments (weight, its moment about the
  sensor, offsets, noise), 83 Hz with jitter and a latency of the force stream;
  poses at 100 Hz. Like a real one it is not where the log says nor ideal: its
  mounting is turned from the nominal one the log declares by ``mount_error`` (a
  printed holder, up to about a degree per axis), and its calibration matrix couples
  the axes (``crosstalk``: each off-diagonal term of the force and of the torque
  block up to that share, as a few tenths of a percent of full scale of an ATI
  calibration are at our 5 N).  The contact wrench is the sum of the face points' forces, its
  moment taken about the TCP and moved to the sensor origin.

The true normal is the undeformed surface's outward normal below the TCP at the
settled first contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, make_transform
from usacq.io.alignment_log import AlignmentLog, RotationCommand, RotationRecord
from usacq.rig import ProbeGeometry

__all__ = ["CASE_TYPES", "ContactCase", "ContactSim", "random_case", "recontact", "simulate_log"]

DEG = math.pi / 180
#: Case types of the benchmark: surface x face.
CASE_TYPES = ("plane x linear", "plane x convex", "limb x linear", "limb x convex")
PROBE_LENGTH = 0.2
#: Probe and fixture weight (N), centre of mass on the axis this far behind the TCP (m).
WEIGHT, COM_BEHIND_TCP = 3.05, 0.1
#: What a calibration of the sensor (``simulate_log(calibrated=True)``) leaves of its
#: mounting error (rad, per axis, uniform) and of its axis coupling (per term): about
#: twice the leak ``usacq calibrate-sensor`` reaches on our simulator (0.06 %, one
#: sigma), an assumption of this simulator, not a measurement.
CALIBRATION_RESIDUAL_MOUNT = 0.1 * DEG
CALIBRATION_RESIDUAL_COUPLING = 0.001
POISSON = 0.45
#: Simulation step (s) and admittance time constant (s).
DT, TAU_FORCE = 0.02, 0.06


@dataclass(frozen=True)
class ContactCase:
    """One independent-simulator case.

    Attributes
    ----------
    surface : {"plane", "limb"}
    face : {"linear", "convex"}
    radius : float, m
        Limb: horizontal semi-axis of the section.
    ellipse : float
        Limb: vertical / horizontal semi-axis (1: circular).
    azimuth : float, rad
        Limb axis direction in the base x-y plane (the probe's x_tcp starts along
        base x: 0 is a longitudinal scan, 90 deg a transverse one).
    plane_tilt : float, rad
        Plane: tilt of its normal about base x.
    layer : float, m
        Soft tissue thickness over bone (``inf``: no bone within reach).
    modulus : float, Pa
        Young's modulus of the soft tissue.
    friction : float
    latency : float, s
        Of the force stream behind the poses.
    tilt_in, tilt_out : float, rad
        Offsets of the first pose from the normal (``R_aligned Ry(tilt_in) Rx(tilt_out)``).
    residual_out : float, rad
        Out-of-plane offset left when the in-plane rotation starts.
    tcp_error : (float, float), m
        Where the face's centre is in the TCP frame (x, y): the tool calibration's error.
    mount_error : (float, float, float), rad
        Rotation vector from the nominal sensor mounting (the log's ``sensor2tcp``) to
        the true one.
    crosstalk : float
        Largest off-diagonal term of the sensor's force and torque coupling (the
        terms are drawn per case from ``seed``, uniform in ``+-crosstalk``).
    seed : int
    """

    surface: str
    face: str
    radius: float = 0.045
    ellipse: float = 1.0
    azimuth: float = 0.0
    plane_tilt: float = 0.0
    layer: float = math.inf
    modulus: float = 30e3
    friction: float = 0.06
    latency: float = 0.02
    tilt_in: float = 3 * DEG
    tilt_out: float = -4 * DEG
    residual_out: float = 0.5 * DEG
    tcp_error: tuple[float, float] = (0.0, 0.0)
    mount_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crosstalk: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.surface not in ("plane", "limb"):
            raise ValueError(f"surface: expected 'plane' or 'limb', got {self.surface!r}")
        if self.face not in ("linear", "convex"):
            raise ValueError(f"face: expected 'linear' or 'convex', got {self.face!r}")

    @property
    def case_type(self) -> str:
        return f"{self.surface} x {self.face}"

    @property
    def probe(self) -> ProbeGeometry:
        return ProbeGeometry.by_name(self.face)


def random_case(case_type: str, seed: int) -> ContactCase:
    """A case of ``case_type`` (one of :data:`CASE_TYPES`) with seeded parameters:
    radius 30-60 mm, ellipse 0.7-1, any azimuth, plane tilt 0-15 deg, a soft layer of
    5-15 mm over bone in half the cases, friction 0.02-0.12, latency 0-40 ms, first pose
    2-5 deg off the normal on each axis, the TCP 0.3 mm (sd, per axis) off the face's
    centre, the sensor's mounting off the nominal by up to 1 deg per axis (uniform) and
    its axes coupled by up to 0.7 %. (The sensor's terms are drawn last, so the other
    parameters of a seed are those of the cases before they were added.)"""
    if case_type not in CASE_TYPES:
        raise ValueError(f"case_type: expected one of {CASE_TYPES}, got {case_type!r}")
    surface, face = case_type.split(" x ")
    rng = np.random.default_rng(seed)
    sign = rng.choice([-1.0, 1.0], 2)
    return ContactCase(
        surface=surface,
        face=face,
        radius=float(rng.uniform(0.030, 0.060)),
        ellipse=float(rng.uniform(0.7, 1.0)),
        azimuth=float(rng.uniform(0.0, math.pi)),
        plane_tilt=float(rng.uniform(0.0, 15.0)) * DEG,
        layer=float(rng.uniform(0.005, 0.015)) if rng.random() < 0.5 else math.inf,
        modulus=float(rng.uniform(20e3, 60e3)),
        friction=float(rng.uniform(0.02, 0.12)),
        latency=float(rng.uniform(0.0, 0.040)),
        tilt_in=float(sign[0] * rng.uniform(2.0, 5.0)) * DEG,
        tilt_out=float(sign[1] * rng.uniform(2.0, 5.0)) * DEG,
        residual_out=float(rng.uniform(-1.0, 1.0)) * DEG,
        tcp_error=(float(rng.normal(0.0, 3e-4)), float(rng.normal(0.0, 3e-4))),
        mount_error=tuple(float(v) for v in rng.uniform(-1.0, 1.0, 3) * DEG),  # type: ignore[arg-type]
        crosstalk=0.007,
        seed=seed,
    )


# --- the tissue --------------------------------------------------------------------


class _Tissue:
    """Undeformed surface: signed distance (outside > 0) and outward normal."""

    def __init__(self, case: ContactCase) -> None:
        self.case = case
        self.u = np.array([math.cos(case.azimuth), math.sin(case.azimuth), 0.0])  # limb axis
        self.s_dir = np.array([-self.u[1], self.u[0], 0.0])
        c, s = math.cos(case.plane_tilt), math.sin(case.plane_tilt)
        self.n_plane = np.array([0.0, -s, c])

    def gap(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``x`` (n, 3) in {base} -> signed distance (n,) and outward normal (n, 3)."""
        if self.case.surface == "plane":
            return x @ self.n_plane, np.broadcast_to(self.n_plane, x.shape).copy()
        a, b = self.case.radius, self.case.radius * self.case.ellipse
        s, z = x @ self.s_dir, x[:, 2] + b
        f = (s / a) ** 2 + (z / b) ** 2 - 1.0
        gs, gz = 2 * s / a**2, 2 * z / b**2
        norm = np.sqrt(gs**2 + gz**2)
        n = (gs / norm)[:, None] * self.s_dir + (gz / norm)[:, None] * np.array([0.0, 0.0, 1.0])
        return f / norm, n

    def normal_below(self, point: NDArray[np.float64]) -> NDArray[np.float64]:
        """Outward normal at the surface point closest to ``point`` (3,)."""
        if self.case.surface == "plane":
            return self.n_plane.copy()
        a, b = self.case.radius, self.case.radius * self.case.ellipse
        s, z = float(point @ self.s_dir), float(point[2]) + b
        t = np.linspace(0.05, math.pi - 0.05, 20001)
        k = int(np.argmin((a * np.cos(t) - s) ** 2 + (b * np.sin(t) - z) ** 2))
        n = math.cos(t[k]) / a * self.s_dir + math.sin(t[k]) / b * np.array([0.0, 0.0, 1.0])
        return n / np.linalg.norm(n)


# --- the probe face ------------------------------------------------------------------


def _face(probe: ProbeGeometry, spacing: float = 2e-3) -> tuple[NDArray, NDArray, float, float]:
    """Face points (n, 3) in {tcp}, their areas (n,), and the cell size (dx, dy)."""
    nx = max(2, int(round(probe.face_length / spacing)))
    ny = max(2, int(round(probe.face_width / spacing)))
    dx, dy = probe.face_length / nx, probe.face_width / ny
    x = (np.arange(nx) + 0.5) * dx - probe.face_length / 2
    y = (np.arange(ny) + 0.5) * dy - probe.face_width / 2
    gx, gy = np.meshgrid(x, y, indexing="ij")
    xx, yy = gx.ravel(), gy.ravel()
    r_e = probe.edge_radius
    ex = np.maximum(np.abs(xx) - (probe.face_length / 2 - r_e), 0.0)
    ey = np.maximum(np.abs(yy) - (probe.face_width / 2 - r_e), 0.0)
    e = np.minimum(np.hypot(ex, ey), r_e)
    z = -(r_e - np.sqrt(r_e**2 - e**2)) if r_e > 0 else np.zeros_like(xx)
    if math.isfinite(probe.face_radius):
        big = probe.face_radius
        z = z - (big - np.sqrt(big**2 - xx**2))
    pts = np.column_stack([xx, yy, z])
    return pts, np.full(xx.shape, dx * dy), dx, dy


def _compliance(pts: NDArray[np.float64], dx: float, dy: float, case: ContactCase) -> NDArray:
    """``C`` (n, n), m/N: surface deflection at i per unit force at j."""
    h = case.layer
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    far = 1.0 / np.sqrt(d**2 + (2 * h) ** 2) if math.isfinite(h) else np.zeros_like(d)
    with np.errstate(divide="ignore"):
        k = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0) - far
    diag = math.hypot(dx, dy)
    self_k = (dx * math.log((dy + diag) / dx) + dy * math.log((dx + diag) / dy)) / (dx * dy)
    k[np.diag_indices_from(k)] = self_k - (1.0 / (2 * h) if math.isfinite(h) else 0.0)
    return (1 - POISSON**2) / (math.pi * case.modulus) * k


class ContactSim:
    """The probe face on the tissue: contact solve, friction state, wrench about the TCP.

    Parameters
    ----------
    case : ContactCase
    """

    def __init__(self, case: ContactCase) -> None:
        self.case = case
        self.tissue = _Tissue(case)
        self.pts, self.areas, dx, dy = _face(case.probe)
        self.pts[:, :2] += case.tcp_error
        self.c = _compliance(self.pts, dx, dy, case)
        self.bristle = np.zeros((self.pts.shape[0], 3))
        self.prev: NDArray[np.float64] | None = None
        self.pressure_force = np.zeros(self.pts.shape[0])

    def _solve(self, delta: NDArray[np.float64]) -> NDArray[np.float64]:
        """Forces ``P >= 0`` (n,) with ``C P >= delta`` and complementarity.

        Projected conjugate gradients (Polonsky and Keer, Wear 231, 1999), for a
        given rigid penetration, warm-started from the previous step's forces.
        """
        c = self.c
        p = np.where(delta > 0, self.pressure_force, 0.0)
        if not (p > 0).any():
            p = np.where(delta > 0, delta / np.diag(c), 0.0)
        t = np.zeros_like(p)
        g_old, restart = 1.0, True
        for _ in range(500):
            gap = c @ p - delta
            s = p > 0
            if not s.any():
                break
            g = float(gap[s] @ gap[s])
            t = np.where(s, gap + (0.0 if restart else g / g_old) * t, 0.0)
            g_old = g
            r = c @ t
            den = float(r[s] @ t[s])
            if den <= 0:
                break
            tau = float(gap[s] @ t[s]) / den
            p_old = p
            p = np.maximum(p - tau * t, 0.0)
            over = (p == 0) & (gap < 0)
            restart = bool(over.any())
            if restart:
                p[over] -= tau * gap[over]
            if float(np.abs(p - p_old).sum()) <= 1e-6 * max(float(p.sum()), 1e-12):
                break
        return p

    def wrench(self, tcp2base: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        """Contact wrench on the probe, ``[F, M]`` in {tcp}, moment about the TCP (6,)."""
        r, t = tcp2base[:3, :3], tcp2base[:3, 3]
        x = self.pts @ r.T + t
        g, n = self.tissue.gap(x)
        # Rigid penetration along the tissue's normal (the face's points are close to it).
        p = self._solve(-g)
        self.pressure_force = p
        # Dahl bristles in the tangent plane, driven by the points' slip.
        if self.prev is not None and dt > 0:
            dxs = x - self.prev
            dxs -= np.sum(dxs * n, axis=1, keepdims=True) * n
            step = np.linalg.norm(dxs, axis=1, keepdims=True)
            self.bristle += (dxs - step * self.bristle) / 2e-4
            self.bristle -= np.sum(self.bristle * n, axis=1, keepdims=True) * n
            mag = np.linalg.norm(self.bristle, axis=1, keepdims=True)
            self.bristle /= np.maximum(mag, 1.0)
        self.prev = x
        self.bristle[p <= 0] = 0.0
        f = p[:, None] * n - self.case.friction * p[:, None] * self.bristle  # {base}
        f_tcp = f @ r
        force = f_tcp.sum(axis=0)
        moment = np.cross(self.pts, f_tcp).sum(axis=0)
        return np.concatenate([force, moment])


# --- the robot -----------------------------------------------------------------------


def _axis_rot(axis: str, angle: float) -> NDArray[np.float64]:
    unit = [1.0, 0.0, 0.0] if axis == "x" else [0.0, 1.0, 0.0]
    return Rotation.from_rotvec(angle * np.asarray(unit)).as_matrix()


class _Robot:
    """Fan rotations about the TCP under 1-DOF admittance force control (eq. 15)."""

    def __init__(self, sim: ContactSim, force: float) -> None:
        self.sim = sim
        self.force = force
        self.t = 0.0
        self.depth = 0.0  # TCP travel along z_tcp from the pivot
        self.gain = 0.0
        self.log_t: list[float] = []
        self.log_pose: list[NDArray[np.float64]] = []
        self.log_wrench: list[NDArray[np.float64]] = []

    def step(self, rot: NDArray[np.float64], pivot: NDArray[np.float64], record: bool) -> None:
        pose = make_transform(rot, pivot + self.depth * rot[:, 2])
        w = self.sim.wrench(pose, DT)
        axial = -w[2]
        self.depth += self.gain * (self.force - axial) * DT
        self.t += DT
        if record:
            self.log_t.append(self.t)
            self.log_pose.append(pose)
            self.log_wrench.append(w)

    def touch(self, rot: NDArray[np.float64], pivot: NDArray[np.float64]) -> None:
        """Press along z_tcp until the axial force settles at the set point; the
        admittance gain from the contact stiffness measured on the way."""
        depths = np.arange(0.0, 0.015, 1e-4)
        for d in depths:  # quasi-static search of the set-point depth
            self.depth = float(d)
            w = self.sim.wrench(make_transform(rot, pivot + d * rot[:, 2]), DT)
            if -w[2] >= self.force:
                break
        d1 = self.depth
        w1 = -self.sim.wrench(make_transform(rot, pivot + (d1 - 2e-4) * rot[:, 2]), DT)[2]
        stiffness = max((self.force - w1) / 2e-4, 100.0)
        self.gain = 1.0 / (TAU_FORCE * stiffness)
        for _ in range(int(1.0 / DT)):
            self.step(rot, pivot, False)

    def rotate(
        self,
        axis: str,
        start: NDArray[np.float64],
        pivot: NDArray[np.float64],
        a0: float,
        a1: float,
        omega: float,
        record: bool,
    ) -> None:
        n = max(1, int(round(abs(a1 - a0) / omega / DT)))
        for k in range(n + 1):
            self.step(start @ _axis_rot(axis, a0 + (a1 - a0) * k / n), pivot, record)

    def take(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        out = (np.array(self.log_t), np.array(self.log_pose), np.array(self.log_wrench))
        self.log_t, self.log_pose, self.log_wrench = [], [], []
        return out


# --- the sensor ----------------------------------------------------------------------


class _Sensor:
    """Eq. (16) for forces and moments: weight, its moment, offsets, noise, latency."""

    def __init__(
        self,
        rng: np.random.Generator,
        latency: float,
        mount_error: tuple[float, float, float] = (0.0, 0.0, 0.0),
        crosstalk: float = 0.0,
        seed: int = 0,
        calibrated: bool = False,
    ) -> None:
        self.rng = rng
        self.latency = latency
        # What the log declares (nominal) and what the sensor is (turned by the error).
        self.s2t = make_transform(SENSOR2TCP_ROTATION_PAPER, [0.0, 0.0, -PROBE_LENGTH])
        self.r_s2t_true = SENSOR2TCP_ROTATION_PAPER @ Rotation.from_rotvec(mount_error).as_matrix()
        self.offset = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.02, 0.02, 3)])
        self.com_tcp = np.array([0.0, 0.0, -COM_BEHIND_TCP])
        # Coupling of the calibration matrix, drawn from its own stream so that the
        # noise and offsets of a seed stay those drawn before it was added.
        xt = np.random.default_rng([seed, 7]).uniform(-crosstalk, crosstalk, (2, 3, 3))
        xt[:, range(3), range(3)] = 0.0
        self.coupling = np.eye(3)[None] + xt  # (force, torque) blocks
        if calibrated:
            # A lab that calibrated the sensor declares the measured mounting and reads
            # through the measured coupling's inverse: what is left is the calibration's
            # residual, up to CALIBRATION_RESIDUAL_MOUNT per axis and
            # CALIBRATION_RESIDUAL_COUPLING per term (its own stream again).
            cal = np.random.default_rng([seed, 11])
            res = cal.uniform(-1.0, 1.0, 3) * CALIBRATION_RESIDUAL_MOUNT
            declared = self.r_s2t_true @ Rotation.from_rotvec(res).as_matrix()
            self.s2t = make_transform(declared, [0.0, 0.0, -PROBE_LENGTH])
            xr = cal.uniform(-1.0, 1.0, (2, 3, 3)) * CALIBRATION_RESIDUAL_COUPLING
            xr[:, range(3), range(3)] = 0.0
            self.coupling = np.eye(3)[None] + xr

    def record(
        self,
        command: RotationCommand,
        times: NDArray[np.float64],
        poses: NDArray[np.float64],
        wrench_tcp: NDArray[np.float64],
    ) -> RotationRecord:
        r_s2t, t_s = self.r_s2t_true, self.s2t[:3, 3]
        pose_time = np.arange(times[0], times[-1], 0.01)
        pose_time = pose_time[pose_time <= times[-1]]
        robot_poses = np.empty((pose_time.shape[0], 4, 4))
        slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
        robot_poses[:] = np.eye(4)
        robot_poses[:, :3, :3] = slerp(pose_time).as_matrix()
        for k in range(3):
            robot_poses[:, k, 3] = np.interp(pose_time, times, poses[:, k, 3])
        # Sensor stamps at 83 Hz with jitter; content from t - latency.
        st = np.arange(times[0] + self.latency + 0.02, times[-1], 1.0 / 83.0)
        st = st + self.rng.uniform(-5e-4, 5e-4, st.shape)
        src = np.clip(st - self.latency, times[0], times[-1])
        w = np.stack([np.interp(src, times, wrench_tcp[:, k]) for k in range(6)], axis=1)
        r_at = slerp(src).as_matrix()
        f_tcp, m_tcp = w[:, :3], w[:, 3:]
        w_tcp = np.array([0.0, 0.0, -WEIGHT]) @ r_at  # R^T W per sample
        # About the sensor origin (at t_s in {tcp}): M_s = M_tcp - t_s x F.
        f_all = f_tcp + w_tcp
        m_all = m_tcp - np.cross(t_s, f_tcp) + np.cross(self.com_tcp - t_s, w_tcp)
        f_s = (f_all @ r_s2t) @ self.coupling[0].T
        m_s = (m_all @ r_s2t) @ self.coupling[1].T
        f_s = f_s + self.offset[:3] + self.rng.normal(0.0, 0.03, f_all.shape)
        m_s = m_s + self.offset[3:] + self.rng.normal(0.0, 0.002, m_all.shape)
        return RotationRecord(command, pose_time, robot_poses, st, np.concatenate([f_s, m_s], 1))


def _free_air(sensor: _Sensor, t0: float) -> list[RotationRecord]:
    """Free-air rotations +-20 deg about x_tcp and y_tcp at 0.2 rad/s from probe-down."""
    down = np.diag([1.0, -1.0, -1.0])
    records = []
    for axis in ("x", "y"):
        dur = 4 * 20 * DEG / 0.2
        t = t0 + np.arange(0.0, dur, 0.01)
        phi = 20 * DEG * np.sin(2 * math.pi * (t - t0) / dur)
        poses = np.repeat(np.eye(4)[None], t.shape[0], axis=0)
        unit = np.eye(3)[0 if axis == "x" else 1]
        poses[:, :3, :3] = down @ Rotation.from_rotvec(np.outer(phi, unit)).as_matrix()
        poses[:, :3, 3] = [0.0, 0.0, 0.15]
        cmd = RotationCommand("free_air", axis, -20 * DEG, 20 * DEG, 0.2, 0.0)
        records.append(sensor.record(cmd, t, poses, np.zeros((t.shape[0], 6))))
        t0 = float(t[-1]) + 1.0
    return records


def _aligned(normal: NDArray[np.float64], x_hint: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation with ``z_tcp = -normal`` and ``x_tcp`` along ``x_hint`` in the tangent plane."""
    z = -normal / np.linalg.norm(normal)
    x = x_hint - (x_hint @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def simulate_log(
    case: ContactCase,
    force: float = 5.0,
    omega: float = 0.05,
    out_range: tuple[float, float] = (-15 * DEG, 10 * DEG),
    in_range: tuple[float, float] = (-13 * DEG, 8 * DEG),
    back_and_forth: bool = False,
    calibrated: bool = False,
) -> AlignmentLog:
    """An alignment log of one case: free air, then the out-of-plane and the in-plane
    rotation, as the closed loop would record them.

    The rotations sweep ``out_range`` / ``in_range`` relative to the first pose (the
    paper's one-way ranges by default; ``back_and_forth``: there and back again), at
    ``omega`` rad/s; the in-plane rotation starts ``residual_out`` off the true
    ``N_o``, as after an imperfect first estimate.  ``calibrated``: the sensor read as
    after a calibration of its mounting and coupling (what is left of them: up to
    :data:`CALIBRATION_RESIDUAL_MOUNT` and :data:`CALIBRATION_RESIDUAL_COUPLING`), and
    the log says so (``sensor_calibrated``).
    """
    rng = np.random.default_rng(case.seed)
    sensor = _sensor = _Sensor(
        rng, case.latency, case.mount_error, case.crosstalk, case.seed, calibrated
    )
    records = _free_air(sensor, 0.0)
    sim = ContactSim(case)
    robot = _Robot(sim, force)
    tissue = sim.tissue
    pivot = np.zeros(3)
    n0 = tissue.normal_below(pivot)
    r_al = _aligned(n0, np.array([1.0, 0.0, 0.0]))
    first = r_al @ _axis_rot("y", case.tilt_in) @ _axis_rot("x", case.tilt_out)
    robot.touch(first, pivot)
    truth = tissue.normal_below(pivot)
    t_shift = 100.0 - robot.t

    def sweep(axis: str, start: NDArray[np.float64], lo: float, hi: float) -> RotationRecord:
        robot.rotate(axis, start, pivot, 0.0, lo, 0.15, False)
        for _ in range(30):
            robot.step(start @ _axis_rot(axis, lo), pivot, False)
        robot.rotate(axis, start, pivot, lo, hi, omega, True)
        if back_and_forth:
            robot.rotate(axis, start, pivot, hi, lo, omega, True)
        for _ in range(20):
            robot.step(start @ _axis_rot(axis, lo if back_and_forth else hi), pivot, True)
        times, poses, wr = robot.take()
        kind = "out_of_plane" if axis == "x" else "in_plane"
        cmd = RotationCommand(kind, axis, lo, hi, omega, force, back_and_forth)
        return _sensor.record(cmd, times + t_shift, poses, wr)

    records.append(sweep("x", first, *out_range))
    end = first @ _axis_rot("x", out_range[0] if back_and_forth else out_range[1])
    r_no = r_al @ _axis_rot("y", case.tilt_in) @ _axis_rot("x", case.residual_out)
    rel = Rotation.from_matrix(end.T @ r_no).as_rotvec()
    for k in range(1, 201):  # turn onto the start of the in-plane rotation
        robot.step(end @ Rotation.from_rotvec(k / 200 * rel).as_matrix(), pivot, False)
    records.append(sweep("y", r_no, *in_range))
    return AlignmentLog(
        case.probe,
        sensor.s2t,
        make_transform(None, [0.0, 0.0, PROBE_LENGTH + 0.03]),
        tuple(records),
        0.0,
        true_normal_base=truth,
        source=f"independent-contact:{case.case_type} seed={case.seed}",
        attributes={
            "generator": "benchmarks/independent_contact.py",
            "case": repr(case),
            "calibration_method": "lstsq",
            "sensor_calibrated": "true" if calibrated else "false",
        },
    )


def recontact(case: ContactCase, normal: NDArray[np.float64], residual_out: float) -> ContactCase:
    """The case touched again on ``normal`` (in {base}; a pass's estimate): the tilts that
    put ``-z_tcp`` on it from the pose aligned with the true normal below the TCP, and
    ``residual_out`` (rad) for the in-plane rotation's start (the out-of-plane estimate's
    error in that pass)."""
    truth = _Tissue(case).normal_below(np.zeros(3))
    w = _aligned(truth, np.array([1.0, 0.0, 0.0])).T @ (-np.asarray(normal, dtype=np.float64))
    return replace(
        case,
        tilt_in=float(math.atan2(w[0], w[2])),
        tilt_out=float(-math.asin(np.clip(w[1], -1.0, 1.0))),
        residual_out=float(residual_out),
    )
