"""What the moments say: the centre of pressure, and its zero at the normal.

The F/T sensor measures moments too.  The lateral force alone fails where a flat face
rolls on a curved surface: the reaction stays along the probe axis over a band of
angles, the lateral force is about zero there, and its zero crossing is not defined.
The centre of pressure still moves with the angle in that band.  Equations
(``docs/normal_align.md``, "Moments"):

**(M1) Load identification for torques**, eq. (16) written for the moments: the
sensor reads about its origin

    s_tau_m = s_tau_r + s_c x (s_bR bW) + s_tau_off

with ``s_c`` the centre of mass of probe and fixture in the sensor frame and
``s_tau_off`` the torque offset.  With ``bW`` known from the force identification
both enter linearly (``s_c x w = -[w]x s_c``): closed-form least squares over the
free-air rotations (:func:`identify_torque_load`).

**(M2) The contact moment about the TCP**, in {tcp}: with ``t`` the sensor origin in
{tcp} (``sensor2tcp`` translation) and ``F`` the compensated reaction (eq. 19),

    M = tcp_sR (s_tau_m - s_c x s_bR bW - s_tau_off) + t x F.

**(M3) Centre of pressure.**  A reaction ``F`` acting at ``(x_c, y_c, 0)`` on the face
plane has ``M_x = y_c F_z`` and ``M_y = -x_c F_z`` about the TCP (tangential forces at
the face plane add nothing to them: friction and stored shear do not move it), so

    y_c = M_x / F_z   (rotation about x_tcp),   x_c = -M_y / F_z   (about y_tcp).

**(M4) Where it lies, for the contacts that matter** (``phi`` the rotation angle,
``phi_0`` where the probe axis is on the normal):

* flat face on a convex surface of radius ``R`` (a limb): the face touches where the
  surface normal is along the probe axis, ``c = R sin(phi - phi_0)`` while that point
  lies on the face (``|c| < W/2``); the lateral force is ~0 over that band;
* convex face of radius ``R_f`` on a plane: the arc touches where its normal is along
  ``N``, ``c = R_f sin(phi - phi_0)``; lateral force ``F_c tan(phi - phi_0)``;
* flat face on a soft layer over bone (an elastic foundation, pressure ``k(d) d``),
  penetration ``d(y) = delta + y sin(phi - phi_0)``: ``c = int p y / int p``, for a
  linear foundation ``c = W^2 sin(phi - phi_0) / (12 delta)`` until the face lifts
  (``|c| = W/6``); stiffening near bone makes it smaller, never even in the angle.

In every case ``c`` is odd about ``phi_0`` and vanishes there, with a slope
``r = dc/dphi`` of the order of the radius or ``W^2/(12 delta)``.  :func:`fit_cop`
fits ``c = r sin(phi - phi_0) (+ b d)`` on the samples where the centre of pressure
is not held at the face's edge.

**(M5) Merging.** :func:`combine` merges its zero crossing with the lateral force's
(``normal_align.improved``) by inverse variance, where each variance includes what the
statistics do not see: for the moment, the TCP's placement on the face (an offset
``e`` of the TCP moves the zero by ``e / r``); for the force, a lateral bias that no
rotation can tell from a tilt (stored shear, one-way friction: ``b / a``), which the
moment does not see (a tangential force at the face has no moment about the TCP); a
flat band (the lateral force flatter about its crossing than the tangent model: the
crossing is undefined) gives the force no weight.  Where both exist and disagree by
more than their uncertainties allow, the model is wrong for this contact and the
verdict is ``"repeat"``.

**(M6) The lever.** A lateral sensor error ``beta`` (a ratio to the axial force:
cross-talk, what the mounting estimate leaves) moves the force's zero by ``-beta / a``
and, through the ``t x F`` of M2, the centre of pressure by ``t_z beta`` and its zero by
``-t_z beta / r``: the same error in both, ``|t_z a / r|`` times larger in the moment's.
:func:`merge_variances` adds it to both variances with their covariance and
:func:`combine` merges by generalised least squares. Where the moment's error is mostly
the force's sensor error amplified, its GLS weight is *negative*: the difference of the
two crossings measures ``beta``, and the merge removes it from the force's crossing
(a weight clipped to [0, 1] threw that away and kept the force's share of ``beta``).

**(M7) Centring on the pressure.** The passes converge where the reaction has no
lateral component, which is where the probe axis is the skin normal at the centre of
pressure (M4: a face touches a convex surface where the normal is along the axis; an
elastic foundation's springs act along the skin normal). On a curved limb whose
stiffness is uneven under the face (a bone to one side) the pressure is not centred
there: a centre of pressure ``c`` off the TCP on a limb of radius ``R`` leaves the axis
``c / R`` off the normal under the TCP (on the simulated forearm 1.2 mm on 43 mm:
1.65 deg, ``docs/results/refine_passes.md``), which no rotation can see.  Moving the
TCP by ``(x_c, y_c)`` in the face plane, orientation held, puts it where the pressure
acts, whose normal the axis already has; on a plane it changes nothing.
:func:`centre_of_pressure` reads ``(x_c, y_c)`` from a reading held still in contact
(M2, M3); its error is that of the TCP's placement on the face and the lever's
(M6: ``t_z beta``, 0.2 mm per 0.1 % of lateral sensor error through 0.2 m), which is why
the closed loop centres only with a calibrated sensor (``normal_align.procedure``).

**(M8) The verdict's error model.** The merge's weights use fixed priors (M5, M6); the
verdict propagates this rotation's own error model through those weights
(:func:`merged_std`).  Back and forth, the direction bias is fitted and what is left of
the force's bias is the shear the tissue stored at the touch: touching ``delta`` away
from the normal stores a lateral force of about ``a tan(delta)`` of the axial one, and
the share ``kappa`` the skin still holds while the probe sweeps back pulls the crossing
``kappa delta`` towards the orientation it touched at (:func:`stored_shear_bias`;
``delta`` is the crossing's angle from the pose the rotation was commanded from, where the
probe touched).  A pass that
touched near the normal has little of it, a first pass from a start degrees away much.
One way, the prior force bias stays (friction is not cancelled).  The sensor's lateral
error is the rig's: the nominal mounting's prior, or what a calibrated sensor leaves.
The verdict does not rely on the merge cancelling the sensor's error the two crossings
share (M6): it takes the larger of the propagated spread with and without their
covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from normal_align.calibration import LoadModel
from usacq.io.alignment_log import RotationRecord

__all__ = [
    "CopFit",
    "TorqueLoad",
    "centre_of_pressure",
    "combine",
    "contact_moment_tcp",
    "fit_cop",
    "identify_torque_load",
    "merge_variances",
    "merged_std",
    "moment_weight",
    "stored_shear_bias",
]


@dataclass(frozen=True)
class TorqueLoad:
    """Centre of mass and torque offset of eq. (16) for moments (M1).

    Attributes
    ----------
    com_sensor : (3,) float, m
        Centre of mass of probe and fixture in the sensor frame.
    offset_sensor : (3,) float, N m
    rms : float, N m
        RMS residual of the identification.
    """

    com_sensor: NDArray[np.float64]
    offset_sensor: NDArray[np.float64]
    rms: float


def _weight_in_sensor(
    r_tcp2base: NDArray[np.float64], r_s2t: NDArray[np.float64], weight_base: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``s_bR bW`` per sample, (n, 3): ``R_s2t^T R^T bW``."""
    return (weight_base @ r_tcp2base) @ r_s2t


def identify_torque_load(
    samples: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    weight_base: NDArray[np.float64],
    sensor2tcp: NDArray[np.float64],
) -> TorqueLoad:
    """(M1) by least squares.

    Parameters
    ----------
    samples : list of ((n, 3, 3) rotations tcp2base, (n, 3) measured torques)
        Free-air samples, the poses at each torque sample.
    weight_base : (3,) float, N
    sensor2tcp : (4, 4) float
    """
    r_s2t = np.asarray(sensor2tcp, dtype=np.float64)[:3, :3]
    rows, rhs = [], []
    for rots, tau in samples:
        w = _weight_in_sensor(rots, r_s2t, np.asarray(weight_base, dtype=np.float64))
        # s_c x w = -[w]x s_c
        a = np.zeros((w.shape[0], 3, 6))
        a[:, 0, 1], a[:, 0, 2] = w[:, 2], -w[:, 1]
        a[:, 1, 0], a[:, 1, 2] = -w[:, 2], w[:, 0]
        a[:, 2, 0], a[:, 2, 1] = w[:, 1], -w[:, 0]
        a[:, :, 3:] = np.eye(3)
        rows.append(a.reshape(-1, 6))
        rhs.append(tau.reshape(-1))
    a_all, b_all = np.concatenate(rows), np.concatenate(rhs)
    x = np.asarray(np.linalg.lstsq(a_all, b_all, rcond=None)[0], dtype=np.float64)
    rms = float(np.sqrt(np.mean((a_all @ x - b_all) ** 2)))
    return TorqueLoad(x[:3].copy(), x[3:].copy(), rms)


def contact_moment_tcp(
    torques: NDArray[np.float64],
    rots: NDArray[np.float64],
    reaction_tcp: NDArray[np.float64],
    load: TorqueLoad,
    weight_base: NDArray[np.float64],
    sensor2tcp: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(M2): the contact moment about the TCP in {tcp}, (n, 3) N m.

    Parameters
    ----------
    torques : (n, 3) float, measured torques in the sensor frame
    rots : (n, 3, 3) float, tcp2base rotations at the samples
    reaction_tcp : (n, 3) float, compensated reaction (eq. 19)
    load : TorqueLoad
    weight_base : (3,) float
    sensor2tcp : (4, 4) float
    """
    s2t = np.asarray(sensor2tcp, dtype=np.float64)
    w = _weight_in_sensor(rots, s2t[:3, :3], np.asarray(weight_base, dtype=np.float64))
    tau_r = torques - np.cross(load.com_sensor, w) - load.offset_sensor
    return tau_r @ s2t[:3, :3].T + np.cross(s2t[:3, 3], reaction_tcp)


#: Least axial force (N) a reading must hold for its centre of pressure to mean anything.
MIN_CONTACT_FORCE = 0.5


def centre_of_pressure(
    record: RotationRecord,
    load: LoadModel,
    torque_load: TorqueLoad,
    sensor2tcp: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(M3) The centre of pressure on the face from a reading held still in contact.

    Parameters
    ----------
    record : RotationRecord
        A ``static_contact`` reading (any record whose wrench has torques).
    load : LoadModel
        The force load in force (its offset refreshed).
    torque_load : TorqueLoad
        The torque load in force (its offset refreshed with the force's).
    sensor2tcp : (4, 4) float
        The mounting (as identified, where it was).

    Returns
    -------
    (2,) float, m
        ``(x_c, y_c)`` in {tcp}: ``y_c = M_x / F_z``, ``x_c = -M_y / F_z`` of the mean
        compensated contact wrench about the TCP (M2).

    Raises
    ------
    ValueError
        If the reading has no torques or the probe does not press on the tissue.
    """
    wrench = np.asarray(record.wrench, dtype=np.float64)
    if wrench.shape[0] < 2 or not np.any(wrench[:, 3:]):
        raise ValueError(f"{record.where}: no torques in the reading (a force-only sensor)")
    s2t = np.asarray(sensor2tcp, dtype=np.float64)
    pose = np.asarray(record.tcp2base, dtype=np.float64)[record.tcp2base.shape[0] // 2]
    # Eq. (19) on the mean reading: the probe stands still.
    reaction = load.compensate(wrench[None, :, :3].mean(axis=1), pose[None], s2t)[0]
    f_z = float(reaction[2])
    if -f_z < MIN_CONTACT_FORCE:
        raise ValueError(
            f"{record.where}: the probe presses with {-f_z:.2f} N along its axis "
            f"(at least {MIN_CONTACT_FORCE} N for a centre of pressure)"
        )
    m = contact_moment_tcp(
        wrench[:, 3:].mean(axis=0)[None], pose[None, :3, :3], reaction[None], torque_load,
        load.weight_base, s2t,
    )[0]
    return np.array([-m[1] / f_z, m[0] / f_z])


@dataclass(frozen=True)
class CopFit:
    """Zero crossing of the centre of pressure (M3, M4).

    Attributes
    ----------
    phi0 : float, rad
    std : float, rad
        One-sigma (Jacobian) uncertainty of ``phi0``.
    slope : float, m/rad
        ``r`` of ``c = r sin(phi - phi0)``.
    r_squared : float
    samples : int
    """

    phi0: float
    std: float
    slope: float
    r_squared: float
    samples: int


def fit_cop(
    angle: NDArray[np.float64],
    cop: NDArray[np.float64],
    direction: NDArray[np.float64],
    fit_bias: bool,
    edge_fraction: float = 0.7,
) -> CopFit | None:
    """Fit ``c = r sin(phi - phi0) + b d`` to the centre of pressure (M4).

    Samples where ``|c|`` exceeds ``edge_fraction`` of its 98th percentile are left
    out: there the pressure sits at the face's edge and stops moving with the angle.
    Returns ``None`` when the centre of pressure does not move (fewer than 30
    samples, or a slope below 1 mm/rad).
    """
    if angle.shape[0] < 30:
        return None
    lim = edge_fraction * float(np.percentile(np.abs(cop), 98))
    use = np.abs(cop) <= lim
    if np.count_nonzero(use) < 30:
        return None
    phi, c, d = angle[use], cop[use], direction[use]
    slope, icpt = np.polyfit(phi, c, 1)
    if abs(slope) < 1e-3:
        return None
    x0 = np.array([slope, float(np.clip(-icpt / slope, phi.min(), phi.max())), 0.0])
    mask = np.array([True, True, fit_bias])
    scale = max(float(np.median(np.abs(c - np.median(c)))) * 0.1, 1e-5)

    def model(p: NDArray[np.float64]) -> NDArray[np.float64]:
        full = x0.copy()
        full[mask] = p
        return full[0] * np.sin(phi - full[1]) + full[2] * d - c

    def jac(p: NDArray[np.float64]) -> NDArray[np.float64]:
        full = x0.copy()
        full[mask] = p
        cols = np.column_stack([np.sin(phi - full[1]), -full[0] * np.cos(phi - full[1]), d])
        return cols[:, mask]

    sol = least_squares(model, x0[mask], jac=jac, loss="soft_l1", f_scale=scale, method="trf")
    res = sol.fun
    dof = max(1, res.shape[0] - int(mask.sum()))
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * float(np.sum(res**2) / dof)
        std = float(math.sqrt(max(cov[1, 1], 0.0)))
    except np.linalg.LinAlgError:
        std = math.inf
    ss = float(np.sum((c - c.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss if ss > 0 else 0.0
    full = x0.copy()
    full[mask] = sol.x
    return CopFit(float(full[1]), std, float(full[0]), r2, int(phi.shape[0]))


def flat_band(
    angle: NDArray[np.float64],
    ratio: NDArray[np.float64],
    phi0: float,
    gain: float,
    half_width: float = math.radians(2.0),
    threshold: float = 0.5,
) -> bool:
    """Whether the lateral force ratio is flatter about its crossing than the tangent
    model says: the local slope within ``half_width`` of ``phi0`` below ``threshold``
    times the fitted gain (a flat face rolling on a curved surface)."""
    near = np.abs(angle - phi0) <= half_width
    if np.count_nonzero(near) < 10 or np.ptp(angle[near]) < half_width:
        return True
    local = float(np.polyfit(angle[near], ratio[near], 1)[0])
    return abs(local) < threshold * abs(gain)


def merge_variances(
    std_force: float,
    cop: CopFit,
    tcp_placement: float,
    force_bias: float,
    gain: float,
    lever: float = 0.0,
    sensor_lateral: float = 0.0,
) -> tuple[float, float, float]:
    """Variances and covariance of the two zero crossings (M5, M6), rad^2.

    A lateral error ``beta`` of the sensor (a ratio to the axial force: cross-talk,
    what is left of the mounting error) moves the force's zero by ``-beta / a`` and,
    through the lever ``t_z`` of M2, the centre of pressure by ``t_z beta`` and its
    zero by ``-t_z beta / r`` (M6): the same ``beta`` in both, hence the covariance.

    Parameters
    ----------
    std_force : float, rad
    cop : CopFit
    tcp_placement : float, m
    force_bias : float
    gain : float
        ``a``.
    lever : float, m
        ``t_z``, the sensor origin's z in {tcp} (signed; about -0.2 m).
    sensor_lateral : float
        One-sigma lateral sensor error as a ratio to the axial force.

    Returns
    -------
    var_force, var_moment, cov : float
    """
    a = gain if abs(gain) > 1e-6 else math.copysign(1e-6, gain or 1.0)
    k_f = -1.0 / a
    k_m = -lever / cop.slope
    var_f = std_force**2 + (force_bias / abs(a)) ** 2 + (k_f * sensor_lateral) ** 2
    var_m = cop.std**2 + (tcp_placement / abs(cop.slope)) ** 2 + (k_m * sensor_lateral) ** 2
    return var_f, var_m, k_f * k_m * sensor_lateral**2


def combine(
    phi_force: float,
    std_force: float,
    cop: CopFit | None,
    band: bool,
    tcp_placement: float,
    force_bias: float = 0.0,
    gain: float = 1.0,
    lever: float = 0.0,
    sensor_lateral: float = 0.0,
) -> tuple[float, float, str]:
    """Merge the two zero crossings by generalised least squares (M5, M6).

    Each variance holds what the fit's statistics do not see:

    * the moment's: the TCP's placement on the face (an offset ``e`` of the TCP moves
      the centre of pressure's zero by ``e / |r|``), and the lever: a lateral sensor
      error ``beta`` moves it by ``t_z beta / r`` (:func:`merge_variances`);
    * the force's: a lateral bias ``force_bias`` (as a ratio to the axial force) that a
      rotation cannot tell from a tilt (stored shear from the touch, friction when the
      rotation goes one way), which moves its zero by ``force_bias / |a|``; tangential
      forces at the face have no moment about the TCP, so the moment does not see it;
      and the same sensor error ``beta / a``, correlated with the moment's.
      A flat band leaves the force's crossing undefined (no weight).

    The weights are those of the 2x2 covariance, not clipped: where the moment's
    error is mostly the force's sensor error amplified by ``t_z a / r``, the moment's
    weight is negative, and the merge subtracts the sensor error the two crossings
    share (their difference measures it) instead of keeping the force's share of it.

    Parameters
    ----------
    phi_force, std_force : float, rad
        The lateral force's crossing (``normal_align.improved``) and its uncertainty.
    cop : CopFit or None
    band : bool
        The lateral force shows a flat band (its crossing gets no weight).
    tcp_placement : float, m
        How well the TCP is known on the face.
    force_bias : float
        Lateral bias ratio the force's crossing cannot see.
    gain : float
        The fitted lateral gain ``a``.
    lever : float, m
        ``t_z`` of M2 (signed).
    sensor_lateral : float
        The sensor's lateral error as a ratio to the axial force (one sigma).

    Returns
    -------
    phi0, std : float, rad
        The merged crossing and its one-sigma uncertainty, systematic terms included.
    source : {"force", "moment", "both"}
    """
    a = max(abs(gain), 1e-6)
    var_f = std_force**2 + (force_bias / a) ** 2 + (sensor_lateral / a) ** 2
    if cop is None or not math.isfinite(cop.std):
        return phi_force, (math.inf if band else math.sqrt(var_f)), "force"
    var_f, var_m, cov = merge_variances(
        std_force, cop, tcp_placement, force_bias, gain, lever, sensor_lateral
    )
    if band or not math.isfinite(var_f):
        return cop.phi0, math.sqrt(var_m), "moment"
    w_m = moment_weight(var_f, var_m, cov)
    if w_m is None:
        return phi_force, math.sqrt(var_f), "force"
    phi = (1.0 - w_m) * phi_force + w_m * cop.phi0
    return phi, merged_std(w_m, var_f, var_m, cov), "both"


def moment_weight(var_f: float, var_m: float, cov: float) -> float | None:
    """GLS weight of the moment's crossing in the merge (M5, M6).

    ``(var_f - cov) / (var_f + var_m - 2 cov)``: negative where the two share an error
    that is larger in the moment's.  None when the difference of the two crossings
    has no variance (the force alone then decides).
    """
    den = var_f + var_m - 2.0 * cov
    if not den > 0:
        return None
    return (var_f - cov) / den


def merged_std(w_m: float, var_f: float, var_m: float, cov: float) -> float:
    """One-sigma uncertainty of ``(1 - w_m) phi_force + w_m phi_moment``, rad, for the
    given variances and covariance of the two crossings (rad^2).

    The weight need not be the GLS weight of these variances: the verdict propagates
    the rotation's own error model (M8) through the weight the merge used.
    """
    var = (1.0 - w_m) ** 2 * var_f + w_m**2 * var_m + 2.0 * w_m * (1.0 - w_m) * cov
    return math.sqrt(max(var, 0.0))


def stored_shear_bias(touch_shear: float, gain: float, offset: float, floor: float) -> float:
    """Lateral bias ratio the shear stored since the touch leaves in a rotation (M8).

    ``sqrt(floor^2 + (kappa a offset)^2)``: the shear the tissue stored when the probe
    touched ``offset`` away from the normal is a lateral force of about
    ``a tan(offset)`` of the axial one; the share ``kappa`` of it the skin still holds
    while the probe sweeps back through the normal moves the force's crossing by
    ``kappa offset``, towards the orientation it touched at.

    Parameters
    ----------
    touch_shear : float
        ``kappa``, the share of the touch's lateral force still stored.
    gain : float
        The fitted lateral gain ``a``.
    offset : float, rad
        The crossing's angle from the pose the rotation was commanded from (the touch).
    floor : float
        What is left when the probe touched on the normal (a ratio to the axial force).
    """
    return math.hypot(floor, touch_shear * abs(gain) * abs(offset))


def has_torques(record: RotationRecord) -> bool:
    """Whether the record's torque columns carry a signal (a force-only sensor, or a
    log converted without them, has zeros)."""
    return bool(np.ptp(record.wrench[:, 3:], axis=0).max() > 1e-6)
