"""The sensor's mounting and coupling from static poses (normal_align.sensor_calibration)."""

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from normal_align.calibration import base2sensor_rotations
from normal_align.sensor_calibration import (
    CALIBRATION_TILTS,
    SensorCalibrationError,
    StaticReading,
    calibrate_sensor,
    identify_sensor,
)
from usacq.devices.base import WrenchBatch
from usacq.devices.force_coupling import CoupledForceSensor, check_force_coupling
from usacq.rig import Rig
from usacq.sim.world import SimWorld

DEG = math.pi / 180
S2T = Rig.nominal("linear").sensor2tcp


def _poses(tilts=CALIBRATION_TILTS):
    """Probe-down, the tilts about y_tcp, then about x_tcp (spun), probe-down again."""
    down = np.eye(4)
    down[:3, :3] = np.diag([1.0, -1.0, -1.0])  # z_tcp along -z_base
    down[:3, 3] = [0.55, 0.0, 0.25]
    out = [down]
    for axis in ("y", "x"):
        for t in tilts:
            p = down.copy()
            p[:3, :3] = down[:3, :3] @ Rotation.from_euler(axis, t).as_matrix()
            out.append(p)
    return out + [down]


def _readings(poses, c, r_err, weight=3.0, offset=(0.3, -1.7, 3.9), drift=(0.02, 0, 0)):
    """Exact readings: f = C R_e^T (s_bR W) + offset + drift u (the sensor's model)."""
    g = base2sensor_rotations(np.stack(poses), S2T)[:, :, 2]
    out = []
    for i, (p, gi) in enumerate(zip(poses, g, strict=True)):
        u = i / (len(poses) - 1) - 0.5
        f = c @ r_err.T @ (-weight * gi) + np.asarray(offset) + u * np.asarray(drift)
        out.append(StaticReading(p, float(i), np.r_[f, 0.0, 0.0, 0.0], np.zeros(6), 100))
    return out


def test_identify_recovers_mounting_rotation_and_coupling_exactly():
    r_err = Rotation.from_rotvec(np.array([0.8, -1.1, 0.5]) * DEG).as_matrix()
    c = np.eye(3) + np.array([[0, 4e-3, -3e-3], [2e-3, 0, 5e-3], [-1e-3, 3e-3, 0]])
    cal = identify_sensor(_readings(_poses(), c, r_err), S2T)
    u, p = scipy.linalg.polar(c @ r_err.T, side="left")
    scale = np.trace(p) / 3.0  # gravity cannot tell the coupling's scale from the weight
    np.testing.assert_allclose(cal.force_coupling, p / scale, atol=1e-9)
    assert cal.weight == pytest.approx(3.0 * scale)
    np.testing.assert_allclose(cal.leak, (c @ r_err.T)[:2, 2] / scale, atol=1e-9)
    # the identified mounting maps a corrected reading onto the nominal-frame force
    assert cal.sensor2tcp[:3, :3] == pytest.approx(S2T[:3, :3] @ u.T, abs=1e-9)
    assert cal.residual_rms < 1e-9 and cal.readings == 10
    f_nominal = np.array([0.4, -0.2, 5.0])  # a contact force in the nominal sensor frame
    read = c @ r_err.T @ f_nominal
    sensor = CoupledForceSensor(_Fixed(np.r_[read, 1.0, 2.0, 3.0][None]), cal.force_coupling)
    corrected = sensor.drain().wrench[0]
    assert corrected[3:] == pytest.approx([1.0, 2.0, 3.0])
    tcp_force = cal.sensor2tcp[:3, :3] @ corrected[:3]
    assert tcp_force == pytest.approx(S2T[:3, :3] @ f_nominal * scale, abs=1e-9)


def test_identify_refuses_too_few_poses_and_readings_against_gravity():
    good = _readings(_poses(), np.eye(3), np.eye(3))
    with pytest.raises(SensorCalibrationError, match="6 static readings, need at least 7"):
        identify_sensor(good[:6], S2T)
    flipped = [StaticReading(r.tcp2base, r.time, -r.wrench, r.wrench_std, r.samples)
               for r in good]
    with pytest.raises(SensorCalibrationError, match="do not follow gravity"):
        identify_sensor(flipped, S2T)
    still = _readings([_poses()[0]] * 9, np.eye(3), np.eye(3))
    with pytest.raises(SensorCalibrationError, match="span the gravity directions|leak"):
        identify_sensor(still, S2T)


def test_noisy_readings_at_small_tilts_leave_the_leak_undetermined():
    rng = np.random.default_rng(0)
    readings = _readings(_poses(tuple(a * DEG for a in (5, 10, -5, -10))), np.eye(3), np.eye(3))
    noisy = [StaticReading(r.tcp2base, r.time, r.wrench + np.r_[rng.normal(0, 0.01, 3), 0, 0, 0],
                           r.wrench_std, r.samples) for r in readings]
    with pytest.raises(SensorCalibrationError, match="leak determined to .* tilt further"):
        identify_sensor(noisy, S2T)


def test_on_the_simulator_the_leak_of_the_mounting_and_coupling_is_removed():
    """Seed 2's sensor leaks 4 % of the axial force (1.4 and 2 deg): after it, < 0.2 %."""
    world = SimWorld.create("phantom_0", "linear", seed=2)
    lifted = world.robot.current_pose()
    lifted[2, 3] += 0.1
    world.robot.move_to(lifted, 0.05)
    cal = calibrate_sensor(world.robot, world.sensor, world.sensor2tcp)
    assert cal.skipped == () and cal.readings == 11
    # truth: the simulator reads C R_e^T f (f in the nominal sensor frame)
    r_true = world.sensor2tcp[:3, :3].T @ world.sensor._r_s2t
    a_true = world.sensor._crosstalk @ r_true.T
    assert np.abs(a_true[:2, 2]).max() > 0.03  # the leak the paper's chain reads
    np.testing.assert_allclose(cal.leak, a_true[:2, 2], atol=2e-3)
    # what is left after correction: P^-1 C R_e^T against U (the identified rotation)
    u_id = (world.sensor2tcp[:3, :3].T @ cal.sensor2tcp[:3, :3]).T
    left = np.linalg.inv(cal.force_coupling) @ a_true @ u_id.T
    assert np.abs(left[:2, 2]).max() < 2e-3
    assert abs(cal.weight - world.load.mass * 9.81) < 0.02


class _Fixed:
    def __init__(self, w):
        self.w = w
        self.biased = False

    def drain(self):
        return WrenchBatch(np.arange(len(self.w), dtype=float), self.w)

    def bias(self):
        self.biased = True


def test_coupled_sensor_corrects_forces_only_and_checks_the_matrix():
    p = np.eye(3) + np.array([[0, 3e-3, -2e-3], [3e-3, 0, 1e-3], [-2e-3, 1e-3, 0]])
    raw = np.array([[1.0, 2.0, 5.0, 0.1, 0.2, 0.3]])
    inner = _Fixed(np.r_[p @ raw[0, :3], raw[0, 3:]][None])
    s = CoupledForceSensor(inner, p)
    out = s.drain().wrench[0]
    assert out == pytest.approx(raw[0])
    s.bias()
    assert inner.biased
    with pytest.raises(ValueError, match="symmetric"):
        check_force_coupling(np.eye(3) + np.triu(np.full((3, 3), 1e-3), 1))
    with pytest.raises(ValueError, match="0.100 off the identity"):
        check_force_coupling(np.eye(3) * 1.1)
    with pytest.raises(ValueError, match="3 x 3"):
        check_force_coupling(np.eye(2))


@pytest.mark.slow
def test_a_calibrated_sensor_takes_the_leak_out_of_an_in_plane_rotation():
    """Seed 2's sensor puts both chains 1.5 deg off in plane; calibrated, under 0.7 deg."""
    from normal_align.procedure import AlignmentProtocol
    from usacq.sim.trials import TrialSpec, run_trial

    proto = AlignmentProtocol.paper(in_plane_range=(-13 * DEG, 8 * DEG), rotations=("in_plane",))
    errors = {}
    for calibrated in (False, True):
        spec = TrialSpec(scene="phantom_0", probe="linear", seed=2, tilt_out=5 * DEG,
                         protocol=proto, offline_methods=("paper", "improved"),
                         sensor_calibration=calibrated)
        result, _ = run_trial(spec)
        assert result.spec["sensor_calibration"] is calibrated
        errors[calibrated] = {m: result.offline[m]["e_in"] for m in ("paper", "improved")}
    assert min(errors[False].values()) > 1.2, errors
    assert max(errors[True].values()) < 0.7, errors
