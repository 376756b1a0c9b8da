"""Distributed contact against analytic cases: plane tan law, cylinder, symmetry, friction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from usacq.rig import ProbeGeometry
from usacq.sim.contact import (
    ContactModel,
    ContactParams,
    pressure_law,
    sample_probe_face,
)
from usacq.sim.scenes import LimbSurface, PlaneSurface, SurfaceGrid, TissueLayer, TissueProperties

DOWN = np.diag([1.0, -1.0, -1.0])  # tcp2base rotation of a probe pointing straight down


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose(rot: np.ndarray, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def _plane_grid(modulus=150e3, gamma=1.0, tilt=0.0):
    tissue = TissueProperties(
        (TissueLayer("gel", math.inf, modulus),), stiffening=gamma, max_depth=0.05
    )
    plane = PlaneSurface(0.0, tilt, (0.3, 0.3, 0.05))
    return SurfaceGrid.from_surface(plane, tissue, (-0.06, 0.06), (-0.06, 0.06), 1e-3)


@pytest.mark.parametrize("probe", ["linear", "convex"])
@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("deg", [-15.0, -4.0, 3.0, 10.0, 20.0])
def test_frictionless_plane_obeys_tan_law(probe, axis, deg):
    """Frictionless springs along N: lateral force = |F_z| tan(theta), eq. (11) with F_a = F_c."""
    grid = _plane_grid(modulus=2e6)  # stiff
    cm = ContactModel(
        sample_probe_face(ProbeGeometry.by_name(probe)), grid, ContactParams(stiffening=1.0)
    )
    th = math.radians(deg)
    rot = DOWN @ _rot(axis, th)
    r = cm.evaluate(_pose(rot, 0.0015 * rot[:, 2]))
    fz = -r.force[2]
    lateral = -r.force[1] if axis == "x" else r.force[0]
    assert fz > 1.0
    assert lateral / fz == pytest.approx(math.tan(th), rel=1e-6, abs=1e-12)
    # the force is along the plane normal in the base frame
    f_base = rot @ r.force
    assert np.allclose(f_base / np.linalg.norm(f_base), [0, 0, 1], atol=1e-9)


def test_tilted_plane_reaction_is_along_its_normal():
    tilt = math.radians(10)
    grid = _plane_grid(tilt=tilt)
    n = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    cm = ContactModel(sample_probe_face(ProbeGeometry.linear_l14_5()), grid, ContactParams())
    rot = DOWN @ _rot("y", math.radians(4)) @ _rot("x", math.radians(-6))
    r = cm.evaluate(_pose(rot, -0.002 * rot[:, 2] + [0, 0, 0.0]))
    r = cm.evaluate(_pose(rot, 0.002 * rot[:, 2]))
    f = rot @ r.force
    assert np.allclose(f / np.linalg.norm(f), n, atol=1e-9)


@pytest.mark.parametrize("probe", ["linear", "convex"])
def test_symmetric_contact_has_no_lateral_force_or_moment(probe):
    grid = _plane_grid()
    cm = ContactModel(sample_probe_face(ProbeGeometry.by_name(probe)), grid, ContactParams())
    r = cm.evaluate(_pose(DOWN, [0, 0, -0.003]))
    assert r.normal_force > 1.0
    assert np.all(np.abs(r.force[:2]) < 1e-10 * r.normal_force)
    assert np.all(np.abs(r.torque) < 1e-12)


def _cylinder(radius=0.04, modulus=1e5):
    tissue = TissueProperties(
        (TissueLayer("m", math.inf, modulus),), stiffening=0.0, max_depth=0.03
    )
    surf = LimbSurface(radius, radius, 0.0, 0.4)
    grid = SurfaceGrid.from_surface(surf, tissue, (-0.05, 0.05), (-0.03, 0.03), 2.5e-4)
    return surf, grid, tissue


FLAT = ProbeGeometry("flat", "linear", 0.05, 0.013, math.inf, 0.0, 0.2)  # sharp edges: analytic


def test_symmetric_on_cylinder_top():
    _, grid, _ = _cylinder()
    cm = ContactModel(sample_probe_face(FLAT, spacing=5e-4), grid, ContactParams())
    r = cm.evaluate(_pose(DOWN, [0, 0, 0.04 - 0.002]))
    assert r.normal_force > 0.5
    assert abs(r.force[1]) < 1e-9 * r.normal_force and abs(r.force[0]) < 1e-9 * r.normal_force


@pytest.mark.parametrize("deg", [2.0, 5.0, 8.0])
def test_cylinder_lateral_force_matches_quadrature(deg):
    """Flat probe along the axis of a soft cylinder, tilted about that axis.

    Reference: the same elastic foundation integrated across the face width with
    scipy quad, radial penetration and radial force (independent of the grid, the
    face sampling and the height-field approximation)."""
    radius, modulus, depth = 0.04, 1e5, 0.03
    _, grid, _ = _cylinder(radius, modulus)
    cm = ContactModel(sample_probe_face(FLAT, spacing=2.5e-4), grid, ContactParams(stiffening=0.0))
    th = math.radians(deg)
    rot = DOWN @ _rot("x", th)
    tcp = np.array([0.0, 0.0, radius - 0.0025])
    for _ in range(3):  # converge the feet of the normals (fixed point)
        r = cm.evaluate(_pose(rot, tcp))
    y_t, z_t = rot[:, 1], rot[:, 2]  # face direction across, probe axis (scene = base here)
    k0 = modulus / depth

    def element(u: float, comp: int) -> float:
        q = tcp + u * y_t
        rr = math.hypot(q[1], q[2])
        d = radius - rr
        if d <= 0:
            return 0.0
        n = np.array([0.0, q[1] / rr, q[2] / rr])
        area = FLAT.face_length * abs(float(-z_t @ n))
        f = k0 * d / (1 - d / depth) * area * n  # pressure_law with gamma = 0
        return float(f @ [y_t, z_t][comp])

    w = FLAT.face_width / 2
    f_lat = quad(element, -w, w, args=(0,), epsabs=1e-12, limit=200)[0]
    f_ax = quad(element, -w, w, args=(1,), epsabs=1e-12, limit=200)[0]
    assert r.force[2] == pytest.approx(f_ax, rel=2e-3)
    assert r.force[1] == pytest.approx(f_lat, rel=1e-2)
    # and the curvature shrinks the effective F_a below F_c (small-angle closed form:
    # F_lat / F_z ~ tan(theta) (1 - w^2 / (12 R d_mean)))
    d_mean = -f_ax / (k0 * FLAT.face_length * FLAT.face_width)  # ~ mean penetration
    ratio = -r.force[1] / -r.force[2]
    closed = math.tan(th) * (1 - FLAT.face_width**2 / (12 * radius * d_mean))
    assert ratio < math.tan(th)
    assert ratio == pytest.approx(closed, rel=0.1)  # first-order formula, linear foundation


def test_convex_probe_on_plane_acts_at_the_tangent_point():
    """The arc touches where its normal is parallel to N: the moment arm is known."""
    grid = _plane_grid(modulus=2e7)
    probe = ProbeGeometry.convex_c5_2()
    cm = ContactModel(sample_probe_face(probe, spacing=2.5e-4), grid, ContactParams())
    th = math.radians(8)
    rot = DOWN @ _rot("y", th)
    # tangent point of the arc: angle -theta along the arc from the apex
    c = np.array([probe.face_radius * math.sin(-th), 0.0, -probe.face_radius * (1 - math.cos(th))])
    # place it 0.2 mm into the plane z = 0
    pos = -(rot @ c) + [0, 0, -0.0002]
    r = cm.evaluate(_pose(rot, pos))
    expect = np.cross(c, r.force)
    assert r.force[0] / -r.force[2] == pytest.approx(math.tan(th), rel=1e-6)
    assert r.torque[1] == pytest.approx(expect[1], rel=0.02)


def test_rotation_hysteresis_only_with_friction():
    grid = _plane_grid()
    face = sample_probe_face(ProbeGeometry.linear_l14_5())
    angles = np.radians(np.r_[np.linspace(-8, 8, 33), np.linspace(8, -8, 33)])

    def sweep(params: ContactParams) -> np.ndarray:
        cm = ContactModel(face, grid, params)
        out = []
        for a in angles:
            rot = DOWN @ _rot("x", a)
            r = cm.evaluate(_pose(rot, 0.0025 * rot[:, 2]), dt=0.01)
            out.append(r.force[1] / -r.force[2])
        return np.array(out)

    free = sweep(ContactParams())
    fric = sweep(ContactParams(friction=0.1, shear_stiffness=0.5))
    fwd, bwd = slice(8, 25), slice(41, 58)  # the same angles, both directions
    assert np.max(np.abs(free[fwd] - free[bwd][::-1])) < 1e-12
    gap = fric[fwd] - fric[bwd][::-1]
    assert np.all(np.abs(gap) > 5e-3)
    assert np.all(np.sign(gap) == np.sign(gap[0]))


def test_stick_reduces_the_effective_fa():
    """Pressing a tilted probe in under stick: shear springs tilt the reaction towards the axis."""
    grid = _plane_grid()
    face = sample_probe_face(ProbeGeometry.linear_l14_5())
    th = math.radians(10)
    rot = DOWN @ _rot("x", th)

    def press(params: ContactParams) -> float:
        cm = ContactModel(face, grid, params)
        r = None
        for s in np.linspace(0.0005, 0.003, 11):
            r = cm.evaluate(_pose(rot, s * rot[:, 2]), dt=0.01)
        assert r is not None
        return float(-r.force[1] / -r.force[2])

    assert press(ContactParams()) == pytest.approx(math.tan(th), rel=1e-9)
    stick = press(ContactParams(friction=math.inf, shear_stiffness=0.5))
    assert stick < 0.9 * math.tan(th)
    slippy = press(ContactParams(friction=0.01, shear_stiffness=0.5))
    assert stick < slippy < math.tan(th) * 1.0001


def test_pressure_law_stiffens_with_penetration_and_near_bone():
    d = np.linspace(1e-4, 0.03, 300)
    p, k = pressure_law(d, np.full_like(d, 0.03), np.full_like(d, 1e6), 1.0)
    assert np.all(np.diff(p) > 0) and np.all(np.diff(k) >= 0)  # linear above the strain cap
    assert np.allclose(k[:-1], np.diff(p) / np.diff(d), rtol=2e-2)  # slope is the derivative
    assert p[0] == pytest.approx(1e6 * d[0], rel=1e-2)  # small strain: k0 d
    shallow, _ = pressure_law(np.array([0.002]), np.array([0.01]), np.array([1e6]), 1.0)
    deep, _ = pressure_law(np.array([0.002]), np.array([0.04]), np.array([1e6]), 1.0)
    assert shallow[0] > deep[0]
    assert np.all(
        np.isfinite(pressure_law(np.array([0.05]), np.array([0.01]), np.array([1e6]), 1.0))
    )


def test_damping_opposes_the_rate():
    grid = _plane_grid()
    cm = ContactModel(
        sample_probe_face(ProbeGeometry.linear_l14_5()), grid, ContactParams(damping=0.05)
    )
    cm.evaluate(_pose(DOWN, [0, 0, -0.002]), dt=0.01)
    still = cm.evaluate(_pose(DOWN, [0, 0, -0.002]), dt=0.01, commit=False).normal_force
    pressing = cm.evaluate(_pose(DOWN, [0, 0, -0.0021]), dt=0.01, commit=False).normal_force
    elastic = ContactModel(cm.face, grid, ContactParams()).evaluate(_pose(DOWN, [0, 0, -0.0021]))
    assert pressing > elastic.normal_force > still


def test_stiffness_z_is_the_derivative():
    grid = _plane_grid()
    cm = ContactModel(sample_probe_face(ProbeGeometry.convex_c5_2()), grid, ContactParams())
    rot = DOWN @ _rot("y", 0.1)
    a = cm.evaluate(_pose(rot, 0.003 * rot[:, 2]))
    b = cm.evaluate(_pose(rot, 0.00301 * rot[:, 2]))
    assert a.stiffness_z == pytest.approx((b.normal_force - a.normal_force) / 1e-5, rel=2e-2)


def test_face_sampling():
    lin = sample_probe_face(ProbeGeometry.linear_l14_5(), spacing=1e-3, edge_samples=8)
    assert lin.footprint_area == pytest.approx(0.05 * 0.013 - (4 - math.pi) * 0.002**2, rel=2e-3)
    assert np.allclose(np.linalg.norm(lin.normals, axis=1), 1.0)
    assert np.all(lin.points[:, 2] <= 0) and lin.points[:, 2].min() > -0.002
    cvx = sample_probe_face(ProbeGeometry.convex_c5_2(), spacing=1e-3)
    apex = np.argmin(np.abs(cvx.points[:, 0]) + np.abs(cvx.points[:, 1]))
    assert cvx.points[apex, 2] == pytest.approx(0.0, abs=1e-5)
    ends = np.abs(cvx.points[:, 0]) > 0.025
    assert np.all(cvx.points[ends, 2] < -0.005)  # the arc recedes
    with pytest.raises(ValueError, match="spacing"):
        sample_probe_face(ProbeGeometry.linear_l14_5(), spacing=0.0)
    with pytest.raises(ValueError, match="edge_samples"):
        sample_probe_face(ProbeGeometry.linear_l14_5(), edge_samples=0)


def test_params_validate():
    with pytest.raises(ValueError, match="friction"):
        ContactParams(friction=-0.1)
    with pytest.raises(ValueError, match="damping"):
        ContactParams(damping=math.inf)
    assert not ContactParams(friction=0.1).tangential
    assert ContactParams(friction=0.1, shear_stiffness=0.2).tangential


def test_no_contact_in_the_air():
    grid = _plane_grid()
    cm = ContactModel(sample_probe_face(ProbeGeometry.linear_l14_5()), grid, ContactParams())
    r = cm.evaluate(_pose(DOWN, [0, 0, 0.01]))
    assert r.elements == 0 and np.all(r.wrench == 0)


@pytest.mark.parametrize("deg", [-3.0, 2.0, 5.0])
def test_tilted_flat_face_moment_matches_the_foundation_integral(deg):
    """Hand-computed: a flat L x W face (no rounded edges) turned by theta about x_tcp on
    the plane z = 0, pushed delta in: the penetration along N is d(y) = delta + y sin(theta),
    the tissue area of a face strip L cos(theta) dy, the force p(d) L cos(theta) dy along
    n_tcp = (0, -sin, -cos); about the TCP the moment is sum y e_y x f, i.e.
    M_x = -cos(theta) L cos(theta) int p(d(y)) y dy, M_y = M_z = 0."""
    probe = ProbeGeometry("flat", "linear", 0.040, 0.012, math.inf, 0.0, 0.2)
    tissue = TissueProperties((TissueLayer("gel", math.inf, 150e3),), stiffening=1.0)
    grid = SurfaceGrid.from_surface(
        PlaneSurface(0.0, 0.0, (0.3, 0.3, 0.05)), tissue, (-0.06, 0.06), (-0.06, 0.06), 1e-3
    )
    face = sample_probe_face(probe, spacing=1e-4)
    cm = ContactModel(face, grid, ContactParams(stiffening=1.0))
    th, delta = math.radians(deg), 0.0015
    rot = DOWN @ _rot("x", th)
    r = cm.evaluate(_pose(rot, [0.0, 0.0, -delta]))
    depth = float(grid.interpolate(*grid.locate_xy(np.zeros((2, 1))))[0, 4])
    k0 = float(grid.interpolate(*grid.locate_xy(np.zeros((2, 1))))[0, 5])

    def p(y: float) -> float:
        d = max(delta + y * math.sin(th), 0.0)
        return float(pressure_law(np.array([d]), np.array([depth]), np.array([k0]), 1.0)[0][0])

    w, ln, c, s = probe.face_width / 2, probe.face_length, math.cos(th), math.sin(th)
    fn = ln * c * quad(p, -w, w)[0]
    m_x = -c * ln * c * quad(lambda y: p(y) * y, -w, w)[0]
    assert r.force == pytest.approx([0.0, -s * fn, -c * fn], rel=1e-3, abs=1e-9)
    assert r.torque[0] == pytest.approx(m_x, rel=2e-3)
    assert abs(r.torque[1]) < 1e-9 and abs(r.torque[2]) < 1e-9
    # Centre of pressure: where the axial force's line of action meets the face,
    # y_c = -M_x / F_z (for a force along n through (0, y_c, 0): M_x = y_c n_z |F|).
    y_c = quad(lambda y: p(y) * y, -w, w)[0] / quad(p, -w, w)[0]
    assert r.torque[0] / r.force[2] == pytest.approx(y_c, rel=2e-3)
    assert y_c * deg > 0  # the pressure moves to the side that dips in
