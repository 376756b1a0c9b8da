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

A rotation whose quality verdict is ``"repeat"`` is performed again (up to
``max_repeats``), re-centred on its estimate.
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
    Calibration,
    aligned_pose,
    calibrate,
    compose_normal,
    estimate_rotation,
)
from normal_align.result import NormalEstimate, RotationEstimate
from usacq.devices.base import ForceSensor, PoseBatch, Robot, WrenchBatch
from usacq.geometry import angle_between
from usacq.io.alignment_log import AlignmentLog, ProbeGeometry, RotationCommand, RotationRecord

__all__ = [
    "AlignmentOutcome",
    "AlignmentProtocol",
    "align",
    "calibrate_in_free_air",
    "record_rotation",
]

DEG = math.pi / 180


@dataclass(frozen=True)
class AlignmentProtocol:
    """How to run the alignment (SI units; ranges relative to the current pose).

    Use :meth:`paper` for the published protocol and :meth:`fast` for ours.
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
    tilt: float = 0.0
    tilt_axis: str = "x"

    def __post_init__(self) -> None:
        for name in ("out_of_plane_range", "in_plane_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f"{name}: expected (start, end) with start < end, got ({lo}, {hi})"
                )
            if max(abs(lo), abs(hi)) > 30 * DEG:
                raise ValueError(
                    f"{name}: rotations beyond +-30 deg are not allowed, got ({lo}, {hi}) rad"
                )
        if not 0 < self.angular_velocity <= 0.5:
            raise ValueError(
                f"angular_velocity: expected 0 < w <= 0.5 rad/s, got {self.angular_velocity}"
            )
        if not 0 < self.force <= 20:
            raise ValueError(f"force: expected 0 < F <= 20 N, got {self.force}")
        if self.max_repeats < 0:
            raise ValueError(f"max_repeats: expected >= 0, got {self.max_repeats}")

    @classmethod
    def paper(cls, **changes: Any) -> AlignmentProtocol:
        """The published protocol: 0.025 rad/s, [-15, 10] and [-13, 8] deg, one way."""
        return cls(**{"method": "paper", "max_repeats": 0, **changes})

    @classmethod
    def fast(cls, **changes: Any) -> AlignmentProtocol:
        """Ours: +-7 deg forth and back at 0.1 rad/s (about 11 s in all)."""
        base = {
            "out_of_plane_range": (-7 * DEG, 7 * DEG),
            "in_plane_range": (-7 * DEG, 7 * DEG),
            "angular_velocity": 0.1,
            "back_and_forth": True,
        }
        return cls(**{**base, **changes})


@dataclass(frozen=True)
class AlignmentOutcome:
    """What an alignment produced.

    Attributes
    ----------
    estimate : NormalEstimate
    log : AlignmentLog
        Every rotation performed (free-air, repeats included), ready to write.
    duration : float, s
        Robot-clock time from the first contact rotation to the final pose.
    repeats : int
    final_tcp2base : (4, 4) float
    """

    estimate: NormalEstimate
    log: AlignmentLog
    duration: float
    repeats: int
    final_tcp2base: NDArray[np.float64]


def _rotate_to(robot: Robot, target_rot: NDArray[np.float64], velocity: float) -> None:
    """Rotate about the TCP onto ``target_rot`` by successive x, y, z rotations.

    ``R_cur^T R_target = Rx(a) Ry(b) Rz(c)`` (intrinsic), so rotating by ``a`` about
    x, then ``b`` about the new y, then ``c`` about the new z lands exactly.
    """
    cur = robot.current_pose()[:3, :3]
    a, b, c = Rotation.from_matrix(cur.T @ target_rot).as_euler("XYZ")
    steps: tuple[tuple[Literal["x", "y", "z"], float], ...] = (("x", a), ("y", b), ("z", c))
    for axis, ang in steps:
        if abs(ang) > 1e-5:
            robot.rotate(axis, float(ang), velocity)


def record_rotation(
    robot: Robot,
    sensor: ForceSensor,
    kind: str,
    axis: str,
    start: float,
    end: float,
    angular_velocity: float,
    force: float,
    back_and_forth: bool = False,
    reposition_velocity: float = 0.15,
    settle_time: float = 0.3,
    tail_time: float = 0.2,
) -> RotationRecord:
    """Move to ``start`` (unrecorded), then rotate to ``end`` (and back) recording both streams.

    Angles are relative to the pose at the call. The tail keeps recording a moment
    after the motion so that a lagging force stream is complete.
    """
    if abs(start) > 1e-9:
        robot.rotate(axis, start, reposition_velocity)  # type: ignore[arg-type]
    robot.wait(settle_time)
    robot.drain_poses()
    sensor.drain()
    poses: list[PoseBatch] = []
    wrenches: list[WrenchBatch] = []
    robot.rotate(axis, end - start, angular_velocity)  # type: ignore[arg-type]
    if back_and_forth:
        poses.append(robot.drain_poses())
        wrenches.append(sensor.drain())
        robot.rotate(axis, start - end, angular_velocity)  # type: ignore[arg-type]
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
    angle: float = 30 * DEG,
    angular_velocity: float = 0.2,
) -> tuple[Calibration, tuple[RotationRecord, ...]]:
    """Rotate the probe in free air about x and y and identify the load (eq. 16/17).

    The probe must not touch anything. Returns the calibration and the records
    (kept in every alignment log so that it can be re-estimated offline).
    """
    records = []
    for axis in ("x", "y"):
        records.append(
            record_rotation(robot, sensor, "free_air", axis, -angle, angle, angular_velocity, 0.0)
        )
        robot.rotate(axis, -angle, angular_velocity)  # type: ignore[arg-type]  # back to start
    log = AlignmentLog(probe, sensor2tcp, tcp2flange, tuple(records), sensor_clock_offset)
    return calibrate(log, method), tuple(records)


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
    """
    proto = protocol or AlignmentProtocol()
    say = on_progress or (lambda _m: None)
    robot.enter_force_mode(proto.force)
    t_start = robot.now()
    records: list[RotationRecord] = []
    estimates: dict[str, RotationEstimate] = {}
    repeats = 0
    for kind, axis, rng in (
        ("out_of_plane", "x", proto.out_of_plane_range),
        ("in_plane", "y", proto.in_plane_range),
    ):
        for attempt in range(proto.max_repeats + 1):
            say(
                f"{kind} rotation about {axis}_tcp [{rng[0] / DEG:.1f}, {rng[1] / DEG:.1f}] deg"
                + (" (repeat)" if attempt else "")
            )
            rec = record_rotation(
                robot,
                sensor,
                kind,
                axis,
                rng[0],
                rng[1],
                proto.angular_velocity,
                proto.force,
                proto.back_and_forth,
                proto.reposition_velocity,
                proto.settle_time,
                proto.tail_time,
            )
            records.append(rec)
            est = estimate_rotation(rec, calibration, sensor2tcp, sensor_clock_offset, proto.method)
            estimates[kind] = est
            # Move onto the estimate, but never further than the swept range allows.
            limit = max(abs(rng[0]), abs(rng[1])) + 5 * DEG
            rel = Rotation.from_matrix(rec.tcp2base[0][:3, :3].T @ est.tcp2base[:3, :3])
            if angle_between(np.eye(3)[2], rel.apply([0, 0, 1.0])) > limit:
                say(f"  estimate {est.angle / DEG:.1f} deg is beyond the range; not moving there")
            else:
                _rotate_to(robot, est.tcp2base[:3, :3], proto.reposition_velocity)
            say(f"  zero crossing {est.angle / DEG:.2f} deg, verdict {est.quality.verdict}")
            if est.quality.verdict == "ok":
                break
            if attempt < proto.max_repeats:
                repeats += 1
    normal = compose_normal(estimates.get("out_of_plane"), estimates.get("in_plane"), proto.method)
    target = aligned_pose(robot.current_pose(), normal, proto.tilt, proto.tilt_axis)
    _rotate_to(robot, target[:3, :3], proto.reposition_velocity)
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
            "calibration_latency_s": f"{calibration.latency:.6f}",
        },
    )
    final = robot.current_pose()
    say(f"normal [{normal[0]:.4f} {normal[1]:.4f} {normal[2]:.4f}] in {duration:.1f} s")
    return AlignmentOutcome(estimate, log, duration, repeats, final)
