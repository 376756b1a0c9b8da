"""Simulated robot: report rates, force control (eq. 15), fan rotations about the TCP,
acceleration limits, safety, reachability, the Robot protocol."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from usacq.devices.base import DeviceError, Robot
from usacq.sim.effects import SimEffects
from usacq.sim.kinematics import IIWA7_JOINT_LIMITS
from usacq.sim.robot import RobotConfig
from usacq.sim.world import SimWorld

IDEAL = SimEffects.ideal()


@pytest.fixture
def world() -> SimWorld:
    return SimWorld.create(
        "phantom_5", "linear", seed=0, tilt_in=math.radians(3), tilt_out=math.radians(-6)
    )


def test_implements_the_protocol(world):
    assert isinstance(world.robot, Robot)


def test_pose_reports_at_100_hz_and_sensor_at_83_hz(world):
    r = world.robot
    r.drain_poses()
    world.sensor.drain()
    r.wait(2.0)
    p = r.drain_poses()
    assert len(p) == 200
    assert np.allclose(np.diff(p.times), 0.01)
    assert p.times[-1] == pytest.approx(r.now())
    w = world.sensor.drain()
    assert abs(len(w) - 166) <= 1
    assert 1 / np.mean(np.diff(w.times)) == pytest.approx(83.0, rel=1e-3)


def test_pose_noise_is_small(world):
    r = world.robot
    r.wait(1.0)
    p = r.drain_poses()
    truth = r.true_pose()
    dev = p.tcp2base[:, :3, 3] - truth[:3, 3]
    assert 2e-5 < np.std(dev) < 1e-4  # ~0.05 mm
    ang = np.degrees(
        np.arccos(
            np.clip(
                (
                    np.trace(
                        np.einsum("nji,jk->nik", p.tcp2base[:, :3, :3], truth[:3, :3]),
                        axis1=1,
                        axis2=2,
                    )
                    - 1
                )
                / 2,
                -1,
                1,
            )
        )
    )
    assert np.median(ang) < 0.05  # ~0.01 deg per axis
    assert np.allclose(r.current_pose(), p.tcp2base[-1])


@pytest.mark.parametrize("effects", [IDEAL, SimEffects()], ids=["ideal", "default"])
def test_force_control_settles_at_the_setpoint(effects):
    w = SimWorld.create("phantom_5", "linear", seed=1, effects=effects, tilt_out=math.radians(-5))
    r = w.robot
    assert w.robot.last_contact.elements == 0  # starts in the air
    r.enter_force_mode(5.0)
    assert r.in_force_mode
    assert r.last_contact.normal_force == pytest.approx(5.0, abs=0.06)
    t0 = r.now()
    r.wait(1.0)
    h = w.history
    f = -h.wrenches[h.times > t0, 2]
    assert np.mean(f) == pytest.approx(5.0, abs=0.05)
    assert np.std(f) < 0.05
    # indentation of a few mm (gel wax, 150 kPa over 50 mm)
    assert 1e-3 < r.last_contact.max_penetration < 5e-3


def test_rotation_about_the_tcp_keeps_the_contact_point(world):
    r = world.robot
    r.enter_force_mode(5.0)
    n = world.true_normal_base()
    p0 = r.true_pose()[:3, 3]
    t0 = r.now()
    r.rotate("x", math.radians(12), 0.05)
    r.rotate("y", math.radians(-8), 0.05)
    h = world.history
    pos = h.positions[h.times >= t0]
    lateral = (pos - p0) - np.outer((pos - p0) @ n, n)
    assert np.max(np.linalg.norm(lateral, axis=1)) < 1e-3
    assert r.last_contact.normal_force == pytest.approx(5.0, abs=1.0)
    off = world.true_offsets()
    assert math.degrees(off.tilt_out) == pytest.approx(6.0, abs=0.05)
    assert math.degrees(off.tilt_in) == pytest.approx(-5.0, abs=0.05)


def test_position_mode_rotation_is_exact_about_the_tcp():
    w = SimWorld.create("phantom_5", "linear", seed=0, effects=IDEAL)
    r = w.robot
    p0 = r.true_pose()[:3, 3]
    r.rotate("z", math.radians(30), 0.2)
    assert np.allclose(r.true_pose()[:3, 3], p0, atol=1e-12)
    rot = w.true_offsets()
    assert rot.total == pytest.approx(0.0, abs=1e-9)


def test_rotation_starts_and_stops_with_limited_acceleration():
    w = SimWorld.create(
        "phantom_5", "linear", seed=0, effects=dataclasses.replace(IDEAL, servo_bandwidth=6.0)
    )
    r = w.robot
    cfg = r.config
    r.drain_poses()
    r.rotate("x", math.radians(4), 0.025)
    p = r.drain_poses()
    z0 = p.tcp2base[0, :3, 2]
    ang = np.arccos(np.clip(p.tcp2base[:, :3, 2] @ z0, -1, 1))
    t = p.times - p.times[0]
    early = t <= 0.3
    # a step in speed would give 0.025 t; the ramp gives about alpha t^2 / 2
    assert np.all(ang[early] <= 0.5 * cfg.angular_acceleration * t[early] ** 2 + 2e-4)
    speed = np.diff(ang) / np.diff(t)
    assert np.max(speed) == pytest.approx(0.025, rel=0.05)
    assert ang[-1] == pytest.approx(math.radians(4), abs=2e-4)


def test_force_limit_stops_the_robot(world):
    r = world.robot
    r.enter_force_mode(5.0)
    r.exit_force_mode()
    with pytest.raises(DeviceError, match="force limit: contact force .* exceeds 25.0 N"):
        r.move_linear(np.array([0.0, 0.0, 0.03]), 0.01)  # position control into the phantom
    assert not r.in_force_mode
    held = r.true_pose()
    r.wait(0.1)
    assert np.allclose(r.true_pose(), held)


def test_unreachable_target_raises_naming_it(world):
    r = world.robot
    target = r.true_pose()
    target[:3, 3] = [1.5, 0.0, 0.2]
    with pytest.raises(
        DeviceError, match=r"tcp2base position \[1500.0, 0.0, 200.0\] mm.*unreachable"
    ):
        r.move_to(target, speed=0.1)
    assert r.now() == 0.0  # checked before moving


def test_no_contact_raises():
    w = SimWorld.create(
        "phantom_5", "linear", seed=0, effects=IDEAL, robot_config=RobotConfig(approach_travel=0.01)
    )
    w.robot.move_linear(np.array([0.0, 0.0, -0.02]), 0.1)  # 20 mm up
    with pytest.raises(DeviceError, match="no contact within 10 mm"):
        w.robot.enter_force_mode(5.0)
    assert not w.robot.in_force_mode


def test_move_linear_and_move_to(world):
    r = world.robot
    start = r.true_pose()
    r.move_linear(np.array([0.01, -0.005, -0.01]), 0.05)
    end = r.true_pose()
    assert np.allclose(end[:3, :3], start[:3, :3], atol=1e-12)
    assert np.allclose(end[:3, 3] - start[:3, 3], start[:3, :3] @ [0.01, -0.005, -0.01], atol=1e-9)
    r.move_to(start, speed=0.05)
    assert np.allclose(r.true_pose(), start, atol=1e-9)
    assert np.all(np.abs(r.joint_positions) <= IIWA7_JOINT_LIMITS)


def test_wait_stop_and_validation(world):
    r = world.robot
    r.wait(0.5)
    assert r.now() == pytest.approx(0.5)
    r.enter_force_mode(4.0, stiffness=0.0)
    r.stop()
    assert not r.in_force_mode
    with pytest.raises(ValueError, match="axis"):
        r.rotate("w", 0.1, 0.02)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="angular_velocity"):
        r.rotate("x", 0.1, 0.0)
    with pytest.raises(ValueError, match="speed"):
        r.move_linear(np.zeros(3), 5.0)
    with pytest.raises(ValueError, match="force"):
        r.enter_force_mode(30.0)
    with pytest.raises(ValueError, match="duration"):
        r.wait(-1.0)
    with pytest.raises(ValueError, match="servo_rate / pose_rate"):
        RobotConfig(servo_rate=250.0, pose_rate=100.0)


@pytest.mark.parametrize("stiffness", [0.0, 500.0])
def test_spring_of_eq15_acts_after_settling(stiffness):
    """Push the commanded path 2 mm deeper: with K = 0 the force returns to F_d; with K the
    equilibrium of eq. (15) is F = F_d + K k_t dz / (k_t + K) (k_t: tissue stiffness)."""
    w = SimWorld.create("lower_back", "linear", seed=0, effects=SimEffects.ideal())
    r = w.robot
    r.enter_force_mode(5.0, stiffness=stiffness)
    r.move_linear(np.array([0.0, 0.0, 0.002]), 0.005)  # 2 mm deeper along z_tcp
    r.wait(2.0)
    kt = r.last_contact.stiffness_z
    expect = 5.0 + stiffness * kt * 0.002 / (kt + stiffness)
    assert r.last_contact.normal_force == pytest.approx(expect, abs=0.05 + 0.1 * (expect - 5.0))


def test_zero_motions_take_no_time(world):
    r = world.robot
    r.rotate("y", 0.0, 0.02)
    r.move_linear(np.zeros(3), 0.01)
    r.move_to(r.true_pose(), 0.01)
    assert r.now() == 0.0


def test_pose_reports_do_not_depend_on_drain_pattern():
    def reports(chunks: int):
        w = SimWorld.create("phantom_0", "linear", seed=9)
        out = []
        for _ in range(chunks):
            w.robot.wait(1.2 / chunks)  # whole servo periods
            out.append(w.robot.drain_poses())
        return out

    from usacq.devices.base import PoseBatch

    a = PoseBatch.concatenate(reports(1))
    b = PoseBatch.concatenate(reports(8))
    assert np.array_equal(a.times, b.times) and np.array_equal(a.tcp2base, b.tcp2base)
