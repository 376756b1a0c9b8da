"""External-load identification: probe weight and sensor offset (Jiang et al. 2021, eqs. 16-17).

Model, eq. (16), with the sign used everywhere in usacq::

    sF_m = sF_r + s_bR @ bW + sF_off

``sF_m`` the measured force in the sensor frame, ``sF_r`` the contact (reaction)
force, ``bW`` the weight of probe and fixture in the base frame, ``sF_off`` the
sensor offset (bias plus mounting preload), and

    s_bR = (tcp_sR)^T (b_tcpR)^T = sensor2tcp_R^T @ tcp2base_R^T

the rotation from base to sensor coordinates.

The sign of ``sF_off``
----------------------
Eq. (17) of the paper subtracts the offset (``sF_m - (s_bR bW - sF_off)``) while
eq. (16) and eq. (19) add it.  That is an inconsistency of the paper; we use the
eq. (16) form (offset *added* to the measurement) in the model, in the fitness of
eq. (17) and in the compensation of eq. (19).  The paper's numbers agree with this
choice: the sensor was zeroed with the probe pointing down, so ``sF_off ~ -s_bR bW``
there, and the reported ``bW = [0 0 -4.33]`` N with ``sF_off = [-0.01 0.04 -4.31]`` N
is what eq. (16) gives for a probe pointing down (``s_bR bW ~ [0 0 +4.33]``).

Two estimators
--------------
The unknowns ``(bW, sF_off)`` enter eq. (16) linearly, so ordinary least squares
(:func:`identify_load_lstsq`) gives the optimum of the *squared* residual in
closed form.  The paper instead minimises the eq. (17) fitness (a mean of residual
*norms*, not squares) by particle swarm optimisation; :func:`identify_load_pso`
is a faithful, seeded, vectorised PSO.  The two optima differ slightly: LSQ is
optimal for the sum of squares, PSO (when converged) for the sum of norms.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from normal_align.threads import single_blas_thread
from usacq.geometry import PoseTrajectory, as_transform, as_transforms, as_vector3
from usacq.io.alignment_log import RotationRecord

__all__ = [
    "CalibrationData",
    "LoadIdentification",
    "LoadModel",
    "PSO_BOUND_N",
    "base2sensor_rotations",
    "calibration_data",
    "identify_load_lstsq",
    "identify_load_pso",
    "load_fitness",
]

#: Default half-width of the PSO search box for every unknown, N.  A probe with
#: fixture weighs well under 5 kg (the iiwa 7 payload is 7 kg, ~69 N), and
#: sensor offsets after biasing are of the same order as the weight.
PSO_BOUND_N = 50.0

# Relative singular-value threshold below which eq. (16) is not identifiable.
_RANK_RTOL = 1e-6


def _as_forces(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: {int(np.count_nonzero(~np.isfinite(arr)))} non-finite value(s)")
    return arr


def base2sensor_rotations(tcp2base: ArrayLike, sensor2tcp: ArrayLike) -> NDArray[np.float64]:
    """Rotations ``s_bR`` mapping base-frame vectors into the sensor frame.

    ``s_bR = sensor2tcp_R^T @ tcp2base_R^T`` (eq. 16, ``s_bR = tcp_sR^-1 b_tcpR^-1``).

    Parameters
    ----------
    tcp2base : (n, 4, 4) float
        TCP poses in the base frame.
    sensor2tcp : (4, 4) float
        Sensor mounting (only its rotation ``tcp_sR`` is used).

    Returns
    -------
    (n, 3, 3) float
    """
    poses = as_transforms(tcp2base, "tcp2base")
    s2t = as_transform(sensor2tcp, "sensor2tcp")
    r_tb = poses[:, :3, :3]
    # s_bR(i) = s2t_R^T @ r_tb(i)^T
    return np.einsum("ji,nkj->nik", s2t[:3, :3], r_tb)


@dataclass(frozen=True)
class LoadModel:
    """Probe weight and sensor offset of eq. (16).

    Attributes
    ----------
    weight_base : (3,) float, N
        Weight of probe and fixture in the base frame, ``bW`` (about ``[0, 0, -m g]``).
    offset_sensor : (3,) float, N
        Sensor offset ``sF_off``, *added* to the measurement (eq. 16 sign).
    """

    weight_base: NDArray[np.float64]
    offset_sensor: NDArray[np.float64]

    def __post_init__(self) -> None:
        w = as_vector3(self.weight_base, "weight_base")
        o = as_vector3(self.offset_sensor, "offset_sensor")
        w.setflags(write=False)
        o.setflags(write=False)
        object.__setattr__(self, "weight_base", w)
        object.__setattr__(self, "offset_sensor", o)

    @classmethod
    def zero(cls) -> LoadModel:
        """No weight, no offset (compensation is then a pure rotation into {tcp})."""
        return cls(np.zeros(3), np.zeros(3))

    def predict_sensor(self, tcp2base: ArrayLike, sensor2tcp: ArrayLike) -> NDArray[np.float64]:
        """Free-air load seen by the sensor, ``s_bR bW + sF_off`` (eq. 16 with ``sF_r = 0``).

        Parameters
        ----------
        tcp2base : (n, 4, 4) float
        sensor2tcp : (4, 4) float

        Returns
        -------
        (n, 3) float, N, sensor frame.
        """
        r_sb = base2sensor_rotations(tcp2base, sensor2tcp)
        return r_sb @ self.weight_base + self.offset_sensor

    def compensate(
        self, forces_sensor: ArrayLike, tcp2base: ArrayLike, sensor2tcp: ArrayLike
    ) -> NDArray[np.float64]:
        """Reaction force in {tcp}, eq. (19): ``tcp_sR (sF_m - s_bR bW - sF_off)``.

        Parameters
        ----------
        forces_sensor : (n, 3) float, N
            Measured forces ``sF_m`` (filtered or raw) in the sensor frame.
        tcp2base : (n, 4, 4) float
            Pose at each force sample (same clock, same length).
        sensor2tcp : (4, 4) float

        Returns
        -------
        (n, 3) float, N
            Force of the tissue on the probe, in {tcp}.
        """
        f = _as_forces(forces_sensor, "forces_sensor")
        poses = as_transforms(tcp2base, "tcp2base")
        if poses.shape[0] != f.shape[0]:
            raise ValueError(
                f"tcp2base: expected {f.shape[0]} poses (one per force sample), "
                f"got {poses.shape[0]}"
            )
        s2t = as_transform(sensor2tcp, "sensor2tcp")
        reaction_sensor = f - self.predict_sensor(poses, s2t)  # eq. (16) solved for sF_r
        return reaction_sensor @ s2t[:3, :3].T  # eq. (19)

    def as_dict(self) -> dict[str, list[float]]:
        return {
            "weight_base_N": [float(v) for v in self.weight_base],
            "offset_sensor_N": [float(v) for v in self.offset_sensor],
        }


@dataclass(frozen=True)
class LoadIdentification:
    """Result of a load identification.

    Attributes
    ----------
    load : LoadModel
    fitness : float, N
        Eq. (17) with the eq. (16) sign: ``1/(3N) sum_i ||sF_m(i) - (s_bR(i) bW + sF_off)||``.
    rms : float, N
        Root mean square of the residual components (what least squares minimises).
    iterations : int
        Iterations used (1 for least squares).
    wall_time : float, s
    method : {"lstsq", "pso"}
    n_samples : int
    converged : bool
        Least squares: always True.  PSO: True when the early-stop tolerance was met
        before the iteration limit.
    """

    load: LoadModel
    fitness: float
    rms: float
    iterations: int
    wall_time: float
    method: str
    n_samples: int
    converged: bool


@dataclass(frozen=True)
class CalibrationData:
    """Force samples with the pose at each sample, ready for identification.

    Attributes
    ----------
    times : (n,) float, s, robot clock
    tcp2base : (n, 4, 4) float
    forces_sensor : (n, 3) float, N
    """

    times: NDArray[np.float64]
    tcp2base: NDArray[np.float64]
    forces_sensor: NDArray[np.float64]


def _check_inputs(
    tcp2base: ArrayLike, forces_sensor: ArrayLike, sensor2tcp: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    f = _as_forces(forces_sensor, "forces_sensor")
    poses = as_transforms(tcp2base, "tcp2base")
    if poses.shape[0] != f.shape[0]:
        raise ValueError(
            f"tcp2base: expected {f.shape[0]} poses (one per force sample), got {poses.shape[0]}"
        )
    if f.shape[0] < 2:
        raise ValueError(f"forces_sensor: need at least 2 samples, got {f.shape[0]}")
    return base2sensor_rotations(poses, sensor2tcp), f


def _design(r_sb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eq. (16) as a linear system: rows ``[s_bR(i), I_3]``, shape (3n, 6)."""
    n = r_sb.shape[0]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    return np.concatenate([r_sb, eye], axis=2).reshape(3 * n, 6)


def _fitness(
    design: NDArray[np.float64], f_flat: NDArray[np.float64], params: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Eq. (17) for a batch of parameter vectors ``params (p, 6) = [bW, sF_off]``.

    ``design`` is :func:`_design`'s (3n, 6) matrix, ``f_flat`` the (3n,) measured forces.
    """
    resid = (f_flat[None, :] - params @ design.T).reshape(params.shape[0], -1, 3)
    return np.sqrt(np.einsum("pni,pni->pn", resid, resid)).sum(axis=1) / (3.0 * resid.shape[1])


_TRIU = np.triu_indices(7)


def _quadratic_terms(
    design: NDArray[np.float64], f_flat: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Per-sample coefficients of ``||A_i x - F_i||^2`` as a quadratic form in ``[x, 1]``.

    Returns (n, 28): the upper triangle of ``M_i = [[A_i^T A_i, -A_i^T F_i],
    [-F_i^T A_i, F_i^T F_i]]`` with off-diagonal entries doubled, so that the squared
    residual norms of ``p`` particles are one (p, 28) x (28, n) product.
    """
    n = f_flat.shape[0] // 3
    a = design.reshape(n, 3, 6)
    f = f_flat.reshape(n, 3)
    m = np.empty((n, 7, 7))
    m[:, :6, :6] = np.einsum("nij,nik->njk", a, a)
    m[:, :6, 6] = -np.einsum("nij,ni->nj", a, f)
    m[:, 6, :6] = m[:, :6, 6]
    m[:, 6, 6] = np.einsum("ni,ni->n", f, f)
    weight = np.where(_TRIU[0] == _TRIU[1], 1.0, 2.0)
    return m[:, _TRIU[0], _TRIU[1]] * weight


def _fitness_quadratic(
    terms: NDArray[np.float64], params: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Eq. (17) for (p, 6) parameter vectors from :func:`_quadratic_terms` (fast path).

    Equal to :func:`_fitness` up to rounding (the squared norm is formed by expansion,
    which loses a few digits when the residual is tiny against the forces; clipped at 0).
    """
    x = np.concatenate([params, np.ones((params.shape[0], 1))], axis=1)
    q = x[:, _TRIU[0]] * x[:, _TRIU[1]]
    sq = np.maximum(q @ terms.T, 0.0)
    return np.sqrt(sq).sum(axis=1) / (3.0 * terms.shape[0])


def _summary(
    r_sb: NDArray[np.float64], f: NDArray[np.float64], load: LoadModel
) -> tuple[float, float]:
    params = np.concatenate([load.weight_base, load.offset_sensor])[None, :]
    fit = float(_fitness(_design(r_sb), f.reshape(-1), params)[0])
    resid = f - (r_sb @ load.weight_base + load.offset_sensor)
    return fit, float(np.sqrt(np.mean(resid**2)))


def load_fitness(
    load: LoadModel, tcp2base: ArrayLike, forces_sensor: ArrayLike, sensor2tcp: ArrayLike
) -> float:
    """Eq. (17) fitness of a load model on free-air data (eq. 16 sign), N.

    Parameters
    ----------
    load : LoadModel
    tcp2base : (n, 4, 4) float
    forces_sensor : (n, 3) float, N
    sensor2tcp : (4, 4) float
    """
    r_sb, f = _check_inputs(tcp2base, forces_sensor, sensor2tcp)
    return _summary(r_sb, f, load)[0]


def identify_load_lstsq(
    tcp2base: ArrayLike, forces_sensor: ArrayLike, sensor2tcp: ArrayLike
) -> LoadIdentification:
    """Closed-form linear least-squares identification of eq. (16).

    Each sample contributes three rows ``[s_bR(i), I_3] @ [bW; sF_off] = sF_m(i)``.

    Parameters
    ----------
    tcp2base : (n, 4, 4) float
        Poses of a free-air motion (no contact), one per force sample.
    forces_sensor : (n, 3) float, N
    sensor2tcp : (4, 4) float

    Returns
    -------
    LoadIdentification

    Raises
    ------
    ValueError
        On mis-shaped input, or when the poses do not excite all six unknowns (e.g. a
        rotation about a single axis leaves the weight component along that axis
        indistinguishable from the offset).
    """
    t0 = time.perf_counter()
    r_sb, f = _check_inputs(tcp2base, forces_sensor, sensor2tcp)
    n = f.shape[0]
    a = _design(r_sb)
    b = f.reshape(3 * n)
    x, _, rank, sv = np.linalg.lstsq(a, b, rcond=None)
    if sv[-1] < _RANK_RTOL * sv[0]:
        raise ValueError(
            "tcp2base: poses do not identify weight and offset separately "
            f"(singular values of the eq. 16 system {sv[0]:.3g} .. {sv[-1]:.3g}); "
            "rotate about at least two axes"
        )
    load = LoadModel(np.asarray(x[:3], dtype=np.float64), np.asarray(x[3:], dtype=np.float64))
    fit, rms = _summary(r_sb, f, load)
    return LoadIdentification(
        load=load,
        fitness=fit,
        rms=rms,
        iterations=1,
        wall_time=time.perf_counter() - t0,
        method="lstsq",
        n_samples=n,
        converged=True,
    )


@single_blas_thread
def identify_load_pso(
    tcp2base: ArrayLike,
    forces_sensor: ArrayLike,
    sensor2tcp: ArrayLike,
    seed: int | None = 0,
    particles: int = 24,
    iterations: int = 2000,
    c1: float = 2.0,
    c2: float = 2.0,
    inertia: tuple[float, float] = (0.9, 0.4),
    bound: float = PSO_BOUND_N,
    velocity_fraction: float = 0.2,
    tolerance: float | None = None,
    patience: int = 300,
) -> LoadIdentification:
    """Particle swarm minimisation of the eq. (17) fitness (paper's constants by default).

    Global-best PSO: ``v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x)``,
    ``x <- x + v``, with the inertia ``w`` decreasing linearly from ``inertia[0]``
    to ``inertia[1]`` over ``iterations``; ``r1, r2 ~ U(0, 1)`` per particle and
    coordinate.  Velocities are clipped to ``velocity_fraction`` of the box width (with
    ``c1 = c2 = 2`` an unclipped swarm diverges) and positions to the box.

    Search box: every unknown (``bW`` and ``sF_off``, six in all) in ``[-bound, bound]`` N.

    Early stop (optional, off by default): when ``tolerance`` is not None the search
    ends once the best fitness has improved by less than ``tolerance`` N over the last
    ``patience`` iterations.  The paper stopped after 1400 of 2000 iterations without
    giving its rule.  With the paper's constants the swarm does not collapse
    (``c1 + c2 = 4`` lies outside the convergent region for inertia 0.4..0.9), and on
    synthetic free-air data the global best stalls for up to ~260 iterations while the
    inertia is still high, then reaches the optimum to 1e-6 N after 1360..1540
    iterations (12 seeds) -- in line with the paper's 1400.  A short ``patience``
    therefore stops early at a poor point; use >= 300 if you enable it.

    Parameters
    ----------
    tcp2base : (n, 4, 4) float
    forces_sensor : (n, 3) float, N
    sensor2tcp : (4, 4) float
    seed : int or None
        Seed of ``numpy.random.default_rng``.
    particles : int
        Swarm size ``J_p`` (24 in the paper).
    iterations : int
        Iteration limit (2000 in the paper).
    c1, c2 : float
        Cognitive and social acceleration constants (2, 2).
    inertia : (float, float)
        Inertia weight at the first and at the last iteration (0.9, 0.4).
    bound : float, N
    velocity_fraction : float
    tolerance : float or None, N
    patience : int

    Returns
    -------
    LoadIdentification
    """
    t0 = time.perf_counter()
    r_sb, f = _check_inputs(tcp2base, forces_sensor, sensor2tcp)
    if particles < 2:
        raise ValueError(f"particles: expected >= 2, got {particles}")
    if iterations < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    if not (np.isfinite(bound) and bound > 0):
        raise ValueError(f"bound: expected a finite value > 0 N, got {bound}")
    if not (0 < velocity_fraction <= 1):
        raise ValueError(f"velocity_fraction: expected in (0, 1], got {velocity_fraction}")
    if c1 < 0 or c2 < 0:
        raise ValueError(f"c1, c2: expected >= 0, got {c1}, {c2}")
    if patience < 1:
        raise ValueError(f"patience: expected >= 1, got {patience}")
    w_start, w_end = (float(v) for v in inertia)

    rng = np.random.default_rng(seed)
    dim = 6
    lo, hi = -float(bound), float(bound)
    v_max = velocity_fraction * (hi - lo)
    x = rng.uniform(lo, hi, size=(particles, dim))
    v = rng.uniform(-v_max, v_max, size=(particles, dim))
    terms = _quadratic_terms(_design(r_sb), f.reshape(-1))
    fit = _fitness_quadratic(terms, x)
    p_best, p_fit = x.copy(), fit.copy()
    g = int(np.argmin(p_fit))
    g_best, g_fit = p_best[g].copy(), float(p_fit[g])
    history = [g_fit]
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        w = w_start + (w_end - w_start) * (it - 1) / max(iterations - 1, 1)
        r1 = rng.random((particles, dim))
        r2 = rng.random((particles, dim))
        v = w * v + c1 * r1 * (p_best - x) + c2 * r2 * (g_best - x)
        np.clip(v, -v_max, v_max, out=v)
        x = np.clip(x + v, lo, hi)
        fit = _fitness_quadratic(terms, x)
        better = fit < p_fit
        p_best[better] = x[better]
        p_fit[better] = fit[better]
        g = int(np.argmin(p_fit))
        if p_fit[g] < g_fit:
            g_best, g_fit = p_best[g].copy(), float(p_fit[g])
        history.append(g_fit)
        if tolerance is not None and it >= patience and history[-1 - patience] - g_fit < tolerance:
            converged = True
            break

    load = LoadModel(g_best[:3], g_best[3:])
    fitness, rms = _summary(r_sb, f, load)
    return LoadIdentification(
        load=load,
        fitness=fitness,
        rms=rms,
        iterations=it,
        wall_time=time.perf_counter() - t0,
        method="pso",
        n_samples=f.shape[0],
        converged=converged,
    )


def calibration_data(
    records: RotationRecord | Sequence[RotationRecord], sensor_clock_offset: float = 0.0
) -> CalibrationData:
    """Pair every free-air force sample with the pose at its time.

    Poses are on the robot clock (about 100 Hz), forces on the sensor clock (about
    83 Hz); ``robot_time = sensor_time + sensor_clock_offset``.  Poses are
    interpolated (Slerp / linear, :meth:`usacq.geometry.PoseTrajectory.interpolate`)
    at the force times; force samples outside the pose time span are dropped.

    Parameters
    ----------
    records : RotationRecord or sequence of RotationRecord
        Free-air rotations (``command.kind == "free_air"``), e.g. one about ``x_tcp``
        and one about ``y_tcp``; their samples are concatenated.
    sensor_clock_offset : float, s

    Returns
    -------
    CalibrationData
    """
    recs = [records] if isinstance(records, RotationRecord) else list(records)
    if not recs:
        raise ValueError("records: expected at least one free-air RotationRecord, got none")
    if not np.isfinite(sensor_clock_offset):
        raise ValueError(f"sensor_clock_offset: expected a finite value, got {sensor_clock_offset}")
    times, poses, forces = [], [], []
    for i, rec in enumerate(recs):
        if not isinstance(rec, RotationRecord):
            raise ValueError(f"records[{i}]: expected RotationRecord, got {type(rec).__name__}")
        if rec.command.kind != "free_air":
            raise ValueError(
                f"records[{i}]: expected a 'free_air' rotation, got {rec.command.kind!r}"
            )
        traj = PoseTrajectory(rec.pose_time, rec.tcp2base, name=f"records[{i}].poses")
        t_robot = rec.wrench_time + sensor_clock_offset
        keep = (t_robot >= rec.pose_time[0]) & (t_robot <= rec.pose_time[-1])
        if not np.any(keep):
            raise ValueError(
                f"records[{i}]: no force sample inside the pose time span "
                f"[{rec.pose_time[0]:.3f}, {rec.pose_time[-1]:.3f}] s "
                f"(sensor_clock_offset={sensor_clock_offset} s)"
            )
        times.append(t_robot[keep])
        poses.append(traj.interpolate(t_robot[keep]))
        forces.append(rec.forces[keep])
    return CalibrationData(
        times=np.concatenate(times),
        tcp2base=np.concatenate(poses),
        forces_sensor=np.concatenate(forces),
    )
