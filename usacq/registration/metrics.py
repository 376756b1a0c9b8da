"""Errors of a registration against a known truth (the simulator's bone, in the reference frame).

* :func:`target_registration_error`: distance between where the estimate and the truth put
  landmarks of the model, per landmark;
* :func:`surface_distance`: RMS / mean / max distance from the registered points to the
  *true* bone surface (not to the model the registration saw);
* :func:`observable_error`: the estimate's error with the motions the data cannot see
  (null space of :attr:`Registration.information`) removed, and the TRE of what is left.
* :func:`random_rigid`: the perturbation of a start (a known random rigid transform).
"""

from __future__ import annotations

import math

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from usacq.registration.icp import Registration

__all__ = [
    "landmarks_near",
    "observable_error",
    "random_rigid",
    "surface_distance",
    "target_registration_error",
]


def target_registration_error(
    estimate: ArrayLike, truth: ArrayLike, landmarks_model: ArrayLike
) -> NDArray[np.float64]:
    """(k,) distances (m) between ``estimate @ L`` and ``truth @ L`` for model landmarks L."""
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    lm = np.asarray(landmarks_model, dtype=np.float64).reshape(-1, 3)
    a = lm @ e[:3, :3].T + e[:3, 3]
    b = lm @ t[:3, :3].T + t[:3, 3]
    return np.asarray(np.linalg.norm(a - b, axis=1), dtype=np.float64)


def surface_distance(points: ArrayLike, true_mesh: trimesh.Trimesh) -> dict[str, float]:
    """Distances (m) from points (reference frame) to the true bone surface."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    _, d, _ = trimesh.proximity.closest_point(true_mesh, p)
    d = np.asarray(d)
    return {
        "rms": float(np.sqrt(np.mean(d**2))),
        "mean": float(d.mean()),
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
    }


def landmarks_near(
    mesh: trimesh.Trimesh,
    centre: ArrayLike,
    radius: float,
    count: int = 16,
    seed: int = 0,
    facing: ArrayLike | None = None,
    min_cos: float = 0.9,
) -> NDArray[np.float64]:
    """``count`` points on ``mesh`` within ``radius`` (m) of ``centre``, spread (seeded).

    With ``facing`` (a direction towards the probe), only surface points whose outward
    normal is within ``arccos(min_cos)`` of it: the bone surface the sweep looked at.
    """
    c = np.asarray(centre, dtype=np.float64)
    pts, face = trimesh.sample.sample_surface(mesh, 40000, seed=seed)
    pts = np.asarray(pts)
    keep = np.linalg.norm(pts - c, axis=1) <= radius
    if facing is not None:
        f = np.asarray(facing, dtype=np.float64)
        keep &= mesh.face_normals[face] @ (f / np.linalg.norm(f)) >= min_cos
    near = pts[keep]
    if near.shape[0] < count:
        raise ValueError(f"landmarks: only {near.shape[0]} surface points within {radius} m")
    # Farthest-point sampling: spread over the region.
    out = [int(np.argmin(np.linalg.norm(near - c, axis=1)))]
    dmin = np.linalg.norm(near - near[out[0]], axis=1)
    for _ in range(count - 1):
        k = int(np.argmax(dmin))
        out.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(near - near[k], axis=1))
    return np.asarray(near[out], dtype=np.float64)


def random_rigid(
    rng: np.random.Generator, angle_deg: float, shift: float, centre: ArrayLike
) -> NDArray[np.float64]:
    """A rigid transform: rotation of ``angle_deg`` about a random axis through ``centre``,
    then a translation of ``shift`` (m) in a random direction."""
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    c = np.asarray(centre, dtype=np.float64)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(math.radians(angle_deg) * ax).as_matrix()
    t[:3, 3] = c - t[:3, :3] @ c + shift * d
    return t


def observable_error(
    reg: Registration, truth: ArrayLike, landmarks_model: ArrayLike, rel: float = 1e-2
) -> tuple[NDArray[np.float64], int]:
    """TRE (m, per landmark) of the error that the data constrain, and their DOF count.

    The error ``E = truth^-1 @ estimate`` (a motion of the model frame) is written as a
    twist about :attr:`Registration.centre` (rotation scaled by
    :attr:`Registration.scale`); its components along the eigenvectors of the information
    matrix whose eigenvalues are below ``rel`` x the largest (motions that move no point
    off the surface to first order) are removed, and the TRE of the rest is returned.
    """
    t = np.asarray(truth, dtype=np.float64)
    e = np.linalg.inv(t) @ reg.model2reference
    c = reg.centre
    w = Rotation.from_matrix(e[:3, :3]).as_rotvec()
    v = e[:3, :3] @ c + e[:3, 3] - c
    xi = np.concatenate([w * reg.scale, v])
    ev, vec = np.linalg.eigh(reg.information)
    obs = vec[:, ev > rel * ev.max()]
    xo = obs @ (obs.T @ xi)
    eo = np.eye(4)
    eo[:3, :3] = Rotation.from_rotvec(xo[:3] / reg.scale).as_matrix()
    eo[:3, 3] = c + xo[3:] - eo[:3, :3] @ c
    est_obs = t @ eo
    return target_registration_error(est_obs, t, landmarks_model), int(obs.shape[1])
