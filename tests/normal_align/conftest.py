"""Small synthetic signals for the paper-method tests, built from the physics directly.

A rigid frictionless plane with outward normal ``N`` pushes on the probe with
``F_base = F_n N``; the compliant controller holds ``tcp F_z = -F_c``, so
``F_n = F_c / (-z_tcp . N)`` and the lateral reaction in {tcp} is ``F_c tan(theta)``.
The sensor adds the probe weight (base frame) and its offset (eq. 16)::

    sF_m = s_bR (F_base + bW) + sF_off + noise,   s_bR = sensor2tcp_R^T tcp2base_R^T

Poses at 100 Hz on the robot clock, wrench at 83 Hz with jitter on a sensor clock,
``robot_time = sensor_time + clock_offset``.  Self-contained on purpose: no
dependence on ``usacq.sim``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from normal_align.calibration import LoadModel
from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, make_transform
from usacq.io.alignment_log import RotationCommand, RotationRecord

#: The paper's convex-probe load (Sec. V-B), eq. (16) sign.
TRUE_LOAD = LoadModel(np.array([0.0, 0.0, -4.33]), np.array([-0.01, 0.04, -4.31]))
SENSOR2TCP = make_transform(SENSOR2TCP_ROTATION_PAPER, [0.0, 0.0, -0.2])
SENSOR2TCP.setflags(write=False)
CONTACT_POINT = np.array([0.55, 0.05, 0.12])
CLOCK_OFFSET = 12.345


def tilted_normal(alpha: float, azimuth: float = 0.3) -> NDArray[np.float64]:
    """Unit normal tilted by ``alpha`` rad from +z_base about a horizontal axis."""
    axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    return Rotation.from_rotvec(alpha * axis).apply([0.0, 0.0, 1.0])


def aligned_rotation(normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 3) with ``z = -N`` and ``x`` along the base x axis projected on the plane."""
    z = -normal / np.linalg.norm(normal)
    x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _axis_rot(axis: str, angle: float | NDArray[np.float64]) -> Rotation:
    unit = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0]}[axis]
    return Rotation.from_rotvec(np.multiply.outer(np.atleast_1d(angle), unit))


@dataclass(frozen=True)
class SynthRotation:
    """A synthetic contact rotation and its truth."""

    record: RotationRecord
    normal: NDArray[np.float64]
    #: Robot-clock time at which the lateral force is exactly zero.
    t_true: float
    #: Rotation angle (from the first pose) at the zero crossing, rad.
    angle_true: float
    #: The part of N the rotation can find (N_o or N_i): N projected orthogonal to the axis.
    target_normal: NDArray[np.float64]


def synth_rotation(
    kind: str = "out_of_plane",
    start_deg: float = -15.0,
    end_deg: float = 10.0,
    other_deg: float = 0.0,
    alpha_deg: float = 5.0,
    omega: float = 0.025,
    force: float = 5.0,
    noise: float = 0.05,
    load: LoadModel = TRUE_LOAD,
    clock_offset: float = CLOCK_OFFSET,
    fs_sensor: float = 83.0,
    fs_robot: float = 100.0,
    jitter: float = 0.5e-3,
    hold: float = 0.0,
    axial_ripple: float = 0.0,
    back_and_forth: bool = False,
    seed: int = 0,
) -> SynthRotation:
    """A fan rotation through the normal.

    ``start_deg``/``end_deg`` are the offsets from the normal about the rotation axis
    (``x_tcp`` for ``out_of_plane``, ``y_tcp`` for ``in_plane``); ``other_deg`` is the
    constant offset about the other axis.  ``hold`` seconds of standstill at both ends;
    ``axial_ripple`` a relative sinusoidal fluctuation of the contact force (0.3 Hz);
    ``back_and_forth`` returns to the start angle after reaching the end.
    """
    rng = np.random.default_rng(seed)
    axis, other = ("x", "y") if kind == "out_of_plane" else ("y", "x")
    normal = tilted_normal(math.radians(alpha_deg))
    base_rot = Rotation.from_matrix(aligned_rotation(normal))
    start = math.radians(start_deg)
    span = math.radians(end_deg - start_deg)
    duration = abs(span) / omega
    direction = math.copysign(1.0, span)
    legs = 2 if back_and_forth else 1
    total = legs * duration + 2 * hold

    # out_of_plane: R = aligned Ry(other) Rx(theta); in_plane: R = aligned Rx(other) Ry(theta)
    r_fixed = base_rot * _axis_rot(other, math.radians(other_deg))[0]

    def theta(t: NDArray[np.float64]) -> NDArray[np.float64]:
        u = np.clip(t - hold, 0.0, legs * duration)
        travelled = np.where(u <= duration, u, 2 * duration - u)
        return start + direction * omega * travelled

    def rotation(t: NDArray[np.float64]) -> Rotation:
        return r_fixed * _axis_rot(axis, theta(t))

    pose_time = np.arange(0.0, total + 1e-9, 1.0 / fs_robot)
    rots = rotation(pose_time).as_matrix()
    poses = np.repeat(np.eye(4)[None], pose_time.shape[0], axis=0)
    poses[:, :3, :3] = rots
    poses[:, :3, 3] = CONTACT_POINT

    # Sensor stream on its own clock, covering a little more than the poses.
    n_w = int((total + 0.6) * fs_sensor)
    sensor_time = (-0.3 - clock_offset) + np.arange(n_w) / fs_sensor
    sensor_time = sensor_time + rng.uniform(-jitter, jitter, n_w)
    t_robot = sensor_time + clock_offset
    r_w = rotation(t_robot).as_matrix()
    z_tcp = r_w[:, :, 2]
    fc = force * (1.0 + axial_ripple * np.sin(2 * math.pi * 0.3 * t_robot))
    f_n = fc / (-(z_tcp @ normal))
    f_base = f_n[:, None] * normal[None, :]
    s_b = np.einsum("ji,nkj->nik", SENSOR2TCP[:3, :3], r_w)  # sensor2tcp_R^T R^T
    f_sensor = np.einsum("nij,nj->ni", s_b, f_base + load.weight_base) + load.offset_sensor
    f_sensor = f_sensor + rng.normal(0.0, noise, f_sensor.shape)
    wrench = np.concatenate([f_sensor, np.zeros_like(f_sensor)], axis=1)

    cmd = RotationCommand(kind, axis, 0.0, span, omega, force, back_and_forth=back_and_forth)
    record = RotationRecord(cmd, pose_time, poses, sensor_time, wrench)

    # Truth: angle from the first pose where the lateral component of N in {tcp} vanishes.
    v = rots[0].T @ normal
    phi = math.atan(-v[1] / v[2]) if axis == "x" else math.atan(v[0] / v[2])
    t_true = hold + phi / (direction * omega)
    axis_base = rots[0][:, 0 if axis == "x" else 1]
    target = normal - (normal @ axis_base) * axis_base
    return SynthRotation(record, normal, t_true, phi, target / np.linalg.norm(target))


def synth_free_air(
    amplitude_deg: float = 30.0,
    duration: float = 8.0,
    noise: float = 0.05,
    load: LoadModel = TRUE_LOAD,
    clock_offset: float = CLOCK_OFFSET,
    seed: int = 1,
) -> list[RotationRecord]:
    """Two free-air rotations from a probe-down pose: about x_tcp, then about y_tcp."""
    rng = np.random.default_rng(seed)
    down = Rotation.from_matrix(aligned_rotation(np.array([0.0, 0.0, 1.0])))
    amp = math.radians(amplitude_deg)
    records = []
    for axis in ("x", "y"):

        def angle(t: NDArray[np.float64]) -> NDArray[np.float64]:
            return amp * np.sin(2 * math.pi * t / duration)

        pose_time = np.arange(0.0, duration, 0.01)
        rots = (down * _axis_rot(axis, angle(pose_time))).as_matrix()
        poses = np.repeat(np.eye(4)[None], pose_time.shape[0], axis=0)
        poses[:, :3, :3] = rots
        poses[:, :3, 3] = CONTACT_POINT + [0.0, 0.0, 0.1]
        n_w = int((duration + 0.4) * 83.0)
        sensor_time = (-0.2 - clock_offset) + np.arange(n_w) / 83.0
        r_w = (down * _axis_rot(axis, angle(sensor_time + clock_offset))).as_matrix()
        s_b = np.einsum("ji,nkj->nik", SENSOR2TCP[:3, :3], r_w)
        f = s_b @ load.weight_base + load.offset_sensor + rng.normal(0.0, noise, (n_w, 3))
        wrench = np.concatenate([f, np.zeros_like(f)], axis=1)
        cmd = RotationCommand("free_air", axis, -amp, amp, 2 * math.pi * amp / duration, 0.0)
        records.append(RotationRecord(cmd, pose_time, poses, sensor_time, wrench))
    return records


def angle_error_deg(estimate_normal: NDArray[np.float64], truth: NDArray[np.float64]) -> float:
    c = np.linalg.norm(np.cross(estimate_normal, truth))
    return math.degrees(math.atan2(c, float(estimate_normal @ truth)))


@pytest.fixture(scope="session")
def make_rotation():
    """Factory fixture: :func:`synth_rotation`."""
    return synth_rotation


@pytest.fixture(scope="session")
def make_free_air():
    """Factory fixture: :func:`synth_free_air`."""
    return synth_free_air


@pytest.fixture(scope="session")
def lstsq_load(make_free_air) -> LoadModel:
    """Load identified by least squares from the default free-air rotations."""
    from normal_align.calibration import calibration_data, identify_load_lstsq

    data = calibration_data(make_free_air(), CLOCK_OFFSET)
    return identify_load_lstsq(data.tcp2base, data.forces_sensor, SENSOR2TCP).load


@pytest.fixture(scope="session")
def sensor2tcp() -> NDArray[np.float64]:
    return SENSOR2TCP


@pytest.fixture(scope="session")
def true_load() -> LoadModel:
    return TRUE_LOAD


@pytest.fixture(scope="session")
def clock_offset() -> float:
    return CLOCK_OFFSET


@pytest.fixture(scope="session")
def angle_error():
    """``angle_error_deg(a, b)``: angle between two directions, degrees."""
    return angle_error_deg
