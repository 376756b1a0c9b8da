"""Weight compensation (eq. 19) and FCRF (eq. 20)."""

import numpy as np
import pytest

from normal_align.calibration import LoadModel, base2sensor_rotations
from normal_align.compensation import FCRF_THRESHOLD, compensate_load, fcrf, fcrf_scale
from usacq.geometry import PoseTrajectory


def test_fcrf_scales_samples_below_the_threshold_to_the_mean_axial_force():
    f = np.array(
        [
            [0.1, 0.2, -5.0],
            [0.2, 0.4, -6.0],  # ratio 5/6 < T1: scaled down
            [0.3, 0.6, -4.5],  # ratio 1.11 < 1.2: scaled up
            [0.4, 0.8, -4.5],
        ]
    )
    mean_fz = f[:, 2].mean()
    out = fcrf(f, threshold=1.2)
    ratio = mean_fz / f[:, 2]
    np.testing.assert_allclose(out, f * ratio[:, None])
    np.testing.assert_allclose(out[:, 2], mean_fz)


def test_fcrf_leaves_samples_at_or_above_the_threshold_unscaled():
    f = np.array([[0.1, 1.0, -5.0], [0.1, 1.0, -5.0], [0.1, 1.0, -5.0], [0.1, 1.0, -1.0]])
    mean_fz = f[:, 2].mean()  # -4.0: the last sample has ratio 4 >= T1
    scale = fcrf_scale(f, threshold=1.2)
    np.testing.assert_allclose(scale, [0.8, 0.8, 0.8, 1.0])
    out = fcrf(f, threshold=1.2)
    np.testing.assert_array_equal(out[3], f[3])
    np.testing.assert_allclose(out[:3, 2], mean_fz)
    # All three components of a sample are scaled by the same factor.
    np.testing.assert_allclose(out[0] / f[0], 0.8)
    # The boundary itself is not scaled: eq. (20) demands ratio < T1.
    edge = np.array([[0.0, 1.0, -6.0], [0.0, 1.0, -4.0]])  # mean -5, ratios 5/6 and 1.25
    np.testing.assert_allclose(fcrf_scale(edge, threshold=1.25), [5 / 6, 1.0])


def test_fcrf_never_flips_a_sample_with_the_wrong_sign():
    f = np.array([[0.0, 1.0, -5.0], [0.0, 1.0, -5.0], [0.0, 1.0, 0.5], [0.0, 1.0, 0.0]])
    scale = fcrf_scale(f)
    assert scale[2] == 1.0 and scale[3] == 1.0
    assert np.all(scale > 0)


def test_fcrf_default_threshold_is_exposed():
    assert FCRF_THRESHOLD == 1.2
    f = np.array([[0.0, 0.5, -5.0], [0.0, 0.5, -4.0]])
    np.testing.assert_array_equal(fcrf(f), fcrf(f, threshold=FCRF_THRESHOLD))


def test_compensate_load_recovers_the_reaction_force_in_tcp(make_rotation, sensor2tcp, true_load):
    rng = np.random.default_rng(0)
    s = make_rotation()
    poses = s.record.tcp2base[::20]
    f_base = rng.normal(0.0, 2.0, (poses.shape[0], 3))
    r_sb = base2sensor_rotations(poses, sensor2tcp)
    measured = np.einsum("nij,nj->ni", r_sb, f_base + true_load.weight_base)
    measured = measured + true_load.offset_sensor
    out = compensate_load(measured, poses, true_load, sensor2tcp)
    np.testing.assert_allclose(out, np.einsum("nji,nj->ni", poses[:, :3, :3], f_base), atol=1e-12)
    np.testing.assert_array_equal(out, true_load.compensate(measured, poses, sensor2tcp))


def test_compensated_contact_force_has_the_setpoint_along_the_probe(
    make_rotation, sensor2tcp, true_load, clock_offset
):
    s = make_rotation(noise=0.0)
    rec = s.record
    t = rec.wrench_time + clock_offset
    keep = (t > rec.pose_time[0]) & (t < rec.pose_time[-1])
    poses = PoseTrajectory(rec.pose_time, rec.tcp2base).interpolate(t[keep])
    out = compensate_load(rec.forces[keep], poses, true_load, sensor2tcp)
    np.testing.assert_allclose(out[:, 2], -5.0, atol=1e-3)  # tcp F_z = -F_c


def test_validation():
    good = np.array([[0.0, 0.0, -5.0], [0.0, 0.0, -5.0]])
    with pytest.raises(ValueError, match=r"forces_tcp: expected shape \(n, 3\), got \(2, 2\)"):
        fcrf(good[:, :2])
    with pytest.raises(ValueError, match="threshold: expected a finite T1 > 1"):
        fcrf(good, threshold=1.0)
    with pytest.raises(ValueError, match="mean F_z is 0 N"):
        fcrf(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        fcrf(np.array([[0.0, 0.0, np.nan]]))
    with pytest.raises(ValueError, match="expected at least one sample"):
        fcrf(np.zeros((0, 3)))
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    with pytest.raises(ValueError, match="load: expected LoadModel, got dict"):
        compensate_load(good, poses, {}, np.eye(4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"forces_sensor: expected shape \(n, 3\)"):
        compensate_load(good[:, :2], poses, LoadModel.zero(), np.eye(4))
