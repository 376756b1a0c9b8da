"""KUKA LBR iiwa 7 R800 kinematics: forward kinematics, Jacobian, numerical IK.

Standard Denavit-Hartenberg parameters (``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``):

====  ======  ===  ==========
 i    d (m)   a    alpha (deg)
====  ======  ===  ==========
 1    0.340   0    -90
 2    0       0     90
 3    0.400   0     90
 4    0       0    -90
 5    0.400   0    -90
 6    0       0     90
 7    0.126   0      0
====  ======  ===  ==========

Frame 7 is the flange; ``flange2base = A_1 ... A_7``.  At ``q = 0`` the arm is
straight up and the flange sits at ``(0, 0, 1.266)`` m with ``z_flange = z_base``.

The inverse kinematics is damped least squares on the 6-D pose error with
clamping to the joint limits and a nullspace term that keeps the joints away
from their limits (and near a rest posture); it restarts from a few seeds and
raises :class:`UnreachableError`, naming the target, when none converges.

Pure numpy; nothing of the simulator is imported here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "IIWA7_ALPHA",
    "IIWA7_D",
    "IIWA7_JOINT_LIMITS",
    "IIWA7_REST_POSTURE",
    "IIWA7_SPEED_LIMITS",
    "IKResult",
    "UnreachableError",
    "check_joint_limits",
    "fk",
    "ik",
    "jacobian",
    "pose_error",
]

#: Link offsets ``d_i``, m.
IIWA7_D: NDArray[np.float64] = np.array([0.34, 0.0, 0.40, 0.0, 0.40, 0.0, 0.126])
#: Twist angles ``alpha_i``, rad.
IIWA7_ALPHA: NDArray[np.float64] = np.radians([-90.0, 90.0, 90.0, -90.0, -90.0, 90.0, 0.0])
#: Symmetric joint limits ``|q_i| <= limit_i``, rad.
IIWA7_JOINT_LIMITS: NDArray[np.float64] = np.radians(
    [170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]
)
#: Joint speed limits, rad/s (KUKA data sheet).
IIWA7_SPEED_LIMITS: NDArray[np.float64] = np.radians(
    [98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0]
)
#: Elbow-up posture with the flange pointing down, used as the IK nullspace target
#: and first seed, rad.
IIWA7_REST_POSTURE: NDArray[np.float64] = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0])

for _a in (IIWA7_D, IIWA7_ALPHA, IIWA7_JOINT_LIMITS, IIWA7_SPEED_LIMITS, IIWA7_REST_POSTURE):
    _a.setflags(write=False)

_COS_ALPHA = np.cos(IIWA7_ALPHA)
_SIN_ALPHA = np.sin(IIWA7_ALPHA)
# exact zeros for the +-90 deg twists
_COS_ALPHA[np.abs(_COS_ALPHA) < 1e-12] = 0.0


class UnreachableError(ValueError):
    """No joint configuration within the limits reaches the target pose."""


def _as_joints(q: ArrayLike, name: str = "q") -> NDArray[np.float64]:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"{name}: expected shape (7,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: non-finite joint angle(s): {arr}")
    return arr


def _frames(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cumulative transforms ``T_0 = I, T_1 = A_1, ..., T_7``: (8, 4, 4)."""
    cq, sq = np.cos(q), np.sin(q)
    out = np.empty((8, 4, 4))
    out[0] = np.eye(4)
    t = np.eye(4)
    for i in range(7):
        ca, sa, c, s, d = _COS_ALPHA[i], _SIN_ALPHA[i], cq[i], sq[i], IIWA7_D[i]
        a = np.array(
            [
                [c, -s * ca, s * sa, 0.0],
                [s, c * ca, -c * sa, 0.0],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        t = t @ a
        out[i + 1] = t
    return out


def fk(q: ArrayLike) -> NDArray[np.float64]:
    """Forward kinematics.

    Parameters
    ----------
    q : (7,) array_like, rad

    Returns
    -------
    flange2base : (4, 4) float64
    """
    return _frames(_as_joints(q))[7].copy()


def _jacobian_from_frames(frames: NDArray[np.float64]) -> NDArray[np.float64]:
    z = frames[:7, :3, 2]
    p = frames[:7, :3, 3]
    pe = frames[7, :3, 3]
    jac = np.empty((6, 7))
    jac[:3] = np.cross(z, pe - p).T
    jac[3:] = z.T
    return jac


def jacobian(q: ArrayLike) -> NDArray[np.float64]:
    """Geometric Jacobian of the flange in the base frame.

    Parameters
    ----------
    q : (7,) array_like, rad

    Returns
    -------
    (6, 7) float64
        Rows ``[v; omega]``: flange linear velocity (m/s) and angular velocity
        (rad/s) in {base} per unit joint rate.
    """
    return _jacobian_from_frames(_frames(_as_joints(q)))


def pose_error(current: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """6-D error ``[p_t - p_c; rotvec(R_t R_c^T)]`` in {base}, m and rad."""
    err = np.empty(6)
    err[:3] = target[:3, 3] - current[:3, 3]
    r = target[:3, :3] @ current[:3, :3].T
    cos_a = max(-1.0, min(1.0, 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)))
    vee = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_a = float(np.linalg.norm(vee))
    angle = math.atan2(sin_a, cos_a)
    if sin_a < 1e-9:
        if cos_a > 0:
            err[3:] = vee
        else:  # 180 deg: axis from the symmetric part
            m = 0.5 * (r + np.eye(3))
            k = int(np.argmax(np.diag(m)))
            axis = m[:, k] / math.sqrt(max(m[k, k], 1e-12))
            err[3:] = angle * axis
    else:
        err[3:] = vee * (angle / sin_a)
    return err


def check_joint_limits(q: ArrayLike, margin: float = 0.0) -> None:
    """Raise ``ValueError`` naming the joint when ``|q_i| > limit_i - margin``.

    Parameters
    ----------
    q : (7,) array_like, rad
    margin : float, rad
    """
    arr = _as_joints(q)
    over = np.abs(arr) > IIWA7_JOINT_LIMITS - margin + 1e-12
    if np.any(over):
        i = int(np.argmax(over))
        raise ValueError(
            f"joint A{i + 1} at {math.degrees(arr[i]):.2f} deg exceeds its limit "
            f"+-{math.degrees(IIWA7_JOINT_LIMITS[i] - margin):.1f} deg"
        )


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`ik`.

    Attributes
    ----------
    q : (7,) float, rad
    position_error : float, m
    rotation_error : float, rad
    iterations : int
        Total over all restarts.
    """

    q: NDArray[np.float64]
    position_error: float
    rotation_error: float
    iterations: int


def _describe(target: NDArray[np.float64]) -> str:
    p = target[:3, 3] * 1000.0
    z = target[:3, 2]
    return (
        f"flange at [{p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}] mm, "
        f"z_flange [{z[0]:.3f}, {z[1]:.3f}, {z[2]:.3f}]"
    )


def _solve_from(
    target: NDArray[np.float64],
    q0: NDArray[np.float64],
    max_iter: int,
    pos_tol: float,
    rot_tol: float,
    damping: float,
    nullspace_gain: float,
) -> tuple[NDArray[np.float64], float, float, int]:
    q = np.clip(q0, -IIWA7_JOINT_LIMITS, IIWA7_JOINT_LIMITS)
    lim = IIWA7_JOINT_LIMITS
    ep = er = math.inf
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - returned
        frames = _frames(q)
        err = pose_error(frames[7], target)
        ep = float(np.linalg.norm(err[:3]))
        er = float(np.linalg.norm(err[3:]))
        if ep < pos_tol and er < rot_tol:
            break
        jac = _jacobian_from_frames(frames)
        # Damped least squares, damping grows with the error (Levenberg-like).
        lam2 = damping**2 * (1.0 + 10.0 * min(ep + 0.1 * er, 1.0))
        jjt = jac @ jac.T
        jpinv = jac.T @ np.linalg.inv(jjt + lam2 * np.eye(6))
        step = jpinv @ err
        # The projector uses the (nearly) undamped pseudo-inverse so that the nullspace
        # motion does not leak into the task space and stall convergence.
        jpinv0 = jac.T @ np.linalg.inv(jjt + 1e-10 * np.eye(6))
        # Nullspace: gradient descent on a joint-limit cost plus a weak rest-posture pull.
        u = q / lim
        grad_limits = 2.0 * u / lim / np.maximum(1.0 - u * u, 1e-3) ** 2
        grad = 0.05 * grad_limits + 0.2 * (q - IIWA7_REST_POSTURE)
        step += (np.eye(7) - jpinv0 @ jac) @ (-nullspace_gain * grad)
        norm = float(np.max(np.abs(step)))
        if norm > 0.3:
            step *= 0.3 / norm
        q = np.clip(q + step, -lim, lim)
    return q, ep, er, it


def ik(
    flange2base: ArrayLike,
    q0: ArrayLike | None = None,
    *,
    max_iter: int = 200,
    position_tolerance: float = 1e-6,
    rotation_tolerance: float = 1e-6,
    damping: float = 0.01,
    nullspace_gain: float = 0.5,
    restarts: int = 6,
) -> IKResult:
    """Numerical inverse kinematics (damped least squares, joint limits, nullspace).

    Parameters
    ----------
    flange2base : (4, 4) array_like
        Target pose of the flange.
    q0 : (7,) array_like, rad, optional
        Initial guess (the current joints); :data:`IIWA7_REST_POSTURE` when omitted.
    max_iter : int
        Iterations per start.
    position_tolerance : float, m
    rotation_tolerance : float, rad
    damping : float
        DLS damping factor (in units of the Jacobian, m or 1).
    nullspace_gain : float
        Gain of the joint-limit / rest-posture term projected into the nullspace.
    restarts : int
        Further seeds tried when the first start does not converge.

    Returns
    -------
    IKResult

    Raises
    ------
    UnreachableError
        If no start converges within the joint limits; the message names the target.
    """
    target = np.asarray(flange2base, dtype=np.float64)
    if target.shape != (4, 4) or not np.all(np.isfinite(target)):
        raise ValueError(
            f"flange2base: expected a finite (4, 4) transform, got shape {target.shape}"
        )
    seeds = [IIWA7_REST_POSTURE.copy() if q0 is None else _as_joints(q0, "q0").copy()]
    if q0 is not None:
        seeds.append(IIWA7_REST_POSTURE.copy())
    # Deterministic extra seeds spread over the joint space.
    rng = np.random.default_rng(7)
    for _ in range(restarts):
        seeds.append(rng.uniform(-0.8, 0.8, 7) * IIWA7_JOINT_LIMITS)
    total = 0
    best: tuple[float, NDArray[np.float64], float, float] | None = None
    for seed in seeds:
        q, ep, er, it = _solve_from(
            target, seed, max_iter, position_tolerance, rotation_tolerance, damping, nullspace_gain
        )
        total += it
        if ep < position_tolerance and er < rotation_tolerance:
            return IKResult(q, ep, er, total)
        score = ep + 0.1 * er
        if best is None or score < best[0]:
            best = (score, q, ep, er)
    assert best is not None
    raise UnreachableError(
        f"IK: target unreachable within the joint limits ({_describe(target)}); best "
        f"position error {best[2] * 1000:.2f} mm, rotation error {math.degrees(best[3]):.3f} deg "
        f"after {len(seeds)} starts"
    )
