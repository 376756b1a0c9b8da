"""Simulated tissue scenes: skin and bone meshes with a known surface normal everywhere.

A scene is read from ``usacq/sim/scenes/<name>.toml`` (parameters and provenance)
and built into a :class:`Scene`:

* a parametric skin surface ``z = h(x, y)`` in the *scene frame* (z up), with an
  analytic gradient, so the true outward normal is known exactly at every point;
* trimesh meshes of the skin and of the bones (the ground truth for images and
  for checking the normals), in the robot base frame;
* layered tissue properties (skin / fat / muscle over bone): the local elastic
  foundation modulus depends on the depth to bone, so thin tissue over bone is
  stiffer;
* a :class:`SurfaceGrid`: the skin height, its gradient, the depth to bone
  (ray-cast once against the bone meshes) and the foundation modulus sampled on a
  regular grid, which the contact model interpolates (vectorised bilinear) every
  servo step instead of querying the mesh;
* an optional breathing motion: the whole region moves along the scene z axis by
  ``A sin(2 pi f t + phase)``.

The scene frame differs from the base frame by a yaw and a translation only
(``scene z = base z``), so "the surface point below a base-frame ``(x, y)``" means
the same thing in both frames.

Available scenes (:func:`available_scenes`): ``phantom_0``, ``phantom_5``,
``phantom_10``, ``phantom_15`` (gel-wax block on a slope base of ``alpha_t`` deg),
``forearm``, ``forearm_radius`` (the forearm over a featured distal radius), ``upper_arm``,
``leg``, ``lower_back``, ``shin`` (the lower leg over the subcutaneous tibia: bone 4 mm
under the skin; not one of the paper's regions, for images of shallow bone).
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from typing import Any, Protocol

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Bone",
    "Breathing",
    "LimbSurface",
    "LongBone",
    "PlaneSurface",
    "Scene",
    "SceneError",
    "Surface",
    "SurfaceGrid",
    "TissueLayer",
    "TissueProperties",
    "TorsoSurface",
    "available_scenes",
    "check_scenes",
    "load_scene",
    "scene_from_dict",
]

#: Height given to grid cells where the skin is not a height field (beyond the
#: sides of a limb): far below anything, so nothing touches there.
NO_SURFACE = -1.0


class SceneError(ValueError):
    """A scene file is missing or invalid; the message names the scene and the key."""


# --------------------------------------------------------------------------- tissue


@dataclass(frozen=True)
class TissueLayer:
    """One soft-tissue layer.

    Attributes
    ----------
    name : str
    thickness : float, m
        ``inf`` for the last layer, which fills the remaining depth to bone.
    youngs_modulus : float, Pa
        Effective (small-strain, compressive) modulus used by the foundation model.
    """

    name: str
    thickness: float
    youngs_modulus: float

    def __post_init__(self) -> None:
        t, e = float(self.thickness), float(self.youngs_modulus)
        if not t > 0:
            raise ValueError(f"layer {self.name!r}: thickness must be > 0 m, got {t}")
        if not (math.isfinite(e) and e > 0):
            raise ValueError(f"layer {self.name!r}: youngs_modulus must be > 0 Pa, got {e}")
        object.__setattr__(self, "thickness", t)
        object.__setattr__(self, "youngs_modulus", e)


@dataclass(frozen=True)
class TissueProperties:
    """Layered soft tissue over bone (or over the rigid base of a phantom).

    The layers act as springs in series over the local depth ``D`` to bone, giving
    the effective modulus ``E_eff(D) = D / sum_i (t_i / E_i)`` (layer thicknesses
    truncated at ``D``; the last layer fills the rest) and the elastic foundation
    modulus ``k0(D) = E_eff(D) / D`` (Pa/m): pressure per metre of penetration at
    small strain.  The contact model stiffens it with the strain ``d / D``.

    Attributes
    ----------
    layers : tuple of TissueLayer
        Top (skin) first.
    stiffening : float
        ``gamma`` of the strain-stiffening law ``p = k0 d (1 + gamma e) / (1 - e)``.
    max_depth : float, m
        Depth used where no bone lies below within this distance.
    min_depth : float, m
        Lower clip of the depth to bone.
    """

    layers: tuple[TissueLayer, ...]
    stiffening: float = 1.0
    max_depth: float = 0.05
    min_depth: float = 0.002

    def __post_init__(self) -> None:
        if not self.layers:
            raise ValueError("tissue: at least one layer is needed")
        object.__setattr__(self, "layers", tuple(self.layers))
        g = float(self.stiffening)
        if not (math.isfinite(g) and g >= 0):
            raise ValueError(f"tissue.stiffening: expected >= 0, got {g}")
        lo, hi = float(self.min_depth), float(self.max_depth)
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"tissue: expected 0 < min_depth < max_depth, got {lo}, {hi}")
        object.__setattr__(self, "stiffening", g)
        object.__setattr__(self, "min_depth", lo)
        object.__setattr__(self, "max_depth", hi)

    def effective_modulus(self, depth: ArrayLike) -> NDArray[np.float64]:
        """``E_eff(D)``, Pa, for depths to bone ``D`` (m), any shape."""
        d = np.clip(np.asarray(depth, dtype=np.float64), self.min_depth, self.max_depth)
        compliance = np.zeros_like(d)  # sum t_i / E_i, m/Pa
        top = np.zeros_like(d)
        for i, layer in enumerate(self.layers):
            last = i == len(self.layers) - 1
            t = d - top if last else np.clip(d - top, 0.0, layer.thickness)
            compliance += t / layer.youngs_modulus
            top = top + t
        return d / compliance

    def foundation_modulus(self, depth: ArrayLike) -> NDArray[np.float64]:
        """``k0(D) = E_eff(D) / D``, Pa/m."""
        d = np.clip(np.asarray(depth, dtype=np.float64), self.min_depth, self.max_depth)
        return self.effective_modulus(d) / d


@dataclass(frozen=True)
class Breathing:
    """Breathing motion of the whole region along the scene z axis.

    Attributes
    ----------
    amplitude : float, m
    frequency : float, Hz
    phase : float, rad
    """

    amplitude: float
    frequency: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        a, f, p = float(self.amplitude), float(self.frequency), float(self.phase)
        if not (math.isfinite(a) and a >= 0):
            raise ValueError(f"breathing.amplitude: expected >= 0 m, got {a}")
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"breathing.frequency: expected > 0 Hz, got {f}")
        if not math.isfinite(p):
            raise ValueError(f"breathing.phase: not finite: {p}")
        object.__setattr__(self, "amplitude", a)
        object.__setattr__(self, "frequency", f)
        object.__setattr__(self, "phase", p)

    def displacement(self, t: float) -> float:
        """Offset along scene z at time ``t`` (s), m."""
        return self.amplitude * math.sin(2.0 * math.pi * self.frequency * t + self.phase)


# --------------------------------------------------------------------------- surfaces


class Surface(Protocol):
    """A skin surface ``z = h(x, y)`` in the scene frame."""

    def height_and_gradient(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``h, dh/dx, dh/dy`` (m, 1, 1) and a mask of where the surface is defined."""
        ...

    def mesh(self) -> trimesh.Trimesh:
        """Closed skin mesh in the scene frame."""
        ...


@dataclass(frozen=True)
class PlaneSurface:
    """Top face of a flat block tilted by ``tilt`` about the scene y axis.

    The outward normal is ``(sin tilt, 0, cos tilt)``; the top face centre is at
    ``(0, 0, top)``.

    Attributes
    ----------
    top : float, m
    tilt : float, rad
    size : (3,) float, m
        Block extents (x, y, thickness) in its own frame.
    """

    top: float
    tilt: float
    size: tuple[float, float, float]

    def height_and_gradient(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``h``, ``dh/dx``, ``dh/dy`` at scene points ``(x, y)`` (m), and where defined.

        Parameters
        ----------
        x, y : (n,) float, m

        Returns
        -------
        h, hx, hy : (n,) float
        ok : (n,) bool
        """
        slope = math.tan(self.tilt)
        h = self.top - slope * x + 0.0 * y
        ok = np.ones(np.shape(h), dtype=bool)
        return h, np.full_like(h, -slope), np.zeros_like(h), ok

    def block_transform(self) -> NDArray[np.float64]:
        """``block2scene``: block centre and orientation (local z = outward normal)."""
        c, s = math.cos(self.tilt), math.sin(self.tilt)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = np.array([0.0, 0.0, self.top]) - 0.5 * self.size[2] * rot[:, 2]
        return out

    def mesh(self) -> trimesh.Trimesh:
        """Closed skin mesh in the scene frame."""
        return trimesh.creation.box(extents=self.size, transform=self.block_transform())


@dataclass(frozen=True)
class LimbSurface:
    """Elliptic cylinder along the scene x axis, tapering linearly.

    Cross-section at ``x``: ``(y / a(x))^2 + (z / b(x))^2 = 1`` with
    ``a(x) = a0 (1 + taper x)``, ``b(x) = b0 (1 + taper x)``.  The height field is
    the upper half, defined for ``|y| < 0.97 a(x)``.

    Attributes
    ----------
    half_width : float, m
        ``a0``.
    half_height : float, m
        ``b0``.
    taper : float, 1/m
    length : float, m
    """

    half_width: float
    half_height: float
    taper: float
    length: float

    def _ab(
        self, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
        f = 1.0 + self.taper * x
        return (
            self.half_width * f,
            self.half_height * f,
            self.half_width * self.taper,
            (self.half_height * self.taper),
        )

    def height_and_gradient(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``h``, ``dh/dx``, ``dh/dy`` at scene points ``(x, y)`` (m), and where defined.

        Parameters
        ----------
        x, y : (n,) float, m

        Returns
        -------
        h, hx, hy : (n,) float
        ok : (n,) bool
        """
        a, b, da, db = self._ab(x)
        u = y / a
        ok = (np.abs(u) < 0.97) & (np.abs(x) < 0.5 * self.length)
        s = np.sqrt(np.clip(1.0 - u * u, 1e-6, None))
        h = b * s
        hx = db * s + b * (u * u) * (da / a) / s
        hy = -b * u / (a * s)
        return np.where(ok, h, NO_SURFACE), np.where(ok, hx, 0.0), np.where(ok, hy, 0.0), ok

    def mesh(self, sections: int = 160, stations: int = 61) -> trimesh.Trimesh:
        """Closed skin mesh in the scene frame."""
        xs = np.linspace(-0.5 * self.length, 0.5 * self.length, stations)
        phi = np.linspace(0.0, 2.0 * math.pi, sections, endpoint=False)
        a, b, _, _ = self._ab(xs)
        verts = np.empty((stations * sections + 2, 3))
        k = 0
        for i in range(stations):
            verts[k : k + sections, 0] = xs[i]
            verts[k : k + sections, 1] = a[i] * np.cos(phi)
            verts[k : k + sections, 2] = b[i] * np.sin(phi)
            k += sections
        verts[-2] = [xs[0], 0.0, 0.0]
        verts[-1] = [xs[-1], 0.0, 0.0]
        faces = []
        for i in range(stations - 1):
            for j in range(sections):
                j2 = (j + 1) % sections
                p, q = i * sections + j, i * sections + j2
                r, s = p + sections, q + sections
                faces.append([p, q, s])
                faces.append([p, s, r])
        c0, c1 = len(verts) - 2, len(verts) - 1
        last = (stations - 1) * sections
        for j in range(sections):
            j2 = (j + 1) % sections
            faces.append([c0, j2, j])
            faces.append([c1, last + j, last + j2])
        m = trimesh.Trimesh(verts, np.asarray(faces), process=True)
        trimesh.repair.fix_normals(m)
        return m


@dataclass(frozen=True)
class TorsoSurface:
    """Gently curved lower back, prone: ``z = top - y^2 / (2 R_y) + x^2 / (2 R_x)
    - g exp(-y^2 / (2 w^2))``.

    Convex across the back (``R_y``), concave along the spine (lordosis, ``R_x``),
    with a shallow midline groove between the paraspinal muscles.

    Attributes
    ----------
    top : float, m
    radius_across : float, m
    radius_along : float, m
    groove_depth : float, m
    groove_width : float, m
    extent : (2,) float, m
        Size of the modelled region (x, y).
    thickness : float, m
        Depth of the closed mesh below ``top``.
    """

    top: float
    radius_across: float
    radius_along: float
    groove_depth: float
    groove_width: float
    extent: tuple[float, float]
    thickness: float

    def height_and_gradient(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``h``, ``dh/dx``, ``dh/dy`` at scene points ``(x, y)`` (m), and where defined.

        Parameters
        ----------
        x, y : (n,) float, m

        Returns
        -------
        h, hx, hy : (n,) float
        ok : (n,) bool
        """
        g = self.groove_depth * np.exp(-(y * y) / (2.0 * self.groove_width**2))
        h = self.top - y * y / (2.0 * self.radius_across) + x * x / (2.0 * self.radius_along) - g
        hx = x / self.radius_along
        hy = -y / self.radius_across + g * y / self.groove_width**2
        ok = (np.abs(x) <= 0.5 * self.extent[0]) & (np.abs(y) <= 0.5 * self.extent[1])
        return np.where(ok, h, NO_SURFACE), np.where(ok, hx, 0.0), np.where(ok, hy, 0.0), ok

    def mesh(self, n: int = 121) -> trimesh.Trimesh:
        """Closed skin mesh in the scene frame."""
        xs = np.linspace(-0.5 * self.extent[0], 0.5 * self.extent[0], n)
        ys = np.linspace(-0.5 * self.extent[1], 0.5 * self.extent[1], n)
        gx, gy = np.meshgrid(xs, ys, indexing="xy")
        h, _, _, _ = self.height_and_gradient(gx, gy)
        return _heightfield_solid(xs, ys, h, self.top - self.thickness)


def _heightfield_solid(
    xs: NDArray[np.float64], ys: NDArray[np.float64], h: NDArray[np.float64], z_bottom: float
) -> trimesh.Trimesh:
    """Closed mesh: top surface ``h[j, i]`` over ``(xs[i], ys[j])``, flat bottom, walls."""
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    top = np.column_stack([gx.ravel(), gy.ravel(), h.ravel()])
    bot = top.copy()
    bot[:, 2] = z_bottom
    verts = np.vstack([top, bot])
    off = nx * ny

    def vid(i: int, j: int) -> int:
        return j * nx + i

    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)
            faces += [
                [a, b, c],
                [a, c, d],
                [a + off, c + off, b + off],
                [a + off, d + off, c + off],
            ]
    ring = (
        [vid(i, 0) for i in range(nx)]
        + [vid(nx - 1, j) for j in range(1, ny)]
        + [vid(i, ny - 1) for i in range(nx - 2, -1, -1)]
        + [vid(0, j) for j in range(ny - 2, 0, -1)]
    )
    for k in range(len(ring)):
        a, b = ring[k], ring[(k + 1) % len(ring)]
        faces += [[a, a + off, b + off], [a, b + off, b]]
    m = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    trimesh.repair.fix_normals(m)
    return m


# --------------------------------------------------------------------------- bones


@dataclass(frozen=True)
class Bone:
    """A rigid structure under the tissue, as a mesh in the scene frame.

    Attributes
    ----------
    name : str
    mesh : trimesh.Trimesh
        Scene frame.
    """

    name: str
    mesh: trimesh.Trimesh


def _cylinder_x(
    center_yz: tuple[float, float], radius: float, length: float, x0: float = 0.0
) -> trimesh.Trimesh:
    """Closed cylinder along the scene x axis."""
    rot = np.array(
        [[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]]
    )
    rot[:3, 3] = [x0, center_yz[0], center_yz[1]]
    return trimesh.creation.cylinder(radius=radius, height=length, sections=64, transform=rot)


@dataclass(frozen=True)
class LongBone:
    """A long bone along the scene x axis with the shape features a registration needs.

    A real radius is no cylinder: its shaft is oval, widens towards the wrist, bows
    laterally and dorsally, carries the sharp interosseous crest towards the ulna and
    flares into the distal metaphysis.  Station ``x`` (``u = (x - x0) / length + 1/2``
    from the proximal end, 0 .. 1) has the section

    ``c(x) + (a(x) cos phi, b(x) sin phi) + crest(x, phi) (cos phi, sin phi)``

    with

    * semi-axes ``a = a0 (1 + taper (x - x0)) + da s(x)``, ``b`` likewise with ``db``,
      where ``s = 3 xi^2 - 2 xi^3`` rises from 0 to 1 as ``xi`` goes from 0 to 1 over the
      distal ``flare_length`` (the flare starts and ends with zero slope, steepest half-way);
    * the axis ``c(x) = center + bow sin(pi u^k)``, ``k`` such that the bow peaks at
      ``u = bow_at``;
    * the crest, a ridge of ``crest_height`` with a Gaussian profile (``crest_width``
      standard deviation) about the angle ``crest_angle``, fading out over the flare.

    Attributes
    ----------
    center : (2,) float, m
        ``(y, z)`` of the axis at the bone's ends.
    semi_axes : (2,) float, m
        ``(a0, b0)``: half-width (scene y) and half-height (scene z) at ``x0``.
    length, x0 : float, m
    taper : float, 1/m
    bow : (2,) float, m
    bow_at : float
    flare : (2,) float, m
        ``(da, db)``.
    flare_length : float, m
    crest_height : float, m
    crest_angle, crest_width : float, rad
        ``phi`` is measured from scene +y towards +z (volar, the probe's side).
    """

    center: tuple[float, float]
    semi_axes: tuple[float, float]
    length: float
    x0: float = 0.0
    taper: float = 0.0
    bow: tuple[float, float] = (0.0, 0.0)
    bow_at: float = 0.5
    flare: tuple[float, float] = (0.0, 0.0)
    flare_length: float = 0.0
    crest_height: float = 0.0
    crest_angle: float = math.pi
    crest_width: float = math.radians(15.0)

    def __post_init__(self) -> None:
        if not (self.length > 0 and min(self.semi_axes) > 0):
            raise ValueError("length and semi_axes must be > 0")
        if not 0.0 < self.bow_at < 1.0:
            raise ValueError(f"bow_at: expected (0, 1), got {self.bow_at}")
        if not 0.0 <= self.flare_length < self.length:
            raise ValueError(f"flare_length: expected [0, length), got {self.flare_length}")

    def section(self, x: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Surface points ``(len(x), len(phi), 3)`` in the scene frame."""
        x = np.asarray(x, dtype=np.float64)
        phi = np.asarray(phi, dtype=np.float64)
        u = np.clip((x - self.x0) / self.length + 0.5, 0.0, 1.0)
        if self.flare_length > 0:
            start = self.x0 + 0.5 * self.length - self.flare_length
            xi = np.clip((x - start) / self.flare_length, 0.0, 1.0)
            s = xi * xi * (3.0 - 2.0 * xi)
        else:
            s = np.zeros_like(x)
        lin = 1.0 + self.taper * (x - self.x0)
        a = self.semi_axes[0] * lin + self.flare[0] * s
        b = self.semi_axes[1] * lin + self.flare[1] * s
        k = math.log(0.5) / math.log(self.bow_at)
        bowf = np.sin(math.pi * u**k)
        cy = self.center[0] + self.bow[0] * bowf
        cz = self.center[1] + self.bow[1] * bowf
        d = np.angle(np.exp(1j * (phi[None, :] - self.crest_angle)))
        ridge = self.crest_height * (1.0 - s)[:, None] * np.exp(-0.5 * (d / self.crest_width) ** 2)
        out = np.empty((x.size, phi.size, 3))
        out[..., 0] = x[:, None]
        out[..., 1] = cy[:, None] + (a[:, None] + ridge) * np.cos(phi)[None, :]
        out[..., 2] = cz[:, None] + (b[:, None] + ridge) * np.sin(phi)[None, :]
        return out

    def mesh(self, sections: int = 72, step: float = 0.0015) -> trimesh.Trimesh:
        """Closed mesh in the scene frame: stations ``step`` apart, ``sections`` around."""
        stations = max(2, int(math.ceil(self.length / step)) + 1)
        xs = self.x0 + np.linspace(-0.5 * self.length, 0.5 * self.length, stations)
        phi = np.linspace(0.0, 2.0 * math.pi, sections, endpoint=False)
        ring = self.section(xs, phi)
        verts = np.vstack([ring.reshape(-1, 3), ring[0].mean(axis=0), ring[-1].mean(axis=0)])
        i, j = np.meshgrid(np.arange(stations - 1), np.arange(sections), indexing="ij")
        p = (i * sections + j).ravel()
        q = (i * sections + (j + 1) % sections).ravel()
        r, t = p + sections, q + sections
        side = np.vstack([np.column_stack([p, q, t]), np.column_stack([p, t, r])])
        jj = np.arange(sections)
        c0, c1 = len(verts) - 2, len(verts) - 1
        last = (stations - 1) * sections
        caps = np.vstack(
            [
                np.column_stack([np.full(sections, c0), (jj + 1) % sections, jj]),
                np.column_stack([np.full(sections, c1), last + jj, last + (jj + 1) % sections]),
            ]
        )
        m = trimesh.Trimesh(verts, np.vstack([side, caps]), process=True)
        trimesh.repair.fix_normals(m)
        return m


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    out = trimesh.util.concatenate(meshes)
    if not isinstance(out, trimesh.Trimesh):  # pragma: no cover - trimesh returns a Trimesh
        raise TypeError(f"expected a Trimesh, got {type(out).__name__}")
    return out


def _make_bone(spec: dict[str, Any], where: str) -> Bone:
    kind = _get(spec, "type", str, where)
    name = _get(spec, "name", str, where)
    if kind == "cylinder":
        c = _vec(spec, "center", 2, where)
        return Bone(
            name,
            _cylinder_x(
                (c[0], c[1]),
                _get(spec, "radius", float, where),
                _get(spec, "length", float, where),
                float(spec.get("x0", 0.0)),
            ),
        )
    if kind == "long_bone":  # a radius-like shaft: oval, tapering, bowed, crest, flare

        def pair(key: str, default: tuple[float, float] | None = None) -> tuple[float, float]:
            if default is not None and key not in spec:
                return default
            v = _vec(spec, key, 2, where)
            return (v[0], v[1])

        try:
            shaft = LongBone(
                center=pair("center"),
                semi_axes=pair("semi_axes"),
                length=_get(spec, "length", float, where),
                x0=float(spec.get("x0", 0.0)),
                taper=float(spec.get("taper", 0.0)),
                bow=pair("bow", (0.0, 0.0)),
                bow_at=float(spec.get("bow_at", 0.5)),
                flare=pair("flare", (0.0, 0.0)),
                flare_length=float(spec.get("flare_length", 0.0)),
                crest_height=float(spec.get("crest_height", 0.0)),
                crest_angle=math.radians(float(spec.get("crest_angle_deg", 180.0))),
                crest_width=math.radians(float(spec.get("crest_width_deg", 15.0))),
            )
        except ValueError as exc:
            raise SceneError(f"{where}: {exc}") from None
        return Bone(name, shaft.mesh())
    if kind == "box":
        c = _vec(spec, "center", 3, where)
        e = _vec(spec, "extents", 3, where)
        t = np.eye(4)
        t[:3, 3] = c
        return Bone(name, trimesh.creation.box(extents=e, transform=t))
    if kind == "tilted_box":  # box rotated about the scene y axis (a phantom's slope base)
        c = _vec(spec, "center", 3, where)
        e = _vec(spec, "extents", 3, where)
        tilt = math.radians(_get(spec, "tilt_deg", float, where))
        t = np.eye(4)
        t[:3, :3] = [
            [math.cos(tilt), 0.0, math.sin(tilt)],
            [0.0, 1.0, 0.0],
            [-math.sin(tilt), 0.0, math.cos(tilt)],
        ]
        t[:3, 3] = c
        return Bone(name, trimesh.creation.box(extents=e, transform=t))
    if kind == "boxes":  # a row of equal boxes along x (spinous processes)
        c = _vec(spec, "center", 3, where)
        e = _vec(spec, "extents", 3, where)
        pitch = _get(spec, "pitch", float, where)
        count = int(_get(spec, "count", int, where))
        parts = []
        for k in range(count):
            t = np.eye(4)
            t[:3, 3] = [c[0] + (k - 0.5 * (count - 1)) * pitch, c[1], c[2]]
            parts.append(trimesh.creation.box(extents=e, transform=t))
        return Bone(name, _concatenate(parts))
    raise SceneError(
        f"{where}.type: expected 'cylinder', 'long_bone', 'box', 'tilted_box' or 'boxes', "
        f"got {kind!r}"
    )


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True, eq=False)
class SurfaceGrid:
    """Precomputed fields on a regular grid of the scene frame, for the contact model.

    Channels (:data:`CHANNELS`): ``h`` height (m); ``nx, ny, nz`` the outward unit
    normal ``(-h_x, -h_y, 1) / |.|`` (interpolated componentwise, so unit to
    ``O(spacing^2 curvature^2)``); ``depth`` to bone along the inward normal ``D`` (m);
    ``k0`` the foundation modulus (Pa/m).  Cells where the skin is not a height field
    carry ``h = -1 m``; the grid is padded with one ring of such cells, so anything
    beyond the sampled region is out of contact (a cliff at the border).

    Attributes
    ----------
    x0, y0 : float, m
        Coordinates of node ``(0, 0)`` of the padded grid.
    spacing : float, m
    nx, ny : int
        Padded grid size.
    fields : (6, ny * nx) float64
        Row ``c`` is channel ``c``; column ``j * nx + i`` is the node
        ``(x0 + i spacing, y0 + j spacing)``.
    """

    x0: float
    y0: float
    spacing: float
    nx: int
    ny: int
    fields: NDArray[np.float64]

    #: Channel names, in row order of :attr:`fields`.
    CHANNELS = ("h", "nx", "ny", "nz", "depth", "k0")

    @classmethod
    def from_surface(
        cls,
        surface: Surface,
        tissue: TissueProperties,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        spacing: float = 1e-3,
        bones: trimesh.Trimesh | None = None,
        depth_spacing: float = 2e-3,
    ) -> SurfaceGrid:
        """Sample a surface, its depth to ``bones`` (ray casting) and the tissue modulus.

        Parameters
        ----------
        surface : Surface
        tissue : TissueProperties
        x_range, y_range : (2,) float, m, scene frame
        spacing : float, m
        bones : trimesh.Trimesh, optional
            Scene frame; without bones the depth is ``tissue.max_depth`` everywhere.
        depth_spacing : float, m
            Spacing of the ray-cast depth grid (up-sampled bilinearly).
        """
        return _build_grid(surface, tissue, bones, x_range, y_range, spacing, depth_spacing)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Sampled region without the padding, ``(x_min, x_max, y_min, y_max)``, m."""
        return (
            self.x0 + self.spacing,
            self.x0 + (self.nx - 2) * self.spacing,
            self.y0 + self.spacing,
            self.y0 + (self.ny - 2) * self.spacing,
        )

    def __post_init__(self) -> None:
        f = np.asarray(self.fields, dtype=np.float64)
        nc = len(self.CHANNELS)
        if f.shape != (nc, self.nx * self.ny):
            raise ValueError(
                f"SurfaceGrid.fields: expected shape ({nc}, {self.nx * self.ny}), got {f.shape}"
            )
        # Per-cell bilinear coefficients: v = c0 + c1 wx + c2 wy + c3 wx wy, shape (cells, 6, 4).
        g = f.reshape(nc, self.ny, self.nx)
        coef = np.zeros((self.ny, self.nx, nc, 4))
        f00 = g[:, :-1, :-1]
        f01 = g[:, :-1, 1:]
        f10 = g[:, 1:, :-1]
        f11 = g[:, 1:, 1:]
        coef[:-1, :-1, :, 0] = np.moveaxis(f00, 0, -1)
        coef[:-1, :-1, :, 1] = np.moveaxis(f01 - f00, 0, -1)
        coef[:-1, :-1, :, 2] = np.moveaxis(f10 - f00, 0, -1)
        coef[:-1, :-1, :, 3] = np.moveaxis(f11 - f10 - f01 + f00, 0, -1)
        flat = coef.reshape(self.ny * self.nx, nc, 4)
        flat.setflags(write=False)
        object.__setattr__(self, "_coef", flat)
        object.__setattr__(self, "_origin", np.array([[self.x0], [self.y0]]))
        object.__setattr__(self, "_upper", np.array([[self.nx - 1.000001], [self.ny - 1.000001]]))

    def locate(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
        """Cell index and bilinear weights of points (clamped into the padded grid).

        Parameters
        ----------
        x, y : (n,) float, m, scene frame

        Returns
        -------
        cell : (n,) intp
            Flat index of the cell's lower-left node.
        wx, wy : (n,) float
            Fractional position in the cell.
        """
        return self.locate_xy(np.vstack([x, y]))

    def locate_xy(
        self, xy: NDArray[np.float64]
    ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`locate` for points given as one ``(2, n)`` array (faster)."""
        f = (xy - self._origin) * (1.0 / self.spacing)  # type: ignore[attr-defined]
        np.maximum(f, 0.0, out=f)
        np.minimum(f, self._upper, out=f)  # type: ignore[attr-defined]
        i = f.astype(np.intp)
        w = f - i
        return i[1] * self.nx + i[0], w[0], w[1]

    def interpolate(
        self, cell: NDArray[np.intp], wx: NDArray[np.float64], wy: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Bilinear values of all channels at located points.

        Returns
        -------
        (n, 6) float64
            Columns in :data:`CHANNELS` order.
        """
        g = self._coef.take(cell, axis=0)  # type: ignore[attr-defined]
        wx1 = wx[:, None]
        return g[..., 0] + wx1 * g[..., 1] + wy[:, None] * (g[..., 2] + wx1 * g[..., 3])

    def sample(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """All channels at points, (n, 6)."""
        xa = np.atleast_1d(np.asarray(x, dtype=np.float64)).copy()
        ya = np.atleast_1d(np.asarray(y, dtype=np.float64)).copy()
        return self.interpolate(*self.locate(xa, ya))


# --------------------------------------------------------------------------- scene


@dataclass(frozen=True, eq=False)
class Scene:
    """A tissue region: parametric skin, meshes, tissue, grid fields, breathing.

    Build one with :func:`load_scene`.  Scenes are cached and shared: treat the meshes
    as read-only (``mesh.copy()`` before modifying; :meth:`skin_mesh_at` returns a copy).

    Attributes
    ----------
    name : str
    kind : str
        ``"phantom"``, ``"limb"`` or ``"torso"``.
    description : str
    provenance : str
        Where the parameters come from (literature, assumptions).
    scene2base : (4, 4) float
        Yaw and translation only.
    surface : Surface
        Parametric skin in the scene frame.
    tissue : TissueProperties
    breathing : Breathing or None
        ``None`` for a still scene.
    contact_xy_scene : (2,) float, m
        Suggested contact point (scene frame x, y).
    probe_heading : float, rad
        Suggested direction of ``x_tcp``: angle from the scene x axis, about the
        normal, projected into the tangent plane.
    grid : SurfaceGrid
    skin_mesh : trimesh.Trimesh
        Base frame, at rest (no breathing offset).
    bones : tuple of Bone
        Base frame, at rest.
    sweep_direction : {"x", "y"}
        TCP axis along which a 50 mm sweep from the contact point stays on the
        anatomy (limbs: along the limb; a straight sweep across a 70 mm forearm
        leaves it whatever the force control).
    """

    name: str
    kind: str
    description: str
    provenance: str
    scene2base: NDArray[np.float64]
    surface: Surface
    tissue: TissueProperties
    breathing: Breathing | None
    contact_xy_scene: NDArray[np.float64]
    probe_heading: float
    grid: SurfaceGrid
    skin_mesh: trimesh.Trimesh
    bones: tuple[Bone, ...]
    sweep_direction: str = "x"

    # ---- frames
    @property
    def base2scene(self) -> NDArray[np.float64]:
        """Inverse of :attr:`scene2base`."""
        out = np.eye(4)
        rot = self.scene2base[:3, :3]
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ self.scene2base[:3, 3]
        return out

    def offset(self, t: float, breathing: bool = True) -> NDArray[np.float64]:
        """Displacement of the whole region at time ``t`` (s) in {base}, (3,) m."""
        out = np.zeros(3)
        if breathing and self.breathing is not None:
            out[2] = self.breathing.displacement(t)
        return out

    def bone_meshes(self) -> dict[str, trimesh.Trimesh]:
        """Name to mesh (base frame, at rest)."""
        return {b.name: b.mesh for b in self.bones}

    def skin_mesh_at(self, t: float, breathing: bool = True) -> trimesh.Trimesh:
        """Skin mesh at time ``t`` (breathing offset applied), base frame."""
        m = self.skin_mesh.copy()
        m.apply_translation(self.offset(t, breathing))
        return m

    # ---- geometry queries (exact, from the parametric surface)
    def _to_scene_xy(
        self, xy_base: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        p = np.asarray(xy_base, dtype=np.float64)
        single = p.ndim == 1
        p2 = np.atleast_2d(p)
        if p2.ndim != 2 or p2.shape[1] not in (2, 3):
            raise ValueError(f"xy: expected shape (2,), (3,), (n, 2) or (n, 3), got {p.shape}")
        rot = self.scene2base[:3, :3]
        d = p2[:, :2] - self.scene2base[:2, 3]
        xs = d @ rot[:2, :2]  # rows: rot2^T @ d
        return xs[:, 0], xs[:, 1], single

    def surface_point_and_normal(
        self, xy: ArrayLike, t: float = 0.0, breathing: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Skin point vertically below/above base-frame ``(x, y)`` and its outward normal.

        Parameters
        ----------
        xy : (2,) or (n, 2) array_like, m, base frame (a z column is ignored)
        t : float, s
            Time, for the breathing offset.
        breathing : bool
            Apply the breathing offset.

        Returns
        -------
        points : (3,) or (n, 3) float, m, base frame
        normals : (3,) or (n, 3) float, unit, base frame

        Raises
        ------
        ValueError
            If a point lies where the skin is not a height field (beyond a limb's side).
        """
        x, y, single = self._to_scene_xy(xy)
        h, hx, hy, ok = self.surface.height_and_gradient(x, y)
        if not np.all(ok):
            i = int(np.argmin(ok))
            raise ValueError(
                f"scene {self.name!r}: no skin above/below scene point ({x[i]:.4f}, {y[i]:.4f}) m"
            )
        pts = np.column_stack([x, y, h])
        nrm = np.column_stack([-hx, -hy, np.ones_like(h)])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        rot = self.scene2base[:3, :3]
        pts_b = pts @ rot.T + self.scene2base[:3, 3] + self.offset(t, breathing)
        nrm_b = nrm @ rot.T
        if single:
            return pts_b[0], nrm_b[0]
        return pts_b, nrm_b

    def true_normal(self, point_base: ArrayLike) -> NDArray[np.float64]:
        """Outward unit normal (base frame) of the skin below/above a base point, (3,)."""
        return self.surface_point_and_normal(np.asarray(point_base, dtype=np.float64)[:2])[1]

    def intersect_line(
        self, point: ArrayLike, direction: ArrayLike, t: float = 0.0, breathing: bool = True
    ) -> NDArray[np.float64]:
        """Where the line ``point + s direction`` meets the undeformed skin, base frame, (3,) m.

        Newton iteration on the analytic surface from the vertical projection of
        ``point`` (the probe axis meets the skin close to the TCP).

        Raises
        ------
        ValueError
            If the line is (nearly) tangent to the skin or the iteration leaves the skin.
        """
        p = np.asarray(point, dtype=np.float64) - self.offset(t, breathing)
        d = np.asarray(direction, dtype=np.float64)
        rot, tr = self.scene2base[:3, :3], self.scene2base[:3, 3]
        ps = rot.T @ (p - tr)
        ds = rot.T @ d / np.linalg.norm(d)
        sv = 0.0
        for _ in range(20):
            q = ps + sv * ds
            h, hx, hy, ok = self.surface.height_and_gradient(q[:1], q[1:2])
            if not ok[0]:
                raise ValueError(
                    f"scene {self.name!r}: line leaves the skin at scene point "
                    f"{q.round(4).tolist()}"
                )
            g = q[2] - h[0]
            dg = ds[2] - hx[0] * ds[0] - hy[0] * ds[1]
            if abs(dg) < 1e-6:
                raise ValueError(
                    f"scene {self.name!r}: line direction {d.tolist()} is tangent to the skin"
                )
            step = g / dg
            sv -= step
            if abs(step) < 1e-12:
                break
        return rot @ (ps + sv * ds) + tr + self.offset(t, breathing)

    def closest_point(
        self, point: ArrayLike, t: float = 0.0, breathing: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """The skin point closest to ``point`` (the foot of the normal through it).

        For a probe pivoting about its TCP this is the contact point whatever the
        probe's orientation; its normal is the ground truth the alignment should find.

        Parameters
        ----------
        point : (3,) array_like, m, base frame
        t : float, s
        breathing : bool

        Returns
        -------
        foot : (3,) float, m, base frame
        normal : (3,) float, outward unit normal at ``foot``, base frame
        depth : float, m
            Signed distance of ``point`` below the skin along the normal (> 0 inside).
        """
        p = np.asarray(point, dtype=np.float64) - self.offset(t, breathing)
        rot, tr = self.scene2base[:3, :3], self.scene2base[:3, 3]
        ps = rot.T @ (p - tr)
        xy = ps[:2].copy()
        depth = 0.0
        nrm = np.array([0.0, 0.0, 1.0])
        for _ in range(50):  # fixed point: ps = foot(xy) - depth n(xy)
            h, hx, hy, ok = self.surface.height_and_gradient(xy[:1], xy[1:2])
            if not ok[0]:
                raise ValueError(
                    f"scene {self.name!r}: no skin near scene point {ps.round(4).tolist()}"
                )
            nrm = np.array([-hx[0], -hy[0], 1.0])
            nrm /= np.linalg.norm(nrm)
            depth = float((np.array([xy[0], xy[1], h[0]]) - ps) @ nrm)
            new = ps[:2] + depth * nrm[:2]
            moved = float(np.max(np.abs(new - xy)))
            xy = new
            if moved < 1e-12:
                break
        h = self.surface.height_and_gradient(xy[:1], xy[1:2])[0][0]
        foot = rot @ np.array([xy[0], xy[1], h]) + tr + self.offset(t, breathing)
        return foot, rot @ nrm, depth

    @property
    def contact_point_base(self) -> NDArray[np.float64]:
        """Suggested contact point on the skin at rest, base frame, (3,) m."""
        xy = self.contact_xy_scene @ self.scene2base[:2, :2].T + self.scene2base[:2, 3]
        return self.surface_point_and_normal(xy, breathing=False)[0]

    def depth_to_bone(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Depth to bone along the inward normal below base-frame ``(x, y)``, m (grid)."""
        x, y, single = self._to_scene_xy(xy)
        d = self.grid.sample(x, y)[:, 4]
        return d[0] if single else d  # type: ignore[return-value]

    def foundation_modulus(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Small-strain foundation modulus ``k0`` below base-frame ``(x, y)``, Pa/m (grid)."""
        x, y, single = self._to_scene_xy(xy)
        k = self.grid.sample(x, y)[:, 5]
        return k[0] if single else k  # type: ignore[return-value]


# --------------------------------------------------------------------------- loading


def _get(d: dict[str, Any], key: str, typ: type, where: str) -> Any:
    if key not in d:
        raise SceneError(f"{where}: missing key {key!r}")
    v = d[key]
    if typ is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise SceneError(f"{where}.{key}: expected a number, got {v!r}")
        if not math.isfinite(float(v)) and key != "thickness":
            raise SceneError(f"{where}.{key}: not finite: {v!r}")
        return float(v)
    if typ is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SceneError(f"{where}.{key}: expected an integer, got {v!r}")
        return v
    if not isinstance(v, typ):
        raise SceneError(f"{where}.{key}: expected {typ.__name__}, got {v!r}")
    return v


def _vec(d: dict[str, Any], key: str, n: int, where: str) -> tuple[float, ...]:
    v = _get(d, key, list, where)
    if len(v) != n or not all(isinstance(e, int | float) and not isinstance(e, bool) for e in v):
        raise SceneError(f"{where}.{key}: expected {n} numbers, got {v!r}")
    return tuple(float(e) for e in v)


def _make_surface(spec: dict[str, Any], where: str) -> Surface:
    kind = _get(spec, "type", str, where)
    if kind == "tilted_plane":
        size = _vec(spec, "size", 3, where)
        return PlaneSurface(
            top=_get(spec, "top", float, where),
            tilt=math.radians(_get(spec, "tilt_deg", float, where)),
            size=(size[0], size[1], size[2]),
        )
    if kind == "limb":
        ab = _vec(spec, "semi_axes", 2, where)
        return LimbSurface(
            ab[0], ab[1], _get(spec, "taper", float, where), _get(spec, "length", float, where)
        )
    if kind == "torso":
        ext = _vec(spec, "extent", 2, where)
        return TorsoSurface(
            top=_get(spec, "top", float, where),
            radius_across=_get(spec, "radius_across", float, where),
            radius_along=_get(spec, "radius_along", float, where),
            groove_depth=_get(spec, "groove_depth", float, where),
            groove_width=_get(spec, "groove_width", float, where),
            extent=(ext[0], ext[1]),
            thickness=_get(spec, "thickness", float, where),
        )
    raise SceneError(f"{where}.type: expected 'tilted_plane', 'limb' or 'torso', got {kind!r}")


def _ray_depth(
    points: NDArray[np.float64],
    inward: NDArray[np.float64],
    bones: trimesh.Trimesh | None,
    max_depth: float,
) -> NDArray[np.float64]:
    """Distance from each skin point along ``inward`` to the first bone hit (or max_depth)."""
    depth = np.full(points.shape[0], max_depth)
    if bones is None or points.shape[0] == 0:
        return depth
    origins = points - 1e-7 * inward
    locs, ray_idx, _ = bones.ray.intersects_location(origins, inward, multiple_hits=True)
    if len(ray_idx):
        dist = np.einsum("ij,ij->i", locs - origins[ray_idx], inward[ray_idx])
        good = dist > 0
        np.minimum.at(depth, ray_idx[good], dist[good])
    return depth


def _build_grid(
    surface: Surface,
    tissue: TissueProperties,
    bones: trimesh.Trimesh | None,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    spacing: float,
    depth_spacing: float,
) -> SurfaceGrid:
    nx = int(round((x_range[1] - x_range[0]) / spacing)) + 3  # + one padding node each side
    ny = int(round((y_range[1] - y_range[0]) / spacing)) + 3
    xs = x_range[0] + spacing * (np.arange(nx) - 1)
    ys = y_range[0] + spacing * (np.arange(ny) - 1)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    h, hx, hy, ok = surface.height_and_gradient(gx.ravel(), gy.ravel())
    # Depth to bone: ray-cast on a coarser grid, then bilinear up-sampling.
    mx = max(2, int(round((x_range[1] - x_range[0]) / depth_spacing)) + 1)
    my = max(2, int(round((y_range[1] - y_range[0]) / depth_spacing)) + 1)
    cxs = np.linspace(x_range[0], x_range[1], mx)
    cys = np.linspace(y_range[0], y_range[1], my)
    cgx, cgy = np.meshgrid(cxs, cys, indexing="xy")
    ch, chx, chy, cok = surface.height_and_gradient(cgx.ravel(), cgy.ravel())
    pts = np.column_stack([cgx.ravel(), cgy.ravel(), ch])
    inward = np.column_stack([chx, chy, -np.ones_like(ch)])
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    cdepth = np.full(pts.shape[0], tissue.max_depth)
    cdepth[cok] = _ray_depth(pts[cok], inward[cok], bones, tissue.max_depth)
    cdepth = np.clip(cdepth, tissue.min_depth, tissue.max_depth).reshape(my, mx)
    from scipy.interpolate import RegularGridInterpolator

    interp = RegularGridInterpolator(
        (cys, cxs), cdepth, method="linear", bounds_error=False, fill_value=None
    )
    depth = interp(np.column_stack([gy.ravel(), gx.ravel()]))
    k0 = tissue.foundation_modulus(depth)
    nz = 1.0 / np.sqrt(1.0 + hx * hx + hy * hy)
    fields = np.vstack([h, -hx * nz, -hy * nz, nz, depth, k0])
    ok = ok.reshape(ny, nx).copy()
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    ok = ok.ravel()
    fields[0, ~ok] = NO_SURFACE
    fields[1:3, ~ok] = 0.0
    fields[3, ~ok] = 1.0
    fields = np.ascontiguousarray(fields)
    fields.setflags(write=False)
    return SurfaceGrid(float(xs[0]), float(ys[0]), float(spacing), nx, ny, fields)


def _scene2base(origin: tuple[float, ...], yaw: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:3, 3] = origin
    return out


def scene_from_dict(data: dict[str, Any], where: str = "scene") -> Scene:
    """Build a :class:`Scene` from the parsed contents of a scene file.

    Raises
    ------
    SceneError
        Naming the key that is missing or invalid.
    """
    name = _get(data, "name", str, where)
    where = f"scene {name!r}"
    kind = _get(data, "kind", str, where)
    placement = _get(data, "placement", dict, where)
    s2b = _scene2base(
        _vec(placement, "origin", 3, f"{where}.placement"),
        math.radians(_get(placement, "yaw_deg", float, f"{where}.placement")),
    )
    surface = _make_surface(_get(data, "surface", dict, where), f"{where}.surface")
    t = _get(data, "tissue", dict, where)
    try:
        layers = tuple(
            TissueLayer(
                _get(layer, "name", str, f"{where}.tissue.layers"),
                _get(layer, "thickness", float, f"{where}.tissue.layers"),
                _get(layer, "youngs_modulus", float, f"{where}.tissue.layers"),
            )
            for layer in _get(t, "layers", list, f"{where}.tissue")
        )
        tissue = TissueProperties(
            layers,
            stiffening=float(t.get("stiffening", 1.0)),
            max_depth=_get(t, "max_depth", float, f"{where}.tissue"),
            min_depth=float(t.get("min_depth", 0.002)),
        )
        br = data.get("breathing")
        breathing = (
            None
            if br is None
            else Breathing(
                _get(br, "amplitude", float, f"{where}.breathing"),
                _get(br, "frequency", float, f"{where}.breathing"),
                math.radians(float(br.get("phase_deg", 0.0))),
            )
        )
    except ValueError as exc:
        if isinstance(exc, SceneError):
            raise
        raise SceneError(f"{where}: {exc}") from None
    bones = tuple(_make_bone(b, f"{where}.bones[{i}]") for i, b in enumerate(data.get("bones", [])))
    g = _get(data, "grid", dict, where)
    contact = _get(data, "contact", dict, where)
    sweep_direction = contact.get("sweep_direction", "x")
    if sweep_direction not in ("x", "y"):
        raise SceneError(
            f"{where}: contact.sweep_direction: expected 'x' or 'y', got {sweep_direction!r}"
        )
    cxy = np.array(_vec(contact, "xy", 2, f"{where}.contact"))
    spacing = _get(g, "spacing", float, f"{where}.grid")
    if not 1e-4 <= spacing <= 5e-3:
        raise SceneError(f"{where}.grid.spacing: expected 0.1 .. 5 mm, got {spacing * 1000:.3f} mm")
    xr = _vec(g, "x", 2, f"{where}.grid")
    yr = _vec(g, "y", 2, f"{where}.grid")
    if not (xr[0] < cxy[0] < xr[1] and yr[0] < cxy[1] < yr[1]):
        raise SceneError(f"{where}.contact.xy: {cxy.tolist()} lies outside the grid {xr}, {yr}")
    bone_union = _concatenate([b.mesh for b in bones]) if bones else None
    grid = _build_grid(
        surface,
        tissue,
        bone_union,
        (xr[0], xr[1]),
        (yr[0], yr[1]),
        spacing,
        float(g.get("depth_spacing", 0.002)),
    )
    skin = surface.mesh()
    skin.apply_transform(s2b)
    bones_base = []
    for b in bones:
        m = b.mesh.copy()
        m.apply_transform(s2b)
        bones_base.append(Bone(b.name, m))
    s2b.setflags(write=False)
    cxy.setflags(write=False)
    return Scene(
        name=name,
        kind=kind,
        description=str(data.get("description", "")).strip(),
        provenance=str(data.get("provenance", "")).strip(),
        scene2base=s2b,
        surface=surface,
        tissue=tissue,
        breathing=breathing,
        contact_xy_scene=cxy,
        probe_heading=math.radians(float(contact.get("heading_deg", 0.0))),
        grid=grid,
        skin_mesh=skin,
        bones=tuple(bones_base),
        sweep_direction=sweep_direction,
    )


def available_scenes() -> tuple[str, ...]:
    """Names of the bundled scenes, sorted."""
    folder = resources.files("usacq.sim").joinpath("scenes")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


def check_scenes(names: str | Iterable[str]) -> tuple[str, ...]:
    """``names`` as a tuple, each checked against :func:`available_scenes`.

    The one check of a scene name, for every command and API that takes one.

    Raises
    ------
    SceneError
        Naming the unknown scenes and the available ones (or that none was given).
    """
    listed = (names,) if isinstance(names, str) else tuple(names)
    known = available_scenes()
    if not listed:
        raise SceneError(f"no scene given; available: {', '.join(known)}")
    bad = [n for n in listed if n not in known]
    if len(bad) == 1:
        raise SceneError(f"unknown scene {bad[0]!r}; available: {', '.join(known)}")
    if bad:
        raise SceneError(f"unknown scenes {bad}; available: {', '.join(known)}")
    return listed


@functools.lru_cache(maxsize=16)
def load_scene(name: str) -> Scene:
    """Load a bundled scene by name (cached: scenes are immutable).

    Parameters
    ----------
    name : str
        One of :func:`available_scenes`.

    Raises
    ------
    SceneError
        If there is no such scene or its file is invalid.
    """
    if not isinstance(name, str):
        raise SceneError(f"scene: expected a name, got {name!r}")
    try:
        check_scenes(name)
    except SceneError as exc:
        raise SceneError(f"scene: {exc}") from None
    text = (
        resources.files("usacq.sim").joinpath("scenes", f"{name}.toml").read_text(encoding="utf-8")
    )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene {name!r}: invalid TOML: {exc}") from None
    if data.get("name") != name:
        raise SceneError(f"scene {name!r}: file declares name {data.get('name')!r}")
    return scene_from_dict(data)
