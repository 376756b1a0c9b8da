"""The moment equations of ``normal_align.moments`` (M1-M4), each against a hand-built case."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from normal_align.moments import (
    TorqueLoad,
    combine,
    contact_moment_tcp,
    fit_cop,
    flat_band,
    identify_torque_load,
)
from usacq.geometry import SENSOR2TCP_ROTATION_PAPER, make_transform

S2T = make_transform(SENSOR2TCP_ROTATION_PAPER, [0.0, 0.0, -0.2])
WEIGHT = np.array([0.0, 0.0, -3.05])
COM = np.array([0.001, -0.002, 0.1])  # sensor frame, m
OFFSET = np.array([0.01, -0.02, 0.005])  # N m


def _raw_torques(rots, contact_moment_tcp_, contact_force_tcp):
    """Eq. (16) for moments written out by hand: the contact moment about the TCP moved
    to the sensor origin, plus the weight's moment about it, plus the offset."""
    r = S2T[:3, :3]
    t = S2T[:3, 3]  # sensor origin in {tcp}
    m_s_tcp = contact_moment_tcp_ - np.cross(t, contact_force_tcp)  # about the sensor, {tcp}
    w_s = (WEIGHT @ rots) @ r  # s_bR bW per sample
    return m_s_tcp @ r + np.cross(COM, w_s) + OFFSET


def test_torque_load_identified_exactly_from_free_air():
    rots = Rotation.random(200, random_state=3).as_matrix()
    tau = _raw_torques(rots, np.zeros((200, 3)), np.zeros((200, 3)))
    load = identify_torque_load([(rots[:100], tau[:100]), (rots[100:], tau[100:])], WEIGHT, S2T)
    assert np.allclose(load.com_sensor, COM, atol=1e-12)
    assert np.allclose(load.offset_sensor, OFFSET, atol=1e-12)
    assert load.rms < 1e-12


def test_contact_moment_about_the_tcp_is_recovered():
    """(M2): a known contact wrench at the face, read through the sensor, comes back."""
    rng = np.random.default_rng(0)
    rots = Rotation.random(50, random_state=4).as_matrix()
    f = rng.normal(0.0, 1.0, (50, 3)) + [0.0, 0.0, -5.0]
    cop = np.column_stack([rng.uniform(-0.01, 0.01, 50), rng.uniform(-0.005, 0.005, 50)])
    m = np.cross(np.column_stack([cop, np.zeros(50)]), f)
    tau = _raw_torques(rots, m, f)
    got = contact_moment_tcp(tau, rots, f, TorqueLoad(COM, OFFSET, 0.0), WEIGHT, S2T)
    assert np.allclose(got, m, atol=1e-12)
    # (M3): the centre of pressure from the moments, tangential force irrelevant.
    assert np.allclose(got[:, 0] / f[:, 2], cop[:, 1], atol=1e-12)
    assert np.allclose(-got[:, 1] / f[:, 2], cop[:, 0], atol=1e-12)


@pytest.mark.parametrize("phi0_deg", [-3.0, 0.5, 4.0])
def test_cop_fit_finds_its_zero(phi0_deg):
    rng = np.random.default_rng(1)
    phi = np.linspace(-0.2, 0.15, 800)
    phi0 = math.radians(phi0_deg)
    c = 0.045 * np.sin(phi - phi0)
    # the face's edge holds it: clipped at +-W/2 = 6.5 mm
    c = np.clip(c, -0.0065, 0.0065) + rng.normal(0.0, 2e-4, phi.shape)
    fit = fit_cop(phi, c, np.zeros_like(phi), False)
    assert fit is not None
    assert fit.phi0 == pytest.approx(phi0, abs=math.radians(0.05))
    assert fit.slope == pytest.approx(0.045, rel=0.05)


def test_cop_fit_refuses_a_centre_of_pressure_that_does_not_move():
    phi = np.linspace(-0.2, 0.15, 800)
    assert fit_cop(phi, np.full_like(phi, 1e-4), np.zeros_like(phi), False) is None


def test_flat_band_detected_only_where_the_force_is_flat():
    phi = np.linspace(-0.25, 0.2, 900)
    tangent = 0.8 * np.tan(phi - 0.02)
    assert not flat_band(phi, tangent, 0.02, 0.8)
    rolled = np.where(np.abs(phi - 0.02) < 0.12, 0.0, tangent)  # flat face rolling on a limb
    assert flat_band(phi, rolled, 0.02, 0.8)


def test_combine_weights_by_inverse_variance_and_drops_a_flat_force():
    from normal_align.moments import CopFit

    cop = CopFit(phi0=0.01, std=0.001, slope=0.045, r_squared=0.99, samples=500)
    phi, std, src = combine(0.0, 0.001, cop, False, 0.0)
    assert src == "both" and phi == pytest.approx(0.005) and std == pytest.approx(0.001 / 2**0.5)
    phi, _, src = combine(0.0, 0.001, cop, True, 0.0)
    assert src == "moment" and phi == pytest.approx(0.01)
    phi, std, src = combine(0.0, 0.001, None, True, 0.0)
    assert src == "force" and std == math.inf
    # the TCP's placement on the face limits what the moment can say
    _, std, _ = combine(0.0, 1.0, cop, True, 0.45e-3)
    assert std == pytest.approx(math.hypot(0.001, 0.01))


def test_lever_carries_a_lateral_sensor_error_into_the_centre_of_pressure():
    """(M6): a lateral sensor error ``beta`` (a ratio to the axial force) read through
    M2 moves the centre of pressure by ``t_z beta``: the shift ``merge_variances``
    assumes, in sign and size."""
    rots = np.repeat(np.eye(3)[None], 40, axis=0)
    f = np.tile([0.0, 0.0, -5.0], (40, 1))
    cop_y = np.linspace(-0.004, 0.004, 40)
    m = np.cross(np.column_stack([np.zeros(40), cop_y, np.zeros(40)]), f)
    tau = _raw_torques(rots, m, f)
    beta = 0.01
    f_read = f + np.array([0.0, beta * 5.0, 0.0])  # lateral / axial = F_y / -F_z = beta
    got = contact_moment_tcp(tau, rots, f_read, TorqueLoad(COM, OFFSET, 0.0), WEIGHT, S2T)
    shift = got[:, 0] / f[:, 2] - cop_y
    assert np.allclose(shift, S2T[2, 3] * beta, atol=1e-12)  # t_z beta = -2 mm


def test_combine_with_the_lever_matches_its_stated_uncertainty():
    """(M6): draws of the sensor error (in both crossings, through the lever) and the
    force's own bias: the merged crossing's spread is the stated one; the merge that
    ignores the covariance states one too small."""
    from normal_align.moments import CopFit, merge_variances

    rng = np.random.default_rng(7)
    a, r, t_z, sl, fb, e = -1.0, 0.05, -0.2, 0.01, 0.02, 0.3e-3
    cop = CopFit(phi0=0.0, std=1e-4, slope=r, r_squared=0.99, samples=500)
    var_f, var_m, cov = merge_variances(1e-4, cop, e, fb, a, t_z, sl)
    assert cov == pytest.approx((-1.0 / a) * (-t_z / r) * sl**2)
    errs, stds = [], []
    for _ in range(4000):
        beta, bias, place = rng.normal(0, sl), rng.normal(0, fb), rng.normal(0, e)
        phi_f = -(beta + bias) / a
        phi_m = -t_z * beta / r - place / r
        c = CopFit(phi0=phi_m, std=1e-4, slope=r, r_squared=0.99, samples=500)
        phi, std, src = combine(phi_f, 1e-4, c, False, e, fb, a, t_z, sl)
        assert src == "both"
        errs.append(phi)
        stds.append(std)
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms == pytest.approx(stds[0], rel=0.05)
    assert rms < 1.02 * min(math.sqrt(var_f), math.sqrt(var_m))
    assert math.sqrt(1.0 / (1.0 / var_f + 1.0 / var_m)) < 0.9 * rms


def test_combine_removes_the_sensor_error_the_two_crossings_share():
    """(M6): where the moment's error is the force's sensor error times ``t_z a / r``
    (a narrow face: ``r`` of a few mm) and the force has little else, the GLS weight of
    the moment is negative and the merge removes the shared error: the merged crossing
    is nearer the truth than either (a weight clipped to [0, 1] kept the force's
    ``-beta / a``)."""
    from normal_align.moments import CopFit

    a, r, t_z, sl = -1.0, 0.006, -0.2, 0.01
    beta = 0.008  # the sensor's lateral error in this rotation
    phi_f = -beta / a  # 0.46 deg
    phi_m = -t_z * beta / r  # 15 deg
    cop = CopFit(phi0=phi_m, std=1e-4, slope=r, r_squared=0.99, samples=500)
    phi, std, src = combine(phi_f, 1e-4, cop, False, 0.0, 0.0, a, t_z, sl)
    assert src == "both"
    assert abs(phi) < 0.05 * abs(phi_f)
    assert std < 0.1 * sl / abs(a)
    # without the sensor error term the merge is the plain inverse-variance one
    phi0, _, src0 = combine(0.0, 1e-4, cop, False, 0.0, 0.0, -1.0, -0.2, 0.0)
    assert src0 == "both" and phi0 == pytest.approx(phi_m / 2)


def test_the_verdict_propagates_its_own_error_model_through_the_merges_weight():
    """(M8): the stored shear of a touch ``delta`` from the crossing, by hand; the
    uncertainty of a merge made with a fixed weight under other variances, against
    draws; the weight combine uses."""
    from normal_align.moments import (
        CopFit,
        merge_variances,
        merged_std,
        moment_weight,
        stored_shear_bias,
    )

    # a = -0.8, touched 2 deg away, kappa 0.5: 0.5 * 0.8 * 0.0349 = 0.01396, floor 0.002
    assert stored_shear_bias(0.5, -0.8, math.radians(2.0), 0.002) == pytest.approx(
        math.hypot(0.002, 0.5 * 0.8 * math.radians(2.0)), rel=1e-12
    )
    assert stored_shear_bias(0.5, -0.8, 0.0, 0.002) == 0.002
    # its pull on the crossing alone (bias / |a|) is kappa delta
    assert stored_shear_bias(0.5, -0.8, 0.1, 0.0) / 0.8 == pytest.approx(0.05)

    rng = np.random.default_rng(3)
    w, sf, sm, rho = -0.3, 0.004, 0.01, 0.6
    cov = rho * sf * sm
    draws = rng.multivariate_normal([0, 0], [[sf**2, cov], [cov, sm**2]], 20000)
    spread = float(np.std((1 - w) * draws[:, 0] + w * draws[:, 1]))
    assert merged_std(w, sf**2, sm**2, cov) == pytest.approx(spread, rel=0.03)
    assert merged_std(0.0, sf**2, sm**2, cov) == pytest.approx(sf)
    assert merged_std(1.0, sf**2, sm**2, cov) == pytest.approx(sm)
    assert moment_weight(1.0, 1.0, 1.0) is None  # the difference has no variance

    cop = CopFit(phi0=0.01, std=2e-4, slope=0.03, r_squared=0.99, samples=500)
    args = (3e-4, cop, 0.3e-3, 0.01, -1.0, -0.2, 0.0075)
    phi, std, src = combine(0.0, *args[:1], cop, False, *args[2:])
    w_m = moment_weight(*merge_variances(*args))
    assert src == "both" and phi == pytest.approx(w_m * cop.phi0)
    assert std == pytest.approx(merged_std(w_m, *merge_variances(*args)))
