"""The paper's chain (Fig. 6) end to end on synthetic rotations built from the physics."""

import json
import math

import numpy as np
import pytest

from normal_align.calibration import LoadModel, calibration_data, identify_load_pso
from normal_align.paper import (
    PaperConfig,
    estimate_rotation_paper,
    lateral_index,
    preprocess_rotation,
    rotation_angles,
)

PAPER_BAND_DEG = 3.0  # the paper's own error band (2.1 +- 1.5 deg on the phantom)


def _error_deg(est, synth, angle_error):
    return angle_error(est.normal_base, synth.target_normal)


@pytest.mark.parametrize("seed", [0, 1])
def test_out_of_plane_end_to_end(
    make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error, seed
):
    s = make_rotation("out_of_plane", -15.0, 10.0, other_deg=-10.0, seed=seed)
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    err = _error_deg(est, s, angle_error)
    assert err < PAPER_BAND_DEG
    assert err < 0.5  # clean synthetic data: far better than the paper's band
    assert est.method == "paper" and est.kind == "out_of_plane"
    assert est.quality.verdict == "ok" and est.quality.reasons == ()
    assert est.quality.r_squared > 0.95
    assert est.t_f == pytest.approx(s.t_true, abs=0.5)
    assert est.angle == pytest.approx(s.angle_true, abs=math.radians(0.5))
    assert 0 < est.quality.zero_crossing_std < math.radians(1.0)
    assert est.details["lateral_component"] == "F_y"


def test_in_plane_end_to_end(make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error):
    s = make_rotation("in_plane", -13.0, 8.0, other_deg=5.0, seed=3)
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert _error_deg(est, s, angle_error) < 0.5
    assert est.kind == "in_plane" and est.details["lateral_component"] == "F_x"
    assert est.quality.verdict == "ok"


def test_backward_rotation(make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error):
    s = make_rotation("out_of_plane", 10.0, -15.0, other_deg=5.0, seed=4)
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert _error_deg(est, s, angle_error) < 0.5


def test_with_the_pso_load(make_free_air, make_rotation, sensor2tcp, clock_offset, angle_error):
    data = calibration_data(make_free_air(), clock_offset)
    load = identify_load_pso(data.tcp2base, data.forces_sensor, sensor2tcp, seed=0).load
    s = make_rotation("out_of_plane", -15.0, 10.0, seed=5)
    est = estimate_rotation_paper(s.record, load, sensor2tcp, clock_offset)
    assert _error_deg(est, s, angle_error) < PAPER_BAND_DEG


def test_axial_fluctuation_and_standstill(make_rotation, lstsq_load, sensor2tcp, clock_offset,
                                          angle_error):
    s = make_rotation("out_of_plane", -15.0, 10.0, axial_ripple=0.1, hold=1.0, seed=6)
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert _error_deg(est, s, angle_error) < PAPER_BAND_DEG
    assert est.details["fcrf_scaled_fraction"] > 0.9


def test_back_and_forth_uses_the_first_leg(
    make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error
):
    s = make_rotation("out_of_plane", -15.0, 10.0, back_and_forth=True, seed=7)
    assert s.record.command.back_and_forth
    sig = preprocess_rotation(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert np.all(np.diff(sig.angles) > -1e-4)  # monotonic: only the forward leg
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    assert _error_deg(est, s, angle_error) < PAPER_BAND_DEG


def test_zero_phase_lowpass_option(
    make_rotation, lstsq_load, sensor2tcp, clock_offset, angle_error
):
    s = make_rotation(seed=8)
    cfg = PaperConfig(lowpass="zero_phase")
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset, cfg)
    assert est.details["group_delay_s"] == 0.0 and est.details["lowpass"] == "zero_phase"
    assert _error_deg(est, s, angle_error) < 0.5


def test_phase_zero_reading_is_reported_and_biased(
    make_rotation, true_load, sensor2tcp, clock_offset, angle_error
):
    s = make_rotation("out_of_plane", -15.0, 10.0, noise=0.0)
    force = estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset)
    phase = estimate_rotation_paper(
        s.record, true_load, sensor2tcp, clock_offset, PaperConfig(zero_crossing="phase")
    )
    assert _error_deg(force, s, angle_error) < 0.2
    assert _error_deg(phase, s, angle_error) > PAPER_BAND_DEG
    assert force.details["t_phase_zero_s"] == pytest.approx(phase.t_f)


def test_group_delay_is_corrected(make_rotation, true_load, sensor2tcp, clock_offset):
    # Without the eq. (18) shift t_f would lag by the group delay (0.30 s, i.e. 0.43 deg
    # at 0.025 rad/s); with it the residual is a small fraction of that.
    s = make_rotation(noise=0.0)
    est = estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset)
    delay = est.details["group_delay_s"]
    assert delay == pytest.approx(50 / (2 * 83.0), rel=0.01)
    assert abs(est.t_f - s.t_true) < 0.1 * delay


def test_details_and_quality_are_filled(make_rotation, lstsq_load, sensor2tcp, clock_offset):
    s = make_rotation(seed=9)
    est = estimate_rotation_paper(s.record, lstsq_load, sensor2tcp, clock_offset)
    d = est.details
    for key in ("p1_N", "p2_N", "p3_Hz", "p4_rad", "cutoff_Hz", "cutoff_psd_Hz", "numtaps",
                "group_delay_s", "kalman_gain", "fit", "t_force_zero_s", "t_phase_zero_s"):
        assert key in d
    assert d["numtaps"] == 51
    assert 1.0 <= d["cutoff_Hz"] <= 10.0
    assert d["kalman_gain"] == pytest.approx(0.990195, abs=1e-6)
    assert d["p3_Hz"] > 0
    json.dumps(d)
    q = est.quality
    assert q.samples_used > 1000 and q.residual_rms > 0
    np.testing.assert_allclose(est.tcp2base[:3, 3], s.record.tcp2base[0, :3, 3], atol=1e-12)


def test_fixed_cutoff(make_rotation, lstsq_load, sensor2tcp, clock_offset):
    s = make_rotation(seed=10)
    est = estimate_rotation_paper(
        s.record, lstsq_load, sensor2tcp, clock_offset, PaperConfig(cutoff_hz=5.0, numtaps=31)
    )
    assert est.details["cutoff_Hz"] == 5.0 and math.isnan(est.details["cutoff_psd_Hz"])
    assert est.details["numtaps"] == 31


def test_normal_outside_the_sweep_asks_for_a_repeat(make_rotation, true_load, sensor2tcp,
                                                    clock_offset):
    s = make_rotation("out_of_plane", 4.0, 15.0, seed=11)
    est = estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset)
    assert est.quality.verdict == "repeat"
    assert any("outside the fitted span" in r or "does not cross zero" in r
               for r in est.quality.reasons)


def test_no_contact_asks_for_a_repeat(make_rotation, true_load, sensor2tcp, clock_offset):
    s = make_rotation(force=0.0, seed=12)
    est = estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset)
    assert est.quality.verdict == "repeat"


def test_preprocessing_signals(make_rotation, true_load, sensor2tcp, clock_offset):
    s = make_rotation(noise=0.0)
    sig = preprocess_rotation(s.record, true_load, sensor2tcp, clock_offset)
    assert sig.lateral == 1 and sig.axis == "x"
    np.testing.assert_allclose(sig.forces_tcp[:, 2], -5.0, atol=0.02)
    # R = aligned Rx(theta): N in {tcp} is [0, -sin, -cos], F = (F_c / cos) N, F_y = -F_c tan.
    theta = sig.angles - s.angle_true
    np.testing.assert_allclose(sig.lateral_force, -5.0 * np.tan(theta), atol=0.02)
    assert sig.times[0] >= s.record.pose_time[0]


def test_helpers():
    assert lateral_index("x") == 1 and lateral_index("y") == 0
    with pytest.raises(ValueError, match="axis: expected 'x' or 'y', got 'z'"):
        lateral_index("z")
    with pytest.raises(ValueError, match="axis: expected 'x' or 'y'"):
        rotation_angles(np.eye(4)[None], np.eye(4), "z")


def test_validation(make_rotation, make_free_air, true_load, sensor2tcp, clock_offset):
    free = make_free_air()[0]
    msg = "expected an 'out_of_plane' or 'in_plane' rotation, got 'free_air'"
    with pytest.raises(ValueError, match=msg):
        estimate_rotation_paper(free, true_load, sensor2tcp, clock_offset)
    s = make_rotation()
    with pytest.raises(ValueError, match="load: expected LoadModel"):
        estimate_rotation_paper(s.record, None, sensor2tcp, clock_offset)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="overlap the pose stream"):
        estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset + 1000.0)
    with pytest.raises(ValueError, match="record: expected RotationRecord"):
        estimate_rotation_paper("log", true_load, sensor2tcp)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sensor2tcp"):
        estimate_rotation_paper(s.record, LoadModel.zero(), np.eye(3), clock_offset)
    with pytest.raises(ValueError, match="lowpass: expected"):
        PaperConfig(lowpass="iir")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="zero_crossing: expected"):
        PaperConfig(zero_crossing="time")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cutoff_bounds_hz"):
        PaperConfig(cutoff_bounds_hz=(5.0, 1.0))
    with pytest.raises(ValueError, match="energy_fraction"):
        PaperConfig(energy_fraction=1.5)
    with pytest.raises(ValueError, match="cutoff_hz"):
        PaperConfig(cutoff_hz=-1.0)
    with pytest.raises(ValueError, match="min_r_squared"):
        PaperConfig(min_r_squared=2.0)
    with pytest.raises(ValueError, match="numtaps: expected an odd integer"):
        estimate_rotation_paper(s.record, true_load, sensor2tcp, clock_offset,
                                PaperConfig(cutoff_hz=5.0, numtaps=50))
