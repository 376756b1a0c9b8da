"""Load identification, eqs. (16) and (17): least squares and PSO against a known load."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from normal_align.calibration import (
    LoadModel,
    base2sensor_rotations,
    calibration_data,
    identify_load_lstsq,
    identify_load_pso,
    load_fitness,
)
from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, make_transform

LOAD = LoadModel(np.array([0.05, -0.03, -4.33]), np.array([-0.01, 0.04, -4.31]))
S2T = make_transform(SENSOR2TCP_ROTATION_PAPER, [0.0, 0.0, -0.2])
DOWN = Rotation.from_euler("x", math.pi)  # z_tcp along -z_base: probe pointing down


def _poses(n: int, two_axes: bool = True) -> np.ndarray:
    ang = np.linspace(-0.5, 0.5, n // 2)
    rots = [DOWN * Rotation.from_euler("x", a) for a in ang]
    second = "y" if two_axes else "x"
    rots += [DOWN * Rotation.from_euler(second, a) for a in ang]
    return np.array([make_transform(r, [0.5, 0.0, 0.3]) for r in rots])


def _data(n: int = 300, noise: float = 0.05, seed: int = 0, two_axes: bool = True):
    rng = np.random.default_rng(seed)
    poses = _poses(n, two_axes)
    forces = LOAD.predict_sensor(poses, S2T) + rng.normal(0.0, noise, (poses.shape[0], 3))
    return poses, forces


def test_base2sensor_is_sensor2tcp_transposed_times_tcp2base_transposed():
    poses = _poses(10)
    r = base2sensor_rotations(poses, S2T)
    for i in range(poses.shape[0]):
        np.testing.assert_allclose(r[i], S2T[:3, :3].T @ poses[i, :3, :3].T, atol=1e-15)


def test_eq16_sign_reproduces_the_papers_zeroed_sensor():
    # The paper biased the sensor with the probe pointing down; with the eq. (16)
    # sign its reported weight and offset predict ~0 N there.
    paper = LoadModel(np.array([0.0, 0.0, -4.33]), np.array([-0.01, 0.04, -4.31]))
    down = make_transform(DOWN, [0.5, 0.0, 0.3])[None]
    np.testing.assert_allclose(paper.predict_sensor(down, S2T)[0], [-0.01, 0.04, 0.02], atol=1e-12)


def test_compensation_inverts_eq16():
    rng = np.random.default_rng(3)
    poses = _poses(40)
    f_base = rng.normal(0.0, 3.0, (poses.shape[0], 3))
    r_sb = base2sensor_rotations(poses, S2T)
    measured = np.einsum("nij,nj->ni", r_sb, f_base) + LOAD.predict_sensor(poses, S2T)
    reaction_tcp = LOAD.compensate(measured, poses, S2T)
    expected = np.einsum("nji,nj->ni", poses[:, :3, :3], f_base)  # R^T f_base
    np.testing.assert_allclose(reaction_tcp, expected, atol=1e-12)


def test_lstsq_recovers_weight_and_offset():
    poses, forces = _data(noise=1e-3)
    res = identify_load_lstsq(poses, forces, S2T)
    np.testing.assert_allclose(res.load.weight_base, LOAD.weight_base, atol=1e-3)
    np.testing.assert_allclose(res.load.offset_sensor, LOAD.offset_sensor, atol=1e-3)
    assert res.method == "lstsq" and res.iterations == 1 and res.converged
    assert res.n_samples == poses.shape[0]
    assert res.rms == pytest.approx(1e-3, rel=0.2)
    assert res.fitness == pytest.approx(load_fitness(res.load, poses, forces, S2T))
    assert res.wall_time >= 0


def test_pso_reaches_the_eq17_optimum_next_to_lstsq():
    poses, forces = _data(noise=0.05)
    lsq = identify_load_lstsq(poses, forces, S2T)
    pso = identify_load_pso(poses, forces, S2T, seed=0)
    assert pso.method == "pso" and pso.iterations == 2000 and not pso.converged
    for got in (pso.load, lsq.load):
        np.testing.assert_allclose(got.weight_base, LOAD.weight_base, atol=0.03)
        np.testing.assert_allclose(got.offset_sensor, LOAD.offset_sensor, atol=0.03)
    np.testing.assert_allclose(pso.load.weight_base, lsq.load.weight_base, atol=0.02)
    # LSQ is the optimum of the squared residual ...
    assert lsq.rms <= pso.rms + 1e-12
    # ... PSO minimises eq. (17), a sum of norms, so its fitness is at most LSQ's.
    assert pso.fitness <= lsq.fitness + 1e-7
    assert pso.fitness == pytest.approx(lsq.fitness, rel=0.01)


def test_pso_is_reproducible_by_seed():
    poses, forces = _data(n=60)
    a = identify_load_pso(poses, forces, S2T, seed=7, iterations=150)
    b = identify_load_pso(poses, forces, S2T, seed=7, iterations=150)
    c = identify_load_pso(poses, forces, S2T, seed=8, iterations=150)
    np.testing.assert_array_equal(a.load.weight_base, b.load.weight_base)
    assert a.fitness == b.fitness
    assert not np.array_equal(a.load.weight_base, c.load.weight_base)


def test_pso_early_stop_reports_convergence():
    poses, forces = _data(n=100)
    res = identify_load_pso(poses, forces, S2T, seed=1, tolerance=1e-3, patience=50)
    assert res.converged and res.iterations < 2000


def test_pso_stays_inside_its_bounds():
    poses, forces = _data(n=60)
    res = identify_load_pso(poses, forces, S2T, seed=0, iterations=50, bound=2.0)
    params = np.concatenate([res.load.weight_base, res.load.offset_sensor])
    assert np.all(np.abs(params) <= 2.0)


def test_calibration_data_aligns_clocks_and_drops_samples(make_free_air, clock_offset, sensor2tcp):
    records = make_free_air(noise=0.0)
    data = calibration_data(records, clock_offset)
    for rec in records:
        assert rec.wrench_time.shape[0] > 0
    total = sum(r.wrench_time.shape[0] for r in records)
    assert 0 < data.times.shape[0] < total  # samples outside the pose span dropped
    assert data.tcp2base.shape == (data.times.shape[0], 4, 4)
    # Noise-free: interpolated poses make the true load fit to interpolation error.
    res = identify_load_lstsq(data.tcp2base, data.forces_sensor, sensor2tcp)
    true = LoadModel(np.array([0.0, 0.0, -4.33]), np.array([-0.01, 0.04, -4.31]))
    np.testing.assert_allclose(res.load.weight_base, true.weight_base, atol=2e-3)
    np.testing.assert_allclose(res.load.offset_sensor, true.offset_sensor, atol=2e-3)


def test_calibration_data_with_a_wrong_clock_offset_fits_worse(
    make_free_air, clock_offset, sensor2tcp
):
    records = make_free_air(noise=0.0)
    good = calibration_data(records, clock_offset)
    bad = calibration_data(records, clock_offset + 0.3)
    fit_good = identify_load_lstsq(good.tcp2base, good.forces_sensor, sensor2tcp).rms
    fit_bad = identify_load_lstsq(bad.tcp2base, bad.forces_sensor, sensor2tcp).rms
    assert fit_bad > 10 * fit_good


# --------------------------------------------------------------------------- validation


def test_lstsq_refuses_a_single_axis_rotation():
    poses, forces = _data(two_axes=False)
    with pytest.raises(ValueError, match="do not identify weight and offset"):
        identify_load_lstsq(poses, forces, S2T)


def test_shape_validation():
    poses, forces = _data(n=20)
    with pytest.raises(ValueError, match=r"forces_sensor: expected shape \(n, 3\), got \(20, 2\)"):
        identify_load_lstsq(poses, forces[:, :2], S2T)
    with pytest.raises(ValueError, match="tcp2base: expected 20 poses"):
        identify_load_lstsq(poses[:10], forces, S2T)
    with pytest.raises(ValueError, match="sensor2tcp"):
        identify_load_lstsq(poses, forces, np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        identify_load_lstsq(poses, np.full_like(forces, np.nan), S2T)
    with pytest.raises(ValueError, match="weight_base: expected shape"):
        LoadModel(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="tcp2base: expected 20 poses"):
        LOAD.compensate(forces, poses[:5], S2T)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"particles": 1}, "particles: expected >= 2"),
        ({"iterations": 0}, "iterations: expected >= 1"),
        ({"bound": -1.0}, "bound: expected"),
        ({"velocity_fraction": 0.0}, "velocity_fraction"),
        ({"c1": -1.0}, "c1, c2"),
        ({"patience": 0}, "patience"),
    ],
)
def test_pso_parameter_validation(kwargs, message):
    poses, forces = _data(n=20)
    with pytest.raises(ValueError, match=message):
        identify_load_pso(poses, forces, S2T, **kwargs)


def test_calibration_data_validation(make_free_air, make_rotation, clock_offset):
    with pytest.raises(ValueError, match="expected at least one"):
        calibration_data([], clock_offset)
    contact = make_rotation().record
    msg = r"records\[0\]: expected a 'free_air' rotation, got 'out_of_plane'"
    with pytest.raises(ValueError, match=msg):
        calibration_data(contact, clock_offset)
    with pytest.raises(ValueError, match="no force sample inside the pose time span"):
        calibration_data(make_free_air(), clock_offset + 100.0)
    with pytest.raises(ValueError, match="sensor_clock_offset"):
        calibration_data(make_free_air(), float("nan"))
    with pytest.raises(ValueError, match="expected RotationRecord"):
        calibration_data(["not a record"], 0.0)  # type: ignore[list-item]
