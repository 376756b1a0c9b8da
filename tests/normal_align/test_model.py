"""Sine model (eqs. 12-14) by SLSQP and tangent model (eq. 11)."""

import json
import math

import numpy as np
import pytest

from normal_align.model import (
    ETA_BOUNDS,
    fit_sine,
    fit_tangent,
    force_zero_angle,
    force_zero_time,
    sine_model,
    tangent_model,
    zero_crossing_angle,
    zero_crossing_time,
)

OMEGA = 0.025  # rad/s
FS = 83.0


def _sweep(lo_deg=-15.0, hi_deg=10.0, t0=100.0):
    """Times (s, from t0) and offset angles theta(t) of a fan rotation at OMEGA."""
    lo, hi = math.radians(lo_deg), math.radians(hi_deg)
    tau = np.arange(0.0, abs(hi - lo) / OMEGA, 1.0 / FS)
    sign = math.copysign(1.0, hi - lo)
    return t0 + tau, lo + sign * OMEGA * tau, t0 - lo / (sign * OMEGA)


def test_sine_fit_recovers_known_parameters():
    # The parameters are identifiable when the phase covers most of the monotonic
    # branch (here -1.2 .. 1.2 rad); over a 25 deg fan rotation p1, p2, p3 trade off.
    t = 50.0 + np.linspace(0.0, 20.0, 1000)
    w = 2.4 / 20.0
    rng = np.random.default_rng(0)
    true = (0.2, 4.0, 1.1 * w / (2 * math.pi), -1.2)
    f = sine_model(true, t, origin=t[0]) + rng.normal(0.0, 0.01, t.shape[0])
    fit = fit_sine(t, f, w)
    assert fit.converged and fit.model == "sine" and fit.n_samples == t.shape[0]
    np.testing.assert_allclose(fit.params, true, rtol=0.01, atol=0.01)
    assert fit.origin == t[0]
    assert fit.residual_rms == pytest.approx(0.01, rel=0.1)
    assert fit.r_squared > 0.999
    t_f = zero_crossing_time(fit)
    assert t_f == fit.zero_crossing
    assert t_f == pytest.approx(t[0] + 1.2 / (2 * math.pi * true[2]), abs=0.02)
    assert abs(t_f - (t[0] + 1.2 / (2 * math.pi * true[2]))) < 4 * fit.zero_crossing_std
    # The zero of the curve is where sin(phase) = -p1/p2.
    assert sine_model(fit.params, [force_zero_time(fit)], fit.origin)[0] == pytest.approx(
        0.0, abs=1e-9
    )


def test_sine_fit_zero_crossing_uncertainty_is_calibrated():
    t, theta, t_true = _sweep()
    errors, stds = [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        f = 5.0 * np.sin(theta) + rng.normal(0.0, 0.05, t.shape[0])
        fit = fit_sine(t, f, OMEGA)
        errors.append(fit.force_zero - t_true)
        stds.append(fit.force_zero_std)
    ratio = float(np.sqrt(np.mean(np.square(errors)))) / float(np.mean(stds))
    assert 0.5 < ratio < 2.0


def test_sine_fit_respects_the_phase_constraints_at_every_sample():
    # A sine whose phase spans [-2.5, 1.0] rad: the fit may not leave [-1, 1].
    t = np.linspace(0.0, 20.0, 800)
    w = 3.5 / 20.0
    f = 2.0 * np.sin(w * t - 2.5)
    fit = fit_sine(t, f, w, eta_bounds=(-1.0, 1.0), p3_bounds=(0.2, 5.0))
    p1, p2, p3, p4 = fit.params
    phase = 2 * math.pi * p3 * (t - fit.origin) + p4
    assert phase.min() >= -1.0 - 1e-6
    assert phase.max() <= 1.0 + 1e-6
    assert "eta_min" in fit.active_constraints or "eta_max" in fit.active_constraints


def test_default_phase_bounds_are_a_quarter_turn_either_way():
    assert ETA_BOUNDS == (-math.pi / 2, math.pi / 2)


@pytest.mark.parametrize(("lo", "hi"), [(-15.0, 10.0), (-10.0, 10.0), (10.0, -15.0), (-13.0, 8.0)])
def test_force_zero_of_a_clean_tangent_signal(lo, hi):
    t, theta, t_true = _sweep(lo, hi)
    fit = fit_sine(t, 5.0 * np.tan(theta), OMEGA)
    assert fit.converged and fit.r_squared > 0.9999
    assert abs(force_zero_time(fit) - t_true) * OMEGA < math.radians(0.05)


def test_phase_zero_reading_is_biased_on_an_asymmetric_tangent_sweep():
    # Eq. (14) literally (phase 0, where F = p1): the bias trades against the phase over
    # a short sweep and absorbs the quadratic part of tan on [-15, 10] deg.
    t, theta, t_true = _sweep(-15.0, 10.0)
    fit = fit_sine(t, 5.0 * np.tan(theta), OMEGA, p3_bounds=(1.0, 1.0))
    assert abs(zero_crossing_time(fit) - t_true) * OMEGA > math.radians(5.0)
    assert abs(force_zero_time(fit) - t_true) * OMEGA < math.radians(0.05)
    # On a symmetric sweep the two readings agree.
    t, theta, t_true = _sweep(-10.0, 10.0)
    fit = fit_sine(t, 5.0 * np.tan(theta), OMEGA, p3_bounds=(1.0, 1.0))
    assert abs(zero_crossing_time(fit) - t_true) * OMEGA < math.radians(0.05)


def test_tangent_fit_recovers_eq11():
    _, theta, _ = _sweep()
    phi = theta - theta[0]  # measured angle from the first pose
    phi0 = -theta[0]
    rng = np.random.default_rng(1)
    f = tangent_model((5.0, 0.1, phi0), phi) + rng.normal(0.0, 0.01, phi.shape[0])
    fit = fit_tangent(phi, f)
    assert fit.model == "tangent" and fit.converged
    np.testing.assert_allclose(fit.params, (5.0, 0.1, phi0), atol=0.02)
    assert zero_crossing_angle(fit) == pytest.approx(phi0, abs=math.radians(0.5))
    expected = phi0 - math.atan(0.1 / 5.0)
    assert force_zero_angle(fit) == pytest.approx(expected, abs=math.radians(0.1))
    assert fit.force_zero_std < math.radians(0.05)


def test_tangent_fit_on_noise_free_data_is_exact():
    _, theta, _ = _sweep(-13.0, 8.0)
    phi = theta - theta[0]
    fit = fit_tangent(phi, 5.0 * np.tan(theta))
    assert fit.zero_crossing == pytest.approx(-theta[0], abs=1e-7)
    assert fit.force_zero == pytest.approx(-theta[0], abs=1e-7)
    assert fit.r_squared == pytest.approx(1.0)


def test_fit_record_is_serialisable():
    t, theta, _ = _sweep()
    d = fit_sine(t, 5.0 * np.sin(theta), OMEGA).as_dict()
    assert d["model"] == "sine" and len(d["params"]) == 4
    json.dumps(d)


def test_validation():
    t, theta, _ = _sweep()
    f = 5.0 * np.tan(theta)
    with pytest.raises(ValueError, match=r"forces: expected shape \(n,\), got"):
        fit_sine(t, np.column_stack([f, f]), OMEGA)
    with pytest.raises(ValueError, match="forces: expected"):
        fit_sine(t, f[:-1], OMEGA)
    with pytest.raises(ValueError, match="angular_velocity: expected a finite value > 0"):
        fit_sine(t, f, 0.0)
    with pytest.raises(ValueError, match="eta_bounds: expected eta_min < 0 < eta_max"):
        fit_sine(t, f, OMEGA, eta_bounds=(0.1, 1.0))
    with pytest.raises(ValueError, match="p3_bounds"):
        fit_sine(t, f, OMEGA, p3_bounds=(1.5, 2.0))
    with pytest.raises(ValueError, match="t: expected at least 5 samples"):
        fit_sine(t[:3], f[:3], OMEGA)
    with pytest.raises(ValueError, match="nothing to fit against"):
        fit_sine(np.zeros(10), np.zeros(10), OMEGA)
    with pytest.raises(ValueError, match="non-finite"):
        fit_sine(t, np.where(t > t[5], f, np.nan), OMEGA)
    with pytest.raises(ValueError, match="too wide for the tangent model"):
        fit_tangent(np.linspace(0.0, 3.0, 50), np.zeros(50))
    tan_fit = fit_tangent(theta, f)
    with pytest.raises(ValueError, match="expected a sine ModelFit, got 'tangent'"):
        zero_crossing_time(tan_fit)
    with pytest.raises(ValueError, match="expected a sine ModelFit"):
        force_zero_time(tan_fit)
    sine_fit = fit_sine(t, f, OMEGA)
    with pytest.raises(ValueError, match="expected a tangent ModelFit, got 'sine'"):
        zero_crossing_angle(sine_fit)
    with pytest.raises(ValueError, match="expected a tangent ModelFit"):
        force_zero_angle(sine_fit)
