"""Batched ray casting against a static triangle mesh, with smooth shading normals.

:class:`MeshCaster` is built once per mesh (the "cached intersector") and answers, for a
batch of rays, the first ``n`` hits along each ray: distance, face, barycentric
coordinates, the hit point and an interpolated surface normal.  Two engines:

``"numpy"``
    Vectorised Moller-Trumbore over the faces that survive a cull against the bounding
    box of all ray segments, taken in a frame the caller chooses (the probe frame:
    the rays of one B-mode frame fill a thin slab there, so a few hundred of tens of
    thousands of faces remain).  Needs nothing beyond numpy.
``"trimesh"``
    ``mesh.ray`` (trimesh's intersector, Embree through ``embreex`` when installed).

``"auto"`` picks ``"trimesh"`` when Embree is available and ``"numpy"`` otherwise
(trimesh's pure-Python fallback is about 30x slower than Embree on the B-mode rays).

Shading normals are interpolated from per-corner normals that average the neighbouring
face normals within a crease angle (smooth across the facets of a cylinder, sharp at
the edges of a box), so the specular law does not see the tessellation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

__all__ = ["ENGINES", "Hits", "MeshCaster", "corner_normals"]

#: Accepted ``engine`` names.
ENGINES = ("auto", "numpy", "trimesh")

_EPS_BARY = 1e-6  # barycentric slack (float32 arithmetic): no ray slips between faces


@dataclass(frozen=True, eq=False)
class Hits:
    """First ``k`` hits of ``n`` rays (missing hits: ``t = inf``, ``face = -1``).

    Attributes
    ----------
    t : (n, k) float, m
        Distance along the (unit) ray direction.
    face : (n, k) int
    points : (n, k, 3) float, m
    normals : (n, k, 3) float
        Unit shading normals, oriented against the ray (``normal . direction <= 0``).
    """

    t: NDArray[np.float64]
    face: NDArray[np.intp]
    points: NDArray[np.float64]
    normals: NDArray[np.float64]


def corner_normals(
    mesh: trimesh.Trimesh, crease: float = math.radians(30.0)
) -> NDArray[np.float64]:
    """Per-corner smooth normals.

    The normal at corner ``k`` of face ``f`` is the area-weighted mean of the normals of
    the faces around that vertex whose normal is within ``crease`` of face ``f``'s.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    crease : float, rad

    Returns
    -------
    (F, 3, 3) float
        ``out[f, k]`` is the unit normal at vertex ``mesh.faces[f, k]`` as seen from ``f``.
    """
    fn = np.asarray(mesh.face_normals, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.intp)
    n_faces = faces.shape[0]
    # Every (face, corner) slot paired with every face around the corner's vertex, without
    # padding each vertex to the largest degree (a cap's pole has 160 faces, the mean is 6:
    # the padded (F, 3, 160, 3) arrays did 60x the work).
    slot_vertex = faces.ravel()  # (3F,) slot f * 3 + k holds vertex faces[f, k]
    by_vertex = np.argsort(slot_vertex, kind="stable")  # slots grouped by vertex
    count = np.bincount(slot_vertex, minlength=int(slot_vertex.max()) + 1)
    first = np.cumsum(count) - count  # where each vertex's slots start in by_vertex
    degree = count[slot_vertex]  # (3F,) faces around each slot's vertex
    pair_slot = np.repeat(np.arange(3 * n_faces), degree)
    within = np.arange(pair_slot.size) - np.repeat(np.cumsum(degree) - degree, degree)
    pair_face = by_vertex[first[slot_vertex[pair_slot]] + within] // 3
    nn = fn[pair_face]  # (P, 3)
    cos = np.einsum("pi,pi->p", nn, fn[pair_slot // 3])
    w = np.where(cos >= math.cos(crease), area[pair_face], 0.0)
    out = np.empty((3 * n_faces, 3))
    for i in range(3):
        out[:, i] = np.bincount(pair_slot, weights=w * nn[:, i], minlength=3 * n_faces)
    out = out.reshape(n_faces, 3, 3)
    norm = np.linalg.norm(out, axis=2, keepdims=True)
    bad = norm[..., 0] < 1e-12
    out = np.where(bad[..., None], fn[:, None, :], out / np.maximum(norm, 1e-300))
    return out


class MeshCaster:
    """Cached ray intersector for one static mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    engine : {"auto", "numpy", "trimesh"}
    crease : float, rad
        Crease angle of the smooth shading normals.
    """

    def __init__(
        self, mesh: trimesh.Trimesh, engine: str = "auto", crease: float = math.radians(30.0)
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {ENGINES}, got {engine!r}")
        if len(mesh.faces) == 0:
            raise ValueError("mesh: has no faces")
        if engine == "auto":
            engine = "trimesh" if trimesh.ray.has_embree else "numpy"
        self.engine = engine
        self.mesh = mesh
        tri = np.asarray(mesh.triangles, dtype=np.float64)
        self._v0 = np.ascontiguousarray(tri[:, 0])
        self._e1 = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
        self._e2 = np.ascontiguousarray(tri[:, 2] - tri[:, 0])
        self._tri = tri
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._box_lo = tri.min(axis=1)
        self._box_hi = tri.max(axis=1)
        self._corner = corner_normals(mesh, crease)
        self._intersector = mesh.ray if engine == "trimesh" else None

    @property
    def faces(self) -> int:
        """Number of faces."""
        return int(self._v0.shape[0])

    def cast(
        self,
        origins: NDArray[np.float64],
        directions: NDArray[np.float64],
        t_max: float | NDArray[np.float64],
        n_hits: int = 1,
        frame2world: NDArray[np.float64] | None = None,
        front_only: bool = False,
    ) -> Hits:
        """First ``n_hits`` hits with ``0 < t <= t_max`` along each ray.

        Parameters
        ----------
        origins : (n, 3) float, m
        directions : (n, 3) float
            Unit vectors.
        t_max : float or (n,) float, m
            Length of each ray segment.
        n_hits : int
            Hits to return per ray, nearest first.
        frame2world : (4, 4) float, optional
            Frame in which the numpy engine culls faces against the bounding box of the
            ray segments (default: the world axes).
        front_only : bool
            The mesh is closed with outward normals and the rays start outside it: the
            numpy engine may skip faces turned away from all rays (first hits only).
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = o.shape[0]
        if d.shape[0] != n:
            raise ValueError(f"directions: expected {n} rays, got {d.shape[0]}")
        tmax = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,))
        if self.engine == "trimesh":
            t, face = self._cast_trimesh(o, d, tmax, n_hits)
        else:
            t, face = self._cast_numpy(o, d, tmax, n_hits, frame2world, front_only and n_hits == 1)
        hit = face >= 0
        fc = np.where(hit, face, 0)
        pts = o[:, None, :] + np.where(hit, t, 0.0)[..., None] * d[:, None, :]
        nrm = self._normals(fc, pts)
        flip = np.einsum("nki,ni->nk", nrm, d) > 0
        nrm = np.where(flip[..., None], -nrm, nrm)
        return Hits(t=t, face=face, points=pts, normals=nrm)

    # ---- engines
    def _cast_numpy(
        self,
        o: NDArray[np.float64],
        d: NDArray[np.float64],
        tmax: NDArray[np.float64],
        n_hits: int,
        frame2world: NDArray[np.float64] | None,
        front_only: bool,
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        n = o.shape[0]
        t_out = np.full((n, n_hits), np.inf)
        f_out = np.full((n, n_hits), -1, dtype=np.intp)
        if n == 0:
            return t_out, f_out
        rot = np.eye(3) if frame2world is None else np.asarray(frame2world)[:3, :3]
        ends = o + tmax[:, None] * d
        seg = np.vstack([o, ends]) @ rot  # segment end points in the cull frame
        lo, hi = seg.min(axis=0), seg.max(axis=0)
        # faces whose world box meets the segments' world box, then the same test in the
        # cull frame (tighter for a tilted slab of rays)
        wlo, whi = np.minimum(o, ends).min(axis=0), np.maximum(o, ends).max(axis=0)
        keep = np.flatnonzero(np.all((self._box_hi >= wlo) & (self._box_lo <= whi), axis=1))
        if keep.size == 0:
            return t_out, f_out
        if front_only:
            # closed mesh, rays from outside: the first hit is on a face turned towards the
            # ray; drop faces turned away from every ray of the bundle
            dm = d.mean(axis=0)
            dm /= np.linalg.norm(dm)
            spread = float(np.sqrt(np.clip(1.0 - (d @ dm).min() ** 2, 0.0, 1.0)))
            keep = keep[self._face_normals[keep] @ dm <= spread + 1e-3]
        tri = self._tri[keep] @ rot  # (m, 3, 3) vertices in the cull frame
        inside = np.all((tri.max(axis=1) >= lo) & (tri.min(axis=1) <= hi), axis=1)
        keep = keep[inside]
        if keep.size == 0:
            return t_out, f_out
        # float32 relative to the bundle's mean origin (tens of cm: ~10 nm resolution)
        ref = o.mean(axis=0)
        f32 = np.float32
        o32, d32 = (o - ref).astype(f32), d.astype(f32)
        v0, e1, e2 = (
            (self._v0[keep] - ref).astype(f32),
            self._e1[keep].astype(f32),
            self._e2[keep].astype(f32),
        )
        tm32 = tmax.astype(f32)
        # A ray through an edge or a vertex meets every face that shares it at the same
        # distance: keep a few more candidates than hits and drop the repeats (a line
        # along a limb's ridge crossed the skin "twice" at its entry and lost its tissue).
        k_search = n_hits if n_hits == 1 else n_hits + _SHARED_FACES
        # Chunk the faces to bound the (rays x faces) temporaries.
        step = max(1, 400_000 // n)
        ts, fs = [], []
        for s in range(0, keep.size, step):
            sl = slice(s, s + step)
            tt = _moller_trumbore(o32, d32, v0[sl], e1[sl], e2[sl], tm32)
            t_k, i_k = _smallest(tt, k_search)
            ts.append(t_k)
            fs.append(keep[sl][i_k])
        t_all = np.concatenate(ts, axis=1)
        f_all = np.concatenate(fs, axis=1)
        t_k, i_k = _smallest(t_all, k_search)
        f_k = np.take_along_axis(f_all, i_k, axis=1)
        if n_hits > 1:
            t_k, f_k = _distinct(t_k, f_k, n_hits, _SAME_HIT)
        m = t_k.shape[1]
        f_out[:, :m] = np.where(np.isfinite(t_k), f_k, -1)
        t_out[:, :m] = self._refine(o, d, f_out[:, :m], t_k)
        return t_out, f_out

    def _refine(
        self, o: NDArray[np.float64], d: NDArray[np.float64], face: NDArray[np.intp], t: NDArray
    ) -> NDArray[np.float64]:
        """Distances of the found hits recomputed in float64 (ray-plane intersection)."""
        hit = face >= 0
        fc = np.where(hit, face, 0)
        n = self._face_normals[fc]  # (n, k, 3)
        num = np.einsum("nki,nki->nk", self._v0[fc] - o[:, None, :], n)
        den = np.einsum("nki,ni->nk", n, d)
        ok = hit & (np.abs(den) > 1e-12)
        t64 = np.where(ok, num / np.where(ok, den, 1.0), t.astype(np.float64))
        return np.where(hit, t64, np.inf)

    def _cast_trimesh(
        self, o: NDArray[np.float64], d: NDArray[np.float64], tmax: NDArray[np.float64], n_hits: int
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        n = o.shape[0]
        t_out = np.full((n, n_hits), np.inf)
        f_out = np.full((n, n_hits), -1, dtype=np.intp)
        start = np.zeros(n)
        active = np.arange(n)
        assert self._intersector is not None
        for j in range(n_hits):
            if active.size == 0:
                break
            oo = o[active] + start[active, None] * d[active]
            tri, ray, loc = self._intersector.intersects_id(
                oo, d[active], multiple_hits=False, return_locations=True
            )
            tt = np.einsum("ij,ij->i", loc - oo[ray], d[active][ray]) + start[active][ray]
            good = tt <= tmax[active][ray]
            rows = active[ray[good]]
            t_out[rows, j] = tt[good]
            f_out[rows, j] = tri[good]
            start[rows] = tt[good] + 1e-5  # step past the hit before casting again
            active = rows
        return t_out, f_out

    # ---- shading
    def _normals(self, face: NDArray[np.intp], pts: NDArray[np.float64]) -> NDArray[np.float64]:
        v0 = self._v0[face]
        e1 = self._e1[face]
        e2 = self._e2[face]
        w = pts - v0
        d11 = np.einsum("...i,...i->...", e1, e1)
        d12 = np.einsum("...i,...i->...", e1, e2)
        d22 = np.einsum("...i,...i->...", e2, e2)
        dw1 = np.einsum("...i,...i->...", w, e1)
        dw2 = np.einsum("...i,...i->...", w, e2)
        den = d11 * d22 - d12 * d12
        den = np.where(np.abs(den) < 1e-30, 1.0, den)
        u = np.clip((d22 * dw1 - d12 * dw2) / den, 0.0, 1.0)
        v = np.clip((d11 * dw2 - d12 * dw1) / den, 0.0, 1.0)
        cn = self._corner[face]  # (..., 3, 3)
        nrm = (
            (1.0 - u - v)[..., None] * cn[..., 0, :]
            + u[..., None] * cn[..., 1, :]
            + v[..., None] * cn[..., 2, :]
        )
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-300)
        return nrm


#: Extra candidates kept per ray for the repeats of a hit on a shared edge or vertex.
_SHARED_FACES = 6
#: Hits closer than this along a ray (m) are one crossing of the surface.
_SAME_HIT = 1e-6


def _distinct(
    t: NDArray[np.floating], face: NDArray[np.intp], k: int, eps: float
) -> tuple[NDArray[np.floating], NDArray[np.intp]]:
    """The first ``k`` hits of each row of sorted ``t`` that are more than ``eps`` apart."""
    n = t.shape[0]
    out_t = np.full((n, k), np.inf, dtype=t.dtype)
    out_f = np.full((n, k), -1, dtype=np.intp)
    prev = np.full(n, -np.inf)
    count = np.zeros(n, dtype=np.intp)
    for j in range(t.shape[1]):
        tj = t[:, j].astype(np.float64)
        take = np.isfinite(tj) & (tj - prev > eps) & (count < k)
        rows = np.flatnonzero(take)
        out_t[rows, count[rows]] = t[rows, j]
        out_f[rows, count[rows]] = face[rows, j]
        count[rows] += 1
        prev[rows] = tj[rows]
    return out_t, out_f


def _smallest(t: NDArray[np.floating], k: int) -> tuple[NDArray[np.floating], NDArray[np.intp]]:
    """The ``k`` smallest values of each row, sorted, and their column indices."""
    k = min(k, t.shape[1])
    if k == 1:
        i = np.argmin(t, axis=1)[:, None]
    else:
        i = np.argpartition(t, k - 1, axis=1)[:, :k] if t.shape[1] > k else np.argsort(t, axis=1)
        i = np.take_along_axis(i, np.argsort(np.take_along_axis(t, i, axis=1), axis=1), axis=1)
    return np.take_along_axis(t, i, axis=1), i


def _moller_trumbore(
    o: NDArray[np.floating],
    d: NDArray[np.floating],
    v0: NDArray[np.floating],
    e1: NDArray[np.floating],
    e2: NDArray[np.floating],
    tmax: NDArray[np.floating],
) -> NDArray[np.floating]:
    """Ray-triangle distances for all (ray, face) pairs, ``inf`` where there is no hit.

    Returns
    -------
    (n_rays, n_faces) float
    """
    # pvec = d x e2, broadcast (n, 1, 3) x (1, m, 3), written out per component
    dx, dy, dz = (d[:, i, None] for i in range(3))
    e1x, e1y, e1z = (e1[None, :, i] for i in range(3))
    e2x, e2y, e2z = (e2[None, :, i] for i in range(3))
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    ok = np.abs(det) > 1e-24
    inv = np.reciprocal(np.where(ok, det, det.dtype.type(1.0)))
    tx = o[:, 0, None] - v0[None, :, 0]
    ty = o[:, 1, None] - v0[None, :, 1]
    tz = o[:, 2, None] - v0[None, :, 2]
    u = (tx * px + ty * py + tz * pz) * inv
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    ok &= (u >= -_EPS_BARY) & (v >= -_EPS_BARY) & (u + v <= 1.0 + _EPS_BARY)
    ok &= (t > 0.0) & (t <= tmax[:, None])
    return np.where(ok, t, det.dtype.type(np.inf))
