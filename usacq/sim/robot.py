"""Simulated LBR iiwa 7 R800 holding the probe: servo loop, compliant force control, motions.

Control (one servo step every ``1 / servo_rate`` s, default 200 Hz):

* **5-DOF position control.**  Every motion is a one-parameter path
  ``u in [0, 1]``: a rotation by ``u Theta`` about a fixed axis through a fixed
  pivot plus a translation ``u D`` (``move_to``, ``rotate`` about a TCP axis through
  the TCP, ``move_linear``).  ``u`` follows a trapezoidal velocity profile
  (acceleration-limited starts and stops), and the arm tracks it through a
  second-order lag (natural frequency ``SimEffects.servo_bandwidth``, damping 0.7).
  Before a motion starts, the path is checked with inverse kinematics (joint
  limits; joint speed limits, slowing the motion down if needed); an unreachable
  path raises :class:`~usacq.devices.base.DeviceError` naming the target.
* **1-DOF compliant force control along z_tcp** (eq. 15 of the paper,
  ``tcpF = F_d - K (P_i - P_0)``): an admittance ``m dv/dt + b v = F_d - K s_K - F_c``
  on the offset ``s`` of the TCP along ``z_tcp`` from the commanded path, where
  ``F_c`` is the contact force along ``-z_tcp`` and ``s_K`` the displacement since
  the force settled (``P_0`` is latched when the force has settled at ``F_d``, so the
  spring acts on deviations from the settled position).  Integrated implicitly
  with the contact stiffness linearised, so stiff tissue near bone stays stable.
* **Force tracking** (``enter_force_tracking``, the default for sweeps): the same
  admittance without the spring, plus an integral of the force error, so the
  reference along ``z_tcp`` moves until the measured contact force equals ``F_d``
  wherever the surface goes (``m dv/dt + b v = F_d + I - F_c``,
  ``dI/dt = k_I (F_d - F_c)`` in contact, ``|I| <= F_d``); the rate is bounded by
  ``max_compliant_speed`` and the travel from where tracking began by
  ``tracking_travel`` (beyond it: a safety stop, the surface is lost).
* **Normal tracking** (optional, with force tracking): during the constant-speed part
  of a ``move_linear``, small rotations about ``x_tcp`` / ``y_tcp`` through the TCP
  drive the lateral-force ratio ``(F_x, F_y) / F_c`` back to the value it had when
  the constant speed was reached (the orientation the sweep started with: the
  alignment's result plus any requested tilt, and the friction of the motion):
  ``omega = k_n (e_y, -e_x, 0)`` in {tcp}, rate and total angle bounded.  The path's
  positions (5 DOF) are unchanged; only the orientation about the TCP follows.
* **Safety**: a contact force above ``force_limit`` (25 N) stops the robot, leaves
  force mode and raises ``DeviceError``.

Motions block by advancing simulated time; nothing sleeps, no thread runs.  The
controller uses the true contact force (the robot's own force estimate); the F/T
sensor stream is a separate device (:mod:`usacq.sim.ft_sensor`).  Poses are
reported at 100 Hz with small noise; the ground truth of every servo step is kept
in a :class:`~usacq.sim.history.StateHistory`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.devices.base import DeviceError, PoseBatch
from usacq.geometry import as_transform, as_vector3, invert_transform
from usacq.sim.contact import ContactResult
from usacq.sim.effects import SimEffects
from usacq.sim.history import StateHistory
from usacq.sim.kinematics import (
    IIWA7_REST_POSTURE,
    IIWA7_SPEED_LIMITS,
    UnreachableError,
    ik,
)

__all__ = ["Environment", "RobotConfig", "SimRobot"]

_AXES = {"x": 0, "y": 1, "z": 2}
_I3 = np.eye(3)
_I3.setflags(write=False)


class Environment(Protocol):
    """What the robot touches: returns the contact reaction for a TCP pose."""

    def contact(
        self, rotation: NDArray[np.float64], position: NDArray[np.float64], t: float, dt: float
    ) -> ContactResult:
        """Reaction on the probe with ``tcp2base = [rotation, position]`` at time ``t`` (s);
        ``dt`` is the time since the previous call (0 for a query without state change)."""
        ...


@dataclass(frozen=True)
class RobotConfig:
    """Controller and motion parameters of the simulated arm.

    Attributes
    ----------
    servo_rate : float, Hz
        Servo / contact update rate.
    pose_rate : float, Hz
        Pose report rate; ``servo_rate / pose_rate`` must be an integer.
    force_limit : float, N
        Contact force magnitude that triggers a safety stop.
    admittance_mass : float, kg
        Virtual mass of the compliant DOF.
    admittance_damping : float, N s/m
        Virtual damping (the force-loop gain is ``1 / damping``).
    max_compliant_speed : float, m/s
        Speed limit of the compliant DOF (approach speed).
    approach_travel : float, m
        How far force mode searches for contact before giving up.
    settle_tolerance : float, N
        ``|F_c - F_d|`` below which the force counts as settled.
    settle_time : float, s
        How long it must stay there.
    settle_timeout : float, s
        Time in contact after which ``enter_force_mode`` returns even if the force
        keeps moving (breathing, very stiff tissue).
    linear_acceleration : float, m/s^2
    angular_acceleration : float, rad/s^2
    max_linear_speed : float, m/s
    max_angular_speed : float, rad/s
        Also the rotation speed used by ``move_to``.
    path_check_angle : float, rad
        Spacing of the inverse-kinematics checks along a path (rotation).
    path_check_distance : float, m
        Same for translation.
    force_integral_gain : float, 1/s
        ``k_I`` of force tracking (integral of the force error).
    tracking_travel : float, m
        Largest compliant offset along ``z_tcp`` from where force tracking began.
    normal_gain : float, 1/s
        ``k_n`` of normal tracking (rad/s per unit of lateral-force ratio).
    normal_max_rate : float, rad/s
        Largest correction rate of normal tracking.
    normal_max_angle : float, rad
        Largest total turn of normal tracking from the orientation where tracking began.
    normal_integral_gain : float, 1/s
        Integral action of normal tracking (removes the lag behind a steadily
        turning normal).
    normal_cop_length : float, m
        Centre-of-pressure shift that counts as much as a unit lateral-force ratio
        (about the radius of a limb under a flat face).
    normal_filter_time : float, s
        Time constant of the low-pass on the lateral-force ratio.
    normal_latch_time : float, s
        Averaging window for the friction-biased lateral force along the motion, once
        the speed is constant.
    normal_settle_time : float, s
        Wait after the end of the acceleration before that window opens (servo lag).
    """

    servo_rate: float = 200.0
    pose_rate: float = 100.0
    force_limit: float = 25.0
    admittance_mass: float = 1.0
    admittance_damping: float = 150.0
    max_compliant_speed: float = 0.02
    approach_travel: float = 0.05
    settle_tolerance: float = 0.05
    settle_time: float = 0.2
    settle_timeout: float = 3.0
    linear_acceleration: float = 0.25
    angular_acceleration: float = 0.5
    max_linear_speed: float = 0.25
    max_angular_speed: float = 0.5
    path_check_angle: float = math.radians(3.0)
    path_check_distance: float = 0.01
    force_integral_gain: float = 5.0
    tracking_travel: float = 0.03
    normal_gain: float = 3.0
    normal_integral_gain: float = 2.0
    normal_cop_length: float = 0.03
    normal_max_rate: float = math.radians(8.0)
    normal_max_angle: float = math.radians(30.0)
    normal_filter_time: float = 0.1
    normal_latch_time: float = 0.4
    normal_settle_time: float = 0.3

    def __post_init__(self) -> None:
        for key in self.__dataclass_fields__:
            v = float(getattr(self, key))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RobotConfig.{key}: expected a finite value > 0, got {v}")
            object.__setattr__(self, key, v)
        ratio = self.servo_rate / self.pose_rate
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"RobotConfig: servo_rate / pose_rate must be an integer >= 1, got "
                f"{self.servo_rate} / {self.pose_rate}"
            )


class _Trapezoid:
    """Trapezoidal (or triangular) velocity profile of ``u`` from 0 to 1.

    Parameters
    ----------
    rate : float, 1/s
        Peak ``du/dt`` (lower when the acceleration phases meet: a triangle).
    accel : float, 1/s^2
    """

    __slots__ = ("accel", "duration", "peak", "t_acc")

    def __init__(self, rate: float, accel: float) -> None:
        self.accel = accel
        self.peak = min(rate, math.sqrt(accel))
        self.t_acc = self.peak / accel
        self.duration = 2.0 * self.t_acc + (1.0 - self.peak * self.t_acc) / self.peak

    def __call__(self, tau: float) -> float:
        if tau <= 0.0:
            return 0.0
        if tau >= self.duration:
            return 1.0
        ta = self.t_acc
        if tau < ta:
            return 0.5 * self.accel * tau * tau
        if tau > self.duration - ta:
            r = self.duration - tau
            return 1.0 - 0.5 * self.accel * r * r
        return 0.5 * self.peak * ta + self.peak * (tau - ta)


class _Motion:
    """Path ``u -> (R(u), p(u))``: rotation ``u Theta`` about ``axis`` through ``pivot``,
    plus translation ``u D``; all in {base}."""

    def __init__(
        self,
        rot0: NDArray[np.float64],
        pos0: NDArray[np.float64],
        axis: NDArray[np.float64],
        angle: float,
        pivot: NDArray[np.float64],
        displacement: NDArray[np.float64],
        profile: _Trapezoid | None,
        label: str,
    ) -> None:
        self.rot0 = rot0.copy()
        self.pos0 = pos0.copy()
        self.axis = axis.copy()
        self.angle = float(angle)
        self.pivot = pivot.copy()
        self.disp = displacement.copy()
        self.profile = profile
        self.label = label
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        self._k = k
        self._k2 = k @ k
        self._arm = pos0 - pivot
        self.t0 = 0.0
        self.u = 0.0
        self.du = 0.0

    @property
    def duration(self) -> float:
        return 0.0 if self.profile is None else self.profile.duration

    def reference(self, tau: float) -> float:
        return 1.0 if self.profile is None else self.profile(tau)

    def pose(self, u: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        phi = u * self.angle
        if phi == 0.0:
            return self.rot0, self.pos0 + u * self.disp
        rz = _I3 + math.sin(phi) * self._k + (1.0 - math.cos(phi)) * self._k2
        return rz @ self.rot0, self.pivot + rz @ self._arm + u * self.disp


def _rotvec_of(rot: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Unit axis and angle of a rotation matrix (angle in [0, pi])."""
    cos_a = max(-1.0, min(1.0, 0.5 * (np.trace(rot) - 1.0)))
    vee = 0.5 * np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    s = float(np.linalg.norm(vee))
    angle = math.atan2(s, cos_a)
    if angle < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if s < 1e-6:  # near pi
        m = 0.5 * (rot + np.eye(3))
        i = int(np.argmax(np.diag(m)))
        axis = m[:, i] / math.sqrt(max(m[i, i], 1e-12))
        return axis / np.linalg.norm(axis), angle
    return vee / s, angle


def _small_rotations(vecs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices of rotation vectors, (k, 3) -> (k, 3, 3) (Rodrigues)."""
    theta = np.linalg.norm(vecs, axis=1)
    safe = np.where(theta > 0, theta, 1.0)
    k = vecs / safe[:, None]
    kx = np.zeros((vecs.shape[0], 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * kx + c * (kx @ kx)


def _describe_pose(rot: NDArray[np.float64], pos: NDArray[np.float64]) -> str:
    p = pos * 1000.0
    z = rot[:, 2]
    return (
        f"tcp2base position [{p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}] mm, "
        f"z_tcp [{z[0]:.3f}, {z[1]:.3f}, {z[2]:.3f}]"
    )


class SimRobot:
    """The simulated arm; implements ``usacq.devices.base.Robot``.

    Parameters
    ----------
    tcp2base : (4, 4) array_like
        Initial TCP pose (must be reachable).
    tcp2flange : (4, 4) array_like
        The TCP offset (sensor and probe).
    environment : Environment
    history : StateHistory
        Ground truth is written here (the F/T sensor reads it).
    effects : SimEffects
    rng : numpy Generator
        Pose-report noise stream.
    config : RobotConfig, optional
    q0 : (7,) array_like, optional
        IK seed for the initial configuration.
    """

    def __init__(
        self,
        tcp2base: ArrayLike,
        tcp2flange: ArrayLike,
        environment: Environment,
        history: StateHistory,
        effects: SimEffects,
        rng: np.random.Generator,
        config: RobotConfig | None = None,
        q0: ArrayLike | None = None,
    ) -> None:
        self.config = config or RobotConfig()
        self.effects = effects
        self.tcp2flange = as_transform(tcp2flange, "tcp2flange")
        self._flange2tcp = invert_transform(self.tcp2flange)
        self._env = environment
        self._hist = history
        self._rng = rng
        c = self.config
        self._dt = 1.0 / c.servo_rate
        self._report_every = int(round(c.servo_rate / c.pose_rate))
        start = as_transform(tcp2base, "tcp2base")
        self._rot_ref = start[:3, :3].copy()
        self._pos_ref = start[:3, 3].copy()
        seed = IIWA7_REST_POSTURE if q0 is None else np.asarray(q0, dtype=np.float64)
        self._q = self._solve(self._rot_ref, self._pos_ref, seed, "initial pose")
        bw = effects.servo_bandwidth
        self._omega = 2.0 * math.pi * bw if math.isfinite(bw) else math.inf
        self._zeta = 0.7
        # time and state
        self._k = 0
        self._motion: _Motion | None = None
        self._force_mode = False
        self._fd = 0.0
        self._stiff = 0.0
        self._s = 0.0
        self._v = 0.0
        self._s_spring0 = 0.0  # s at which the spring of eq. (15) is relaxed
        self._latched = False
        # force tracking: integral of the force error; travel is s - _s_spring0
        self._tracking = False
        self._integral = 0.0
        # normal tracking: body-frame correction of the orientation about the TCP
        self._normal_tracking = False
        self._track_rot0 = _I3.copy()
        self._corr = _I3.copy()
        self._corr_angle = 0.0
        self._ratio = np.zeros(4)  # low-passed (F_x, F_y) / F_c and centre of pressure
        self._ratio_ref: NDArray[np.float64] | None = None
        self._along_sum = 0.0
        self._ratio_n = 0
        self._along = np.zeros(2)  # unit motion direction on the face, {tcp}
        self._along_ref: float | None = None
        self._normal_integral = np.zeros(2)
        self._rot_act = self._rot_ref.copy()
        self._pos_act = self._pos_ref.copy()
        self._contact = self._env.contact(self._rot_act, self._pos_act, 0.0, 0.0)
        self._hist.append(0.0, self._pos_act, self._rot_act, self._contact.wrench)
        self._cursor = history.register(0.0)
        self._next_report = 0  # next servo step to report
        self._pending: list[PoseBatch] = []
        self._last_report = start.copy()
        self._last_report_time = 0.0
        self._clock_jumps: list[tuple[float, float]] = []
        self._step_listeners: list[Callable[[float], None]] = []
        self._generate_reports()

    # ------------------------------------------------------------------ queries
    def now(self) -> float:
        """Current time on the robot clock (the simulation clock), s."""
        return self._k * self._dt

    @property
    def servo_period(self) -> float:
        """Time between servo steps, s."""
        return self._dt

    @property
    def joint_positions(self) -> NDArray[np.float64]:
        """(7,) rad, from inverse kinematics of the last settled pose."""
        return self._q.copy()

    @property
    def in_force_mode(self) -> bool:
        """Whether the compliant force control along ``z_tcp`` is active."""
        return self._force_mode

    @property
    def force_control(self) -> str:
        """``"position"``, ``"spring"`` (eq. 15) or ``"tracking"``."""
        if not self._force_mode:
            return "position"
        return "tracking" if self._tracking else "spring"

    @property
    def normal_tracking(self) -> bool:
        """Whether normal tracking is on (with force tracking)."""
        return self._force_mode and self._normal_tracking

    @property
    def last_contact(self) -> ContactResult:
        """Contact reaction at the latest servo step (ground truth)."""
        return self._contact

    def true_pose(self) -> NDArray[np.float64]:
        """Noise-free ``tcp2base`` now, (4, 4)."""
        out = np.eye(4)
        out[:3, :3] = self._rot_act
        out[:3, 3] = self._pos_act
        return out

    def flange2base(self) -> NDArray[np.float64]:
        """Noise-free flange pose now, (4, 4)."""
        return self.true_pose() @ self._flange2tcp

    # ------------------------------------------------------------------ reports
    def _generate_reports(self) -> None:
        n = self._report_every
        first = self._next_report
        if first > self._k:
            return
        steps = np.arange(first, self._k + 1, n)
        self._next_report = int(steps[-1]) + n
        rows = self._hist.rows(steps)
        m = steps.size
        poses = np.zeros((m, 4, 4))
        poses[:, 3, 3] = 1.0
        rot = rows[:, StateHistory.ROTATION].reshape(m, 3, 3)
        pos = rows[:, StateHistory.POSITION]
        e = self.effects
        noise = self._rng.normal(size=(m, 6))
        if e.pose_noise_rotation > 0:
            rot = _small_rotations(noise[:, 3:] * e.pose_noise_rotation) @ rot
        if e.pose_noise_position > 0:
            pos = pos + noise[:, :3] * e.pose_noise_position
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = pos
        times = rows[:, StateHistory.TIME].copy()
        for at, jump in self._clock_jumps:
            times[times >= at] += jump
        self._pending.append(PoseBatch(times, poses))
        self._last_report = poses[-1].copy()
        self._last_report_time = float(times[-1])
        self._hist.release(self._cursor, self._next_report * self._dt)

    def current_pose(self) -> NDArray[np.float64]:
        """Latest measured ``tcp2base`` (noisy, 100 Hz), (4, 4)."""
        self._generate_reports()
        return self._last_report.copy()

    def latest_pose(self) -> tuple[float, NDArray[np.float64]]:
        """The latest pose report without draining it: (robot time s, ``tcp2base`` (4, 4))."""
        self._generate_reports()
        return self._last_report_time, self._last_report.copy()

    def inject_clock_jump(self, at: float, jump: float) -> None:
        """Stamp the pose reports from robot time ``at`` on ``jump`` s later (a clock jump
        of the controller's time stamps, for tests); the servo loop is unaffected."""
        if not (math.isfinite(at) and math.isfinite(jump)):
            raise ValueError(f"clock jump: expected finite values, got {at}, {jump}")
        self._clock_jumps.append((float(at), float(jump)))

    def add_step_listener(self, listener: Callable[[float], None]) -> None:
        """Call ``listener(t)`` after every servo step (``t``: the robot time reached).

        The listener runs between two steps, in the thread that moves the robot; an
        exception it raises ends the running motion and propagates out of the motion
        command (a host-side safety monitor stops the robot this way).
        """
        if not callable(listener):
            raise ValueError(f"listener: expected a callable listener(t), got {listener!r}")
        self._step_listeners.append(listener)

    def remove_step_listener(self, listener: Callable[[float], None]) -> None:
        """Undo :meth:`add_step_listener` (no error when it is not there)."""
        if listener in self._step_listeners:
            self._step_listeners.remove(listener)

    def drain_poses(self) -> PoseBatch:
        """All pose reports since the previous call, oldest first (robot clock)."""
        self._generate_reports()
        batch = PoseBatch.concatenate(self._pending)
        self._pending = []
        return batch

    # ------------------------------------------------------------------ kinematics
    def _solve(
        self, rot: NDArray[np.float64], pos: NDArray[np.float64], seed: ArrayLike, what: str
    ) -> NDArray[np.float64]:
        t = np.eye(4)
        t[:3, :3] = rot
        t[:3, 3] = pos
        try:
            return ik(t @ self._flange2tcp, seed, restarts=4).q
        except UnreachableError as exc:
            raise DeviceError(
                f"{what}: {_describe_pose(rot, pos)} is unreachable ({exc})"
            ) from None

    def _check_path(self, motion: _Motion) -> None:
        """IK along the path; slow the profile down for the joint speed limits."""
        c = self.config
        steps = max(
            2,
            int(math.ceil(abs(motion.angle) / c.path_check_angle)),
            int(math.ceil(float(np.linalg.norm(motion.disp)) / c.path_check_distance)),
        )
        q = self._q
        qs = [q]
        us = np.linspace(0.0, 1.0, steps + 1)
        for u in us[1:]:
            rot, pos = motion.pose(float(u))
            try:
                q = self._solve(rot, pos, q, motion.label)
            except DeviceError as exc:
                raise DeviceError(f"{exc} (at {u:.0%} of the path)") from None
            qs.append(q)
        if motion.profile is None:
            return
        dq = np.abs(np.diff(np.asarray(qs), axis=0))  # per u step
        # worst joint speed ~ peak du/dt * dq/du
        need = float(np.max(dq / (us[1] - us[0]) / IIWA7_SPEED_LIMITS)) * motion.profile.peak
        if need > 0.95:
            prof = motion.profile
            motion.profile = _Trapezoid(prof.peak / (need / 0.9), prof.accel / (need / 0.9) ** 2)

    # ------------------------------------------------------------------ servo loop
    def _step(self) -> None:
        self._k += 1
        t = self._k * self._dt
        dt = self._dt
        mo = self._motion
        if mo is not None:
            u_ref = mo.reference(t - mo.t0)
            if self._omega == math.inf:
                mo.u, mo.du = u_ref, 0.0
            else:
                w = self._omega
                acc = w * w * (u_ref - mo.u) - 2.0 * self._zeta * w * mo.du
                mo.du += acc * dt
                mo.u += mo.du * dt
            rot, pos = mo.pose(mo.u)
        else:
            rot, pos = self._rot_ref, self._pos_ref
        if self._corr_angle > 0.0:
            rot = rot @ self._corr
        if self._force_mode:
            pos = pos + self._s * rot[:, 2]
        contact = self._env.contact(rot, pos, t, dt)
        self._rot_act, self._pos_act, self._contact = rot, pos, contact
        self._hist.append(t, pos, rot, contact.wrench)
        f = contact.force
        fmag = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if fmag > self.config.force_limit:
            self._safety_stop()
            raise DeviceError(
                f"force limit: contact force {fmag:.1f} N exceeds {self.config.force_limit:.1f} N "
                f"at t = {t:.3f} s; robot stopped, force mode off"
            )
        if self._force_mode:
            c = self.config
            m, b = c.admittance_mass, c.admittance_damping
            fc = -f[2]
            if self._tracking:
                spring, kk = 0.0, 0.0
                if contact.elements:
                    # integral of the force error (in contact only: no wind-up in free air)
                    self._integral += dt * c.force_integral_gain * (self._fd - fc)
                    self._integral = min(max(self._integral, -self._fd), self._fd)
                target = self._fd + self._integral
            else:
                spring = self._stiff * (self._s - self._s_spring0) if self._latched else 0.0
                kk = self._stiff if self._latched else 0.0
                target = self._fd
            # implicit Euler, contact linearised: F_c(s') ~ F_c + k_c (s' - s) + c_c (v' - v)
            denom = m + dt * (b + contact.damping_z) + dt * dt * (kk + contact.stiffness_z)
            v = (m * self._v + dt * (target - spring - fc + contact.damping_z * self._v)) / denom
            vmax = c.max_compliant_speed
            v = min(max(v, -vmax), vmax)
            self._v = v
            self._s += v * dt
            if (
                self._tracking
                and self._latched
                and abs(self._s - self._s_spring0) > c.tracking_travel
            ):
                travel = (self._s - self._s_spring0) * 1000.0
                self._safety_stop()
                raise DeviceError(
                    f"force tracking: the probe travelled {travel:+.1f} mm along z_tcp from "
                    f"where tracking began (limit {c.tracking_travel * 1000:.0f} mm) at t = "
                    f"{t:.3f} s: surface lost; robot stopped, force mode off"
                )
            if self._normal_tracking and mo is not None:
                self._track_normal(mo, t, contact.wrench, fc, dt)
        for listener in self._step_listeners:
            listener(t)

    def _track_normal(
        self, mo: _Motion, t: float, wrench: NDArray[np.float64], fc: float, dt: float
    ) -> None:
        """One step of normal tracking during a linear motion (module docstring).

        Two signals of the face's angle to the surface: the lateral-force ratio
        ``(F_x, F_y) / F_c`` (eq. 11: about ``tan`` of the angle on a plane) and the
        centre of pressure on the face, ``(x, y)_cop = (M_y, -M_x) / F_c`` (a flat face
        rolling on a curved limb barely changes the lateral force but moves the centre
        of pressure by about the surface's radius times the angle).  Both are referred
        to their values at rest when the motion starts (the aligned pose, and any
        requested tilt), except the lateral force along the motion, which friction
        biases: it is referred to its mean once the speed is constant and used from
        then on.
        """
        c = self.config
        prof = mo.profile
        f, m = wrench[:3], wrench[3:]
        if prof is None or mo.angle != 0.0:
            return
        if fc < 0.2 * self._fd:
            return
        signal = np.array([f[0] / fc, f[1] / fc, m[1] / fc, -m[0] / fc])
        if self._ratio_ref is None:  # first step of the motion: the probe was at rest
            self._ratio = signal.copy()
            self._ratio_ref = signal.copy()
            d = mo.rot0.T @ mo.disp
            nd = float(np.hypot(d[0], d[1]))
            self._along = d[:2] / nd if nd > 0 else np.zeros(2)
            self._along_ref = None
            self._normal_integral = np.zeros(2)
            return
        self._ratio += (dt / (c.normal_filter_time + dt)) * (signal - self._ratio)
        tau = t - mo.t0
        if tau > prof.duration - prof.t_acc:
            return  # decelerating: friction fades, hold the orientation
        lateral = self._ratio[:2] - self._ratio_ref[:2]
        along = float(lateral @ self._along)
        lateral = lateral - along * self._along  # across the motion: no friction bias
        start = prof.t_acc + c.normal_settle_time
        if tau >= start:
            if self._along_ref is None:
                self._along_sum += along
                self._ratio_n += 1
                if self._ratio_n * dt >= c.normal_latch_time:
                    self._along_ref = self._along_sum / self._ratio_n
            else:
                lateral = lateral + (along - self._along_ref) * self._along
        cop = self._ratio[2:] - self._ratio_ref[2:]
        # angle errors about x_tcp and y_tcp (rad, approximately), then PI
        err = np.array(
            [lateral[1] - cop[1] / c.normal_cop_length, -lateral[0] + cop[0] / c.normal_cop_length]
        )
        self._normal_integral += err * dt
        w = np.zeros(3)
        w[:2] = c.normal_gain * (err + c.normal_integral_gain * self._normal_integral)
        rate = float(np.linalg.norm(w))
        if rate > c.normal_max_rate:
            w *= c.normal_max_rate / rate
        new = self._corr @ _small_rotations((w * dt)[None, :])[0]
        # the bound is on the total turn since tracking began, over all motions
        total = _rotvec_of(mo.rot0 @ new @ self._track_rot0.T)[1]
        if total <= c.normal_max_angle:
            self._corr, self._corr_angle = new, max(_rotvec_of(new)[1], 1e-15)

    def _reset_normal_tracking(self) -> None:
        """Fold the orientation correction into the reference; a new reference ratio is
        taken on the next constant-speed phase."""
        if self._corr_angle > 0.0:
            self._rot_ref = self._rot_ref @ self._corr
        self._corr = _I3.copy()
        self._corr_angle = 0.0
        self._ratio_ref = None
        self._along_sum = 0.0
        self._ratio_n = 0
        self._along_ref = None
        self._normal_integral = np.zeros(2)

    def _safety_stop(self) -> None:
        self._freeze()
        self._force_mode = False
        self._latched = False
        self._tracking = self._normal_tracking = False

    def _freeze(self) -> None:
        """End any motion: the current actual pose becomes the reference."""
        self._motion = None
        self._rot_ref = self._rot_act.copy()
        self._pos_ref = self._pos_act.copy()
        self._corr, self._corr_angle = _I3.copy(), 0.0  # already in the actual pose
        self._reset_normal_tracking()
        if self._force_mode:
            self._s_spring0 -= self._s
        self._s = self._v = 0.0

    def _rebase(self) -> None:
        """Fold the compliant offset into the reference so that a new path starts at the
        actual TCP; the spring of eq. (15) keeps its displacement."""
        if self._force_mode:
            z = (self._rot_ref @ self._corr)[:, 2]
            self._pos_ref = self._pos_ref + self._s * z
            self._s_spring0 -= self._s
            self._s = 0.0
        self._reset_normal_tracking()

    def _finish_block(self) -> None:
        self._hist.trim()

    def _run_motion(self, motion: _Motion) -> None:
        if motion.profile is None:  # nothing to do: zero angle and zero displacement
            return
        self._check_path(motion)
        motion.t0 = self.now()
        self._motion = motion
        end = motion.duration
        extra = 0.0 if self._omega == math.inf else 20.0 / self._omega
        try:
            while True:
                self._step()
                tau = self.now() - motion.t0
                if tau >= end - 1e-12:
                    if self._omega == math.inf:
                        break
                    if (abs(motion.u - 1.0) < 1e-7 and abs(motion.du) < 1e-6) or tau > end + extra:
                        break
            self._rot_ref, self._pos_ref = motion.pose(1.0)
            self._rot_ref = self._rot_ref.copy()
            self._pos_ref = self._pos_ref.copy()
            self._reset_normal_tracking()
            self._motion = None
            try:
                self._q = self._solve(self._rot_act, self._pos_act, self._q, motion.label)
            except DeviceError:
                pass  # keep the last joints: the compliant offset is a few mm at most
        finally:
            self._motion = None
            self._finish_block()

    def _profile(
        self, angle: float, distance: float, omega: float, speed: float
    ) -> _Trapezoid | None:
        c = self.config
        rates, accels = [], []
        if angle > 1e-12:
            rates.append(omega / angle)
            accels.append(c.angular_acceleration / angle)
        if distance > 1e-12:
            rates.append(speed / distance)
            accels.append(c.linear_acceleration / distance)
        if not rates:
            return None
        return _Trapezoid(min(rates), min(accels))

    # ------------------------------------------------------------------ Robot protocol
    def move_to(self, tcp2base: NDArray[np.float64], speed: float = 0.02) -> None:
        """Cartesian move to ``tcp2base`` (position linear at ``speed`` m/s, orientation
        about a fixed axis at up to ``max_angular_speed``). Blocks.

        In force mode the compliant DOF keeps acting along the moving ``z_tcp``.

        Raises
        ------
        ValueError
            For an invalid pose or speed.
        DeviceError
            If the path is unreachable or the force limit is hit.
        """
        target = as_transform(tcp2base, "tcp2base")
        speed = self._check_speed(speed, "speed", self.config.max_linear_speed, "m/s")
        self._rebase()
        rot0, pos0 = self._rot_ref, self._pos_ref
        axis, angle = _rotvec_of(target[:3, :3] @ rot0.T)
        disp = target[:3, 3] - pos0
        prof = self._profile(
            angle, float(np.linalg.norm(disp)), self.config.max_angular_speed, speed
        )
        label = f"move_to({_describe_pose(target[:3, :3], target[:3, 3])})"
        self._run_motion(_Motion(rot0, pos0, axis, angle, pos0, disp, prof, label))

    def rotate(self, axis: Literal["x", "y", "z"], angle: float, angular_velocity: float) -> None:
        """Fan rotation by ``angle`` (rad) about TCP axis ``axis`` through the TCP at
        ``angular_velocity`` (rad/s), acceleration-limited. Blocks.

        Under force mode the contact force is held during the rotation.
        """
        if axis not in _AXES:
            raise ValueError(f"axis: expected 'x', 'y' or 'z', got {axis!r}")
        angle = float(angle)
        if not math.isfinite(angle) or abs(angle) > 2 * math.pi:
            raise ValueError(f"angle: expected a finite angle within +-2 pi rad, got {angle}")
        omega = self._check_speed(
            angular_velocity, "angular_velocity", self.config.max_angular_speed, "rad/s"
        )
        self._rebase()
        rot0, pos0 = self._rot_ref, self._pos_ref
        a = rot0[:, _AXES[axis]] * (1.0 if angle >= 0 else -1.0)
        prof = self._profile(abs(angle), 0.0, omega, 0.0)
        label = f"rotate({axis!r}, {math.degrees(angle):.2f} deg) from {_describe_pose(rot0, pos0)}"
        self._run_motion(_Motion(rot0, pos0, a, abs(angle), pos0, np.zeros(3), prof, label))

    def move_linear(self, displacement_tcp: NDArray[np.float64], speed: float) -> None:
        """Straight-line move by ``displacement_tcp`` (m, TCP frame at the start), orientation
        held; force mode, if active, stays active. Blocks."""
        d = as_vector3(displacement_tcp, "displacement_tcp")
        speed = self._check_speed(speed, "speed", self.config.max_linear_speed, "m/s")
        self._rebase()
        rot0, pos0 = self._rot_ref, self._pos_ref
        disp = rot0 @ d
        prof = self._profile(0.0, float(np.linalg.norm(disp)), 0.0, speed)
        label = f"move_linear({(d * 1000).round(1).tolist()} mm) from {_describe_pose(rot0, pos0)}"
        self._run_motion(
            _Motion(rot0, pos0, np.array([0.0, 0.0, 1.0]), 0.0, pos0, disp, prof, label)
        )

    def enter_force_mode(self, force: float, stiffness: float = 500.0) -> None:
        """1-DOF compliant control along ``z_tcp`` holding ``force`` (N), eq. (15).

        The probe moves along ``z_tcp`` (at most ``max_compliant_speed``) until the
        contact force has settled at ``force``; then ``P_0`` is latched and the spring
        ``stiffness`` (N/m) acts on further displacements.  Blocks.

        Raises
        ------
        ValueError
            For a force outside ``(0, force_limit)`` or a negative stiffness.
        DeviceError
            If no contact is found within ``approach_travel`` (force mode is left).
        """
        k = float(stiffness)
        if not (math.isfinite(k) and k >= 0):
            raise ValueError(f"stiffness: expected a finite value >= 0 N/m, got {stiffness!r}")
        self._enter_force(force, k, tracking=False, normal_tracking=False)

    def enter_force_tracking(self, force: float, normal_tracking: bool = False) -> None:
        """Force tracking along ``z_tcp`` holding ``force`` (N): the reference moves until
        the contact force equals ``force`` (no spring: see the module docstring), rate
        and travel bounded; with ``normal_tracking`` the orientation also follows the
        surface during linear motions.  Approaches and settles like
        :meth:`enter_force_mode`.  Blocks.

        Raises
        ------
        ValueError, DeviceError
            As :meth:`enter_force_mode`.
        """
        if not isinstance(normal_tracking, bool):
            raise ValueError(f"normal_tracking: expected a bool, got {normal_tracking!r}")
        self._enter_force(force, 0.0, tracking=True, normal_tracking=normal_tracking)

    def _enter_force(
        self, force: float, stiffness: float, tracking: bool, normal_tracking: bool
    ) -> None:
        c = self.config
        fd = float(force)
        if not (math.isfinite(fd) and 0 < fd < c.force_limit):
            raise ValueError(f"force: expected 0 < force < {c.force_limit} N, got {force!r}")
        if self._force_mode:
            self._rebase()
        else:
            self._s = self._v = 0.0
        self._s_spring0 = 0.0
        self._force_mode, self._fd, self._stiff, self._latched = True, fd, stiffness, False
        self._tracking, self._normal_tracking = tracking, False
        self._integral = 0.0
        s_start = self._s
        in_tol = 0
        in_contact = 0.0
        need = int(math.ceil(c.settle_time / self._dt))
        tol = c.settle_tolerance
        try:
            while True:
                self._step()
                fc = self._contact.normal_force
                if self._contact.elements:
                    in_contact += self._dt
                elif self._s - s_start > c.approach_travel:
                    self._freeze()
                    self._force_mode = self._tracking = False
                    raise DeviceError(
                        f"enter_force_mode: no contact within {c.approach_travel * 1000:.0f} mm "
                        f"along z_tcp from {_describe_pose(self._rot_ref, self._pos_ref)}"
                    )
                in_tol = in_tol + 1 if abs(fc - fd) < tol else 0
                if in_tol >= need or in_contact > c.settle_timeout:
                    break
            self._s_spring0 = self._s
            self._latched = True  # P_0 of the spring; in tracking, the travel origin
            self._track_rot0 = self._rot_act.copy()  # normal tracking's bound refers to it
            self._normal_tracking = normal_tracking
        finally:
            self._finish_block()

    def exit_force_mode(self) -> None:
        """Back to pure position control at the current pose."""
        if self._force_mode:
            self._rebase()
            self._force_mode = False
            self._s = self._v = 0.0
            self._latched = False
            self._tracking = self._normal_tracking = False

    def wait(self, duration: float) -> None:
        """Hold the current command for ``duration`` s, rounded to whole servo periods
        (control and streams keep running)."""
        d = float(duration)
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"duration: expected a finite value >= 0 s, got {duration!r}")
        n = int(round(d / self._dt))
        try:
            for _ in range(n):
                self._step()
        finally:
            self._finish_block()

    def stop(self) -> None:
        """Stop all motion now: hold the current pose, leave force mode."""
        self._safety_stop()

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _check_speed(value: float, name: str, limit: float, unit: str) -> float:
        v = float(value)
        if not (math.isfinite(v) and 0 < v <= limit):
            raise ValueError(f"{name}: expected 0 < {name} <= {limit} {unit}, got {value!r}")
        return v
