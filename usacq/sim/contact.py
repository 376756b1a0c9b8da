"""Distributed soft contact between the probe face and the tissue (elastic foundation).

The probe face is sampled as a grid of points with area weights
(:func:`sample_probe_face`): the linear probe is flat with rounded edges, the
convex probe is a cylindrical arc in the x-z plane of the TCP frame, also with
rounded edges.  Every servo step, :class:`ContactModel` maps the face points into
the scene frame, interpolates the precomputed :class:`~usacq.sim.scenes.SurfaceGrid`
(skin height and gradient, depth to bone, foundation modulus) and sums the element
forces into the reaction wrench at the TCP.  See ``docs/simulator.md`` for the
model and its formulas.

Per face element ``i`` (scene frame, all vectorised):

* tissue outward normal ``n = (-h_x, -h_y, 1) / |.|``;
* penetration along the normal ``d = (h(x, y) - z) n_z`` (exact for a plane);
* strain ``e = d / D`` over the local depth to bone ``D``; pressure
  ``p = k0 d (1 + gamma e) / (1 - e)`` (stiffens with penetration and close to bone,
  continued linearly above ``e = 0.8``), plus Kelvin-Voigt damping
  ``tau k_t dd/dt`` (``k_t = dp/dd``), never negative;
* tissue area ``a = A_face |m . n|`` (``m``: face normal), normal force ``p a n``;
* optional tangential spring to an anchor on the tissue, ``tau_t = -c k_t u_t``
  with Coulomb limit ``|tau_t| <= mu p`` (stick / slip; the anchor follows on slip).

With frictionless springs along the normal every element force is along the local
``n``; on a plane the net reaction is exactly along ``N``, so the lateral force in
the TCP frame is ``|F_z| tan(theta)`` (eq. 11 with ``F_a = F_c``).  Tangential
stiffness (stick) tilts the reaction towards the probe axis (smaller effective
``F_a``) and friction adds a bias that depends on the direction of motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from usacq.rig import ProbeGeometry
from usacq.sim.scenes import SurfaceGrid

__all__ = [
    "ContactModel",
    "ContactParams",
    "ContactResult",
    "ProbeFace",
    "pressure_law",
    "sample_probe_face",
]

#: Strain above which the stiffening law is continued linearly (keeps it finite).
STRAIN_CAP = 0.8


@dataclass(frozen=True, eq=False)
class ProbeFace:
    """The probe face sampled as points with area weights, TCP frame.

    Attributes
    ----------
    points : (n, 3) float, m
        Face points; the TCP is the origin, ``z_tcp`` points into the tissue, the
        face recedes towards ``-z`` away from its centre.
    normals : (n, 3) float
        Outward unit normals of the face (pointing into the tissue, ``+z`` at the centre).
    areas : (n,) float, m^2
        Face surface area represented by each point.
    probe : ProbeGeometry
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    areas: NDArray[np.float64]
    probe: ProbeGeometry

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def footprint_area(self) -> float:
        """Projected area of the face on the TCP x-y plane, m^2."""
        return float(np.sum(self.areas * self.normals[:, 2]))


def _nodes(
    extent: float, edge: float, spacing: float, edge_samples: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cell centres and widths over ``[-extent/2, extent/2]``, finer in the edge bands."""
    half = 0.5 * extent
    inner = max(half - edge, 0.0)
    edges: list[float] = []
    if edge > 0:
        edges += list(np.linspace(-half, -inner, edge_samples + 1))
    n_in = max(1, int(math.ceil(2.0 * inner / spacing))) if inner > 0 else 0
    if n_in:
        mid = list(np.linspace(-inner, inner, n_in + 1))
        edges += mid[1:] if edges else mid
    if edge > 0:
        tail = list(np.linspace(inner, half, edge_samples + 1))
        edges += tail[1:]
    e = np.asarray(edges)
    return 0.5 * (e[1:] + e[:-1]), np.diff(e)


def sample_probe_face(
    probe: ProbeGeometry, spacing: float = 2e-3, edge_samples: int = 3
) -> ProbeFace:
    """Sample a probe face as a tensor grid of points with area weights.

    The footprint ``face_length x face_width`` (x, y in the TCP frame) is divided
    into cells: ``spacing`` in the flat interior, ``edge_samples`` cells across each
    rounded edge band of width ``edge_radius``.  The face surface is

    ``z(x, y) = -(R - sqrt(R^2 - x^2)) - (r - sqrt(r^2 - e^2))``

    with ``R`` the face radius (``inf``: flat) and ``e`` the distance of ``(x, y)``
    from the inner rectangle inset by the edge radius ``r`` (rounded edges and
    corners); cells with ``e >= r`` (cut corners) are dropped.

    Parameters
    ----------
    probe : ProbeGeometry
    spacing : float, m
        Cell size in the interior, 0.1 .. 5 mm.
    edge_samples : int
        Cells across each rounded edge band, >= 1.

    Returns
    -------
    ProbeFace
    """
    if not 1e-4 <= spacing <= 5e-3:
        raise ValueError(f"spacing: expected 0.1 .. 5 mm, got {spacing * 1000:.4g} mm")
    if not isinstance(edge_samples, int) or edge_samples < 1:
        raise ValueError(f"edge_samples: expected an integer >= 1, got {edge_samples!r}")
    r = probe.edge_radius
    L, W, R = probe.face_length, probe.face_width, probe.face_radius
    if 2 * r >= min(L, W):
        raise ValueError(f"probe {probe.name}: edge radius {r} m too large for a {L} x {W} m face")
    if math.isfinite(R) and R <= 0.5 * L:
        raise ValueError(f"probe {probe.name}: face radius {R} m must exceed half the face length")
    xs, wx = _nodes(L, r, spacing, edge_samples)
    ys, wy = _nodes(W, r, spacing, edge_samples)
    mx, my = np.meshgrid(xs, ys, indexing="xy")
    gx, gy = mx.ravel(), my.ravel()
    da = np.outer(wy, wx).ravel()
    ex = np.maximum(np.abs(gx) - (0.5 * L - r), 0.0)
    ey = np.maximum(np.abs(gy) - (0.5 * W - r), 0.0)
    e2 = ex * ex + ey * ey
    keep = e2 < (0.999 * r) ** 2 if r > 0 else np.ones_like(gx, dtype=bool)
    gx, gy, da, ex, ey, e2 = gx[keep], gy[keep], da[keep], ex[keep], ey[keep], e2[keep]
    z = np.zeros_like(gx)
    fx = np.zeros_like(gx)
    fy = np.zeros_like(gx)
    if math.isfinite(R):
        s = np.sqrt(R * R - gx * gx)
        z -= R - s
        fx -= gx / s
    if r > 0:
        s = np.sqrt(r * r - e2)
        z -= r - s
        fx -= ex * np.sign(gx) / s
        fy -= ey * np.sign(gy) / s
    norm = np.sqrt(1.0 + fx * fx + fy * fy)
    normals = np.column_stack([-fx, -fy, np.ones_like(gx)]) / norm[:, None]
    pts = np.column_stack([gx, gy, z])
    areas = da * norm
    for a in (pts, normals, areas):
        a.setflags(write=False)
    return ProbeFace(pts, normals, areas, probe)


def pressure_law(
    d: NDArray[np.float64], depth: NDArray[np.float64], k0: NDArray[np.float64], gamma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Elastic foundation pressure and its slope.

    ``p = k0 d (1 + gamma e) / (1 - e)``, ``e = d / D``, continued linearly above
    ``e = 0.8``.

    Parameters
    ----------
    d : (n,) float, m
        Penetration along the tissue normal, >= 0.
    depth : (n,) float, m
        Depth to bone ``D``.
    k0 : (n,) float, Pa/m
        Small-strain foundation modulus.
    gamma : float
        Stiffening coefficient.

    Returns
    -------
    p : (n,) float, Pa
    dp_dd : (n,) float, Pa/m
    """
    e = d / depth
    capped = bool(e.max(initial=0.0) > STRAIN_CAP)
    ec = np.minimum(e, STRAIN_CAP) if capped else e
    inv = 1.0 / (1.0 - ec)
    ge = gamma * ec
    g = ec * (1.0 + ge) * inv  # p / (k0 D)
    dg = (1.0 + 2.0 * ge + g) * inv  # d g / d e
    if capped:
        g = g + dg * (e - ec)
    return k0 * depth * g, k0 * dg


@dataclass(frozen=True)
class ContactParams:
    """Material parameters of the contact that are not properties of the scene.

    Attributes
    ----------
    stiffening : float
        ``gamma`` of :func:`pressure_law`.
    friction : float
        Coulomb coefficient ``mu`` (0: frictionless; ``inf``: perfect stick).
    shear_stiffness : float
        Tangential stiffness as a fraction ``c`` of the local normal stiffness ``dp/dd``.
    damping : float, s
        Kelvin-Voigt relaxation time ``tau``.
    """

    stiffening: float = 1.0
    friction: float = 0.0
    shear_stiffness: float = 0.0
    damping: float = 0.0

    def __post_init__(self) -> None:
        for key in ("stiffening", "friction", "shear_stiffness", "damping"):
            v = float(getattr(self, key))
            if math.isnan(v) or v < 0 or (key != "friction" and not math.isfinite(v)):
                raise ValueError(f"ContactParams.{key}: expected a value >= 0, got {v}")
            object.__setattr__(self, key, v)

    @property
    def tangential(self) -> bool:
        """Whether tangential (shear / friction) forces are modelled at all."""
        return self.friction > 0 and self.shear_stiffness > 0


@dataclass(frozen=True)
class ContactResult:
    """Reaction of the tissue on the probe.

    Attributes
    ----------
    wrench : (6,) float
        ``[F, T]``: force (N) and moment about the TCP (N m), both in the TCP frame.
    stiffness_z : float, N/m
        ``d(-F_z)/dz`` for a move of the probe along ``z_tcp`` (for implicit control).
    damping_z : float, N s/m
        Same for the rate.
    elements : int
        Face elements in contact.
    slipping : int
        Elements in contact that slip (friction at its Coulomb limit).
    max_penetration : float, m
    """

    wrench: NDArray[np.float64]
    stiffness_z: float
    damping_z: float
    elements: int
    slipping: int
    max_penetration: float

    @property
    def force(self) -> NDArray[np.float64]:
        """(3,) N, TCP frame."""
        return self.wrench[:3]

    @property
    def torque(self) -> NDArray[np.float64]:
        """(3,) N m about the TCP, TCP frame."""
        return self.wrench[3:]

    @property
    def normal_force(self) -> float:
        """Contact force along ``-z_tcp`` (pushing the probe back), N."""
        return float(-self.wrench[2])


class ContactModel:
    """Stateful distributed contact between one probe face and one surface grid.

    Parameters
    ----------
    face : ProbeFace
    grid : SurfaceGrid
        Fields in the scene frame.
    params : ContactParams

    Notes
    -----
    State (per face element): the previous penetration (for the damping rate), the
    horizontal offset to the foot of its normal on the skin (where the next step looks
    the skin up; repeated evaluation at one pose is a fixed-point iteration that
    converges to the exact foot) and, when tangential forces are on, the stick anchor
    on the tissue.  Call
    :meth:`evaluate` once per servo step with ``commit=True`` (the default); use
    ``commit=False`` for queries that must not change the state.

    The arrays are kept as ``(3, n)`` (struct of arrays): the evaluation is
    dominated by per-call overhead at a few hundred points, and 1-D operations are
    the cheapest.
    """

    def __init__(self, face: ProbeFace, grid: SurfaceGrid, params: ContactParams) -> None:
        self.face = face
        self.grid = grid
        self.params = params
        n = len(face)
        self._pts = np.ascontiguousarray(face.points.T)  # (3, n)
        self._nrm = np.ascontiguousarray(face.normals.T)  # (3, n)
        self._area = np.ascontiguousarray(face.areas)
        self._d_prev = np.zeros(n)
        self._foot = np.zeros((2, n))  # horizontal offset to the foot of the normal, m
        self._anchor = np.zeros((3, n))  # stick anchors on the tissue, scene frame
        self._fresh = True  # anchors not set yet: the first evaluation puts them in place

    def reset(self) -> None:
        """Forget the contact history (penetration rates, feet, stick anchors)."""
        self._d_prev[:] = 0.0
        self._foot[:] = 0.0
        self._fresh = True

    def evaluate(
        self, tcp2scene: NDArray[np.float64], dt: float = 0.0, commit: bool = True
    ) -> ContactResult:
        """Reaction wrench for the probe at ``tcp2scene``.

        Parameters
        ----------
        tcp2scene : (4, 4) float
            TCP pose in the scene frame (breathing already removed: the grid is at rest).
        dt : float, s
            Time since the previous committed evaluation, for the damping rate
            (0: no damping this call).
        commit : bool
            Update the per-element state.
        """
        t = np.asarray(tcp2scene, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"tcp2scene: expected shape (4, 4), got {t.shape}")
        return self.evaluate_rt(t[:3, :3], t[:3, 3], dt, commit)

    def evaluate_rt(
        self,
        rot: NDArray[np.float64],
        tr: NDArray[np.float64],
        dt: float = 0.0,
        commit: bool = True,
    ) -> ContactResult:
        """:meth:`evaluate` with the pose given as rotation (3, 3) and translation (3,)."""
        grid = self.grid
        prm = self.params
        r = rot @ self._pts  # face points relative to the TCP, scene axes (3, n)
        q = r + tr[:, None]
        # Look the skin up at the foot of each element's normal, estimated from the
        # previous step (quasi-static motion), not at its vertical projection: on a
        # curved skin the two differ by d tan(slope).
        foot = self._foot
        # channel-major copy: every channel a contiguous row (strided views are 3x slower)
        vals = np.ascontiguousarray(grid.interpolate(*grid.locate_xy(q[:2] + foot)).T)
        n3 = vals[1:4]  # outward normals (3, n)
        # Penetration along the normal: depth of q below the tangent plane at the foot.
        # Every element is processed (zero pressure when out of contact): gathers and
        # scatters would cost more than they save.
        d = (vals[0] - q[2]) * n3[2] + (foot * n3[:2]).sum(axis=0)
        inside = d > 0.0
        count = int(np.count_nonzero(inside))
        if count == 0:
            if commit:
                self._d_prev[:] = 0.0
                self._foot[:] = 0.0
                self._fresh = True
            return ContactResult(np.zeros(6), 0.0, 0.0, 0, 0, 0.0)
        np.maximum(d, 0.0, out=d)
        p, kt = pressure_law(d, vals[4], vals[5], prm.stiffening)
        # tissue area under each element: face area projected on the tangent plane
        a = self._area * np.abs(((rot @ self._nrm) * n3).sum(axis=0))
        a *= inside
        if prm.damping > 0 and dt > 0:
            p += (prm.damping / dt) * kt * (d - self._d_prev)
            np.maximum(p, 0.0, out=p)
        f = (p * a) * n3
        slipping = 0
        if prm.tangential:
            # Stick anchors on the tissue.  Out of contact an element's anchor follows it
            # (scale 0 below), so it touches down stuck where it lands.
            u = q - (q if self._fresh else self._anchor)
            u -= (u * n3).sum(axis=0) * n3  # tangential part
            ks = prm.shear_stiffness * kt
            if math.isfinite(prm.friction):
                tmag = ks * np.sqrt((u * u).sum(axis=0))
                # Coulomb |tau| <= mu p: on slip the anchor follows so that the spring sits
                # at the limit; out of contact p = 0, so the scale is 0.
                scale = np.minimum(prm.friction * p / np.maximum(tmag, 1e-300), 1.0)
                slipping = int(np.count_nonzero(scale < 1.0)) - (d.shape[0] - count)
            else:
                scale = inside.astype(np.float64)
            u *= scale
            f -= (ks * a) * u
            if commit:
                np.subtract(q, u, out=self._anchor)
                self._fresh = False
        if commit:
            np.copyto(self._d_prev, d)
            np.multiply(d, n3[:2], out=self._foot)
        # Net force and moment about the TCP (scene axes), then into {tcp}.
        mm = r @ f.T  # sum_i r_i f_i^T
        out = np.empty(6)
        out[:3] = f.sum(axis=1) @ rot
        out[3:] = np.array([mm[1, 2] - mm[2, 1], mm[2, 0] - mm[0, 2], mm[0, 1] - mm[1, 0]]) @ rot
        nzt = rot[:, 2] @ n3
        kz = float(np.dot(kt * a, nzt * nzt))
        return ContactResult(out, kz, kz * prm.damping, count, slipping, float(d.max()))
