"""Kalman filter, cumulative-PSD cut-off, FIR with the eq. (18) group delay, zero-phase filter."""

import math
import time

import numpy as np
import pytest
from scipy import signal as sps

from normal_align.filters import (
    KALMAN_Q,
    KALMAN_R,
    cumulative_psd,
    design_lowpass_fir,
    fir_lowpass,
    group_delay,
    kalman_filter,
    kalman_filter_reference,
    kalman_gains,
    kalman_steady_state_gain,
    nominal_rate,
    psd_cutoff,
    resample_uniform,
    zero_phase_lowpass,
)

FS = 83.0


def _hand_kalman(z, q, r, x0, p0):
    """Scalar random-walk Kalman filter, predict then update, written out."""
    x, p, out = x0, p0, []
    for zk in z:
        p = p + q
        k = p / (p + r)
        x = x + k * (zk - x)
        p = (1 - k) * p
        out.append(x)
    return np.array(out)


# --------------------------------------------------------------------------- Kalman


def test_kalman_matches_filterpy_batch_filter_and_a_hand_recursion():
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 1.0, (300, 3))
    for q, r in [(KALMAN_Q, KALMAN_R), (1e-6, 1e-2)]:
        fast = kalman_filter(z, q, r, x0=np.zeros(3))
        ref = kalman_filter_reference(z, q, r, x0=np.zeros(3))
        np.testing.assert_allclose(fast, ref, atol=1e-12)
        for k in range(3):
            hand = _hand_kalman(z[:, k], q, r, 0.0, 1.0)
            np.testing.assert_allclose(fast[:, k], hand, atol=1e-12)


def test_kalman_with_q_much_larger_than_r_passes_the_measurement():
    k = kalman_steady_state_gain(KALMAN_Q, KALMAN_R)
    assert k == pytest.approx(0.99019514, abs=1e-8)
    gains = kalman_gains(50)
    assert gains[-1] == pytest.approx(k, abs=1e-15)
    assert np.all(gains > 0.99)
    rng = np.random.default_rng(1)
    z = np.cumsum(rng.normal(0.0, 0.1, 1000))
    y = kalman_filter(z)
    # e_k = y_k - z_k = (1 - K)(e_{k-1} - dz_k), so |e| <= (1 - K)/K max|dz| ~ 1 % of a step.
    bound = (1 - k) / k * np.max(np.abs(np.diff(z)))
    assert np.max(np.abs(y - z)) <= bound * (1 + 1e-9)
    assert bound < 0.01 * np.max(np.abs(np.diff(z)))


def test_kalman_gain_sequence_converges_to_the_riccati_solution():
    for q, r in [(1e-4, 1e-6), (1e-6, 1e-4), (1e-3, 1e-3)]:
        gains = kalman_gains(5000, q, r)
        assert gains[-1] == pytest.approx(kalman_steady_state_gain(q, r), rel=1e-9)


def test_kalman_is_fast_and_keeps_shape():
    z = np.random.default_rng(2).normal(0.0, 1.0, (1500, 3))
    kalman_filter(z)  # warm-up (imports, caches)
    t0 = time.perf_counter()
    y = kalman_filter(z)
    assert time.perf_counter() - t0 < 0.05
    assert y.shape == z.shape
    assert kalman_filter(z[:, 0]).shape == (1500,)


def test_kalman_validation():
    z = np.zeros((10, 3))
    with pytest.raises(ValueError, match="q: expected"):
        kalman_filter(z, q=0.0)
    with pytest.raises(ValueError, match="r: expected"):
        kalman_filter(z, r=-1.0)
    with pytest.raises(ValueError, match="x0: expected 3"):
        kalman_filter(z, x0=np.zeros(2))
    shape_msg = r"values: expected shape \(n,\) or \(n, k\), got \(2, 2, 2\)"
    with pytest.raises(ValueError, match=shape_msg):
        kalman_filter(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        kalman_filter(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="n: expected >= 1"):
        kalman_gains(0)


# --------------------------------------------------------------------------- PSD


def _tones(n=1000, fs=100.0):
    # Powers 0.5, 0.2, 0.2, 0.1 at bin-centred 1, 3, 7, 20 Hz (power of A sin = A^2 / 2).
    t = np.arange(n) / fs
    powers = {1.0: 0.5, 3.0: 0.2, 7.0: 0.2, 20.0: 0.1}
    x = sum(math.sqrt(2 * p) * np.sin(2 * math.pi * f * t + f) for f, p in powers.items())
    return x, fs


@pytest.mark.parametrize(
    ("fraction", "expected"),
    [(0.3, 1.0), (0.5, 1.0), (0.6, 3.0), (0.86, 7.0), (0.9, 7.0), (0.95, 20.0)],
)
def test_psd_cutoff_on_tones_of_known_power(fraction, expected):
    x, fs = _tones()
    assert psd_cutoff(x, fs, fraction) == pytest.approx(expected)


def test_cumulative_psd_counts_the_variance_of_the_detrended_signal():
    x, fs = _tones()
    freqs, frac = cumulative_psd(x + 3.0, fs)  # the mean is not counted
    assert frac[-1] == pytest.approx(1.0)
    assert np.all(np.diff(frac) >= 0)
    at = {f: frac[np.argmin(np.abs(freqs - f))] for f in (1.0, 3.0, 7.0, 20.0)}
    np.testing.assert_allclose(list(at.values()), [0.5, 0.7, 0.9, 1.0], atol=1e-9)
    # Welch with Hann windows leaks a little but finds the same band.
    assert psd_cutoff(x, fs, 0.86, method="welch", nperseg=500) == pytest.approx(7.0, abs=0.5)


def test_psd_validation():
    x, fs = _tones()
    with pytest.raises(ValueError, match="energy_fraction"):
        psd_cutoff(x, fs, 0.0)
    with pytest.raises(ValueError, match="no energy left"):
        psd_cutoff(np.ones(100), fs)
    with pytest.raises(ValueError, match="method: expected"):
        psd_cutoff(x, fs, method="fft")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"values: expected shape \(n,\)"):
        psd_cutoff(np.zeros((10, 2)), fs)
    with pytest.raises(ValueError, match="fs: expected"):
        psd_cutoff(x, 0.0)


# --------------------------------------------------------------------------- FIR


def test_group_delay_eq18():
    assert group_delay(51, 83.0) == pytest.approx(50 / 166.0)
    assert group_delay(3, 100.0) == pytest.approx(0.01)


def test_fir_group_delay_of_a_ramp_is_removed_by_the_time_shift():
    t = 2.0 + np.arange(600) / FS
    ramp = 0.7 * t - 3.0
    out = fir_lowpass(t, ramp, cutoff=5.0, numtaps=51)
    assert out.delay == pytest.approx(25 / FS)
    assert out.values.shape == (600 - 50,)  # S - 1 warm-up samples dropped
    # Causal output lags by t_de; after the eq. (18) shift it lies on the ramp.
    np.testing.assert_allclose(out.values, 0.7 * out.times - 3.0, atol=1e-9)
    lagged = np.interp(out.times + out.delay, t, ramp)
    assert np.max(np.abs(out.values - lagged)) == pytest.approx(0.7 * out.delay, rel=1e-6)
    assert out.times[0] == pytest.approx(t[0] + out.delay)
    assert out.times[-1] == pytest.approx(t[-1] - out.delay)


def test_fir_passes_a_slow_sine_in_phase_and_removes_fast_noise():
    t = np.arange(2000) / FS
    slow = np.sin(2 * math.pi * 0.2 * t)
    fast = 0.5 * np.sin(2 * math.pi * 25.0 * t)
    out = fir_lowpass(t, np.column_stack([slow + fast, slow]), cutoff=5.0, numtaps=51)
    truth = np.sin(2 * math.pi * 0.2 * out.times)
    np.testing.assert_allclose(out.values[:, 1], truth, atol=2e-3)
    np.testing.assert_allclose(out.values[:, 0], truth, atol=5e-3)


def test_fir_and_zero_phase_share_the_minus_6db_point():
    taps = design_lowpass_fir(5.0, FS, 51)
    assert np.sum(taps) == pytest.approx(1.0)
    _, h = sps.freqz(taps, worN=[5.0], fs=FS)
    assert abs(h[0]) == pytest.approx(0.5, abs=0.01)
    sos = sps.butter(4, 5.0, fs=FS, output="sos")
    _, hb = sps.sosfreqz(sos, worN=[5.0], fs=FS)
    assert abs(hb[0]) ** 2 == pytest.approx(0.5, abs=1e-6)  # forward-backward: |H|^2


def test_zero_phase_has_no_delay():
    t = np.arange(1500) / FS
    x = np.sin(2 * math.pi * 0.2 * t)
    out = zero_phase_lowpass(t, x, cutoff=5.0)
    assert out.delay == 0.0 and out.times.shape == t.shape
    np.testing.assert_allclose(out.values[10:-10], x[10:-10], atol=1e-3)
    np.testing.assert_allclose(out.values, x, atol=5e-3)  # odd padding at the ends


def test_resample_uniform_handles_jitter():
    rng = np.random.default_rng(4)
    t = np.arange(800) / FS + rng.uniform(-1e-3, 1e-3, 800)
    assert nominal_rate(t) == pytest.approx(FS, rel=1e-2)
    line = np.column_stack([2.0 * t + 1.0, -t])
    uni = resample_uniform(t, line)
    assert uni.fs == pytest.approx(nominal_rate(t))
    np.testing.assert_allclose(np.diff(uni.times), 1.0 / uni.fs, rtol=1e-9)
    np.testing.assert_allclose(uni.values[:, 0], 2.0 * uni.times + 1.0, atol=1e-9)
    assert uni.times[0] == t[0] and uni.times[-1] <= t[-1]
    fixed = resample_uniform(t, line[:, 0], fs=50.0)
    assert fixed.fs == 50.0 and fixed.values.ndim == 1


def test_filter_validation():
    t = np.arange(100) / FS
    x = np.zeros(100)
    with pytest.raises(ValueError, match="numtaps: expected an odd integer"):
        fir_lowpass(t, x, 5.0, numtaps=50)
    with pytest.raises(ValueError, match="cutoff: expected 0 < cutoff < fs/2"):
        fir_lowpass(t, x, 50.0)
    with pytest.raises(ValueError, match="resample with resample_uniform first"):
        fir_lowpass(t + np.random.default_rng(0).uniform(0, 2e-3, 100), x, 5.0)
    with pytest.raises(ValueError, match="warm-up"):
        fir_lowpass(t[:40], x[:40], 5.0, numtaps=51)
    with pytest.raises(ValueError, match="values: expected 100 samples"):
        fir_lowpass(t, x[:90], 5.0)
    with pytest.raises(ValueError, match="not strictly increasing"):
        fir_lowpass(t[::-1], x, 5.0)
    with pytest.raises(ValueError, match="order: expected"):
        zero_phase_lowpass(t, x, 5.0, order=0)
    with pytest.raises(ValueError, match="need more than"):
        zero_phase_lowpass(t[:12], x[:12], 5.0)
    with pytest.raises(ValueError, match="resample with resample_uniform first"):
        zero_phase_lowpass(t + np.random.default_rng(0).uniform(0, 2e-3, 100), x, 5.0)
    with pytest.raises(ValueError, match=r"times: expected shape \(n,\)"):
        resample_uniform(np.zeros((3, 3)), np.zeros(3))
