"""Rigid registration of bone points to a bone mesh: several starts, then robust ICP.

The mesh is sampled densely (points with their face normals, a k-d tree over them) and
the points are registered by point-to-plane ICP with outlier rejection: each iteration
keeps the correspondences nearer than a gate that shrinks with the fit (``gate_sigmas``
robust standard deviations, never below ``inlier_distance``) and, of those, the
``trim`` nearest share.  The initialisation does not rely on luck: a set of starts
(rotations of ``start_angles_deg`` about each principal axis of the points, through
their centroid, both ways, plus the given start) each runs a few iterations on a
subsample of the points (``start_points``: choosing the basin needs no precision), and
the best trimmed fit is refined to convergence on all of them (``max_points``).

Ultrasound places a bone surface that the beam meets obliquely too near the probe: the
beam has a width, and the first echo of a sloped surface comes from its shallowest part
within that width (both detectors, and any that reads the echo's onset, inherit it; on
the simulated radius the error grows from 0 at normal incidence to about 0.5 mm at 45 deg).
Along the surface normal that error is ``beta sin(theta)`` (theta: the angle between the
beam and the normal; ``beta``: about the beam's half width). It is not a rigid motion,
but on a shaft the motions the points hardly see (sliding along a gently flaring bone)
absorb it: 0.1 mm of such a pattern moved a one-sweep registration by 2-3 mm. Given each
point's beam direction, :func:`register` estimates ``beta`` with the motion (one more
unknown, zero at normal incidence, so not a rigid motion in disguise; bounded by a beam's
half width) in a second refinement from the one that takes the points as exact, and
reports it.

The result carries the fit's information matrix (the point-to-plane normal equations,
``beta`` eliminated): its near-zero eigenvalues are the motions the data cannot see (a
straight bone is a cylinder: sliding along it and rolling about it move no point off its
surface).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

__all__ = ["MeshModel", "Registration", "register"]


class MeshModel:
    """A bone mesh ready for registration: dense surface samples, normals, a k-d tree.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        In the model frame, metres.
    spacing : float, m
        Mean distance between samples (0.4 mm by default).
    seed : int
    """

    def __init__(self, mesh: trimesh.Trimesh, spacing: float = 4e-4, seed: int = 0) -> None:
        if len(mesh.faces) == 0:
            raise ValueError("mesh: no faces")
        self.mesh = mesh
        count = int(min(max(mesh.area / (spacing * spacing), 2000), 400_000))
        pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
        self.points = np.asarray(pts, dtype=np.float64)
        self.normals = np.asarray(mesh.face_normals[face], dtype=np.float64)
        self.tree = cKDTree(self.points)

    def distances(self, points: ArrayLike) -> NDArray[np.float64]:
        """(n,) unsigned point-to-surface distances (m), exact (trimesh closest point)."""
        p = np.asarray(points, dtype=np.float64)
        _, d, _ = trimesh.proximity.closest_point(self.mesh, p)
        return np.asarray(d, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Registration:
    """A rigid registration of points (reference frame) to a mesh (model frame).

    Attributes
    ----------
    model2reference : (4, 4) float64, m
        Maps model points onto the reference frame (the mesh onto the points).
    fitness : float, m
        RMS point-to-plane distance of the inliers at the end.
    inlier_ratio : float
        Share of the points within ``inlier_distance`` of the surface at the end.
    rms_all : float, m
        RMS distance of all points (outliers included).
    iterations : int
        Of the refinement.
    start : int
        Which start won (0: the given initial pose).
    starts : int
    information : (6, 6) float64
        Point-to-plane normal equations at the solution, in coordinates centred on
        ``centre``, rotation rows scaled by ``scale`` (so both blocks are in metres).
    centre : (3,) float64, m
        Centroid of the inlier points in the model frame.
    scale : float, m
        RMS radius of the inliers about ``centre``.
    n_points : int
        Points used (after subsampling).
    seconds : float
    incidence_bias : float, m
        ``beta``: the estimated shift of the points towards the probe, along the surface
        normal, per unit ``sin(incidence)``; ``nan`` when no beam directions were given.
    """

    model2reference: NDArray[np.float64]
    fitness: float
    inlier_ratio: float
    rms_all: float
    iterations: int
    start: int
    starts: int
    information: NDArray[np.float64]
    centre: NDArray[np.float64]
    scale: float
    n_points: int
    seconds: float
    incidence_bias: float = math.nan

    def observable_dof(self, rel: float = 1e-2) -> int:
        """Motions the data constrain: eigenvalues of ``information`` above ``rel`` x max."""
        ev = np.linalg.eigvalsh(self.information)
        return int(np.sum(ev > rel * ev.max())) if ev.max() > 0 else 0


def _apply(t: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    return p @ t[:3, :3].T + t[:3, 3]


def _twist(d: NDArray[np.float64], c: NDArray[np.float64], scale: float) -> NDArray[np.float64]:
    """(6,) twist of a rigid motion about ``c``: rotation vector x ``scale``, translation."""
    w = Rotation.from_matrix(d[:3, :3]).as_rotvec()
    v = d[:3, :3] @ c + d[:3, 3] - c
    return np.concatenate([w * scale, v])


def _step(
    src: NDArray[np.float64],
    q: NDArray[np.float64],
    n: NDArray[np.float64],
    moved: NDArray[np.float64],
    prior: float,
    sin: NDArray[np.float64] | None = None,
    beta: float = 0.0,
    beta_max: float = math.inf,
) -> tuple[NDArray[np.float64], float]:
    """Point-to-plane Gauss-Newton step: (4, 4) increment moving ``src`` onto the planes.

    ``moved`` is the motion already made since the start; ``prior`` (relative to the
    data's mean information) pulls the total motion back towards zero, which holds the
    motions the points do not constrain at the start instead of letting them drift.
    With ``sin`` ((k,) sine of each point's incidence angle) the incidence bias ``beta``
    is a seventh unknown: the point lies ``beta * sin`` outside the plane; returns the
    increment and the new ``beta``.
    """
    c = src.mean(axis=0)
    p = src - c
    scale = float(np.sqrt(np.mean(np.sum(p * p, axis=1)))) or 1.0
    cols = [np.cross(p, n) / scale, n]
    r = np.einsum("ij,ij->i", q - src, n)
    x0 = _twist(moved, c, scale)
    if sin is not None:
        cols.append(-sin[:, None])
        r = r + beta * sin
        x0 = np.append(x0, beta)
    j = np.concatenate(cols, axis=1)
    k = src.shape[0]
    a = j.T @ j / k
    lam = prior * float(np.trace(a)) / a.shape[0]
    x = np.linalg.solve(a + (lam + 1e-15) * np.eye(a.shape[0]), j.T @ r / k - lam * x0)
    inc = np.eye(4)
    inc[:3, :3] = Rotation.from_rotvec(x[:3] / scale).as_matrix()
    inc[:3, 3] = c + x[3:6] - inc[:3, :3] @ c
    # The bias is towards the probe (the echo's onset comes early, never late), and no
    # larger than a beam's half width: 0 <= beta <= beta_max.
    return inc, (min(max(beta + float(x[6]), 0.0), beta_max) if sin is not None else beta)


def _incidence_sin(
    a: NDArray[np.float64], beams: NDArray[np.float64], n: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(k,) sine of the angle between each beam (reference frame, moved by ``a``) and ``n``."""
    cos = np.einsum("ij,ij->i", beams @ a[:3, :3].T, n)
    return np.sqrt(np.clip(1.0 - cos * cos, 0.0, 1.0))


def _iterate(
    model: MeshModel,
    pts: NDArray[np.float64],
    a: NDArray[np.float64],
    iterations: int,
    trim: float,
    gate_min: float,
    gate_sigmas: float,
    tol: float,
    prior: float,
    origin: NDArray[np.float64],
    beams: NDArray[np.float64] | None = None,
    beta_max: float = math.inf,
) -> tuple[NDArray[np.float64], float, int, float]:
    """ICP from ``a`` (reference -> model); returns (a, trimmed RMS, iterations, beta).

    ``origin`` is the start the prior pulls towards; with ``beams`` ((n, 3) unit beam
    directions of the points) the incidence bias is estimated too.
    """
    cost = math.inf
    origin_inv = np.linalg.inv(origin)
    done = 0
    beta = 0.0
    for it in range(1, iterations + 1):
        done = it
        src = _apply(a, pts)
        d, idx = model.tree.query(src, workers=1)
        q = model.points[idx]
        n = model.normals[idx]
        sin = _incidence_sin(a, beams, n) if beams is not None else None
        dp = np.abs(np.einsum("ij,ij->i", src - q, n) + (beta * sin if sin is not None else 0.0))
        sigma = 1.4826 * float(np.median(dp)) + 1e-9
        gate = max(gate_min, gate_sigmas * sigma)
        keep = d < gate + 2 * gate_min
        if keep.sum() < 12:
            keep = np.argsort(d)[: max(12, int(0.5 * d.size))]
            keep = np.isin(np.arange(d.size), keep)
        kd = np.nonzero(keep)[0]
        if trim < 1.0 and kd.size > 12:
            cut = np.quantile(dp[kd], trim)
            kd = kd[dp[kd] <= cut]
        cost = float(np.sqrt(np.mean(dp[kd] ** 2)))
        inc, beta_new = _step(
            src[kd],
            q[kd],
            n[kd],
            a @ origin_inv,
            prior,
            sin[kd] if sin is not None else None,
            beta,
            beta_max,
        )
        a = inc @ a
        moved = (
            np.linalg.norm(inc[:3, 3])
            + np.linalg.norm(Rotation.from_matrix(inc[:3, :3]).as_rotvec()) * 0.01
            + abs(beta_new - beta)
        )
        beta = beta_new
        if moved < tol:
            break
    return a, cost, done, beta


def register(
    points: ArrayLike,
    model: MeshModel | trimesh.Trimesh,
    initial: ArrayLike | None = None,
    *,
    beams: ArrayLike | None = None,
    max_incidence_bias: float = 2e-3,
    start_angles_deg: tuple[float, ...] = (8.0, 16.0),
    start_iterations: int = 6,
    max_iterations: int = 30,
    trim: float = 0.9,
    inlier_distance: float = 1e-3,
    gate_sigmas: float = 3.0,
    max_points: int = 2000,
    start_points: int = 500,
    tol: float = 1e-6,
    switch_margin: float = 0.1,
    prior: float = 1e-2,
    seed: int = 0,
) -> Registration:
    """Register bone points (reference frame) to a bone mesh (model frame).

    Parameters
    ----------
    points : (n, 3) float, m
        Bone points in the reference frame.
    model : MeshModel or trimesh.Trimesh
        The bone, in its own (model) frame, metres.
    initial : (4, 4) float, optional
        Initial guess of ``model2reference`` (default identity).
    beams : (n, 3) float, optional
        Each point's beam direction in the reference frame (the image's depth axis of
        its frame, :attr:`BonePoints.beams`). Given, the incidence bias ``beta`` (module
        docstring) is estimated with the motion and reported as
        :attr:`Registration.incidence_bias`; without it the points are taken as exact.
    max_incidence_bias : float, m
        Upper bound of ``beta``: about the largest half width of a clinical probe's beam
        at bone depth (a fit that wants more is explaining outliers, not the beam).
    start_angles_deg : tuple of float
        Extra starts: the initial guess rotated by each angle, both ways, about each of
        the points' principal axes through their centroid (``6 x len`` starts);
        ``()`` for the given start only.
    start_iterations : int
        ICP iterations per start before the best is refined.
    max_iterations : int
    trim : float
        Share of the gated correspondences kept (the nearest).
    inlier_distance : float, m
        Inliers at the end are within this distance; the gate never shrinks below it.
    gate_sigmas : float
        Gate in robust standard deviations (1.4826 MAD) of the point-to-plane distance.
    max_points : int
        Points are subsampled (evenly, seeded) to at most this many.
    start_points : int
        The starts run on at most this many of them (a seeded subsample).
    prior : float
        Weight of the pull towards the start, relative to the mean eigenvalue of the
        data's information: motions whose information is below it (the data hardly see
        them) stay near the start; 0 for plain ICP.
    switch_margin : float
        A start replaces the best one only if its trimmed RMS is lower by this share.
    tol : float
        Stop when an increment moves less than this (m; rotations count 1 cm per rad).
    seed : int

    Raises
    ------
    ValueError
        Fewer than 12 finite points; ``beams`` not one finite, non-zero direction per
        point; ``max_incidence_bias`` negative.
    """
    t0 = time.perf_counter()
    if not max_incidence_bias >= 0:
        raise ValueError(
            f"registration: max_incidence_bias must be >= 0 m, got {max_incidence_bias}"
        )
    m = model if isinstance(model, MeshModel) else MeshModel(model, seed=seed)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    b: NDArray[np.float64] | None = None
    if beams is not None:
        b = np.asarray(beams, dtype=np.float64)
        if b.shape != p.shape:
            raise ValueError(
                f"registration: beams must be one direction per point, shape {p.shape}, "
                f"got {b.shape}"
            )
        norm = np.linalg.norm(b, axis=1)
        if not np.all(np.isfinite(norm) & (norm > 0)):
            raise ValueError("registration: beams must be finite, non-zero directions")
        b = b / norm[:, None]
    ok = np.all(np.isfinite(p), axis=1)
    p = p[ok]
    b = b[ok] if b is not None else None
    if p.shape[0] < 12:
        raise ValueError(f"registration: need at least 12 finite points, got {p.shape[0]}")
    if p.shape[0] > max_points:
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(p.shape[0], max_points, replace=False))
        p = p[keep]
        b = b[keep] if b is not None else None
    t_init = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
    a0 = np.asarray(np.linalg.inv(t_init), dtype=np.float64)  # reference -> model
    starts = [a0]
    c_ref = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c_ref, full_matrices=False)
    for ang in start_angles_deg:
        for ax in vt:
            for sgn in (1.0, -1.0):
                r = np.eye(4)
                r[:3, :3] = Rotation.from_rotvec(sgn * math.radians(ang) * ax).as_matrix()
                r[:3, 3] = c_ref - r[:3, :3] @ c_ref
                starts.append(np.asarray(a0 @ r, dtype=np.float64))
    ps = p
    if p.shape[0] > start_points:
        rng = np.random.default_rng(seed + 1)
        ps = p[np.sort(rng.choice(p.shape[0], max(start_points, 12), replace=False))]
    best: tuple[float, int, NDArray[np.float64]] | None = None
    for i, s in enumerate(starts):
        a, cost, _, _ = _iterate(
            m, ps, s, start_iterations, trim, inlier_distance, gate_sigmas, tol, prior, s
        )
        # Another start wins only if clearly better (by ``switch_margin``): where the
        # data leave a motion free, every start fits equally and the given one stays.
        if best is None or cost < best[0] * (1.0 - switch_margin):
            best = (cost, i, a)
    assert best is not None
    # The points as exact first: choosing the basin and fitting the motions the points
    # hold well need no bias, and a seventh unknown fitted from a rough start with
    # outliers about can run away. Then, given the beams, the bias with the motion.
    origin = starts[best[1]]

    def refine(
        a: NDArray[np.float64], beams: NDArray[np.float64] | None
    ) -> tuple[NDArray[np.float64], float, int, float]:
        return _iterate(
            m, p, a, max_iterations, trim, inlier_distance, gate_sigmas, tol, prior, origin,
            beams, max_incidence_bias,
        )  # fmt: skip

    a, cost, iters, beta = refine(best[2], None)
    if b is not None:
        a, cost, more, beta = refine(a, b)
        iters += more
    src = _apply(a, p)
    d, idx = m.tree.query(src, workers=1)
    n = m.normals[idx]
    sin = _incidence_sin(a, b, n) if b is not None else np.zeros(p.shape[0])
    dp = np.abs(np.einsum("ij,ij->i", src - m.points[idx], n) + beta * sin)
    dist = np.minimum(d, dp + 0.5 * d)  # point-to-plane where the sample is near
    inl = dist <= inlier_distance
    fit = float(np.sqrt(np.mean(dp[inl] ** 2))) if inl.any() else math.inf
    use = inl if inl.sum() >= 12 else np.ones(p.shape[0], dtype=bool)
    sel, nn = src[use], n[use]
    centre = sel.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((sel - centre) ** 2, axis=1)))) or 1.0
    j = np.concatenate([np.cross(sel - centre, nn) / scale, nn], axis=1)
    info = j.T @ j / sel.shape[0]
    if b is not None:
        # beta is estimated with the motion: what the points tell of the motion is
        # what is left after it (the Schur complement of its row).
        g = -sin[use]
        jb = j.T @ g / sel.shape[0]
        gg = float(g @ g) / sel.shape[0]
        if gg > 1e-12:
            info = info - np.outer(jb, jb) / gg
    return Registration(
        model2reference=np.asarray(np.linalg.inv(a), dtype=np.float64),
        fitness=fit,
        inlier_ratio=float(inl.mean()),
        rms_all=float(np.sqrt(np.mean(dp**2))),
        iterations=iters,
        start=best[1],
        starts=len(starts),
        information=info,
        centre=centre,
        scale=scale,
        n_points=int(p.shape[0]),
        seconds=time.perf_counter() - t0,
        incidence_bias=beta if b is not None else math.nan,
    )
