"""Baselines: reaction-force normal (Table II) and minimum lateral force (ref. [25])."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from normal_align.baselines import (
    estimate_rotation_min_force,
    estimate_rotation_reaction_force,
    reaction_force_normal,
)


def test_reaction_force_normal_of_forces_along_a_known_direction():
    rng = np.random.default_rng(0)
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    rots = Rotation.random(50, random_state=1).as_matrix()
    poses = np.repeat(np.eye(4)[None], 50, axis=0)
    poses[:, :3, :3] = rots
    f_base = 5.0 * n + rng.normal(0.0, 0.01, (50, 3))
    f_tcp = np.einsum("nji,nj->ni", rots, f_base)
    normal, mag, std = reaction_force_normal(f_tcp, poses)
    assert np.degrees(np.arccos(np.clip(normal @ n, -1, 1))) < 0.1
    assert mag == pytest.approx(5.0, abs=0.01)
    assert 0 < std < math.radians(0.1)


def test_reaction_force_method_on_frictionless_contact(
    make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error
):
    # Frictionless: the reaction force is along N, so one window at the start pose
    # gives the whole normal (both components), not just N_o.
    s = make_rotation("out_of_plane", -15.0, 10.0, other_deg=-10.0, seed=0)
    est = estimate_rotation_reaction_force(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert est.method == "reaction_force" and est.kind == "out_of_plane"
    assert angle_error(est.normal_base, s.normal) < 0.5
    assert est.angle == pytest.approx(s.angle_true, abs=math.radians(0.5))
    assert est.quality.verdict == "ok" and math.isnan(est.quality.r_squared)
    # F_n = F_c / cos(angle between probe and normal), cos = cos(15 deg) cos(10 deg).
    f_n = 5.0 / (math.cos(math.radians(15.0)) * math.cos(math.radians(10.0)))
    assert est.details["mean_force_N"] == pytest.approx(f_n, rel=0.01)
    # The estimate pose turns about the TCP: the contact point stays.
    np.testing.assert_allclose(est.tcp2base[:3, 3], s.record.tcp2base[0, :3, 3], atol=1e-12)
    assert est.t_f < s.record.pose_time[0] + 1.0


def test_reaction_force_without_contact_asks_for_a_repeat(
    make_rotation, true_load, sensor2tcp, clock_offset
):
    s = make_rotation(force=0.0, noise=0.01)
    est = estimate_rotation_reaction_force(s.record, true_load, sensor2tcp, clock_offset)
    assert est.quality.verdict == "repeat"
    assert "no contact" in est.quality.reasons[0]


def test_min_force_finds_the_crossing(
    make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error
):
    for kind, lo, hi in (("out_of_plane", -15.0, 10.0), ("in_plane", -13.0, 8.0)):
        s = make_rotation(kind, lo, hi, other_deg=5.0, seed=2)
        est = estimate_rotation_min_force(s.record, lstsq_load, sensor2tcp, clock_offset)
        assert est.method == "min_force" and est.kind == kind
        assert angle_error(est.normal_base, s.target_normal) < 0.5
        assert est.quality.verdict == "ok"
        assert 0 < est.quality.zero_crossing_std < math.radians(1.0)
        assert est.details["min_abs_lateral_N"] < 0.05


def test_min_force_outside_the_sweep_asks_for_a_repeat(
    make_rotation, true_load, sensor2tcp, clock_offset
):
    s = make_rotation("out_of_plane", 4.0, 15.0)
    est = estimate_rotation_min_force(s.record, true_load, sensor2tcp, clock_offset)
    assert est.quality.verdict == "repeat"
    assert any("does not change sign" in r for r in est.quality.reasons)


def test_validation(make_rotation, make_free_air, true_load, sensor2tcp, clock_offset):
    s = make_rotation()
    with pytest.raises(ValueError, match="window: expected a finite duration > 0 s"):
        estimate_rotation_reaction_force(s.record, true_load, sensor2tcp, clock_offset, window=0.0)
    with pytest.raises(ValueError, match="local_fit_window"):
        estimate_rotation_min_force(
            s.record, true_load, sensor2tcp, clock_offset, local_fit_window=-1.0
        )
    with pytest.raises(ValueError, match="got 'free_air'"):
        estimate_rotation_min_force(make_free_air()[0], true_load, sensor2tcp, clock_offset)
    with pytest.raises(ValueError, match=r"forces_tcp: expected shape \(n, 3\)"):
        reaction_force_normal(np.zeros((4, 2)), np.repeat(np.eye(4)[None], 4, axis=0))
    with pytest.raises(ValueError, match=r"tcp2base: expected shape \(4, 4, 4\)"):
        reaction_force_normal(np.ones((4, 3)), np.eye(4))
    with pytest.raises(ValueError, match="mean reaction force is zero"):
        reaction_force_normal(np.zeros((4, 3)), np.repeat(np.eye(4)[None], 4, axis=0))
