"""The two-touch probe's geometry (benchmarks/two_touch.py): the angles it reads from a
record against the truth, and the extrapolation it measures."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.benchmark_modules import load as load_benchmark
from usacq.io.alignment_log import RotationCommand, RotationRecord

tt = load_benchmark("two_touch")
DEG = math.pi / 180
DOWN = np.diag([1.0, -1.0, -1.0])  # z_tcp down: the outward normal is +z


def _record(axis: str, lo: float, hi: float, back_and_forth: bool) -> RotationRecord:
    """A rotation about ``axis`` from the commanded pose DOWN, at 0.1 rad/s."""
    path = [np.linspace(lo, hi, 200)]
    if back_and_forth:
        path = [np.linspace(0.0, hi, 100), np.linspace(hi, lo, 200), np.linspace(lo, 0.0, 100)]
    angles = np.concatenate(path)
    unit = np.eye(3)["xy".index(axis)]
    poses = np.repeat(np.eye(4)[None], angles.size, axis=0)
    poses[:, :3, :3] = DOWN @ Rotation.from_rotvec(angles[:, None] * unit).as_matrix()
    step = float(np.max(np.abs(np.diff(angles)))) / 0.1
    t = np.arange(angles.size) * step
    cmd = RotationCommand("out_of_plane" if axis == "x" else "in_plane", axis, lo, hi, 0.1,
                          5.0, back_and_forth)
    return RotationRecord(cmd, t, poses, t.copy(), np.zeros((angles.size, 6)))


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("back_and_forth", [False, True])
def test_relative_reads_touch_and_estimate_from_the_truth(axis, back_and_forth):
    """Truth 2 deg from the commanded pose: the touch is -2 deg from it, and an estimate
    placed on the truth (its angle from the record's first pose) is 0."""
    theta = 2.0 * DEG
    unit = np.eye(3)["xy".index(axis)]
    truth = -(DOWN @ Rotation.from_rotvec(theta * unit).as_matrix())[:, 2]
    rec = _record(axis, -6 * DEG, 6 * DEG, back_and_forth)
    first = 0.0 if back_and_forth else -6 * DEG  # where the record starts
    touch, est = tt.relative(rec, SimpleNamespace(angle=theta - first), truth)
    assert touch == pytest.approx(-theta, abs=1e-9)
    assert est == pytest.approx(0.0, abs=1e-9)


def test_extrapolation_recovers_the_truth_when_both_touches_keep_the_same_share():
    k = 0.4
    a0, a1 = 3.0 * DEG, 1.2 * DEG
    assert tt.extrapolate(a0, k * a0, a1, k * a1) == pytest.approx(0.0, abs=1e-12)


def test_extrapolation_leaves_touches_too_close_together_alone():
    """Below MIN_SPREAD the difference of the crossings is their noise: c1 is kept."""
    a0, a1 = 0.5 * DEG, 0.1 * DEG
    assert tt.extrapolate(a0, 0.3 * DEG, a1, 0.05 * DEG) == 0.05 * DEG
