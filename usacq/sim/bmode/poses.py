"""Probe poses on a scene's skin (for experiments, tests and benchmarks)."""

from __future__ import annotations

import math

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from usacq.sim.bmode.raycast import MeshCaster
from usacq.sim.scenes import Scene

__all__ = ["bone_facing_point", "contact_pose"]


def contact_pose(
    scene: Scene,
    indentation: float = 0.003,
    in_plane: float = 0.0,
    out_of_plane: float = 0.0,
    point: ArrayLike | None = None,
    heading: float | None = None,
) -> NDArray[np.float64]:
    """Probe pose on a scene's skin, tilted about the contact point.

    ``z_tcp = -N`` at the contact point, ``x_tcp`` along the scene's suggested heading
    projected on the tangent plane, then rotated by ``in_plane`` about ``y_tcp`` and by
    ``out_of_plane`` about ``x_tcp`` (``R = R_N Ry(in_plane) Rx(out_of_plane)``), and
    pushed ``indentation`` along the new ``z_tcp``.

    Parameters
    ----------
    scene : Scene
    indentation : float, m
        Push of the TCP past the undeformed skin along the probe axis.
    in_plane, out_of_plane : float, rad
    point : (2,) or (3,) array_like, optional, m
        Base-frame ``(x, y)`` of the contact (default: the scene's suggested one).
    heading : float, optional, rad
        Direction of ``x_tcp`` from the scene x axis (default: the scene's suggested
        heading); e.g. ``scene.probe_heading + pi / 2`` turns a longitudinal view of a
        long bone into a transverse one.

    Returns
    -------
    (4, 4) float
        ``tcp2base``.
    """
    if point is None:
        p = scene.contact_point_base
    else:
        p = scene.surface_point_and_normal(
            np.asarray(point, dtype=np.float64)[:2], breathing=False
        )[0]
    n = scene.true_normal(p)
    s2b = scene.scene2base[:3, :3]
    h = scene.probe_heading if heading is None else float(heading)
    hint = math.cos(h) * s2b[:, 0] + math.sin(h) * s2b[:, 1]
    z = -n
    x = hint - np.dot(hint, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    ci, si = math.cos(in_plane), math.sin(in_plane)
    co, so = math.cos(out_of_plane), math.sin(out_of_plane)
    ry = np.array([[ci, 0.0, si], [0.0, 1.0, 0.0], [-si, 0.0, ci]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, co, -so], [0.0, so, co]])
    rot = np.column_stack([x, y, z]) @ ry @ rx
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = p + float(indentation) * rot[:, 2]
    return out


def bone_facing_point(
    scene: Scene, half_width: float = 0.02, samples: int = 81
) -> NDArray[np.float64]:
    """Skin point near the suggested contact whose inward normal meets a bone head-on.

    Scans base-frame points across the suggested probe heading (``+-half_width``
    through :attr:`Scene.contact_point_base`), casts the inward skin normal of each
    against the bone meshes and returns the point where the incidence angle on the
    first bone hit is smallest: over the crest of a long bone, the position a
    sonographer finds by sliding the probe sideways until the bone line is brightest.

    Parameters
    ----------
    scene : Scene
    half_width : float, m
    samples : int

    Returns
    -------
    (3,) float
        Skin point, base frame (at rest).
    """
    p0 = scene.contact_point_base
    n0 = scene.true_normal(p0)
    s2b = scene.scene2base[:3, :3]
    h = scene.probe_heading
    hint = math.cos(h) * s2b[:, 0] + math.sin(h) * s2b[:, 1]
    across = np.cross(n0, hint)
    across /= np.linalg.norm(across)
    offs = np.linspace(-half_width, half_width, samples)
    xy = p0[None, :2] + offs[:, None] * across[None, :2]
    ok = np.ones(samples, dtype=bool)
    pts = np.zeros((samples, 3))
    nrm = np.zeros((samples, 3))
    for i in range(samples):
        try:
            pts[i], nrm[i] = scene.surface_point_and_normal(xy[i], breathing=False)
        except ValueError:
            ok[i] = False
    bones = list(scene.bone_meshes().values())
    if not bones or not np.any(ok):
        return p0
    mesh = trimesh.util.concatenate(bones)
    assert isinstance(mesh, trimesh.Trimesh)
    caster = MeshCaster(mesh, "numpy")
    hits = caster.cast(pts[ok], -nrm[ok], 0.2)
    cos = np.where(hits.face[:, 0] >= 0, np.einsum("ij,ij->i", hits.normals[:, 0], nrm[ok]), -1.0)
    return pts[ok][int(np.argmax(cos))]
