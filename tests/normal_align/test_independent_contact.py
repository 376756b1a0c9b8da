"""The independent distributed-contact simulator (benchmarks/independent_contact.py):
its contact solve and its resultant force and moment against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.benchmark_modules import load as load_benchmark

ic = load_benchmark("independent_contact")

DOWN = np.diag([1.0, -1.0, -1.0])
DEG = math.pi / 180


def _pose(rot, pos):
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    return t


def _rot(axis, angle):
    return Rotation.from_rotvec(angle * np.eye(3)["xy".index(axis)]).as_matrix()


def test_contact_solve_satisfies_complementarity():
    """P >= 0, no interpenetration (C P >= delta), C P = delta where it presses."""
    sim = ic.ContactSim(ic.ContactCase("limb", "linear", radius=0.04, friction=0.0))
    rot = DOWN @ _rot("x", 3 * DEG)
    sim.wrench(_pose(rot, [0.0, 0.0, -0.002]), 0.0)
    p = sim.pressure_force
    x = sim.pts @ rot.T + [0.0, 0.0, -0.002]
    delta = -sim.tissue.gap(x)[0]
    u = sim.c @ p
    assert np.all(p >= 0) and p.sum() > 1.0
    assert np.all(u >= delta - 1e-6 * np.abs(delta).max())
    pressing = p > 1e-6 * p.max()
    assert np.allclose(u[pressing], delta[pressing], atol=1e-3 * delta.max())


def test_symmetric_press_on_a_plane_has_no_lateral_force_or_moment():
    sim = ic.ContactSim(ic.ContactCase("plane", "linear", friction=0.0))
    w = sim.wrench(_pose(DOWN, [0.0, 0.0, -0.002]), 0.0)
    assert w[2] < -1.0
    assert np.allclose(w[:2], 0.0, atol=1e-12)
    assert np.allclose(w[3:], 0.0, atol=1e-6)  # a centre of pressure within 0.5 um


@pytest.mark.parametrize(("axis", "deg"), [("x", 4.0), ("y", -6.0)])
def test_frictionless_plane_reaction_is_along_its_normal(axis, deg):
    """Every point force is along the plane's normal, so the resultant is too,
    whatever the pressure distribution: |F_lat| / |F_z| = tan(theta)."""
    sim = ic.ContactSim(ic.ContactCase("plane", "linear", friction=0.0))
    rot = DOWN @ _rot(axis, deg * DEG)
    w = sim.wrench(_pose(rot, [0.0, 0.0, -0.002]), 0.0)
    lat = w[1] if axis == "x" else w[0]
    assert abs(lat) / abs(w[2]) == pytest.approx(math.tan(abs(deg) * DEG), rel=1e-9)
    # and the moment is that of the resultant through the centre of pressure on the
    # face plane: the moment about the TCP has no component along the probe axis
    assert abs(w[5]) < 1e-9


@pytest.mark.parametrize("deg", [5.0, 10.0])
def test_flat_face_on_a_stiff_limb_presses_where_the_limb_is_tangent(deg):
    """Hand-computed: a flat face tilted by theta about y_tcp on a circular limb of
    radius R lying across x_tcp touches where the face plane is tangent, the foot of
    the perpendicular from the limb's centre; the gap is even about that point, so the
    pressure is, and the centre of pressure x_c = -M_y / F_z lies there:
    x_c = (c - p) . x_tcp (up to the 2 mm sampling of the face)."""
    radius = 0.04
    case = ic.ContactCase("limb", "linear", radius=radius, azimuth=90 * DEG, friction=0.0)
    sim = ic.ContactSim(case)
    rot = DOWN @ _rot("y", deg * DEG)
    d = 1e-3
    z0 = (radius - d) / math.cos(deg * DEG) - radius  # face plane R - d from the centre
    p = np.array([0.0, 0.0, z0])
    w = sim.wrench(_pose(rot, p), 0.0)
    centre = np.array([0.0, 0.0, -radius])
    expect = (centre - p) @ rot[:, 0]
    assert -w[4] / w[2] == pytest.approx(expect, abs=0.06e-3)
    assert abs(expect) > 3e-3


def test_convex_face_on_a_plane_acts_at_the_tangent_point():
    """The arc touches where its normal is along N: at angle -theta from the apex,
    c = (R sin(-theta), 0, -R (1 - cos theta)) in {tcp}; the moment about the TCP is
    c x F (a symmetric contact patch about that point)."""
    case = ic.ContactCase("plane", "convex", friction=0.0, modulus=2e6)
    sim = ic.ContactSim(case)
    th = 8 * DEG
    rot = DOWN @ _rot("y", th)
    rf = case.probe.face_radius
    c = np.array([rf * math.sin(-th), 0.0, -rf * (1 - math.cos(th))])
    pos = -(rot @ c) + [0.0, 0.0, -0.1e-3]
    w = sim.wrench(_pose(rot, pos), 0.0)
    assert w[0] / -w[2] == pytest.approx(math.tan(th), rel=1e-9)
    assert w[4] == pytest.approx(np.cross(c, w[:3])[1], rel=0.02)


def test_friction_stores_shear_and_saturates_at_coulomb():
    """Sliding the pressed face along the plane: the tangential force opposes the
    slide and saturates at mu times the normal force; it stays when the face stops."""
    mu = 0.1
    sim = ic.ContactSim(ic.ContactCase("plane", "linear", friction=mu))
    for k in range(40):  # 2 mm slide along base x
        w = sim.wrench(_pose(DOWN, [k * 5e-5, 0.0, -0.002]), 0.01)
    f = w[:3] @ DOWN.T  # {base}
    assert f[0] == pytest.approx(-mu * f[2], rel=1e-3)
    held = sim.wrench(_pose(DOWN, [39 * 5e-5, 0.0, -0.002]), 0.01)
    assert np.allclose(held, w, rtol=1e-6)


def test_free_air_reading_is_the_weight_and_its_moment():
    """Eq. (16) for forces and moments, read back by hand (noise aside)."""
    sensor = ic._Sensor(np.random.default_rng(0), 0.0)
    rec = ic._free_air(sensor, 0.0)[0]
    r_s2t = sensor.s2t[:3, :3]
    k = 200
    pose = rec.tcp2base[np.searchsorted(rec.pose_time, rec.wrench_time[k])]
    w_tcp = pose[:3, :3].T @ [0.0, 0.0, -ic.WEIGHT]
    f = w_tcp @ r_s2t + sensor.offset[:3]
    m = np.cross(sensor.com_tcp - sensor.s2t[:3, 3], w_tcp) @ r_s2t + sensor.offset[3:]
    assert rec.wrench[k, :3] == pytest.approx(f, abs=0.15)
    assert rec.wrench[k, 3:] == pytest.approx(m, abs=0.012)


def test_sensor_is_mounted_off_the_nominal_and_couples_its_axes():
    """The mounting the log declares is nominal; the sensor reads through the true one
    (turned by ``mount_error``) and a coupling matrix within ``+-crosstalk``."""
    err = (0.8 * DEG, -0.5 * DEG, 0.3 * DEG)
    sensor = ic._Sensor(np.random.default_rng(0), 0.0, err, 0.007, seed=3)
    assert np.allclose(sensor.s2t[:3, :3], ic.SENSOR2TCP_ROTATION_PAPER)
    turned = sensor.s2t[:3, :3].T @ sensor.r_s2t_true
    assert Rotation.from_matrix(turned).as_rotvec() == pytest.approx(err, abs=1e-12)
    off = sensor.coupling - np.eye(3)[None]
    assert np.all(np.abs(off) <= 0.007) and np.abs(off).max() > 0.003
    assert np.allclose(np.diagonal(off, axis1=1, axis2=2), 0.0)
    rec = ic._free_air(sensor, 0.0)[0]
    k = 200
    pose = rec.tcp2base[np.searchsorted(rec.pose_time, rec.wrench_time[k])]
    w_tcp = pose[:3, :3].T @ [0.0, 0.0, -ic.WEIGHT]
    f = (w_tcp @ sensor.r_s2t_true) @ sensor.coupling[0].T + sensor.offset[:3]
    assert rec.wrench[k, :3] == pytest.approx(f, abs=0.15)
    # random_case draws them; the parameters drawn before them are unchanged
    case = ic.random_case("plane x linear", 0)
    assert case.crosstalk == 0.007 and max(abs(v) for v in case.mount_error) <= 1.0 * DEG


def test_a_calibrated_sensor_declares_its_mounting_and_leaves_a_small_coupling():
    """``calibrated``: the log declares the measured mounting (the true one up to
    CALIBRATION_RESIDUAL_MOUNT per axis) and the readings keep only the calibration's
    residual coupling; the noise and offsets of the seed are the uncalibrated ones."""
    err = (0.8 * DEG, -0.5 * DEG, 0.3 * DEG)
    plain = ic._Sensor(np.random.default_rng(0), 0.0, err, 0.007, seed=3)
    cal = ic._Sensor(np.random.default_rng(0), 0.0, err, 0.007, seed=3, calibrated=True)
    left = Rotation.from_matrix(cal.s2t[:3, :3].T @ cal.r_s2t_true).as_rotvec()
    assert np.all(np.abs(left) <= ic.CALIBRATION_RESIDUAL_MOUNT + 1e-12)
    assert np.abs(left).max() > 0.2 * ic.CALIBRATION_RESIDUAL_MOUNT
    off = cal.coupling - np.eye(3)[None]
    assert np.all(np.abs(off) <= ic.CALIBRATION_RESIDUAL_COUPLING)
    assert np.allclose(np.diagonal(off, axis1=1, axis2=2), 0.0)
    assert np.array_equal(cal.offset, plain.offset)
    assert np.allclose(cal.s2t[:3, 3], plain.s2t[:3, 3])
    log = ic.simulate_log(
        ic.random_case("plane x convex", 3),
        out_range=(-3 * DEG, 3 * DEG),
        in_range=(-3 * DEG, 3 * DEG),
        calibrated=True,
    )
    assert log.attributes["sensor_calibrated"] == "true"


def test_case_validation():
    with pytest.raises(ValueError, match="surface"):
        ic.ContactCase("sphere", "linear")
    with pytest.raises(ValueError, match="case_type"):
        ic.random_case("limb x phased", 0)
