"""Frames, validators and pose interpolation against analytic truth."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from usacq.geometry import (
    SENSOR2TCP_ROTATION_PAPER,
    PoseTrajectory,
    angle_between,
    as_rotation_matrix,
    as_transform,
    as_transforms,
    as_unit_vector,
    as_vector3,
    invert_transform,
    make_transform,
    rotate_about_point,
    transform_points,
    transform_wrench,
)


def random_transform(rng):
    return make_transform(Rotation.random(random_state=rng.integers(1 << 30)), rng.normal(size=3))


def test_paper_sensor2tcp_rotation_maps_sensor_y_to_tcp_x():
    # tcp_s R = [0 1 0; -1 0 0; 0 0 1]: sensor y is tcp x, sensor x is tcp -y.
    assert np.allclose(SENSOR2TCP_ROTATION_PAPER @ [0, 1, 0], [1, 0, 0])
    assert np.allclose(SENSOR2TCP_ROTATION_PAPER @ [1, 0, 0], [0, -1, 0])
    as_rotation_matrix(SENSOR2TCP_ROTATION_PAPER)
    with pytest.raises(ValueError):
        SENSOR2TCP_ROTATION_PAPER[0, 0] = 1.0


def test_invert_and_compose_round_trip():
    rng = np.random.default_rng(0)
    a2b = random_transform(rng)
    assert np.allclose(invert_transform(a2b) @ a2b, np.eye(4))
    stack = np.stack([random_transform(rng) for _ in range(5)])
    assert np.allclose(invert_transform(stack) @ stack, np.eye(4))


def test_transform_points_matches_matrix_product():
    rng = np.random.default_rng(1)
    t = random_transform(rng)
    p = rng.normal(size=(7, 3))
    expect = (t @ np.c_[p, np.ones(7)].T).T[:, :3]
    assert np.allclose(transform_points(t, p), expect)


def test_transform_wrench_moves_torque_reference():
    # A pure force of 1 N along x at the origin of A; B is A shifted by 1 m along y:
    # about B's origin the torque is p x f = (0,1,0) x (1,0,0) = (0,0,-1).
    a2b = make_transform(None, [0.0, 1.0, 0.0])
    w = transform_wrench(a2b, [1.0, 0, 0, 0, 0, 0])
    assert np.allclose(w, [1, 0, 0, 0, 0, -1])


def test_angle_between_is_exact_near_zero_and_pi():
    assert angle_between([1, 0, 0], [1, 1e-9, 0]) == pytest.approx(1e-9, rel=1e-6)
    assert angle_between([1, 0, 0], [-1, 0, 0]) == pytest.approx(math.pi)
    assert np.allclose(angle_between(np.eye(3), [[0, 1, 0]] * 3), [math.pi / 2, 0, math.pi / 2])


def test_rotate_about_point_keeps_the_point_fixed():
    pose = make_transform(None, [0.5, 0.0, 0.1])
    rot = Rotation.from_euler("x", 10, degrees=True)
    out = rotate_about_point(pose, rot, [0.5, 0.0, 0.1])
    assert np.allclose(out[:3, 3], [0.5, 0.0, 0.1])
    assert np.allclose(out[:3, :3], rot.as_matrix())


def test_slerp_interpolation_is_halfway():
    r0, r1 = Rotation.identity(), Rotation.from_euler("z", 40, degrees=True)
    traj = PoseTrajectory(
        [0.0, 2.0], [make_transform(r0, [0, 0, 0]), make_transform(r1, [2.0, 0, 0])]
    )
    mid = traj.interpolate([1.0])[0]
    assert np.allclose(mid[:3, :3], Rotation.from_euler("z", 20, degrees=True).as_matrix())
    assert np.allclose(mid[:3, 3], [1.0, 0, 0])
    assert np.allclose(traj.interpolate([-1.0], extrapolate=True)[0], traj.transforms[0])
    with pytest.raises(ValueError, match="outside"):
        traj.interpolate([2.5])


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.eye(3), r"expected shape \(4, 4\), got \(3, 3\)"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.diag([2.0, 1, 1, 1]), "not orthonormal"),
        (np.diag([-1.0, 1, 1, 1]), "negative"),
        (np.vstack([np.eye(4)[:3], [1, 0, 0, 1]]), r"last row"),
        ("abc", "expected numbers"),
    ],
)
def test_as_transform_rejects(value, match):
    with pytest.raises(ValueError, match=match):
        as_transform(value, "tcp2base")


def test_validators_name_the_field():
    with pytest.raises(ValueError, match=r"tcp2base: expected shape \(n, 4, 4\), got \(4, 4\)"):
        as_transforms(np.eye(4), "tcp2base")
    with pytest.raises(ValueError, match=r"v: expected shape \(3,\), got \(2,\)"):
        as_vector3([1, 2], "v")
    with pytest.raises(ValueError, match="zero-length"):
        as_unit_vector([0, 0, 0])
    with pytest.raises(ValueError, match="determinant"):
        as_rotation_matrix(np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize(
    ("times", "match"),
    [
        ([0.0], "at least 2"),
        ([0.0, 0.0], "not strictly increasing at index 1"),
        ([[0.0, 1.0]], r"expected shape \(n,\)"),
        ([0.0, np.inf], "non-finite"),
    ],
)
def test_pose_trajectory_rejects_bad_times(times, match):
    n = np.asarray(times).size
    with pytest.raises(ValueError, match=match):
        PoseTrajectory(times, np.tile(np.eye(4), (n, 1, 1)))


def test_pose_trajectory_rejects_count_mismatch():
    with pytest.raises(ValueError, match="3 timestamps but 2 transforms"):
        PoseTrajectory([0, 1, 2], np.tile(np.eye(4), (2, 1, 1)))
