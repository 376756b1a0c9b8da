"""Method registry, composition of both rotations, target pose, error measures."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from normal_align.estimate import (
    METHODS,
    aligned_pose,
    calibrate,
    compose_normal,
    estimate_normal,
    true_zero_crossing_angle,
)
from usacq.geometry import angle_between, make_transform
from usacq.sim.analytic import SyntheticLogConfig, probe_orientation, synthesize_log

DEG = math.pi / 180


@pytest.fixture(scope="module")
def residual_log():
    # The in-plane rotation starts 2 deg off N_o, as after an imperfect first step.
    return synthesize_log(SyntheticLogConfig(theta_out_residual=2 * DEG, latency=0.05), seed=7)


def test_every_method_runs_and_reports(residual_log):
    for m in METHODS:
        est = estimate_normal(residual_log, m)
        assert est.method == m
        assert len(est.rotations) == 2
        assert est.error is not None and est.error < 15 * DEG
        assert np.isclose(np.linalg.norm(est.normal_base), 1.0)


def test_composition_removes_the_in_plane_start_residual(residual_log):
    improved = estimate_normal(residual_log, "improved")
    paper = estimate_normal(residual_log, "paper")
    # The paper's eq. 14 applied to the second rotation keeps the 2 deg residual ...
    assert paper.error == pytest.approx(2 * DEG, abs=0.3 * DEG)
    # ... intersecting both constraints does not.
    assert improved.error < 0.2 * DEG


def test_literal_phase_reading_is_biased_on_asymmetric_ranges(residual_log):
    cal = calibrate(residual_log, "lstsq")
    lit = estimate_normal(residual_log, "paper-phase", calibration=cal)
    force = estimate_normal(residual_log, "paper", calibration=cal)
    e_lit = lit.rotations[0].angle - force.rotations[0].angle
    assert abs(e_lit) > 2 * DEG


def test_compose_normal_is_the_cross_product_of_the_two_constraints():
    n_true = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    # Poses that each satisfy one constraint exactly but are otherwise unrelated.
    out_rot = probe_orientation(n_true, 7 * DEG, 0.0)  # N in the tcp x-z plane
    in_rot = probe_orientation(n_true, 0.0, 0.0) @ Rotation.from_euler("x", 4 * DEG).as_matrix()
    in_rot = in_rot @ Rotation.from_euler("y", 0.0).as_matrix()
    # in_rot rotated about x: N must be orthogonal to its x axis
    assert abs(in_rot[:, 0] @ n_true) < 1e-12 and abs(out_rot[:, 1] @ n_true) < 1e-12

    class E:
        def __init__(self, rot):
            self.tcp2base = make_transform(rot, [0, 0, 0])
            self.normal_base = -rot[:, 2]

    n = compose_normal(E(out_rot), E(in_rot), "improved")  # type: ignore[arg-type]
    assert angle_between(n, n_true) < 1e-9
    n_paper = compose_normal(E(out_rot), E(in_rot), "paper")  # type: ignore[arg-type]
    assert angle_between(n_paper, n_true) == pytest.approx(4 * DEG, abs=1e-6)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_aligned_pose_applies_the_requested_tilt(axis):
    n = np.array([0.0, -math.sin(5 * DEG), math.cos(5 * DEG)])
    pose = make_transform(probe_orientation(n, 8 * DEG, -6 * DEG), [0.5, 0.1, 0.2])
    aligned = aligned_pose(pose, n)
    assert angle_between(aligned[:3, 2], -n) < 1e-9
    np.testing.assert_allclose(aligned[:3, 3], [0.5, 0.1, 0.2])
    tilted = aligned_pose(pose, n, tilt=12 * DEG, tilt_axis=axis)
    assert angle_between(tilted[:3, 2], -n) == pytest.approx(12 * DEG)
    col = 0 if axis == "x" else 1
    np.testing.assert_allclose(tilted[:3, col], aligned[:3, col], atol=1e-12)  # tilt axis kept
    with pytest.raises(ValueError, match="tilt_axis"):
        aligned_pose(pose, n, tilt_axis="z")
    with pytest.raises(ValueError, match=r"\|tilt\| <= 45 deg"):
        aligned_pose(pose, n, tilt=60 * DEG)


def test_true_zero_crossing_angle_matches_the_generator():
    cfg = SyntheticLogConfig(rotations=("out_of_plane",))
    log = synthesize_log(cfg, seed=0)
    rec = log.rotation("out_of_plane")
    phi = true_zero_crossing_angle(rec.tcp2base[0], "x", log.true_normal_base)
    # The rotation starts at -15 deg from N_o, so N_o is 15 deg into it.
    assert phi == pytest.approx(15 * DEG, abs=1e-3 * DEG)
    with pytest.raises(ValueError, match="axis"):
        true_zero_crossing_angle(rec.tcp2base[0], "z", log.true_normal_base)


def test_unknown_method_and_missing_rotations():
    log = synthesize_log(SyntheticLogConfig(rotations=("free_air",)), seed=0)
    with pytest.raises(ValueError, match="method: expected one of"):
        estimate_normal(log, "magic")
    with pytest.raises(ValueError, match="no out_of_plane or in_plane rotation"):
        estimate_normal(log, "improved")
    no_free = synthesize_log(SyntheticLogConfig(rotations=("out_of_plane",)), seed=0)
    with pytest.raises(ValueError, match="no free_air rotation"):
        estimate_normal(no_free, "improved")


def _stalling_free_air_log():
    """The free-air calibration of the alignment benchmark's trial whose PSO (seed 234)
    stalled at the search bound: built the way ``usacq.sim.trials.run_trial`` builds it."""
    from normal_align.procedure import calibrate_in_free_air
    from usacq.io.alignment_log import AlignmentLog
    from usacq.sim.world import SimWorld

    world = SimWorld.create(
        "phantom_5",
        "linear",
        seed=234,
        tilt_in=-7.473699382796223 * DEG,
        tilt_out=3.7848996686023266 * DEG,
        clearance=0.03,
    )
    _, records = calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange, 0.0
    )
    return AlignmentLog(world.probe, world.sensor2tcp, world.tcp2flange, tuple(records), 0.0)


def test_a_stalled_pso_swarm_is_run_again_instead_of_handing_on_a_wrong_load():
    from normal_align.calibration import calibration_data, identify_load_pso

    log = _stalling_free_air_log()
    data = calibration_data(list(log.rotations))
    stalled = identify_load_pso(data.tcp2base, data.forces_sensor, log.sensor2tcp, seed=234)
    assert stalled.fitness > 1.0  # the premise: this seed's swarm stalls
    lstsq = calibrate(log, "paper", load_identification="lstsq")
    pso = calibrate(log, "paper", seed=234, load_identification="pso")
    assert pso.method == "pso"
    assert pso.fitness < 1.5 * lstsq.fitness
    assert np.linalg.norm(pso.load.weight_base - lstsq.load.weight_base) < 0.05


def test_a_pso_that_stalls_every_time_is_a_clear_error(monkeypatch):
    import normal_align.estimate as est
    from normal_align.calibration import LoadIdentification, LoadModel

    def stalled(*_args, seed=0, **_kw):
        load = LoadModel(np.array([50.0, 50.0, -3.0]), np.array([50.0, -49.0, 0.2]))
        return LoadIdentification(load, 3.5, 4.0, 2000, 0.1, "pso", 100, False)

    monkeypatch.setattr(est, "identify_load_pso", stalled)
    log = synthesize_log(SyntheticLogConfig(), seed=1)
    with pytest.raises(ValueError, match=r"PSO stalled in 3 runs \(seeds 5 to 7.*least squares"):
        est.calibrate(log, "paper", seed=5, load_identification="pso")


def _rotation(kind, method, std_deg, verdict="ok"):
    from normal_align.result import FitQuality, RotationEstimate

    q = FitQuality(0.01, 0.99, math.radians(std_deg), 500, verdict, ())
    return RotationEstimate(kind, method, np.eye(4), 0.0, 0.0, q)


@pytest.mark.parametrize(
    ("method", "stds", "expected"),
    [
        # two rotations each within 0.5 deg leave the normal 0.57 deg at one sigma
        ("improved", (0.40, 0.40), "repeat"),
        ("improved", (0.35, 0.35), "ok"),
        ("improved", (0.49,), "ok"),
        # the paper chain's uncertainties are statistical only: its rotations decide
        ("paper", (0.40, 0.40), "ok"),
        ("paper", (float("nan"), float("nan")), "ok"),
    ],
)
def test_the_normal_is_ok_only_when_the_rotations_composed_are_within_the_bound(
    method, stds, expected
):
    from normal_align.result import NORMAL_BOUND, NormalEstimate

    kinds = ("out_of_plane", "in_plane")
    rots = tuple(_rotation(k, method, s) for k, s in zip(kinds, stds, strict=False))
    est = NormalEstimate(np.array([0.0, 0.0, 1.0]), method, rots, np.eye(4))
    assert est.verdict == expected
    if method == "improved":
        assert est.std == pytest.approx(math.radians(math.hypot(*stds)))
        assert (2 * est.std <= NORMAL_BOUND) == (expected == "ok")
    # the rotations have no reasons of their own: the composed bound is the only one
    assert est.reasons == (() if expected == "ok" else (est.reasons[0],))
    assert expected == "ok" or est.reasons[0].startswith("normal: two sigma")
    rots = (_rotation("out_of_plane", method, 0.1, "repeat"),)
    assert NormalEstimate(np.array([0.0, 0.0, 1.0]), method, rots, np.eye(4)).verdict == "repeat"
