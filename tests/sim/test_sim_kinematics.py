"""iiwa 7 R800 kinematics: FK, Jacobian, IK round trip, joint limits, unreachable targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usacq.sim.kinematics import (
    IIWA7_JOINT_LIMITS,
    IIWA7_REST_POSTURE,
    UnreachableError,
    check_joint_limits,
    fk,
    ik,
    jacobian,
    pose_error,
)


def test_zero_configuration_is_straight_up():
    t = fk(np.zeros(7))
    assert np.allclose(t[:3, 3], [0, 0, 0.34 + 0.40 + 0.40 + 0.126], atol=1e-12)
    assert np.allclose(t[:3, :3], np.eye(3), atol=1e-12)


def test_elbow_bend_moves_the_wrist_as_expected():
    q = np.zeros(7)
    q[3] = -math.pi / 2  # elbow A4 by -90 deg
    t = fk(q)
    # shoulder-to-elbow straight up, elbow-to-flange horizontal (0.40 + 0.126)
    assert np.allclose(np.abs(t[:3, 3]), [0.526, 0.0, 0.74], atol=1e-9)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, 7)
    jac = jacobian(q)
    eps = 1e-7
    num = np.column_stack([pose_error(fk(q), fk(q + eps * np.eye(7)[i])) / eps for i in range(7)])
    assert np.allclose(jac, num, atol=1e-6)


def test_ik_round_trip_and_limits():
    rng = np.random.default_rng(2)
    for _ in range(15):
        q = rng.uniform(-0.7, 0.7, 7) * IIWA7_JOINT_LIMITS
        q[3] = -abs(q[3]) - 0.3  # keep away from the stretched singularity
        target = fk(q)
        res = ik(target, q + rng.normal(0, 0.2, 7))
        assert np.all(np.abs(res.q) <= IIWA7_JOINT_LIMITS + 1e-12)
        t = fk(res.q)
        assert np.allclose(t[:3, 3], target[:3, 3], atol=1e-6)
        assert np.allclose(t[:3, :3], target[:3, :3], atol=1e-6)


def test_ik_from_rest_for_a_probe_pose():
    target = np.eye(4)
    target[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # flange pointing down
    target[:3, 3] = [0.55, 0.05, 0.40]
    res = ik(target)
    assert res.position_error < 1e-6 and res.rotation_error < 1e-6
    assert np.allclose(fk(res.q), target, atol=1e-6)
    check_joint_limits(res.q)


def test_unreachable_target_raises_and_names_it():
    target = np.eye(4)
    target[:3, 3] = [1.2, 0.0, 0.4]  # beyond the 0.8 m reach
    with pytest.raises(UnreachableError, match=r"flange at \[1200.0, 0.0, 400.0\] mm"):
        ik(target, IIWA7_REST_POSTURE, restarts=1)


def test_joint_limit_check_names_the_joint():
    q = np.zeros(7)
    q[3] = math.radians(125)
    with pytest.raises(ValueError, match="joint A4 at 125.00 deg exceeds"):
        check_joint_limits(q)
    with pytest.raises(ValueError, match=r"expected shape \(7,\)"):
        fk(np.zeros(6))
