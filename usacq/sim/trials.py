"""Alignment trials on the simulator: the reference experiment of normal_align.

One trial builds a :class:`~usacq.sim.world.SimWorld` with the probe above the
scene's contact point at a given tilt, calibrates the load in free air, runs the
closed-loop alignment (``normal_align.procedure.align``) on the simulated robot
and F/T sensor through their device interfaces, and measures the result against
the scene's true normal.  The recorded rotations are then re-estimated offline
with every method, so methods are compared on identical data (the paper's
Table II).

This is the one simulator module that uses normal_align: it is the simulator's
reference experiment, shared by ``usacq align --sim`` and ``benchmarks/alignment.py``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from normal_align.estimate import (
    Calibration,
    calibrate,
    estimate_normal,
    partial_normal_error,
)
from normal_align.procedure import AlignmentOutcome, AlignmentProtocol, align, calibrate_in_free_air
from normal_align.sensor_calibration import calibrate_sensor
from usacq.devices.base import ForceSensor
from usacq.devices.force_coupling import CoupledForceSensor
from usacq.geometry import angle_between
from usacq.io.alignment_log import AlignmentLog
from usacq.sim.effects import SimEffects
from usacq.sim.world import SimWorld

__all__ = [
    "SENSOR_CALIBRATION_LIFT",
    "TrialResult",
    "TrialSpec",
    "final_contact",
    "reestimate",
    "run_trial",
]

#: How far above the trial's start the sensor calibration's poses are held, m: the
#: probe turns 90 deg about its TCP, and its face's ends must stay clear of the skin.
SENSOR_CALIBRATION_LIFT = 0.1


@dataclass(frozen=True)
class TrialSpec:
    """One simulated alignment.

    Attributes
    ----------
    scene : str
    probe : {"linear", "convex"}
    seed : int
    tilt_in, tilt_out : float, rad
        Initial in-plane / out-of-plane offsets of the probe from the true normal.
    protocol : AlignmentProtocol
    effects : SimEffects or None
        ``None``: all effects at their defaults.
    offline_methods : tuple of str
        Methods that re-estimate the recorded rotations (identical data).
    clearance : float, m
        Initial gap between the probe and the skin (the free-air calibration happens
        there; the alignment approaches under force control).
    sensor_calibration : bool
        First identify the sensor's mounting and coupling from static poses 0.1 m
        higher (``normal_align.sensor_calibration``), as a lab does once per mounting,
        and run the trial with them: the identified ``sensor2tcp`` as the rig's, the
        forces read through the coupling (``usacq.devices.force_coupling``).
    tags : dict
        Free-form labels carried into the result (experiment, row, column...).
    """

    scene: str = "phantom_5"
    probe: str = "linear"
    seed: int = 0
    tilt_in: float = 0.0
    tilt_out: float = 0.0
    protocol: AlignmentProtocol = field(default_factory=AlignmentProtocol)
    effects: SimEffects | None = None
    offline_methods: tuple[str, ...] = ()
    clearance: float = 0.03
    sensor_calibration: bool = False
    tags: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrialResult:
    """Errors (deg) and times (s) of one trial; JSON-friendly.

    Attributes
    ----------
    spec : dict
        The trial's parameters.
    online : dict
        ``method``, ``e_out``, ``e_in`` (per-rotation errors, deg, ``None`` when the
        rotation was not performed), ``e_normal`` (deg), ``duration`` (simulated
        robot time of the alignment, s), ``repeats``, ``verdict``.
    offline : dict
        Per method: ``e_out``, ``e_in``, ``e_normal`` on the same recorded data.
    sim_time : float, s
        Simulated time of the whole trial (calibration included).
    wall_time : float, s
    realtime_factor : float
        ``sim_time / wall_time`` of the simulation itself (offline re-estimation
        excluded).
    final_contact : dict
        The simulator's truth at the final pose (:func:`final_contact`): the centre of
        pressure on the face, the skin normal there and the skin's radii.
    """

    spec: dict[str, Any]
    online: dict[str, Any]
    offline: dict[str, dict[str, float | None]]
    sim_time: float
    wall_time: float
    realtime_factor: float
    final_contact: dict[str, Any] = field(default_factory=dict)


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


def final_contact(world: SimWorld, step: float = 2e-3) -> dict[str, Any]:
    """Where the contact's pressure acts at the probe's current pose (simulator truth).

    A force-based alignment finds the orientation at which the reaction has no lateral
    component; with the tissue's springs along the skin normal that is the skin normal
    at the centre of pressure, which on a curved, unevenly stiff limb is not the normal
    under the TCP (``docs/normal_align.md``, "Protocols").

    Returns
    -------
    dict
        ``cop_tcp_mm``: ``[x, y]`` of the centre of pressure on the face, {tcp}, mm
        (``y = M_x / F_z``, ``x = -M_y / F_z`` of the true contact wrench about the TCP);
        ``normal_at_cop_base``: the skin's outward normal at the skin point closest to
        it, (3,); ``skin_radius_mm``: ``[R_x, R_y]``, the skin's radius of curvature
        along ``x_tcp`` and ``y_tcp`` from the normals ``step`` either side of the TCP
        (``None`` where flat).  Empty without contact.
    """
    wrench = world.true_contact_wrench()
    f_z = float(wrench[2])
    if abs(f_z) < 1e-6:
        return {}
    pose = world.robot.true_pose()
    c_x, c_y = -float(wrench[4]) / f_z, float(wrench[3]) / f_z
    t, breathing = world.now(), world.environment.breathing

    def normal(p: np.ndarray) -> np.ndarray:
        return world.scene.closest_point(p, t, breathing)[1]

    cop = pose[:3, 3] + c_x * pose[:3, 0] + c_y * pose[:3, 1]
    radii: list[float | None] = []
    for col in (0, 1):
        d = step * pose[:3, col]
        ang = float(angle_between(normal(pose[:3, 3] + d), normal(pose[:3, 3] - d)))
        radii.append(2 * step / ang * 1e3 if ang > 1e-9 else None)
    return {
        "cop_tcp_mm": [c_x * 1e3, c_y * 1e3],
        "normal_at_cop_base": normal(cop).tolist(),
        "skin_radius_mm": radii,
    }


def reestimate(
    log: AlignmentLog, methods: tuple[str, ...], true_normal: np.ndarray, seed: int = 0
) -> dict[str, dict[str, float | None]]:
    """Estimate the last out-of-plane and in-plane rotation of ``log`` with each method.

    Each method gets the calibration it would use (least squares with latency for
    ours; for the paper's and the baselines the load identification the log was
    recorded with, else PSO for the paper's and least squares for the baselines),
    computed from the log's free-air rotations; the log's static free-air readings
    refresh the offset as they did online (``estimate_normal``).
    """
    cals: dict[str, Calibration] = {}
    out: dict[str, dict[str, float | None]] = {}
    for m in methods:
        key = "improved" if m == "improved" else ("paper" if m.startswith("paper") else "lstsq")
        if key not in cals:
            cals[key] = calibrate(log, key, seed=seed)
        est = estimate_normal(log, m, calibration=cals[key], seed=seed)
        rot = {r.kind: r for r in est.rotations}
        o, i = rot.get("out_of_plane"), rot.get("in_plane")
        out[m] = {
            "e_out": _deg(partial_normal_error(o, true_normal)) if o else None,
            "e_in": _deg(partial_normal_error(i, true_normal)) if i else None,
            "e_normal": _deg(float(angle_between(est.normal_base, true_normal))),
        }
    return out


def run_trial(
    spec: TrialSpec,
    on_progress: Callable[[str], None] | None = None,
    keep_log: bool = False,
) -> tuple[TrialResult, AlignmentOutcome | None]:
    """Run one trial; returns the result and, with ``keep_log``, the outcome (log)."""
    t0 = time.perf_counter()
    say = on_progress or (lambda _m: None)
    say(f"building the {spec.scene} scene ({spec.probe} probe, seed {spec.seed})")
    world = SimWorld.create(
        spec.scene,
        spec.probe,
        seed=spec.seed,
        effects=spec.effects,
        tilt_in=spec.tilt_in,
        tilt_out=spec.tilt_out,
        clearance=spec.clearance,
    )
    proto = spec.protocol
    sensor: ForceSensor = world.sensor
    sensor2tcp = world.sensor2tcp
    if spec.sensor_calibration:
        say("sensor calibration: static poses 0.1 m higher, tilted up to 90 deg")
        sensor_cal = calibrate_sensor(
            world.robot, world.sensor, world.sensor2tcp, lift=SENSOR_CALIBRATION_LIFT
        )
        sensor = CoupledForceSensor(world.sensor, sensor_cal.force_coupling)
        sensor2tcp = sensor_cal.sensor2tcp
    say("free-air load calibration: rotate +-20 deg about x_tcp and y_tcp")
    cal, free = calibrate_in_free_air(
        world.robot,
        sensor,
        world.probe,
        sensor2tcp,
        world.tcp2flange,
        0.0,
        method=proto.method,
        load_identification=proto.load_identification,
    )
    say(
        f"  probe weight {np.linalg.norm(cal.load.weight_base):.3f} N, force lag "
        f"{cal.latency * 1e3:.1f} ms; approaching the skin under force control"
    )
    truth_start = world.scene.true_normal(world.contact_point_base)
    outcome = align(
        world.robot,
        sensor,
        cal,
        world.probe,
        sensor2tcp,
        world.tcp2flange,
        proto,
        0.0,
        free,
        true_normal_base=truth_start,
        source=f"sim:{spec.scene} probe={spec.probe} seed={spec.seed}",
        on_progress=on_progress,
        sensor_calibrated=spec.sensor_calibration,
    )
    sim_time = world.now()
    wall_sim = time.perf_counter() - t0
    # Truth at the final contact (curved scenes: the contact may have crept); the log
    # carries it too, so that an offline estimate reports the same error.
    truth = world.true_normal_base()
    log = replace(
        outcome.log,
        true_normal_base=truth,
        attributes={
            **outcome.log.attributes,
            "true_normal_at_first_contact": " ".join(f"{v:.9f}" for v in truth_start),
        },
    )
    outcome = replace(outcome, log=log)
    rot = {r.kind: r for r in outcome.estimate.rotations}
    online = {
        "method": proto.method,
        "e_out": _deg(partial_normal_error(rot["out_of_plane"], truth))
        if "out_of_plane" in rot
        else None,
        "e_in": _deg(partial_normal_error(rot["in_plane"], truth)) if "in_plane" in rot else None,
        "e_normal": _deg(float(angle_between(outcome.estimate.normal_base, truth))),
        "duration": outcome.duration,
        "repeats": outcome.repeats,
        "verdict": outcome.estimate.verdict,
        # the probe axis to the true normal at the end (the requested tilt, reached)
        "tilt_reached": _deg(float(angle_between(world.robot.true_pose()[:3, 2], -truth))),
    }
    offline = (
        reestimate(outcome.log, spec.offline_methods, truth, seed=spec.seed)
        if spec.offline_methods
        else {}
    )
    result = TrialResult(
        spec={
            "scene": spec.scene,
            "probe": spec.probe,
            "seed": spec.seed,
            "tilt_in_deg": math.degrees(spec.tilt_in),
            "tilt_out_deg": math.degrees(spec.tilt_out),
            "angular_velocity": proto.angular_velocity,
            "out_of_plane_range_deg": [math.degrees(a) for a in proto.out_of_plane_range],
            "in_plane_range_deg": [math.degrees(a) for a in proto.in_plane_range],
            "rotations": list(proto.rotations),
            "method": proto.method,
            "sensor_calibration": spec.sensor_calibration,
            **spec.tags,
        },
        online=online,
        offline=offline,
        sim_time=sim_time,
        wall_time=time.perf_counter() - t0,
        realtime_factor=sim_time / wall_sim if wall_sim > 0 else math.inf,
        final_contact=final_contact(world),
    )
    return result, (outcome if keep_log else None)
