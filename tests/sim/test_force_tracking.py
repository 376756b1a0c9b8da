"""Force tracking and normal tracking of the simulated robot (sweeps on curved anatomy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usacq.devices.base import DeviceError
from usacq.sim.history import StateHistory as H
from usacq.sim.world import SimWorld


def _sweep(world: SimWorld, displacement_tcp: list[float], speed: float = 0.005) -> np.ndarray:
    """Rows of the ground truth during one linear motion, every 0.1 s."""
    hist = world.history
    cursor = hist.register(world.now())
    t0 = world.now()
    try:
        world.robot.move_linear(np.array(displacement_tcp), speed)
    finally:
        times = np.asarray(hist.times)
        steps = np.flatnonzero(times >= t0)[::20] + hist.first_step
        rows = hist.rows(steps).copy()
        hist.release(cursor, math.inf)
    return rows


def _force(rows: np.ndarray) -> np.ndarray:
    return -rows[:, H.WRENCH][:, 2]


def _normal_error_deg(world: SimWorld, rows: np.ndarray) -> np.ndarray:
    out = []
    for row in rows:
        n = world.scene.closest_point(row[H.POSITION], row[H.TIME], world.environment.breathing)[1]
        z = row[H.ROTATION].reshape(3, 3)[:, 2]
        out.append(math.degrees(math.acos(min(1.0, float(-z @ n)))))
    return np.asarray(out)


def test_spring_loses_the_force_on_an_inclined_path_and_tracking_holds_it() -> None:
    # 15 deg in-plane tilt: a 30 mm sweep along x_tcp climbs 8 mm out of the surface.
    forces = {}
    for control in ("spring", "tracking"):
        world = SimWorld.create("phantom_0", "linear", seed=0, tilt_in=math.radians(15.0))
        if control == "spring":
            world.robot.enter_force_mode(5.0)
        else:
            world.robot.enter_force_tracking(5.0)
        assert world.robot.force_control == control
        forces[control] = _force(_sweep(world, [0.03, 0.0, 0.0]))
    assert np.max(np.abs(forces["spring"] - 5.0)) > 2.0  # eq. 15's spring: 500 N/m x 8 mm
    assert np.max(np.abs(forces["tracking"] - 5.0)) < 0.3
    assert np.min(forces["tracking"]) > 4.7


def test_tracking_stops_the_robot_when_the_surface_is_lost() -> None:
    world = SimWorld.create("phantom_0", "linear", seed=0)
    world.robot.enter_force_tracking(5.0)
    with pytest.raises(DeviceError, match="surface lost"):
        world.robot.move_linear(np.array([0.0, 0.08, 0.0]), 0.01)  # off the block's edge
    assert world.robot.force_control == "position"
    assert world.robot.last_contact.normal_force < 0.05


def test_normal_tracking_follows_a_curved_surface() -> None:
    err = {}
    for normal in (False, True):
        world = SimWorld.create("lower_back", "linear", seed=0)
        world.robot.enter_force_tracking(5.0, normal_tracking=normal)
        rows = _sweep(world, [0.0, 0.04, 0.0])
        err[normal] = _normal_error_deg(world, rows)
        assert np.all(np.abs(_force(rows[5:]) - 5.0) < 0.5)
    # across the back the normal turns by ~13 deg; tracking keeps within a few degrees
    assert np.max(err[False]) > 10.0
    assert np.max(err[True]) < 0.5 * np.max(err[False])
    assert np.mean(err[True]) < 2.5


def test_normal_tracking_keeps_a_requested_tilt() -> None:
    # start 8 deg off the normal: normal tracking holds that angle, it does not undo it
    world = SimWorld.create("phantom_5", "linear", seed=0, tilt_out=math.radians(8.0))
    world.robot.enter_force_tracking(5.0, normal_tracking=True)
    rows = _sweep(world, [0.0, 0.03, 0.0])
    assert np.all(np.abs(_normal_error_deg(world, rows) - 8.0) < 0.5)
    assert np.all(np.abs(_force(rows[5:]) - 5.0) < 0.5)


def test_normal_tracking_needs_force_tracking_and_a_bool() -> None:
    world = SimWorld.create("phantom_0", "linear", seed=0)
    with pytest.raises(ValueError, match="normal_tracking"):
        world.robot.enter_force_tracking(5.0, normal_tracking=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="force"):
        world.robot.enter_force_tracking(30.0)
    world.robot.enter_force_tracking(5.0, normal_tracking=True)
    world.robot.enter_force_mode(5.0)
    assert world.robot.force_control == "spring" and not world.robot.normal_tracking
