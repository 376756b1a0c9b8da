"""The simulator's truth at the final contact: centre of pressure, its normal, the radii."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usacq.geometry import angle_between
from usacq.sim.effects import SimEffects
from usacq.sim.trials import final_contact
from usacq.sim.world import SimWorld

IDEAL = SimEffects.ideal()


def _pressed(scene: str, **kw: float) -> SimWorld:
    w = SimWorld.create(scene, "linear", seed=0, effects=IDEAL, **kw)
    w.robot.enter_force_mode(5.0)
    w.robot.wait(1.0)
    return w


def test_on_a_plane_the_pressure_is_centred_and_its_normal_is_the_truth():
    w = _pressed("phantom_10")
    fc = final_contact(w)
    assert np.allclose(fc["cop_tcp_mm"], 0.0, atol=0.05)
    assert fc["skin_radius_mm"] == [None, None]
    assert math.degrees(angle_between(fc["normal_at_cop_base"], w.true_normal_base())) < 0.01


def test_a_tilted_face_moves_the_pressure_towards_the_deeper_edge():
    """Tilted about x_tcp, the face presses deeper on one side of y: the centre of pressure
    moves there, and the moment sign matches M3 (y_c = M_x / F_z)."""
    w = _pressed("phantom_0", tilt_out=math.radians(3))
    fc = final_contact(w)
    wrench = w.true_contact_wrench()
    assert fc["cop_tcp_mm"][1] == pytest.approx(wrench[3] / wrench[2] * 1e3)
    assert abs(fc["cop_tcp_mm"][1]) > 0.1
    assert abs(fc["cop_tcp_mm"][0]) < 0.05


def test_on_the_forearm_one_radius_is_the_limbs_and_the_other_is_flat():
    w = _pressed("forearm")
    r_x, r_y = final_contact(w)["skin_radius_mm"]
    curved = [r for r in (r_x, r_y) if r is not None and r < 200]
    assert len(curved) == 1 and 25 < curved[0] < 80


def test_without_contact_there_is_nothing_to_report():
    w = SimWorld.create("phantom_0", "linear", seed=0, effects=IDEAL)
    w.robot.move_linear(np.array([0.0, 0.0, -0.02]), 0.05)
    assert final_contact(w) == {}
