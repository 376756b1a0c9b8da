"""Force models of a fan rotation and their fits (Jiang et al. 2021, eqs. 11-14).

Tangent model, eq. (11), against the rotation angle ``phi`` (rad, measured by the
robot)::

    F(phi) = F_a tan(phi - phi_0) + F_b

where ``theta = phi - phi_0`` is the offset from the normal; :func:`fit_tangent`.

Sine model, eq. (12), against time ``t`` (s, measured from the rotation start)::

    F(t) = p1 + p2 sin(2 pi p3 t + p4)

fitted by SLSQP (``scipy.optimize.minimize``) to the eq. (13) objective
``1/(2N) sum_j (F(t_j) - F^_j)^2`` subject to
``eta_min <= 2 pi p3 t_k + p4 <= eta_max`` for all k; :func:`fit_sine`.  The phase
is the offset angle ``theta``, so the normal is at phase 0, ``t_f = -p4 / (2 pi p3)``
(eq. 14): :func:`zero_crossing_time`.

Phase zero or force zero?
-------------------------
Eq. (14) takes the time of phase 0, where the model equals its bias ``p1``
(``F_b`` of eq. 11); Sec. III-A defines the normal as the pose of zero lateral
force.  The two agree only when ``p1 = 0``, and on tan-shaped data they do not:
over the short phase span of a fan rotation (25 deg) the basis
``{1, sin(theta), cos(theta)}`` is nearly degenerate, ``p1`` trades against ``p4``,
and the phase offset absorbs the quadratic part of ``tan`` on an asymmetric range.
On noise-free ``5 tan(theta)`` over ``[-15, 10]`` deg with ``p3`` at its nominal
value the phase-zero reading is 7.6 deg off (15 deg over ``[-15, 5]``), and with
0.05 N of noise it scatters by several degrees; the zero of the fitted *curve* is
within 0.05 deg in all of these cases.  Both are reported: ``zero_crossing``
(phase 0, eq. 14 literally) and ``force_zero`` (fitted force 0,
:func:`force_zero_time`).  The same holds for the tangent model: ``phi_0`` and
``phi_0 - atan(F_b / F_a)``.

Choices the paper leaves open (documented, exposed as parameters):

* ``eta_min, eta_max = -pi/2, +pi/2``: the phase stays on the monotonic branch of
  the sine through its zero, so there is exactly one zero crossing to report.  The
  phase is linear in ``t``, so "for all k" is the same as at the first and the last
  sample; those two are passed to SLSQP (four linear inequality constraints).
* ``p3 > 0`` (the phase increases with time), so the sign of the force slope goes
  into ``p2``; this removes the ``(p2, p3, p4) -> (-p2, -p3, -p4)`` ambiguity.
  ``p3`` is bounded to ``p3_bounds`` times its nominal value ``omega / (2 pi)``,
  ``omega`` the commanded angular velocity (the phase rate *is* the angular rate).
* Initial guess: ``p3 = omega / (2 pi)``, and ``p2``, ``p4`` from a straight-line fit
  (slope ``p2 omega``, zero crossing of the line at phase 0), ``p1 = 0``.
* Time is measured from ``origin`` (the first sample by default) and scaled to
  ``[0, 1]`` inside the optimiser, for conditioning.

Uncertainties are from the Gauss-Newton covariance ``s^2 (J^T J)^-1`` with
``s^2 = SSR / (N - p)``; that assumes independent residuals, so it is optimistic for
low-pass filtered data (see :mod:`normal_align.paper`, which corrects for it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize, minimize_scalar

__all__ = [
    "ETA_BOUNDS",
    "ModelFit",
    "fit_sine",
    "fit_tangent",
    "sine_model",
    "tangent_model",
    "force_zero_angle",
    "force_zero_time",
    "zero_crossing_angle",
    "zero_crossing_time",
]

#: Default phase bounds ``(eta_min, eta_max)`` of eq. (13), rad.
ETA_BOUNDS = (-math.pi / 2, math.pi / 2)

# Keep the tangent away from its poles: |phi - phi_0| <= pi/2 - _TAN_MARGIN.
_TAN_MARGIN = math.radians(5.0)


@dataclass(frozen=True)
class ModelFit:
    """A fitted force model.

    Attributes
    ----------
    model : {"sine", "tangent"}
    params : tuple of float
        Sine: ``(p1 [N], p2 [N], p3 [Hz], p4 [rad])`` of eq. (12), time from ``origin``.
        Tangent: ``(F_a [N], F_b [N], phi_0 [rad])`` of eq. (11).
    param_std : tuple of float
        One-sigma uncertainties of ``params`` (NaN where the covariance is singular).
    residual_rms : float, N
    r_squared : float
    zero_crossing : float
        Where the model phase is 0: absolute time ``t_f`` (s, ``origin`` included) for
        the sine, rotation angle ``phi_0`` (rad) for the tangent.
    zero_crossing_std : float
        One-sigma uncertainty of ``zero_crossing`` (s or rad).
    force_zero : float
        Where the fitted force is 0 on the model's monotonic branch: absolute time
        (sine) or angle (tangent); NaN when the curve does not reach 0 there.
    force_zero_std : float
        One-sigma uncertainty of ``force_zero``: the standard error of the fitted
        curve at ``force_zero`` divided by the curve's slope there.
    converged : bool
        The optimiser reported success.
    message : str
        The optimiser's message.
    n_samples : int
    origin : float, s
        Time subtracted before fitting (sine); 0 for the tangent.
    active_constraints : tuple of str
        Bounds and eq. (13) constraints active at the solution (``"eta_min"``,
        ``"eta_max"``, ``"p3_min"``, ``"p3_max"``, ``"phi0_min"``, ``"phi0_max"``).
    """

    model: str
    params: tuple[float, ...]
    param_std: tuple[float, ...]
    residual_rms: float
    r_squared: float
    zero_crossing: float
    zero_crossing_std: float
    force_zero: float
    force_zero_std: float
    converged: bool
    message: str
    n_samples: int
    origin: float = 0.0
    active_constraints: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, object]:
        """JSON-serialisable summary."""
        return {
            "model": self.model,
            "params": [float(v) for v in self.params],
            "param_std": [float(v) for v in self.param_std],
            "residual_rms_N": self.residual_rms,
            "r_squared": self.r_squared,
            "zero_crossing": self.zero_crossing,
            "zero_crossing_std": self.zero_crossing_std,
            "force_zero": self.force_zero,
            "force_zero_std": self.force_zero_std,
            "converged": self.converged,
            "message": self.message,
            "n_samples": self.n_samples,
            "origin": self.origin,
            "active_constraints": list(self.active_constraints),
        }


# --------------------------------------------------------------------------- helpers


def _as_series(
    x: ArrayLike, y: ArrayLike, xname: str, minimum: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.ndim != 1:
        raise ValueError(f"{xname}: expected shape (n,), got {xa.shape}")
    if ya.ndim != 1:
        raise ValueError(f"forces: expected shape (n,), got {ya.shape}")
    if ya.shape[0] != xa.shape[0]:
        raise ValueError(
            f"forces: expected {xa.shape[0]} samples (one per {xname}), got {ya.shape[0]}"
        )
    if xa.shape[0] < minimum:
        raise ValueError(f"{xname}: expected at least {minimum} samples, got {xa.shape[0]}")
    for name, arr in ((xname, xa), ("forces", ya)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise ValueError(f"{name}: {bad} non-finite value(s)")
    if float(np.ptp(xa)) <= 0:
        raise ValueError(f"{xname}: all samples at the same value, nothing to fit against")
    return xa, ya


def _r_squared(resid: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    sst = float(np.sum((y - np.mean(y)) ** 2))
    ssr = float(np.sum(resid**2))
    return 1.0 - ssr / sst if sst > 0 else float("nan")


def _covariance(jac: NDArray[np.float64], resid: NDArray[np.float64]) -> NDArray[np.float64]:
    n, p = jac.shape
    dof = max(n - p, 1)
    s2 = float(np.sum(resid**2)) / dof
    # Column scaling, then the SVD: the sine parameters are strongly correlated.
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0) or not np.all(np.isfinite(norms)):
        return np.full((p, p), np.nan)
    _, sv, vt = np.linalg.svd(jac / norms, full_matrices=False)
    if sv[-1] <= 1e-12 * sv[0]:
        return np.full((p, p), np.nan)
    inv_scaled = (vt.T / sv**2) @ vt
    return s2 * inv_scaled / np.outer(norms, norms)


def _std(cov: NDArray[np.float64]) -> tuple[float, ...]:
    d = np.diag(cov)
    return tuple(float(math.sqrt(v)) if np.isfinite(v) and v >= 0 else float("nan") for v in d)


def _propagate(grad: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
    v = float(grad @ cov @ grad)
    return math.sqrt(v) if np.isfinite(v) and v >= 0 else float("nan")


def _zero_std(model_grad: NDArray[np.float64], slope: float, cov: NDArray[np.float64]) -> float:
    """Std of the root of a fitted curve: std of the curve there / |slope| (implicit function)."""
    if not (np.isfinite(slope) and slope != 0):
        return float("nan")
    return _propagate(model_grad, cov) / abs(slope)


# --------------------------------------------------------------------------- sine


def sine_model(params: ArrayLike, t: ArrayLike, origin: float = 0.0) -> NDArray[np.float64]:
    """Eq. (12): ``p1 + p2 sin(2 pi p3 (t - origin) + p4)``.

    Parameters
    ----------
    params : (4,) float
        ``(p1 [N], p2 [N], p3 [Hz], p4 [rad])``.
    t : (n,) float, s
    origin : float, s

    Returns
    -------
    (n,) float, N
    """
    p1, p2, p3, p4 = (float(v) for v in np.asarray(params, dtype=np.float64).reshape(4))
    tau = np.asarray(t, dtype=np.float64) - origin
    return p1 + p2 * np.sin(2 * math.pi * p3 * tau + p4)


def fit_sine(
    t: ArrayLike,
    forces: ArrayLike,
    angular_velocity: float,
    eta_bounds: tuple[float, float] = ETA_BOUNDS,
    origin: float | None = None,
    p3_bounds: tuple[float, float] = (0.5, 2.0),
    maxiter: int = 500,
    ftol: float = 1e-10,
) -> ModelFit:
    """Fit eq. (12) by SLSQP under the eq. (13) phase constraints.

    Parameters
    ----------
    t : (n,) float, s
        Sample times (any clock; ``origin`` is subtracted).
    forces : (n,) float, N
        Lateral force (FCRF) of the rotation.
    angular_velocity : float, rad/s
        Commanded speed ``omega`` (> 0); nominal ``p3 = omega / (2 pi)``.
    eta_bounds : (float, float), rad
        ``(eta_min, eta_max)``; must contain 0.
    origin : float, optional, s
        Time origin; ``t[0]`` when omitted.
    p3_bounds : (float, float)
        Bounds on ``p3`` as multiples of its nominal value (a factor of 2 either way:
        the phase rate is the angular rate, so it is known up to the robot's tracking).
    maxiter : int
    ftol : float
        SLSQP tolerance on the (scaled) objective.

    Returns
    -------
    ModelFit
        ``model="sine"``; ``zero_crossing`` is the absolute ``t_f`` of eq. (14).
    """
    ta, y = _as_series(t, forces, "t", 5)
    omega = float(angular_velocity)
    if not (math.isfinite(omega) and omega > 0):
        raise ValueError(
            f"angular_velocity: expected a finite value > 0 rad/s, got {angular_velocity}"
        )
    eta_min, eta_max = (float(v) for v in eta_bounds)
    if not (eta_min < 0 < eta_max):
        raise ValueError(f"eta_bounds: expected eta_min < 0 < eta_max, got {eta_bounds}")
    k_lo, k_hi = (float(v) for v in p3_bounds)
    if not (0 < k_lo <= 1 <= k_hi):
        raise ValueError(f"p3_bounds: expected 0 < low <= 1 <= high, got {p3_bounds}")
    t0 = float(ta[0]) if origin is None else float(origin)
    if not math.isfinite(t0):
        raise ValueError(f"origin: expected a finite time, got {origin}")

    tau = ta - t0
    span = float(np.max(np.abs(tau)))
    s = tau / span  # scaled time, |s| <= 1
    s_lo, s_hi = float(np.min(s)), float(np.max(s))
    # Internal parameters q = (p1, p2, a, b): phase = a s + b, a = 2 pi p3 span, b = p4.
    a_nom = omega * span
    # Initial guess from a straight line F = c0 + c1 tau.
    c1, c0 = np.polyfit(tau, y, 1)
    p2_0 = c1 / omega if c1 != 0 else float(np.std(y))
    tau_zero = -c0 / c1 if c1 != 0 else float(np.mean(tau))
    b_0 = -a_nom * tau_zero / span
    # Keep the start feasible: phase at both ends inside the eta bounds.
    b_lo, b_hi = eta_min - a_nom * s_lo, eta_max - a_nom * s_hi
    b_0 = float(np.clip(b_0, b_lo, b_hi)) if b_lo <= b_hi else 0.5 * (b_lo + b_hi)
    q0 = np.array([0.0, p2_0, a_nom, b_0])

    # Scale the objective to O(1) so that ftol means the same for any force level.
    y_scale = float(np.std(y)) or 1.0
    n = y.shape[0]

    def objective(q: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        phase = q[2] * s + q[3]
        sn, cs = np.sin(phase), np.cos(phase)
        r = (q[0] + q[1] * sn - y) / y_scale
        val = 0.5 * float(r @ r) / n  # eq. (13)
        g = np.array([r.sum(), r @ sn, q[1] * (r @ (cs * s)), q[1] * (r @ cs)]) / (n * y_scale)
        return val, g

    # eq. (13) for all k <=> at the two extreme (scaled) times, since the phase is linear.
    cons_a = np.array([[0, 0, -s_lo, -1], [0, 0, -s_hi, -1], [0, 0, s_lo, 1], [0, 0, s_hi, 1]])
    cons_c = np.array([eta_max, eta_max, -eta_min, -eta_min])
    constraints = {
        "type": "ineq",
        "fun": lambda q: cons_a @ q + cons_c,
        "jac": lambda q: cons_a,
    }
    bounds = [(None, None), (None, None), (k_lo * a_nom, k_hi * a_nom), (None, None)]
    res = minimize(
        objective,
        q0,
        jac=True,
        method="SLSQP",
        bounds=bounds,
        constraints=[constraints],
        options={"maxiter": int(maxiter), "ftol": float(ftol)},
    )
    q = np.asarray(res.x, dtype=np.float64)
    p1, p2, a, b = (float(v) for v in q)
    p3 = a / (2 * math.pi * span)
    p4 = b
    params = np.array([p1, p2, p3, p4])
    fitted = sine_model(params, ta, t0)
    resid = fitted - y

    # Covariance in the natural parameters.
    w = 2 * math.pi * p3
    phase = w * tau + p4
    cs = np.cos(phase)
    jac = np.column_stack([np.ones(n), np.sin(phase), p2 * cs * 2 * math.pi * tau, p2 * cs])
    cov = _covariance(jac, resid)
    tau_f = -p4 / w  # eq. (14): phase 2 pi p3 t_f + p4 = 0
    grad = np.array([0.0, 0.0, p4 / (2 * math.pi * p3**2), -1.0 / w])
    # Fitted force zero on the branch |phase| <= pi/2: sin(phase) = -p1 / p2.
    u = -p1 / p2 if p2 != 0 else float("nan")
    if np.isfinite(u) and abs(u) <= 1:
        phase_z = math.asin(u)
        tau_z = (phase_z - p4) / w
        cz = math.cos(phase_z)
        g_model = np.array([1.0, u, p2 * cz * 2 * math.pi * tau_z, p2 * cz])
        force_zero = t0 + tau_z
        force_zero_std = _zero_std(g_model, p2 * cz * w, cov)
    else:
        force_zero = force_zero_std = float("nan")
    ph_lo, ph_hi = a * s_lo + b, a * s_hi + b
    tol = 1e-7
    active = []
    if min(ph_lo, ph_hi) <= eta_min + tol:
        active.append("eta_min")
    if max(ph_lo, ph_hi) >= eta_max - tol:
        active.append("eta_max")
    if a <= k_lo * a_nom * (1 + 1e-7):
        active.append("p3_min")
    if a >= k_hi * a_nom * (1 - 1e-7):
        active.append("p3_max")
    return ModelFit(
        model="sine",
        params=tuple(float(v) for v in params),
        param_std=_std(cov),
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        r_squared=_r_squared(resid, y),
        zero_crossing=t0 + tau_f,
        zero_crossing_std=_propagate(grad, cov),
        force_zero=force_zero,
        force_zero_std=force_zero_std,
        converged=bool(res.success),
        message=str(res.message),
        n_samples=n,
        origin=t0,
        active_constraints=tuple(active),
    )


def zero_crossing_time(fit: ModelFit) -> float:
    """``t_f`` of eq. (14): the absolute time where ``2 pi p3 (t - origin) + p4 = 0``, s."""
    if not isinstance(fit, ModelFit) or fit.model != "sine":
        got = fit.model if isinstance(fit, ModelFit) else type(fit).__name__
        raise ValueError(f"fit: expected a sine ModelFit, got {got!r}")
    _, _, p3, p4 = fit.params
    return fit.origin - p4 / (2 * math.pi * p3)


def force_zero_time(fit: ModelFit) -> float:
    """Absolute time where the fitted eq. (12) curve is 0 (``sin(phase) = -p1/p2``), s.

    NaN when ``|p1 / p2| > 1`` (the curve does not reach zero).
    """
    if not isinstance(fit, ModelFit) or fit.model != "sine":
        got = fit.model if isinstance(fit, ModelFit) else type(fit).__name__
        raise ValueError(f"fit: expected a sine ModelFit, got {got!r}")
    return fit.force_zero


# --------------------------------------------------------------------------- tangent


def tangent_model(params: ArrayLike, angle: ArrayLike) -> NDArray[np.float64]:
    """Eq. (11): ``F_a tan(angle - phi_0) + F_b``.

    Parameters
    ----------
    params : (3,) float
        ``(F_a [N], F_b [N], phi_0 [rad])``.
    angle : (n,) float, rad

    Returns
    -------
    (n,) float, N
    """
    fa, fb, phi0 = (float(v) for v in np.asarray(params, dtype=np.float64).reshape(3))
    return fa * np.tan(np.asarray(angle, dtype=np.float64) - phi0) + fb


def _tangent_linear(
    phi0: float, angle: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.column_stack([np.tan(angle - phi0), np.ones_like(angle)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return coef, a @ coef - y


def fit_tangent(angle: ArrayLike, forces: ArrayLike) -> ModelFit:
    """Fit eq. (11) against the measured rotation angle.

    For a fixed ``phi_0`` the model is linear in ``(F_a, F_b)``; the fit minimises the
    squared residual over ``phi_0`` (bounded scalar search, variable projection) with
    the linear pair solved in closed form at each step.  ``phi_0`` is bounded so that
    ``|angle - phi_0| <= 85 deg`` over the data (away from the tangent's poles).

    Parameters
    ----------
    angle : (n,) float, rad
        Rotation angle of each sample (e.g. from the first pose of the rotation).
    forces : (n,) float, N

    Returns
    -------
    ModelFit
        ``model="tangent"``, ``params = (F_a, F_b, phi_0)``, ``zero_crossing = phi_0``.
    """
    phi, y = _as_series(angle, forces, "angle", 4)
    lo = float(np.max(phi)) - (math.pi / 2 - _TAN_MARGIN)
    hi = float(np.min(phi)) + (math.pi / 2 - _TAN_MARGIN)
    if lo >= hi:
        raise ValueError(
            f"angle: span {math.degrees(float(np.ptp(phi))):.1f} deg is too wide for the "
            f"tangent model (at most {math.degrees(math.pi - 2 * _TAN_MARGIN):.0f} deg)"
        )

    def ssr(phi0: float) -> float:
        _, r = _tangent_linear(phi0, phi, y)
        return float(r @ r)

    # Coarse grid first (the SSR can have more than one local minimum), then refine.
    grid = np.linspace(lo, hi, 181)
    vals = np.array([ssr(g) for g in grid])
    i = int(np.argmin(vals))
    a_lo, a_hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.shape[0] - 1)]
    res = minimize_scalar(ssr, bounds=(a_lo, a_hi), method="bounded", options={"xatol": 1e-10})
    phi0 = float(res.x)
    (fa, fb), resid = _tangent_linear(phi0, phi, y)
    sec2 = 1.0 / np.cos(phi - phi0) ** 2
    jac = np.column_stack([np.tan(phi - phi0), np.ones_like(phi), -fa * sec2])
    cov = _covariance(jac, resid)
    std = _std(cov)
    # Fitted force zero: tan(phi - phi_0) = -F_b / F_a.
    if fa != 0:
        phi_z = phi0 + math.atan(-fb / fa)
        sec2_z = 1.0 / math.cos(phi_z - phi0) ** 2
        g_model = np.array([math.tan(phi_z - phi0), 1.0, -fa * sec2_z])
        force_zero_std = _zero_std(g_model, fa * sec2_z, cov)
    else:
        phi_z = force_zero_std = float("nan")
    active = []
    if phi0 <= lo + 1e-9:
        active.append("phi0_min")
    if phi0 >= hi - 1e-9:
        active.append("phi0_max")
    return ModelFit(
        model="tangent",
        params=(float(fa), float(fb), phi0),
        param_std=std,
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        r_squared=_r_squared(resid, y),
        zero_crossing=phi0,
        zero_crossing_std=std[2],
        force_zero=float(phi_z),
        force_zero_std=float(force_zero_std),
        converged=bool(res.success),
        message=str(getattr(res, "message", "")),
        n_samples=int(y.shape[0]),
        origin=0.0,
        active_constraints=tuple(active),
    )


def zero_crossing_angle(fit: ModelFit) -> float:
    """``phi_0`` of a tangent fit: the angle where ``tan(angle - phi_0) = 0``, rad."""
    if not isinstance(fit, ModelFit) or fit.model != "tangent":
        got = fit.model if isinstance(fit, ModelFit) else type(fit).__name__
        raise ValueError(f"fit: expected a tangent ModelFit, got {got!r}")
    return fit.params[2]


def force_zero_angle(fit: ModelFit) -> float:
    """Angle where the fitted eq. (11) curve is 0, ``phi_0 - atan(F_b / F_a)``, rad."""
    if not isinstance(fit, ModelFit) or fit.model != "tangent":
        got = fit.model if isinstance(fit, ModelFit) else type(fit).__name__
        raise ValueError(f"fit: expected a tangent ModelFit, got {got!r}")
    return fit.force_zero
