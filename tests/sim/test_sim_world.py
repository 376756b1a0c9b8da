"""The world: placement, determinism, the whole chain against eq. (11), breathing, effects."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, angle_between
from usacq.sim.effects import SimEffects, rng_streams
from usacq.sim.world import SimWorld, aligned_rotation, tilt_offsets

IDEAL = SimEffects.ideal()


@pytest.mark.parametrize("scene", ["phantom_15", "forearm", "lower_back"])
@pytest.mark.parametrize("probe", ["linear", "convex"])
def test_create_places_the_probe_at_the_requested_offsets(scene, probe):
    w = SimWorld.create(scene, probe, seed=0, tilt_in=math.radians(-7), tilt_out=math.radians(4))
    n0 = w.scene.true_normal(w.contact_point_base)
    off = tilt_offsets(w.robot.true_pose()[:3, :3], n0)
    assert off.tilt_in == pytest.approx(math.radians(-7), abs=1e-9)
    assert off.tilt_out == pytest.approx(math.radians(4), abs=1e-9)
    assert w.robot.last_contact.elements == 0  # in the air, just above the skin
    # the ground truth is the normal at the skin point closest to the TCP (the pivot);
    # hovering a few mm above a curved skin on a tilted axis, that is close to n0
    assert math.degrees(angle_between(w.true_normal_base(), n0)) < 1.5
    # the probe axis passes through the suggested contact point
    tcp = w.robot.true_pose()
    rel = w.contact_point_base - tcp[:3, 3]
    assert np.linalg.norm(rel - (rel @ tcp[:3, 2]) * tcp[:3, 2]) < 1e-9
    assert 0 < rel @ tcp[:3, 2] < 0.02
    json.dumps(w.describe())


def test_aligned_rotation_and_offsets_invert():
    n = np.array([0.1, -0.2, 0.97])
    r = aligned_rotation(n, [1, 0, 0], 0.12, -0.07)
    o = tilt_offsets(r, n)
    assert (o.tilt_in, o.tilt_out) == pytest.approx((0.12, -0.07), abs=1e-12)
    # undo out-of-plane (about x_tcp), then in-plane (about y_tcp): aligned
    r2 = r @ np.array(
        [[1, 0, 0], [0, math.cos(0.07), -math.sin(0.07)], [0, math.sin(0.07), math.cos(0.07)]]
    )
    assert tilt_offsets(r2, n).tilt_out == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="parallel"):
        aligned_rotation([0, 0, 1], [0, 0, 2])


def _run(seed: int, effects: SimEffects | None = None):
    w = SimWorld.create(
        "phantom_5", "convex", seed=seed, effects=effects, tilt_out=math.radians(-4)
    )
    w.robot.enter_force_mode(5.0)
    w.robot.rotate("x", math.radians(3), 0.05)
    return w.robot.drain_poses(), w.sensor.drain()


def test_deterministic_under_a_seed():
    p1, f1 = _run(3)
    p2, f2 = _run(3)
    assert np.array_equal(p1.tcp2base, p2.tcp2base) and np.array_equal(p1.times, p2.times)
    assert np.array_equal(f1.wrench, f2.wrench) and np.array_equal(f1.times, f2.times)
    p3, f3 = _run(4)
    assert not np.array_equal(f1.wrench, f3.wrench)
    assert not np.array_equal(p1.tcp2base, p3.tcp2base)


def test_rng_streams_are_independent_and_validated():
    a, b = rng_streams(1), rng_streams(1)
    assert a.keys() == b.keys() and len(a) >= 5
    assert a["ft_noise"].normal() == b["ft_noise"].normal()
    assert a["pose_noise"].normal() != a["ft_noise"].normal()
    with pytest.raises(ValueError, match="seed"):
        rng_streams(-1)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_whole_chain_obeys_the_tan_law_on_a_flat_phantom(axis):
    """Ideal effects: F/T reading -> weight compensation (eq. 19) -> F_lat = F_a tan(theta),
    with F_a = F_c."""
    w = SimWorld.create(
        "phantom_10",
        "linear",
        seed=0,
        effects=IDEAL,
        tilt_in=math.radians(-6) if axis == "y" else 0.0,
        tilt_out=math.radians(-6) if axis == "x" else 0.0,
    )
    r, s = w.robot, w.sensor
    r.enter_force_mode(5.0)
    n = w.true_normal_base()
    r.drain_poses()
    s.drain()
    r.rotate(axis, math.radians(12), 0.05)
    poses, wr = r.drain_poses(), s.drain()
    t = s.sensor_to_robot_time(wr.times)
    keep = (t >= poses.times[0]) & (t <= poses.times[-1])
    idx = np.searchsorted(
        poses.times, t[keep]
    )  # reports coincide with sensor instants only roughly
    rot = w.history.interpolate(t[keep], slice(4, 13)).reshape(-1, 3, 3)
    # eq. (19): F_tcp = tcp_s R (F_m - s_b R bW)
    s2b = np.einsum("nij,jk->nik", rot, SENSOR2TCP_ROTATION_PAPER)
    weight_s = np.einsum("nji,j->ni", s2b, w.load.weight_base)
    f_tcp = (wr.wrench[keep, :3] - weight_s) @ SENSOR2TCP_ROTATION_PAPER.T
    theta = np.array(
        [getattr(tilt_offsets(R, n), "tilt_out" if axis == "x" else "tilt_in") for R in rot]
    )
    lat = -f_tcp[:, 1] if axis == "x" else f_tcp[:, 0]
    assert len(idx) > 100
    assert np.allclose(lat / -f_tcp[:, 2], np.tan(theta), atol=1e-9)
    assert np.allclose(-f_tcp[:, 2], 5.0, atol=0.05)


def test_breathing_moves_the_lower_back_and_the_probe_follows():
    def pk_pk(breathing: bool) -> float:
        eff = dataclasses.replace(SimEffects(), breathing=breathing)
        w = SimWorld.create("lower_back", "linear", seed=0, effects=eff)
        w.robot.enter_force_mode(5.0, stiffness=0.0)
        t0 = w.now()
        w.robot.wait(4.0)
        h = w.history
        z = h.positions[h.times >= t0, 2]
        return float(z.max() - z.min())

    assert pk_pk(True) > 3e-3
    assert pk_pk(False) < 2e-4


def test_effects_validate_and_ideal_is_off():
    with pytest.raises(ValueError, match="ft_noise_force"):
        SimEffects(ft_noise_force=-0.1)
    with pytest.raises(ValueError, match="breathing: expected a bool"):
        SimEffects(breathing=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="servo_bandwidth"):
        SimEffects(servo_bandwidth=0.0)
    ideal = SimEffects.ideal().as_dict()
    assert ideal["gravity"] is True and ideal["servo_bandwidth"] == math.inf
    assert all(
        v in (0.0, False) for k, v in ideal.items() if k not in ("gravity", "servo_bandwidth")
    )
    with pytest.raises(ValueError, match="tilt_in"):
        SimWorld.create("phantom_0", tilt_in=2.0)


def test_package_exports_lazily():
    import usacq.sim as sim

    assert sim.SimWorld is SimWorld
    assert set(sim.__all__) <= set(dir(sim))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        sim.Nope  # noqa: B018


def test_history_stays_bounded_in_a_long_session():
    w = SimWorld.create("phantom_0", "linear", seed=0, effects=IDEAL)
    for _ in range(20):
        w.robot.wait(1.0)
        w.robot.drain_poses()
        w.sensor.drain()
    assert len(w.history) < 3 * 200  # about one second of margin, not 20 s
    assert w.history.last_step == round(w.now() * 200)
