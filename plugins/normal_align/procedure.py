"""The closed loop: drive the two fan rotations on a robot, estimate, move onto the normal.

Works on any :class:`usacq.devices.Robot` and :class:`usacq.devices.ForceSensor`
(hardware or the simulator alike); nothing here knows which.

Sequence (Jiang et al. 2021, Section III-A, Fig. 1):

1. free-air calibration (once per probe mounting): rotations about ``x_tcp`` and
   ``y_tcp`` without contact; load (and, for the improved method, latency)
   identified from them;
2. under 1-DOF force control (eq. 15): the out-of-plane rotation about ``x_tcp``;
   estimate ``N_o``; rotate onto it;
3. the in-plane rotation about ``y_tcp``; estimate ``N_i``; rotate onto it;
4. the final normal from both (``normal_align.estimate.compose_normal``), the
   requested tilt ``theta_t`` applied, and the probe rotated there about the contact.

Ours add offset readings in the air before each touch, lift-and-touch refinements and,
with ``centre_on_pressure``, a move of the TCP onto the centre of pressure before the
tilt (``normal_align.moments``, M7).

A rotation whose quality verdict is ``"repeat"`` is performed again (up to
``max_repeats``), re-centred on its estimate, over ``repeat_range`` when set; when the
data did not have the model's shape (``wrong_shape``: a flat band, a clipped sweep,
force and moment in conflict) it is repeated from where it started, 1.5x wider and
the other way (:func:`repeat_differently`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from normal_align.estimate import (
    LOAD_IDENTIFICATIONS,
    Calibration,
    aligned_pose,
    calibrate,
    compose_normal,
    estimate_rotation,
    refresh_offset,
)
from normal_align.moments import centre_of_pressure
from normal_align.result import NormalEstimate, RotationEstimate
from usacq.devices.base import ForceSensor, PoseBatch, Robot, WrenchBatch
from usacq.geometry import angle_between
from usacq.io.alignment_log import AlignmentLog, RotationCommand, RotationRecord
from usacq.rig import ProbeGeometry, check_force_setpoint

__all__ = [
    "MAX_NORMAL_CORRECTION",
    "MAX_REPEAT_RANGE",
    "AlignmentError",
    "AlignmentOutcome",
    "PROTOCOLS",
    "AlignmentProtocol",
    "RotationCallback",
    "align",
    "calibrate_in_free_air",
    "record_rotation",
    "repeat_differently",
    "rotate_to",
]

DEG = math.pi / 180

#: ``on_rotation(record, estimate, calibration)``: a contact rotation as soon as it is
#: estimated (its lateral force and fit can be drawn before the alignment ends).
RotationCallback = Callable[[RotationRecord, RotationEstimate, Calibration], None]


@dataclass(frozen=True)
class AlignmentProtocol:
    """How to run the alignment (SI units; ranges relative to the current pose).

    Use :meth:`paper` for the published protocol, :meth:`fast`, :meth:`precise` and
    :meth:`thorough` for ours.

    Attributes
    ----------
    method : str
        Estimator (see ``normal_align.estimate.METHODS``).
    force : float, N
        Contact force held along ``z_tcp`` (eq. 15).
    out_of_plane_range, in_plane_range : (float, float), rad
        Sweep of each rotation relative to the pose where it starts, from the first
        angle to the second (``(10, -15)`` deg sweeps backward).
    angular_velocity : float, rad/s
    back_and_forth : bool
        Sweep forth and back (centred on the current pose when the range contains it).
    reposition_velocity : float, rad/s
        Speed of the unrecorded moves (to a start angle, onto an estimate).
    settle_time, tail_time : float, s
        Pause before a one-way sweep; recording after the motion.
    max_repeats : int
        How often a rotation with a ``"repeat"`` verdict is performed again.
    repeat_range : float or None, rad
        Half-width of a repeated rotation, centred on the estimate it was moved onto
        (``None``: the rotation's own range again; an estimate beyond the range always
        repeats the whole range from the start).
    tilt : float, rad
        Requested tilt ``theta_t`` from the normal at the end.
    tilt_axis : {"x", "y"}
    refresh_offset : bool
        Re-estimate the sensor offset from a static free-air reading before touching
        (and before each re-contact of a refinement).
    refresh_time : float, s
        Duration of that reading.
    refine : bool
        After the first pass, lift off, turn onto the coarse normal, touch again and
        sweep ``+-refine_range`` at ``refine_velocity``.
    refine_passes : int
        How often the refinement is done, each from the estimate of the one before.
    lift : float, m
        How far the probe leaves the skin before it turns (it must leave it: the
        offset reading in the air takes whatever force is left for sensor offset).
    centre_on_pressure : bool
        After the last pass, on the estimated normal: hold still for ``centre_time``,
        read the centre of pressure from the moments (a ``static_contact`` record) and
        move the TCP onto it in the face plane, force control on (M7 of
        ``normal_align.moments``: the passes converge on the skin normal where the
        pressure acts, 1-2 mm to one side of the TCP on a limb with a bone under one
        side of the face).  Needs torques and the torque load (the improved method's
        calibration); without them it is skipped, and says so.
    centre_time : float, s
        Duration of that reading: the lever of M2 (0.2 m) turns 5 mN of lateral force
        noise into 0.2 mm of centre of pressure at 5 N.
    min_centre_shift : float, m
        A centre of pressure closer than this to the TCP is not followed: the reading's
        own error is about that large (lateral force error through M2's lever, the
        TCP's placement on the face), and following it where the pressure is centred
        made the upper arm and the leg worse (``docs/normal_align.md``).
    max_centre_shift : float, m
        A centre of pressure farther than this from the TCP is not followed (reported):
        the face is lifting off at an edge, not lying on the skin.
    centring_lift : float, m
        When the protocol centres on the pressure (``centre_on_pressure`` with a
        calibrated sensor), the last refinement lifts at least this far, and its offset
        reading lasts at least ``centring_refresh_time``: the centring reads the moments
        with that offset, through M2's 0.2 m lever, and 3 mm of lift left 0.05-2.4 N of
        contact in the reading (``docs/results/refine_passes.md``).
    centring_refresh_time : float, s
        The shortest offset reading before that last refinement (see ``centring_lift``).
    rotations : tuple of {"out_of_plane", "in_plane"}
        Which rotations to perform (both by default; one alone for experiments that
        study a single rotation, like the paper's Table I).
    load_identification : {"lstsq", "pso"}
        How the free-air calibration identifies the load (eq. 16/17) for the paper's
        and the baseline methods: closed-form least squares (the optimum of the same
        data, 500x faster) or the paper's PSO.  The improved method always uses least
        squares with the latency search.
    """

    method: str = "improved"
    force: float = 5.0
    out_of_plane_range: tuple[float, float] = (-15 * DEG, 10 * DEG)
    in_plane_range: tuple[float, float] = (-13 * DEG, 8 * DEG)
    angular_velocity: float = 0.025
    back_and_forth: bool = False
    reposition_velocity: float = 0.15
    settle_time: float = 0.3
    tail_time: float = 0.2
    max_repeats: int = 1
    repeat_range: float | None = None
    tilt: float = 0.0
    tilt_axis: str = "x"
    refresh_offset: bool = False
    refresh_time: float = 0.3
    refine: bool = False
    refine_passes: int = 1
    refine_range: float = 3 * DEG
    refine_velocity: float = 0.1
    lift: float = 0.003
    centre_on_pressure: bool = False
    centre_time: float = 1.0
    min_centre_shift: float = 0.0008
    max_centre_shift: float = 0.004
    centring_lift: float = 0.01
    centring_refresh_time: float = 1.5
    rotations: tuple[str, ...] = ("out_of_plane", "in_plane")
    load_identification: str = "lstsq"

    def __post_init__(self) -> None:
        if self.load_identification not in LOAD_IDENTIFICATIONS:
            raise ValueError(
                f"load_identification: expected one of {LOAD_IDENTIFICATIONS}, "
                f"got {self.load_identification!r}"
            )
        bad = [r for r in self.rotations if r not in ("out_of_plane", "in_plane")]
        if not self.rotations or bad:
            raise ValueError(
                "rotations: expected a non-empty subset of ('out_of_plane', 'in_plane'), "
                f"got {self.rotations!r}"
            )
        for name in ("out_of_plane_range", "in_plane_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo != hi):
                raise ValueError(
                    f"{name}: expected (start, end) with start != end, got ({lo}, {hi})"
                )
            if max(abs(lo), abs(hi)) > 30 * DEG:
                raise ValueError(
                    f"{name}: rotations beyond +-30 deg are not allowed, got ({lo}, {hi}) rad"
                )
        if not 0 < self.angular_velocity <= 0.5:
            raise ValueError(
                f"angular_velocity: expected 0 < w <= 0.5 rad/s, got {self.angular_velocity}"
            )
        check_force_setpoint(self.force, "force")
        if not (math.isfinite(self.tilt) and abs(self.tilt) <= 30 * DEG):
            # beyond it the arm seldom reaches the pose, and the host's safety monitor
            # stops an alignment that tilts the probe more than 40 deg from where it touched
            raise ValueError(
                f"tilt: expected |tilt| <= 30 deg, got {math.degrees(self.tilt):g} deg"
            )
        if not (isinstance(self.refine_passes, int) and 1 <= self.refine_passes <= 5):
            raise ValueError(f"refine_passes: expected an int 1..5, got {self.refine_passes!r}")
        if not (math.isfinite(self.refresh_time) and 0.05 <= self.refresh_time <= 10.0):
            raise ValueError(
                f"refresh_time: expected 0.05 <= t <= 10 s, got {self.refresh_time!r}"
            )
        for name in ("lift", "centring_lift"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 0.1):
                raise ValueError(f"{name}: expected 0 < lift <= 0.1 m, got {v!r}")
        if not (
            math.isfinite(self.centring_refresh_time) and 0.05 <= self.centring_refresh_time <= 10.0
        ):
            raise ValueError(
                "centring_refresh_time: expected 0.05 <= t <= 10 s, "
                f"got {self.centring_refresh_time!r}"
            )
        if not (math.isfinite(self.centre_time) and 0.1 <= self.centre_time <= 10.0):
            raise ValueError(f"centre_time: expected 0.1 <= t <= 10 s, got {self.centre_time!r}")
        if not (math.isfinite(self.max_centre_shift) and 0 < self.max_centre_shift <= 0.01):
            raise ValueError(
                f"max_centre_shift: expected 0 < shift <= 0.01 m, got {self.max_centre_shift!r}"
            )
        if not (
            math.isfinite(self.min_centre_shift)
            and 0 <= self.min_centre_shift < self.max_centre_shift
        ):
            raise ValueError(
                f"min_centre_shift: expected 0 <= shift < max_centre_shift "
                f"({self.max_centre_shift!r} m), got {self.min_centre_shift!r}"
            )
        if self.max_repeats < 0:
            raise ValueError(f"max_repeats: expected >= 0, got {self.max_repeats}")
        if self.repeat_range is not None and not 0 < self.repeat_range <= 30 * DEG:
            raise ValueError(
                f"repeat_range: expected 0 < r <= 30 deg (in rad) or None, got {self.repeat_range}"
            )

    @property
    def contact_rotations(self) -> int:
        """Contact rotations the protocol performs, repeats aside (each pass sweeps its
        rotations once: the first pass and ``refine_passes`` refinements)."""
        return len(self.rotations) * (1 + (self.refine_passes if self.refine else 0))

    @classmethod
    def paper(cls, **changes: Any) -> AlignmentProtocol:
        """The published protocol: 0.025 rad/s, [-15, 10] and [-13, 8] deg, one way."""
        return cls(**{"method": "paper", "max_repeats": 0, **changes})

    @classmethod
    def fast(cls, **changes: Any) -> AlignmentProtocol:
        """Ours, one pass: +-6 deg forth and back at 0.25 rad/s, offset refreshed in air;
        a rotation to repeat sweeps +-3 deg about the estimate it was moved onto."""
        base = {
            "out_of_plane_range": (-6 * DEG, 6 * DEG),
            "in_plane_range": (-6 * DEG, 6 * DEG),
            "angular_velocity": 0.25,
            "back_and_forth": True,
            "refresh_offset": True,
            "repeat_range": 3 * DEG,
        }
        return cls(**{**base, **changes})

    @classmethod
    def precise(cls, **changes: Any) -> AlignmentProtocol:
        """Ours, two passes: :meth:`fast`'s sweeps at 0.15 rad/s, then lift 3 mm, re-contact
        on the coarse normal and sweep +-3 deg forth and back at 0.1 rad/s; with a
        calibrated sensor the lift is 10 mm with a 1.5 s offset reading, and the TCP is
        then moved onto the centre of pressure (``centre_on_pressure``).

        The centring needs both: with the 3 mm lift the offset reading on the softer
        skin is not in the air (2.4 N left on the upper arm), and centring on what it
        then read mended the forearm (1.54 -> 0.77 deg) but made the upper arm worse
        (1.02 -> 1.14 deg); with the 10 mm lift the forearm goes 1.54 -> 0.56 deg and the
        upper arm 1.02 -> 0.65 deg, the phantoms stay at 0.45 deg, for 3-5 s more
        (``docs/results/refine_passes.md``, 12 starts each).  With the nominal mounting
        (the simulated sessions, the datasets) the centring is skipped (its lever turns
        the sensor's leak into millimetres), and the lift stays 3 mm: precise's
        recordings are what they were.

        The first pass keeps 0.15 rad/s, the fast protocol's speed until 2026-12-24: a
        faster first pass was measured for :meth:`fast` only, and every recording made
        with this protocol (the datasets, the benchmarks' sources) would change."""
        return cls.fast(
            **{"refine": True, "angular_velocity": 0.15, "centre_on_pressure": True,
               "centre_time": 1.5, **changes}
        )

    @classmethod
    def thorough(cls, **changes: Any) -> AlignmentProtocol:
        """Ours, three passes: :meth:`precise` with a second refinement, each re-contact
        10 mm away in free air after a 1.5 s offset reading, then, with a calibrated
        sensor, the TCP moved onto the centre of pressure (``centre_on_pressure``; about
        36 s in all, 2-3 s more with the centring).

        The shear a touch stores pulls a pass's estimate towards the orientation it
        touched at: a refinement leaves about a third of the error of the orientation it
        touched at (``docs/results/refine_passes.md``), and a second lift-and-touch about
        0.4 of that.  The longer reading halves the offset's noise (a 0.3 s reading
        averages the sensor's vibration poorly), and 3 mm of lift (precise) is often not
        enough for the skin to let go of the face: its offset reading took a median
        0.05-0.10 N of contact for sensor offset (2.4 N on the upper arm)."""
        base = {"refine_passes": 2, "lift": 0.01, "refresh_time": 1.5}
        return cls.precise(**{**base, **changes})


#: The protocols by name: what ``usacq align --protocol``, ``[plugins.normal_align]
#: protocol`` and the GUI's list offer (the command lines spell the names out, so that
#: parsing them does not import the estimators; tests/test_cli_help.py holds them equal).
PROTOCOLS: dict[str, Callable[..., AlignmentProtocol]] = {
    "fast": AlignmentProtocol.fast,
    "precise": AlignmentProtocol.precise,
    "thorough": AlignmentProtocol.thorough,
    "paper": AlignmentProtocol.paper,
}


@dataclass(frozen=True)
class AlignmentOutcome:
    """What an alignment produced.

    Attributes
    ----------
    estimate : NormalEstimate
    log : AlignmentLog
        Every rotation performed (free-air, repeats included), ready to write.
    duration : float, s
        Robot-clock time from the settled first contact to the final pose (lifts and
        re-contacts of the precise protocol included).
    repeats : int
    final_tcp2base : (4, 4) float
    """

    estimate: NormalEstimate
    log: AlignmentLog
    duration: float
    repeats: int
    final_tcp2base: NDArray[np.float64]


def rotate_to(robot: Robot, target_rot: NDArray[np.float64], velocity: float) -> None:
    """Rotate about the TCP onto ``target_rot`` by successive x, y, z rotations.

    ``R_cur^T R_target = Rx(a) Ry(b) Rz(c)`` (intrinsic), so rotating by ``a`` about
    x, then ``b`` about the new y, then ``c`` about the new z lands exactly.
    """
    cur = robot.current_pose()[:3, :3]
    a, b, c = Rotation.from_matrix(cur.T @ target_rot).as_euler("XYZ")
    steps: tuple[tuple[Literal["x", "y", "z"], float], ...] = (("x", a), ("y", b), ("z", c))
    for axis, ang in steps:
        # Components below 0.03 deg are decomposition residue (each motion costs its
        # acceleration and settling time, about half a second on the iiwa).
        if abs(ang) > 5e-4:
            robot.rotate(axis, float(ang), velocity)


def record_rotation(
    robot: Robot,
    sensor: ForceSensor,
    kind: str,
    axis: Literal["x", "y", "z"],
    start: float,
    end: float,
    angular_velocity: float,
    force: float,
    back_and_forth: bool = False,
    reposition_velocity: float = 0.15,
    settle_time: float = 0.3,
    tail_time: float = 0.2,
) -> RotationRecord:
    """Rotate through ``[start, end]`` (rad, relative to the pose at the call), recording.

    One way (``back_and_forth=False``): an unrecorded move to ``start``, a pause of
    ``settle_time``, then the recorded sweep to ``end``.  Forth and back: when the
    range contains the current pose the sweep is centred on it, ``0 -> end -> start``,
    all recorded, with no repositioning (the caller moves onto the estimate from
    there); otherwise ``start -> end -> start``.  Recording continues ``tail_time`` after
    the motion so that a lagging force stream is complete.
    """
    centred = back_and_forth and min(start, end) < 0.0 < max(start, end)
    if not centred:
        if abs(start) > 1e-9:
            robot.rotate(axis, start, reposition_velocity)
        robot.wait(settle_time)
    robot.drain_poses()
    sensor.drain()
    poses: list[PoseBatch] = []
    wrenches: list[WrenchBatch] = []
    legs = [end, start - end] if centred else [end - start]
    if back_and_forth and not centred:
        legs.append(start - end)
    for leg in legs:
        robot.rotate(axis, leg, angular_velocity)
        poses.append(robot.drain_poses())
        wrenches.append(sensor.drain())
    robot.wait(tail_time)
    poses.append(robot.drain_poses())
    wrenches.append(sensor.drain())
    p = PoseBatch.concatenate(poses)
    w = WrenchBatch.concatenate(wrenches)
    cmd = RotationCommand(kind, axis, start, end, angular_velocity, force, back_and_forth)
    return RotationRecord(cmd, p.times, p.tcp2base, w.times, w.wrench, where=kind)


def calibrate_in_free_air(
    robot: Robot,
    sensor: ForceSensor,
    probe: ProbeGeometry,
    sensor2tcp: NDArray[np.float64],
    tcp2flange: NDArray[np.float64],
    sensor_clock_offset: float = 0.0,
    method: str = "improved",
    angle: float = 20 * DEG,
    angular_velocity: float = 0.2,
    load_identification: str | None = "lstsq",
) -> tuple[Calibration, tuple[RotationRecord, ...]]:
    """Rotate the probe in free air about x and y and identify the load (eq. 16/17).

    The probe is first turned to point straight down, rotated by ``+-angle`` about
    ``x_tcp`` and ``y_tcp``, and turned back.  It must not touch anything.  Returns
    the calibration and the records
    (kept in every alignment log so that it can be re-estimated offline).
    ``load_identification``: ``"lstsq"`` (default) or ``"pso"`` for the methods
    other than ``"improved"`` (``None``: the method's own, PSO for the paper's).
    """
    start = robot.current_pose()
    # Point the probe straight down first: the best-conditioned start (gravity along
    # the probe axis) and the most room in the arm's workspace for the rotations.
    rotate_to(robot, aligned_pose(start, np.array([0.0, 0.0, 1.0]))[:3, :3], angular_velocity)
    records = []
    axes: tuple[Literal["x", "y"], ...] = ("x", "y")
    for axis in axes:
        records.append(
            record_rotation(robot, sensor, "free_air", axis, -angle, angle, angular_velocity, 0.0)
        )
        robot.rotate(axis, -angle, angular_velocity)  # back to where it started
    rotate_to(robot, start[:3, :3], angular_velocity)
    log = AlignmentLog(probe, sensor2tcp, tcp2flange, tuple(records), sensor_clock_offset)
    return calibrate(log, method, load_identification=load_identification), tuple(records)


def _hold_still(
    robot: Robot, sensor: ForceSensor, kind: str, duration: float, force: float
) -> RotationRecord | None:
    """Hold the current command for ``duration`` and record it (``None``: too few samples)."""
    robot.drain_poses()
    sensor.drain()
    robot.wait(duration)
    poses = robot.drain_poses()
    w = sensor.drain()
    if len(w) < 5 or len(poses) < 2:
        return None
    cmd = RotationCommand(kind, "z", 0.0, 0.0, 0.0, force)
    return RotationRecord(cmd, poses.times, poses.tcp2base, w.times, w.wrench, kind)


def _refresh_offset_in_air(
    robot: Robot,
    sensor: ForceSensor,
    calibration: Calibration,
    sensor2tcp: NDArray[np.float64],
    records: list[RotationRecord],
    say: Callable[[str], None],
    duration: float,
) -> Calibration:
    """Re-estimate the sensor offset from a short static reading in free air.

    The reading is kept in the log (a ``static_free_air`` record) and the offset
    computed from it by :func:`normal_align.estimate.refresh_offset`, which the
    offline estimate replays, so that both see the same calibration.
    """
    rec = _hold_still(robot, sensor, "static_free_air", duration, 0.0)
    if rec is None:
        return calibration
    records.append(rec)
    refreshed, message = refresh_offset(calibration, rec, sensor2tcp)
    say(f"  {message}")
    return refreshed


#: Speed of the move onto the centre of pressure, m/s (a millimetre or two, in contact).
CENTRE_SPEED = 0.005


def _centre_on_pressure(
    robot: Robot,
    sensor: ForceSensor,
    calibration: Calibration,
    sensor2tcp: NDArray[np.float64],
    normal: NDArray[np.float64],
    proto: AlignmentProtocol,
    records: list[RotationRecord],
    say: Callable[[str], None],
) -> None:
    """On the estimated normal, read the centre of pressure and move the TCP onto it.

    ``normal_align.moments`` (M7): the passes converge on the skin normal where the
    pressure acts; moving the TCP there in the face plane, orientation held, leaves the
    axis on the normal under the TCP.  The reading is kept in the log (a
    ``static_contact`` record); no estimator reads it.
    """
    rotate_to(robot, aligned_pose(robot.current_pose(), normal)[:3, :3], proto.reposition_velocity)
    robot.wait(proto.settle_time)
    rec = _hold_still(robot, sensor, "static_contact", proto.centre_time, proto.force)
    if rec is None:
        say("  centre of pressure: no reading; the TCP stays")
        return
    records.append(rec)
    if calibration.torque_load is None:
        say("  centre of pressure: the calibration has no torque load; the TCP stays")
        return
    s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else sensor2tcp
    try:
        c = centre_of_pressure(rec, calibration.load, calibration.torque_load, s2t)
    except ValueError as exc:
        say(f"  centre of pressure: {exc}; the TCP stays")
        return
    dist = float(np.hypot(c[0], c[1]))
    if dist > proto.max_centre_shift:
        say(
            f"  centre of pressure {c[0] * 1e3:+.2f}, {c[1] * 1e3:+.2f} mm from the TCP, "
            f"beyond {proto.max_centre_shift * 1e3:.1f} mm (the face lifts at an edge); "
            "the TCP stays"
        )
        return
    if dist < proto.min_centre_shift:
        say(
            f"  centre of pressure {c[0] * 1e3:+.2f}, {c[1] * 1e3:+.2f} mm from the TCP, "
            f"within {proto.min_centre_shift * 1e3:.1f} mm (the reading's own error); "
            "the TCP stays"
        )
        return
    say(f"  centring on the pressure: TCP moved {c[0] * 1e3:+.2f}, {c[1] * 1e3:+.2f} mm")
    robot.move_linear(np.array([c[0], c[1], 0.0]), CENTRE_SPEED)


#: Farthest a composed normal may lie from the probe axis at the first contact (rad):
#: the protocols' rotations sweep at most 30 deg, and a normal beyond that is the
#: product of two rotations that disagree, not a direction to turn the probe to while
#: it presses on the patient.
MAX_NORMAL_CORRECTION = 30 * DEG


class AlignmentError(RuntimeError):
    """The alignment cannot go on; the probe holds where it is, in contact."""


def _check_normal(
    normal: NDArray[np.float64],
    axis_at_contact: NDArray[np.float64],
    estimates: dict[str, RotationEstimate],
) -> None:
    """Refuse to turn the probe onto a normal beyond :data:`MAX_NORMAL_CORRECTION`."""
    off = float(angle_between(normal, axis_at_contact))
    if off > MAX_NORMAL_CORRECTION:
        verdicts = ", ".join(f"{k} {e.quality.verdict}" for k, e in estimates.items())
        raise AlignmentError(
            f"the estimated normal is {off / DEG:.1f} deg from the probe axis at the first "
            f"contact (at most {MAX_NORMAL_CORRECTION / DEG:.0f} deg): the rotations "
            f"disagree ({verdicts or 'no estimate'}); the probe was not turned onto it"
        )


#: Widest half-range a repeat sweeps (rad).
MAX_REPEAT_RANGE = 20 * DEG


def repeat_differently(rng: tuple[float, float], widen: float = 1.5) -> tuple[float, float]:
    """The range of a repeat after a wrong-shape fit: ``widen`` times wider (each end at
    most :data:`MAX_REPEAT_RANGE`) and swept the other way (start and end swapped).

    Parameters
    ----------
    rng : (start, end) float, rad
        Relative to the pose the rotation starts from.
    """
    start, end = rng
    clip = MAX_REPEAT_RANGE
    return (
        float(np.clip(end * widen, -clip, clip)),
        float(np.clip(start * widen, -clip, clip)),
    )


def _rotation_pass(
    robot: Robot,
    sensor: ForceSensor,
    calibration: Calibration,
    sensor2tcp: NDArray[np.float64],
    sensor_clock_offset: float,
    proto: AlignmentProtocol,
    ranges: tuple[tuple[float, float], tuple[float, float]],
    velocity: float,
    records: list[RotationRecord],
    say: Callable[[str], None],
    on_rotation: RotationCallback | None = None,
    sensor_calibrated: bool = False,
) -> tuple[dict[str, RotationEstimate], int]:
    """Out-of-plane then in-plane rotation, each followed by a move onto its estimate;
    ``on_rotation`` sees each rotation's record and estimate as soon as it is made."""
    estimates: dict[str, RotationEstimate] = {}
    repeats = 0
    plan: tuple[tuple[str, Literal["x", "y"], tuple[float, float]], ...] = (
        ("out_of_plane", "x", ranges[0]),
        ("in_plane", "y", ranges[1]),
    )
    for kind, axis, full_range in plan:
        if kind not in proto.rotations:
            continue
        rng = full_range  # what this attempt sweeps; a repeat may narrow it
        for attempt in range(proto.max_repeats + 1):
            say(
                f"{kind} rotation about {axis}_tcp [{rng[0] / DEG:.1f}, {rng[1] / DEG:.1f}] deg"
                + (" (repeat)" if attempt else "")
            )
            issued = robot.current_pose()
            rec = record_rotation(
                robot,
                sensor,
                kind,
                axis,
                rng[0],
                rng[1],
                velocity,
                proto.force,
                proto.back_and_forth,
                proto.reposition_velocity,
                proto.settle_time,
                proto.tail_time,
            )
            records.append(rec)
            est = estimate_rotation(
                rec, calibration, sensor2tcp, sensor_clock_offset, proto.method, sensor_calibrated
            )
            estimates[kind] = est
            if on_rotation is not None:
                on_rotation(rec, est, calibration)
            # Move onto the estimate, but never further than just beyond the swept range.
            rel = Rotation.from_matrix(issued[:3, :3].T @ est.tcp2base[:3, :3]).as_rotvec()
            offset = float(rel[0 if axis == "x" else 1])
            if min(rng) - 5 * DEG <= offset <= max(rng) + 5 * DEG:
                rotate_to(robot, est.tcp2base[:3, :3], proto.reposition_velocity)
                if proto.repeat_range is not None:
                    rng = (-proto.repeat_range, proto.repeat_range)
            else:
                say(f"  estimate {offset / DEG:.1f} deg is beyond the range; back to start")
                rotate_to(robot, issued[:3, :3], proto.reposition_velocity)
            if est.quality.verdict == "repeat" and est.details.get("wrong_shape"):
                # The data did not have the model's shape (flat band, clipped sweep,
                # force and moment in conflict): the same sweep would say the same.
                rng = repeat_differently(rng)
                say("  not the model's shape: the repeat sweeps wider, the other way")
            say(f"  zero crossing {est.angle / DEG:.2f} deg, verdict {est.quality.verdict}")
            if est.quality.verdict == "ok" or not est.details.get("repeat_helps", True):
                # A repeat cannot shrink what a rotation cannot see (the systematic terms).
                break
            if attempt < proto.max_repeats:
                repeats += 1
    return estimates, repeats


def align(
    robot: Robot,
    sensor: ForceSensor,
    calibration: Calibration,
    probe: ProbeGeometry,
    sensor2tcp: NDArray[np.float64],
    tcp2flange: NDArray[np.float64],
    protocol: AlignmentProtocol | None = None,
    sensor_clock_offset: float = 0.0,
    free_air_records: tuple[RotationRecord, ...] = (),
    true_normal_base: NDArray[np.float64] | None = None,
    source: str = "robot",
    on_progress: Callable[[str], None] | None = None,
    on_rotation: RotationCallback | None = None,
    sensor_calibrated: bool = False,
) -> AlignmentOutcome:
    """Run the two-rotation alignment with the probe in contact.

    Parameters
    ----------
    robot, sensor
        Devices; the probe must already touch the tissue at the contact point.
    calibration : Calibration
        From :func:`calibrate_in_free_air` (or a stored one).
    probe, sensor2tcp, tcp2flange
        Recorded in the log.
    protocol : AlignmentProtocol, optional
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + offset`` for this sensor.
    free_air_records
        Copied into the log.
    true_normal_base : (3,) float, optional
        Ground truth when known (simulator, phantom); only recorded and used for the
        reported error, never by the estimation.
    on_progress : callable, optional
        Receives one line per step.
    on_rotation : callable, optional
        ``on_rotation(record, estimate, calibration)`` after each contact rotation, as
        soon as it is estimated (a GUI draws the lateral force and the fit from it).
    sensor_calibrated : bool
        The sensor's mounting and axis coupling were identified (``usacq
        calibrate-sensor``: the rig's ``force_coupling``, the sensor read through it).
        The protocol's ``centre_on_pressure`` needs it: with the nominal mounting the
        sensor's leak (about 1 deg of mounting) reaches the centre of pressure through
        the 0.2 m lever as millimetres, and moving the TCP by them is worse than not
        moving it (``docs/normal_align.md``, "Centring on the pressure").  The improved
        estimator's verdict counts the lateral error a calibrated sensor leaves instead
        of the nominal mounting's prior; the log records it (``sensor_calibrated``) so
        that an offline estimate gives the same verdict.
    """
    proto = protocol or AlignmentProtocol()
    say = on_progress or (lambda _m: None)
    cal = calibration
    records: list[RotationRecord] = []
    if proto.refresh_offset:
        cal = _refresh_offset_in_air(
            robot, sensor, cal, sensor2tcp, records, say, proto.refresh_time
        )
    robot.enter_force_mode(proto.force)
    # The alignment time runs from the settled first contact (placing the probe on
    # the tissue is not part of it) to the final pose.
    t_start = robot.now()
    axis_at_contact = -robot.current_pose()[:3, 2]
    estimates, repeats = _rotation_pass(
        robot,
        sensor,
        cal,
        sensor2tcp,
        sensor_clock_offset,
        proto,
        (proto.out_of_plane_range, proto.in_plane_range),
        proto.angular_velocity,
        records,
        say,
        on_rotation,
        sensor_calibrated,
    )
    normal = compose_normal(estimates.get("out_of_plane"), estimates.get("in_plane"), proto.method)
    _check_normal(normal, axis_at_contact, estimates)
    centring = proto.centre_on_pressure and sensor_calibrated
    passes = proto.refine_passes if proto.refine else 0
    for k in range(passes):
        # Lift off (the tissue lets go of the shear it stored since the touch), turn
        # onto the estimate in the air, touch again along it, and sweep a narrow range.
        # The shear stored at a touch pulls a pass's estimate towards the orientation it
        # touched at (by about a quarter of the remaining error on our tissues), so each
        # pass leaves a fraction of the error of the one before.  Before the last pass of
        # a protocol that centres, the face must leave the skin: the centring reads the
        # moments with the offset read then.
        lift, refresh_time = proto.lift, proto.refresh_time
        if centring and k == passes - 1:
            lift = max(lift, proto.centring_lift)
            refresh_time = max(refresh_time, proto.centring_refresh_time)
        say(
            f"refine{f' {k + 1}' if proto.refine_passes > 1 else ''}: lift "
            f"{lift * 1e3:.0f} mm, re-contact on the estimated normal"
        )
        robot.exit_force_mode()
        robot.move_linear(np.array([0.0, 0.0, -lift]), 0.05)
        rotate_to(
            robot, aligned_pose(robot.current_pose(), normal)[:3, :3], proto.reposition_velocity
        )
        if proto.refresh_offset:
            cal = _refresh_offset_in_air(robot, sensor, cal, sensor2tcp, records, say, refresh_time)
        robot.enter_force_mode(proto.force)
        r = proto.refine_range
        fine, more = _rotation_pass(
            robot,
            sensor,
            cal,
            sensor2tcp,
            sensor_clock_offset,
            proto,
            ((-r, r), (-r, r)),
            proto.refine_velocity,
            records,
            say,
            on_rotation,
            sensor_calibrated,
        )
        repeats += more
        estimates = fine
        normal = compose_normal(fine.get("out_of_plane"), fine.get("in_plane"), proto.method)
        _check_normal(normal, axis_at_contact, estimates)
    if proto.centre_on_pressure and not centring:
        say(
            "  centre of pressure: the sensor's mounting is not calibrated (usacq "
            "calibrate-sensor); its leak would move the TCP by millimetres; the TCP stays"
        )
    elif proto.centre_on_pressure:
        _centre_on_pressure(robot, sensor, cal, sensor2tcp, normal, proto, records, say)
    target = aligned_pose(robot.current_pose(), normal, proto.tilt, proto.tilt_axis)
    rotate_to(robot, target[:3, :3], proto.reposition_velocity)
    robot.wait(proto.settle_time)
    duration = robot.now() - t_start
    robot.drain_poses()
    sensor.drain()
    err = None if true_normal_base is None else float(angle_between(normal, true_normal_base))
    estimate = NormalEstimate(normal, proto.method, tuple(estimates.values()), target, err)
    log = AlignmentLog(
        probe,
        sensor2tcp,
        tcp2flange,
        tuple(free_air_records) + tuple(records),
        sensor_clock_offset,
        true_normal_base=true_normal_base,
        source=source,
        attributes={
            "method": proto.method,
            "protocol": repr(proto),
            "calibration_latency_s": f"{cal.latency:.6f}",
            # What the offline estimate needs to reproduce this one (estimate_normal).
            "calibration_method": calibration.method,
            "sensor_calibrated": "true" if sensor_calibrated else "false",
        },
    )
    final = robot.current_pose()
    say(f"normal [{normal[0]:.4f} {normal[1]:.4f} {normal[2]:.4f}] in {duration:.1f} s")
    return AlignmentOutcome(estimate, log, duration, repeats, final)
