"""The simulated world: clock, scene, probe, contact, robot and F/T sensor, seeded.

>>> from usacq.sim import SimWorld
>>> world = SimWorld.create("phantom_5", probe="linear", seed=0, tilt_in=0.1, tilt_out=-0.15)
>>> world.robot.enter_force_mode(5.0)          # doctest: +SKIP
>>> world.robot.rotate("x", 0.3, 0.025)         # doctest: +SKIP
>>> poses, wrenches = world.robot.drain_poses(), world.sensor.drain()  # doctest: +SKIP

``world.robot`` implements :class:`usacq.devices.base.Robot` and ``world.sensor``
:class:`usacq.devices.base.ForceSensor`; everything else here is ground truth for
tests and benchmarks (true normal, true wrench, true offsets from the normal).

Mounting (frames as in :mod:`usacq.geometry`): the F/T sensor sits on the flange
with its axes along the flange axes, its origin :data:`SENSOR_MOUNT_HEIGHT` along
``z_flange``; the TCP is ``ProbeGeometry.length`` further along the probe axis;
``sensor2tcp`` has the paper's rotation ``[0 1 0; -1 0 0; 0 0 1]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.geometry import as_transform
from usacq.rig import SENSOR_MOUNT_HEIGHT, ProbeGeometry, nominal_mounting
from usacq.sim.contact import (
    ContactModel,
    ContactParams,
    ContactResult,
    ProbeFace,
    sample_probe_face,
)
from usacq.sim.effects import SimEffects, rng_streams
from usacq.sim.ft_sensor import FTSensorConfig, ProbeLoad, SimForceSensor
from usacq.sim.history import StateHistory
from usacq.sim.robot import RobotConfig, SimRobot
from usacq.sim.scenes import Scene, load_scene

__all__ = [
    "SENSOR_MOUNT_HEIGHT",
    "SceneEnvironment",
    "SimWorld",
    "TiltOffsets",
    "aligned_rotation",
    "mounting",
    "tilt_offsets",
]

def mounting(probe: ProbeGeometry) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``sensor2tcp`` and ``tcp2flange`` of the simulated set-up (the rig's nominal
    mounting, :func:`usacq.rig.nominal_mounting`), (4, 4) each."""
    return nominal_mounting(probe)


def _rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def aligned_rotation(
    normal: ArrayLike, x_hint: ArrayLike, tilt_in: float = 0.0, tilt_out: float = 0.0
) -> NDArray[np.float64]:
    """Probe orientation at given offsets from a surface normal.

    ``R = R_aligned @ Ry(tilt_in) @ Rx(tilt_out)`` where ``R_aligned`` has
    ``z_tcp = -normal`` and ``x_tcp`` along ``x_hint`` projected on the tangent plane.
    A rotation about ``x_tcp`` by ``-tilt_out`` brings the normal into the probe's
    x-z plane (the out-of-plane zero crossing); a rotation about ``y_tcp`` by
    ``-tilt_in`` then aligns the probe.

    Parameters
    ----------
    normal : (3,) array_like
        Outward surface normal, {base}.
    x_hint : (3,) array_like
        Desired direction of ``x_tcp``; must not be parallel to ``normal``.
    tilt_in, tilt_out : float, rad

    Returns
    -------
    (3, 3) float, ``tcp2base`` rotation.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = -n
    h = np.asarray(x_hint, dtype=np.float64)
    x = h - np.dot(h, z) * z
    nx = float(np.linalg.norm(x))
    if nx < 1e-9:
        raise ValueError(f"x_hint {h.tolist()} is parallel to the normal {n.tolist()}")
    x /= nx
    y = np.cross(z, x)
    ra = np.column_stack([x, y, z])
    return ra @ _ry(tilt_in) @ _rx(tilt_out)


@dataclass(frozen=True)
class TiltOffsets:
    """Orientation of the probe relative to the surface normal.

    ``tcp2base rotation = R_aligned @ Ry(tilt_in) @ Rx(tilt_out)`` (see
    :func:`aligned_rotation`), ``R_aligned`` having ``z_tcp = -N`` and ``x_tcp`` in the
    plane of the current ``x_tcp`` and ``N``.

    Attributes
    ----------
    tilt_in : float, rad
        In-plane offset (undone by a rotation about ``y_tcp``).
    tilt_out : float, rad
        Out-of-plane offset (undone by a rotation about ``x_tcp``).
    total : float, rad
        Angle between ``-z_tcp`` and ``N``.
    """

    tilt_in: float
    tilt_out: float
    total: float


def tilt_offsets(tcp2base_rotation: ArrayLike, normal: ArrayLike) -> TiltOffsets:
    """Decompose a probe orientation into in-plane and out-of-plane offsets from ``normal``."""
    r = np.asarray(tcp2base_rotation, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    ra = aligned_rotation(n, r[:, 0])
    m = ra.T @ r
    tilt_out = math.asin(max(-1.0, min(1.0, -m[1, 2])))
    tilt_in = math.atan2(m[0, 2], m[2, 2])
    total = math.acos(max(-1.0, min(1.0, float(-r[:, 2] @ n))))
    return TiltOffsets(tilt_in, tilt_out, total)


class SceneEnvironment:
    """Adapter scene + contact model -> :class:`usacq.sim.robot.Environment`.

    Moves the TCP pose into the scene frame at rest (removing the breathing offset
    of time ``t``) and evaluates the contact.
    """

    def __init__(self, scene: Scene, contact: ContactModel, breathing: bool) -> None:
        self.scene = scene
        self.contact_model = contact
        self.breathing = bool(breathing and scene.breathing is not None)
        b2s = scene.base2scene
        self._rot = np.ascontiguousarray(b2s[:3, :3])
        self._tr = b2s[:3, 3].copy()

    def contact(
        self, rotation: NDArray[np.float64], position: NDArray[np.float64], t: float, dt: float
    ) -> ContactResult:
        """Contact reaction for ``tcp2base = [rotation, position]`` at time ``t`` (s); the
        contact state is committed when ``dt > 0``."""
        p = position
        if self.breathing:
            p = p - self.scene.offset(t)
        rs = self._rot @ rotation
        ps = self._rot @ p + self._tr
        return self.contact_model.evaluate_rt(rs, ps, dt, commit=dt > 0)


class SimWorld:
    """Simulated clock, scene, probe, contact, robot and F/T sensor.

    Build one with :meth:`create`.  ``robot`` and ``sensor`` are the device objects.

    Parameters
    ----------
    scene : Scene
    probe : ProbeGeometry
    tcp2base : (4, 4) array_like
        Initial TCP pose.
    seed : int
    effects : SimEffects
    robot_config : RobotConfig, optional
    sensor_config : FTSensorConfig, optional
    face_spacing : float, m
        Sampling of the probe face for the contact model.
    load : ProbeLoad, optional
        Default :meth:`ProbeLoad.for_probe`.
    """

    def __init__(
        self,
        scene: Scene,
        probe: ProbeGeometry,
        tcp2base: ArrayLike,
        seed: int = 0,
        effects: SimEffects | None = None,
        robot_config: RobotConfig | None = None,
        sensor_config: FTSensorConfig | None = None,
        face_spacing: float = 2e-3,
        load: ProbeLoad | None = None,
    ) -> None:
        self.scene = scene
        self.probe = probe
        self.seed = seed
        self.effects = effects if effects is not None else SimEffects()
        rngs = rng_streams(seed)
        e = self.effects
        self.face: ProbeFace = sample_probe_face(probe, spacing=face_spacing)
        self.contact = ContactModel(
            self.face,
            scene.grid,
            ContactParams(
                stiffening=scene.tissue.stiffening,
                friction=e.friction,
                shear_stiffness=e.shear_stiffness,
                damping=e.tissue_damping,
            ),
        )
        self.environment = SceneEnvironment(scene, self.contact, e.breathing)
        self.sensor2tcp, self.tcp2flange = mounting(probe)
        self.history = StateHistory()
        self.robot = SimRobot(
            as_transform(tcp2base, "tcp2base"),
            self.tcp2flange,
            self.environment,
            self.history,
            e,
            rngs["pose_noise"],
            robot_config,
        )
        self.load = load if load is not None else ProbeLoad.for_probe(probe)
        self.sensor = SimForceSensor(
            self.history, self.robot.now, self.sensor2tcp, self.load, e, rngs, sensor_config
        )
        self.contact_point_base = scene.contact_point_base

    @classmethod
    def create(
        cls,
        scene: str | Scene = "phantom_5",
        probe: str | ProbeGeometry = "linear",
        seed: int = 0,
        effects: SimEffects | None = None,
        *,
        tilt_in: float = 0.0,
        tilt_out: float = 0.0,
        heading: float | None = None,
        clearance: float = 0.002,
        robot_config: RobotConfig | None = None,
        sensor_config: FTSensorConfig | None = None,
        face_spacing: float = 2e-3,
    ) -> SimWorld:
        """A world with the probe just above the scene's contact point.

        Parameters
        ----------
        scene : str or Scene
            Name (see :func:`usacq.sim.scenes.available_scenes`) or a loaded scene.
        probe : {"linear", "convex"} or ProbeGeometry
        seed : int
            Seeds every random stream.
        effects : SimEffects, optional
            Default ``SimEffects()`` (everything on).
        tilt_in, tilt_out : float, rad
            Initial in-plane / out-of-plane offsets from the true normal (see
            :func:`aligned_rotation`).
        heading : float, rad, optional
            Direction of ``x_tcp`` about the normal, from the scene x axis; default
            the scene's suggestion.
        clearance : float, m
            Gap between the lowest point of the face and the skin, along ``z_tcp``.
        robot_config, sensor_config, face_spacing
            Passed on.
        """
        sc = load_scene(scene) if isinstance(scene, str) else scene
        pr = ProbeGeometry.by_name(probe) if isinstance(probe, str) else probe
        for name, v in (("tilt_in", tilt_in), ("tilt_out", tilt_out)):
            if not (math.isfinite(v) and abs(v) < math.radians(60)):
                raise ValueError(
                    f"{name}: expected a finite angle within +-60 deg (rad), got {v!r}"
                )
        if not (math.isfinite(clearance) and 0 <= clearance <= 0.05):
            raise ValueError(f"clearance: expected 0 .. 0.05 m, got {clearance!r}")
        point = sc.contact_point_base
        normal = sc.true_normal(point)
        psi = sc.probe_heading if heading is None else float(heading)
        hint = sc.scene2base[:3, :3] @ np.array([math.cos(psi), math.sin(psi), 0.0])
        rot = aligned_rotation(normal, hint, tilt_in, tilt_out)
        # Back off along the probe axis until no face point touches, plus the clearance.
        face = sample_probe_face(pr, spacing=face_spacing)
        probe_contact = ContactModel(face, sc.grid, ContactParams())
        env = SceneEnvironment(sc, probe_contact, breathing=False)
        back = 0.0
        z = rot[:, 2]
        while env.contact(rot, point - back * z, 0.0, 0.0).elements and back < 0.1:
            back += 2.5e-4
        t = np.eye(4)
        t[:3, :3] = rot
        t[:3, 3] = point - (back + clearance) * z
        return cls(
            sc,
            pr,
            t,
            seed=seed,
            effects=effects,
            robot_config=robot_config,
            sensor_config=sensor_config,
            face_spacing=face_spacing,
        )

    # ---------------------------------------------------------------- ground truth
    def now(self) -> float:
        """Simulation time (= robot clock), s."""
        return self.robot.now()

    def true_contact_point(self) -> NDArray[np.float64]:
        """The point of the undeformed skin closest to the TCP now (breathing included):
        the contact point a rotation about the TCP pivots about, base frame, (3,) m."""
        tcp = self.robot.true_pose()[:3, 3]
        return self.scene.closest_point(tcp, self.now(), self.environment.breathing)[0]

    def true_normal_base(self) -> NDArray[np.float64]:
        """Outward unit normal (base) of the undeformed skin at :meth:`true_contact_point`:
        the ground truth of the alignment, (3,)."""
        tcp = self.robot.true_pose()[:3, 3]
        return self.scene.closest_point(tcp, self.now(), self.environment.breathing)[1]

    def true_contact_wrench(self) -> NDArray[np.float64]:
        """Contact wrench on the probe at the latest servo step, {tcp} about the TCP, (6,)."""
        return self.robot.last_contact.wrench

    def true_offsets(self) -> TiltOffsets:
        """Current in-plane / out-of-plane offsets of the probe from the true normal."""
        return tilt_offsets(self.robot.true_pose()[:3, :3], self.true_normal_base())

    def describe(self) -> dict[str, object]:
        """JSON-friendly summary of the configuration (for logs and benchmarks)."""
        return {
            "scene": self.scene.name,
            "probe": self.probe.name,
            "seed": self.seed,
            "effects": self.effects.as_dict(),
            "servo_rate_hz": self.robot.config.servo_rate,
            "face_points": len(self.face),
            "contact_point_base": self.contact_point_base.tolist(),
            "true_normal_base": self.scene.true_normal(self.contact_point_base).tolist(),
        }
