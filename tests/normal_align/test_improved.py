"""The improved estimator against logs synthesised from the paper's force model."""

import math

import numpy as np
import pytest

from normal_align.improved import (
    SENSOR_LATERAL_CALIBRATED,
    ImprovedConfig,
    calibrate_load_and_latency,
    estimate_rotation_improved,
    rotation_samples,
)
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

DEG = math.pi / 180


def partial_error(est, normal):
    col = 0 if est.kind == "out_of_plane" else 1
    a = est.tcp2base[:3, col]
    proj = normal - (normal @ a) * a
    proj /= np.linalg.norm(proj)
    return math.acos(np.clip(-est.tcp2base[:3, 2] @ proj, -1, 1))


def run(cfg, seed):
    log = synthesize_log(cfg, seed=seed)
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    cal = calibrate_load_and_latency(free, log.sensor2tcp, log.sensor_clock_offset)
    ests = [
        estimate_rotation_improved(
            log.rotation(k), cal.load, log.sensor2tcp, log.sensor_clock_offset, cal.latency
        )
        for k in ("out_of_plane", "in_plane")
    ]
    return log, cal, ests


@pytest.mark.parametrize("latency", [0.0, 0.12])
def test_latency_and_load_recovered_in_free_air(latency):
    cfg = SyntheticLogConfig(latency=latency, rotations=("free_air",))
    log = synthesize_log(cfg, seed=2)
    cal = calibrate_load_and_latency(list(log.rotations), log.sensor2tcp, log.sensor_clock_offset)
    assert cal.latency == pytest.approx(latency, abs=0.008)
    np.testing.assert_allclose(cal.load.weight_base, cfg.weight_base, atol=0.02)
    np.testing.assert_allclose(cal.load.offset_sensor, cfg.offset_sensor, atol=0.02)
    assert cal.rms_residual < 0.08  # noise 0.05 N + vibration 0.04 N amplitude


@pytest.mark.parametrize(
    "changes",
    [
        {},  # the paper's Fig. 5 case, 50 ms latency below
        {"theta_in": 10 * DEG, "out_of_plane_range": (-5 * DEG, 10 * DEG)},
        {"angular_velocity": 0.075, "latency": 0.2},
        {"lateral_gain": 0.6},  # tissue shear: F_a < F_c
        {"probe": "convex", "normal_base": (0.0, -math.sin(15 * DEG), math.cos(15 * DEG))},
    ],
)
def test_improved_within_0p2_deg_of_truth(changes):
    cfg = SyntheticLogConfig(latency=0.05).with_(**changes)
    for seed in (0, 1):
        log, _, ests = run(cfg, seed)
        for est in ests:
            # One way, friction cannot be told from a tilt (the prior force_bias, 0.05:
            # ~2.9 deg): the verdict cannot vouch for 1 deg, and says a repeat would not
            # help; nothing else is wrong with these fits.
            assert est.quality.verdict == "repeat"
            assert len(est.quality.reasons) == 1, est.quality.reasons
            assert "systematic" in est.quality.reasons[0]
            assert est.details["repeat_helps"] is False
            assert partial_error(est, log.true_normal_base) < 0.2 * DEG


def test_back_and_forth_cancels_friction_bias():
    fast = {
        "angular_velocity": 0.1,
        "out_of_plane_range": (-8 * DEG, 8 * DEG),
        "in_plane_range": (-8 * DEG, 8 * DEG),
        "friction_bias": 0.1,
    }
    one_way = SyntheticLogConfig(**fast)
    both = one_way.with_(back_and_forth=True)
    log1, _, est1 = run(one_way, 4)
    log2, _, est2 = run(both, 4)
    # One way: the friction bias shifts the crossing by about bias / F_c = 0.02 rad.
    assert partial_error(est1[0], log1.true_normal_base) > 0.6 * DEG
    assert est2[0].details["direction_bias_fitted"] is True
    assert est2[0].details["direction_bias_b"] == pytest.approx(-0.1 / 5.0, rel=0.2)
    for est in est2:
        assert partial_error(est, log2.true_normal_base) < 0.2 * DEG


def test_zero_crossing_outside_the_range_asks_for_a_repeat():
    cfg = SyntheticLogConfig(
        out_of_plane_range=(4 * DEG, 15 * DEG), rotations=("free_air", "out_of_plane")
    )
    log = synthesize_log(cfg, seed=0)
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    cal = calibrate_load_and_latency(free, log.sensor2tcp, log.sensor_clock_offset)
    est = estimate_rotation_improved(
        log.rotation("out_of_plane"), cal.load, log.sensor2tcp, log.sensor_clock_offset
    )
    assert est.quality.verdict == "repeat"
    assert any("not inside the swept range" in r for r in est.quality.reasons)


def test_lost_contact_asks_for_a_repeat():
    cfg = SyntheticLogConfig(force_setpoint=0.3, force_fluctuation=0.0)
    log, _, ests = run(cfg, 0)
    assert ests[0].quality.verdict == "repeat"
    assert any("in contact" in r for r in ests[0].quality.reasons)


def test_angle_is_read_from_poses():
    cfg = SyntheticLogConfig(rotations=("free_air", "out_of_plane"))
    log, cal, _ = synthesize_log(cfg, seed=0), None, None
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    cal = calibrate_load_and_latency(free, log.sensor2tcp, log.sensor_clock_offset)
    s = rotation_samples(
        log.rotation("out_of_plane"), cal.load, log.sensor2tcp, log.sensor_clock_offset, cal.latency
    )
    span = cfg.out_of_plane_range[1] - cfg.out_of_plane_range[0]
    assert s.angle.max() - s.angle.min() == pytest.approx(span, abs=0.5 * DEG)
    assert np.median(s.speed[len(s.speed) // 3 : 2 * len(s.speed) // 3]) == pytest.approx(
        0.025, rel=0.02
    )
    assert np.all(np.diff(s.time) > 0)


def test_config_validation():
    with pytest.raises(ValueError, match="fit_direction_bias: expected"):
        ImprovedConfig(fit_direction_bias="sometimes")
    with pytest.raises(ValueError, match="f_scale: expected > 0"):
        ImprovedConfig(f_scale=0.0)
    with pytest.raises(ValueError, match="max_moment_placement: expected > 0"):
        ImprovedConfig(max_moment_placement=0.0)
    with pytest.raises(ValueError, match="need at least one free-air rotation"):
        calibrate_load_and_latency([], np.eye(4))


def test_clock_offset_error_is_reported():
    log = synthesize_log(SyntheticLogConfig(rotations=("free_air", "out_of_plane")), seed=0)
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    cal = calibrate_load_and_latency(free, log.sensor2tcp, log.sensor_clock_offset)
    with pytest.raises(ValueError, match="overlap the pose stream"):
        estimate_rotation_improved(log.rotation("out_of_plane"), cal.load, log.sensor2tcp, 0.0)


@pytest.mark.slow
def test_a_centre_of_pressure_that_barely_moves_does_not_place_the_crossing():
    """Across a linear probe's 13 mm elevation width the centre of pressure moves a few
    mm/rad: on the forearm (seed 12, precise protocol) its sine fit, deciding alone
    where the lateral force looked flat, ended the alignment 10.5 deg off.  Left out,
    the lateral force places the refined out-of-plane rotation and the alignment ends
    within 2 deg (the forearm's mean is 1.6, docs/results/alignment_calibrated.md)."""
    from normal_align.estimate import calibrate
    from normal_align.procedure import AlignmentProtocol
    from usacq.geometry import angle_between
    from usacq.sim.trials import TrialSpec, run_trial

    spec = TrialSpec(scene="forearm", probe="linear", seed=12, tilt_in=math.radians(6.878),
                     tilt_out=math.radians(6.532), protocol=AlignmentProtocol.precise(),
                     sensor_calibration=True)
    result, outcome = run_trial(spec, keep_log=True)
    assert outcome is not None
    log = outcome.log
    cal = calibrate(log, "improved")
    last = [r for r in log.rotations if r.command.kind == "out_of_plane"][-1]
    est = estimate_rotation_improved(last, cal.load, cal.sensor2tcp, log.sensor_clock_offset,
                                     cal.latency, ImprovedConfig(), cal.torque_load)
    assert est.details["decided_by"] == "force"
    error = math.degrees(angle_between(outcome.estimate.normal_base, log.true_normal_base))
    assert error == pytest.approx(result.online["e_normal"])
    assert error < 2.0


def test_the_verdict_counts_the_shear_stored_where_the_rotation_started():
    """Back and forth the friction cancels, but the shear stored where the probe touched
    (the pose the rotation was commanded from) pulls the crossing towards it (M8): a
    rotation commanded 8 deg off the normal cannot vouch for 1 deg, even on data without
    that shear and without moments (before M8 such a force-only rotation was "ok" with
    no systematic term at all); one commanded on the normal can.  Both sweeps are
    recorded from one end of their range (the analytic generator's ``lo -> hi -> lo``),
    so the offset is counted from the commanded pose, not from the first recorded one
    (8 and 16 deg away here)."""
    both = SyntheticLogConfig(
        angular_velocity=0.1,
        theta_out_initial=8 * DEG,
        out_of_plane_range=(-8 * DEG, 16 * DEG),  # from the normal: -16..+8 commanded
        in_plane_range=(-8 * DEG, 8 * DEG),  # the in-plane command is on N_o
        back_and_forth=True,
    )
    log = synthesize_log(both, seed=4)
    free = [r for r in log.rotations if r.command.kind == "free_air"]
    cal = calibrate_load_and_latency(free, log.sensor2tcp, log.sensor_clock_offset)

    def judged(kind, **changes):
        # these logs' sensor has no error: judged as a calibrated one
        cfg = ImprovedConfig(verdict_sensor_lateral=SENSOR_LATERAL_CALIBRATED, **changes)
        return estimate_rotation_improved(
            log.rotation(kind), cal.load, log.sensor2tcp, log.sensor_clock_offset,
            cal.latency, cfg,
        )

    out, inp = judged("out_of_plane"), judged("in_plane")
    for est in (out, inp):
        assert partial_error(est, log.true_normal_base) < 0.2 * DEG
        assert est.details["decided_by"] == "force"
    assert 7.0 < abs(out.details["start_offset_deg"]) < 9.0
    # kappa 0.5 of the offset, times a (about 1 on these logs), at least
    assert math.degrees(out.quality.zero_crossing_std) > 0.45 * 7.0
    assert out.quality.verdict == "repeat" and len(out.quality.reasons) == 1
    assert "systematic" in out.quality.reasons[0] and "shear stored" in out.quality.reasons[0]
    assert out.details["repeat_helps"] is False
    assert abs(inp.details["start_offset_deg"]) < 1.0
    assert inp.quality.verdict == "ok", inp.quality.reasons
    # the same out-of-plane rotation judged with no stored shear at all is "ok"
    assert judged("out_of_plane", touch_shear=0.0).quality.verdict == "ok"
    # and the same in-plane one, its sensor read through the nominal mounting, is not
    # (a holder good to a degree: SENSOR_LATERAL_NOMINAL)
    nominal = estimate_rotation_improved(
        log.rotation("in_plane"), cal.load, log.sensor2tcp, log.sensor_clock_offset, cal.latency
    )
    assert nominal.angle == inp.angle  # the verdict's model does not move the estimate
    assert nominal.quality.verdict == "repeat"
    assert "sensor's lateral error" in nominal.quality.reasons[0]
    assert nominal.details["repeat_helps"] is False


@pytest.mark.parametrize("name", ["touch_shear", "shear_floor", "verdict_sensor_lateral"])
@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf")])
def test_the_verdicts_error_model_is_validated(name, value):
    with pytest.raises(ValueError, match=name):
        ImprovedConfig(**{name: value})
