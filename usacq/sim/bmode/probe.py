"""Transducer models, scan-line geometry and the image grid of the B-mode simulator.

Everything here is in the TCP frame ``{tcp}`` (``usacq.geometry``): the origin is the
centre of the probe face, ``x_tcp`` runs along the transducer array, ``y_tcp`` is the
elevation direction and ``z_tcp`` points into the tissue.  Lengths are metres.

* :class:`ProbeModel`: the acoustic hardware (array, element height, elevation lens).
* :class:`BeamSet`: one ray per scan line plus a few elevation sub-rays per line,
  the receive-aperture axes at each line's element, built by :meth:`ProbeModel.beams`.
* :class:`ImageGrid`: the Cartesian B-mode image (pixel spacing, ``image2tcp``) and the
  scan-conversion map from the beam grid (samples x lines) into it.

The image frame (``docs/frames.md``): x along columns, y along rows (depth), z = x cross
y; the centre of pixel ``(row r, column c)`` is the image-frame point
``(c dx, r dy, 0)``.  ``image x = x_tcp``, ``image y = z_tcp``, so ``image z = -y_tcp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from usacq.rig import ProbeGeometry

__all__ = ["BeamSet", "ImageGrid", "ProbeModel"]

_KINDS = ("linear", "convex")


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class ProbeModel:
    """Acoustic model of a 1-D array probe.

    Attributes
    ----------
    name : str
    kind : {"linear", "convex"}
    elements : int
        Number of array elements.
    pitch : float, m
        Element spacing along the array (along the arc for a convex array).
    radius : float, m
        Radius of the convex arc; ``inf`` for a linear array.
    element_height : float, m
        Elevational size of the elements (the receive aperture across the image plane).
    elevation_focus : float, m
        Focal depth of the elevation lens.
    max_active_elements : int
        Largest receive sub-aperture, in elements.
    center_frequency : float, Hz
        Default imaging frequency.
    depth : float, m
        Default imaging depth (from the face; along the central line for a convex array).

    Notes
    -----
    The two presets follow the probes of Jiang et al. (2021): a BK/Ultrasonix
    L14-5/38-like linear array (128 elements, 0.3 mm pitch: 38.4 mm aperture) and a
    C5-2/60-like convex array (128 elements on a 60 mm radius, 0.47 mm pitch: a 57 deg
    fan).  Element heights and lens foci are typical values for such probes, not
    manufacturer data.
    """

    name: str
    kind: str
    elements: int
    pitch: float
    radius: float
    element_height: float
    elevation_focus: float
    max_active_elements: int
    center_frequency: float
    depth: float

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"probe.kind: expected one of {_KINDS}, got {self.kind!r}")
        if (
            isinstance(self.elements, bool)
            or not isinstance(self.elements, int)
            or self.elements < 2
        ):
            raise ValueError(f"probe.elements: expected an integer >= 2, got {self.elements!r}")
        m = self.max_active_elements
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m:
            raise ValueError(f"probe.max_active_elements: expected an integer >= 1, got {m!r}")
        for key in ("pitch", "element_height", "elevation_focus", "center_frequency", "depth"):
            object.__setattr__(self, key, _positive(getattr(self, key), f"probe.{key}"))
        r = float(self.radius)
        if self.kind == "linear" and r != math.inf:
            raise ValueError(f"probe.radius: a linear probe has radius inf, got {self.radius!r}")
        if self.kind == "convex":
            _positive(r, "probe.radius")
            if self.aperture / r >= math.pi:
                raise ValueError(
                    f"probe: the convex arc spans {math.degrees(self.aperture / r):.0f} deg; "
                    "expected less than 180 deg"
                )
        object.__setattr__(self, "radius", r)

    # ---- presets
    @classmethod
    def linear_l14_5(cls) -> ProbeModel:
        """L14-5/38-like linear array: 38.4 mm aperture, 4 mm elements, lens focus 18 mm."""
        return cls("L14-5/38", "linear", 128, 0.0003, math.inf, 0.004, 0.018, 64, 7.5e6, 0.04)

    @classmethod
    def convex_c5_2(cls) -> ProbeModel:
        """C5-2/60-like convex array: 60 mm radius, 57 deg fan, 12 mm elements, focus 65 mm."""
        return cls("C5-2/60", "convex", 128, 0.00047, 0.06, 0.012, 0.065, 64, 3.5e6, 0.09)

    @classmethod
    def from_geometry(cls, geometry: ProbeGeometry) -> ProbeModel:
        """The acoustic preset matching a mechanical :class:`ProbeGeometry` (by kind)."""
        if not isinstance(geometry, ProbeGeometry):
            raise ValueError(f"geometry: expected a ProbeGeometry, got {type(geometry).__name__}")
        return cls.linear_l14_5() if geometry.kind == "linear" else cls.convex_c5_2()

    @classmethod
    def by_name(cls, name: str) -> ProbeModel:
        """``"linear"`` or ``"convex"``."""
        if name == "linear":
            return cls.linear_l14_5()
        if name == "convex":
            return cls.convex_c5_2()
        raise ValueError(f"probe: expected 'linear' or 'convex', got {name!r}")

    # ---- derived
    @property
    def aperture(self) -> float:
        """Array length along x (linear) or along the arc (convex), m."""
        return self.elements * self.pitch

    @property
    def field_of_view(self) -> float:
        """Fan angle of a convex array, rad (0 for a linear array)."""
        return 0.0 if self.kind == "linear" else self.aperture / self.radius

    def beams(self, lines: int, elevation_rays: int, frequency: float) -> BeamSet:
        """Scan lines and their elevation sub-rays.

        Parameters
        ----------
        lines : int
            Number of scan lines, evenly spread over the aperture (linear) or the fan.
        elevation_rays : int
            Sub-rays per line across the element height (odd numbers keep one on the
            image plane).  Sub-ray ``j`` starts at elevation ``u_j h / 2`` on the face
            (``u_j`` the midpoints of ``elevation_rays`` equal bands of ``[-1, 1]``) and
            passes through ``u_j w_f / 2`` at the lens focus, ``w_f = lambda F / h`` the
            diffraction-limited slice width; equal weights.
        frequency : float, Hz
            Sets the wavelength (for ``w_f``) with c = 1540 m/s.
        """
        if isinstance(lines, bool) or not isinstance(lines, int) or lines < 2:
            raise ValueError(f"lines: expected an integer >= 2, got {lines!r}")
        if (
            isinstance(elevation_rays, bool)
            or not isinstance(elevation_rays, int)
            or elevation_rays < 1
        ):
            raise ValueError(f"elevation_rays: expected an integer >= 1, got {elevation_rays!r}")
        f = _positive(frequency, "frequency")
        k = np.arange(lines, dtype=np.float64) + 0.5
        if self.kind == "linear":
            x = -0.5 * self.aperture + k * (self.aperture / lines)
            origins = np.column_stack([x, np.zeros(lines), np.zeros(lines)])
            dirs = np.tile([0.0, 0.0, 1.0], (lines, 1))
            tangents = np.tile([1.0, 0.0, 0.0], (lines, 1))
            angles = np.zeros(lines)
        else:
            fov = self.field_of_view
            angles = -0.5 * fov + k * (fov / lines)
            s, c = np.sin(angles), np.cos(angles)
            r = self.radius
            origins = np.column_stack([r * s, np.zeros(lines), r * c - r])
            dirs = np.column_stack([s, np.zeros(lines), c])
            tangents = np.column_stack([c, np.zeros(lines), -s])
        u = -1.0 + (2.0 * np.arange(elevation_rays) + 1.0) / elevation_rays
        wavelength = 1540.0 / f
        w_focus = wavelength * self.elevation_focus / self.element_height
        ey = np.array([0.0, 1.0, 0.0])
        sub_o = origins[:, None, :] + (0.5 * self.element_height * u)[None, :, None] * ey
        target = (origins + self.elevation_focus * dirs)[:, None, :] + (0.5 * w_focus * u)[
            None, :, None
        ] * ey
        sub_d = target - sub_o
        sub_d /= np.linalg.norm(sub_d, axis=2, keepdims=True)
        return BeamSet(
            origins=origins,
            directions=dirs,
            tangents=tangents,
            angles=angles,
            sub_origins=sub_o,
            sub_directions=sub_d,
            sub_weights=np.full(elevation_rays, 1.0 / elevation_rays),
            sub_offsets=u,
        )


@dataclass(frozen=True, eq=False)
class BeamSet:
    """Scan-line rays of one probe in {tcp}.

    Attributes
    ----------
    origins : (L, 3) float, m
        Element (line origin) on the face, on the image plane.
    directions : (L, 3) float
        Unit beam axes (``z_tcp`` for a linear array, radial for a convex one).
    tangents : (L, 3) float
        Unit array direction at each element (the in-plane receive-aperture axis).
    angles : (L,) float, rad
        Steering angle of each line from ``z_tcp`` (0 for a linear array).
    sub_origins, sub_directions : (L, J, 3) float
        Elevation sub-rays of each line.
    sub_weights : (J,) float
        Sum to 1.
    sub_offsets : (J,) float
        ``u_j`` in ``[-1, 1]``.
    """

    origins: NDArray[np.float64]
    directions: NDArray[np.float64]
    tangents: NDArray[np.float64]
    angles: NDArray[np.float64]
    sub_origins: NDArray[np.float64]
    sub_directions: NDArray[np.float64]
    sub_weights: NDArray[np.float64]
    sub_offsets: NDArray[np.float64]

    @property
    def lines(self) -> int:
        """Number of scan lines ``L``."""
        return int(self.origins.shape[0])

    @property
    def sub_rays(self) -> int:
        """Elevation sub-rays per line ``J``."""
        return int(self.sub_weights.shape[0])

    @property
    def center_ray(self) -> int:
        """Index of the sub-ray nearest the image plane."""
        return int(np.argmin(np.abs(self.sub_offsets)))


#: ``image2tcp`` rotation: image x = x_tcp, image y = z_tcp, image z = -y_tcp.
_IMAGE2TCP_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class ImageGrid:
    """The Cartesian B-mode image in the probe's x-z plane.

    Attributes
    ----------
    height, width : int
        Rows (depth) and columns (lateral).
    dx, dy : float, m
        Pixel spacing along columns (``x_tcp``) and rows (``z_tcp``).
    x0, z0 : float, m
        ``x_tcp`` and ``z_tcp`` of the centre of pixel (0, 0).
    image2tcp : (4, 4) float
        A2B transform, metres (pixel ``(r, c)`` is the image-frame point ``(c dx, r dy, 0)``).
    map_line, map_sample : (H, W) float32
        Scan-conversion map: fractional line and display-sample index of each pixel.
    inside : (H, W) bool
        Pixels covered by the beams (all of them for a linear array; the fan for a
        convex array).
    """

    height: int
    width: int
    dx: float
    dy: float
    x0: float
    z0: float
    image2tcp: NDArray[np.float64]
    map_line: NDArray[np.float32]
    map_sample: NDArray[np.float32]
    inside: NDArray[np.bool_]

    @classmethod
    def build(
        cls, probe: ProbeModel, height: int, width: int, depth: float, lines: int, samples: int
    ) -> ImageGrid:
        """Image covering the beams of ``probe`` to ``depth``.

        Parameters
        ----------
        probe : ProbeModel
        height, width : int
            Image size, pixels.
        depth : float, m
            Imaging depth along each line from its element.
        lines : int
            Number of scan lines.
        samples : int
            Number of display samples per line, evenly spaced over ``[0, depth]``
            (sample ``n`` at depth ``(n + 0.5) depth / samples``).
        """
        for key, v in (("height", height), ("width", width)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 8:
                raise ValueError(f"{key}: expected an integer >= 8 pixels, got {v!r}")
        d = _positive(depth, "depth")
        if probe.kind == "linear":
            half = 0.5 * probe.aperture
            x_lo, x_hi, z_lo, z_hi = -half, half, 0.0, d
        else:
            a, r = 0.5 * probe.field_of_view, probe.radius
            half = (r + d) * math.sin(a)
            x_lo, x_hi, z_lo, z_hi = -half, half, r * math.cos(a) - r, d
        dx = (x_hi - x_lo) / width
        dy = (z_hi - z_lo) / height
        x0, z0 = x_lo + 0.5 * dx, z_lo + 0.5 * dy
        xs = x0 + dx * np.arange(width)
        zs = z0 + dy * np.arange(height)
        gx, gz = np.meshgrid(xs, zs, indexing="xy")
        ds = d / samples
        if probe.kind == "linear":
            line = (gx + 0.5 * probe.aperture) / (probe.aperture / lines) - 0.5
            rho = gz
        else:
            fov = probe.field_of_view
            rho = np.hypot(gx, gz + probe.radius) - probe.radius
            phi = np.arctan2(gx, gz + probe.radius)
            line = (phi + 0.5 * fov) / (fov / lines) - 0.5
        sample = rho / ds - 0.5
        inside = (line >= -0.5) & (line <= lines - 0.5) & (rho >= 0.0) & (rho <= d)
        i2t = np.eye(4)
        i2t[:3, :3] = _IMAGE2TCP_ROTATION
        i2t[:3, 3] = [x0, 0.0, z0]
        arrays = (
            i2t,
            np.clip(line, 0.0, lines - 1).astype(np.float32),
            np.clip(sample, 0.0, samples - 1).astype(np.float32),
            inside,
        )
        for a_ in arrays:
            a_.setflags(write=False)
        return cls(height, width, dx, dy, x0, z0, *arrays)

    def tcp_to_pixel(self, points_tcp: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fractional ``(row, column)`` of points in {tcp} (their y is ignored), (n, 2)."""
        p = np.atleast_2d(np.asarray(points_tcp, dtype=np.float64))
        return np.column_stack([(p[:, 2] - self.z0) / self.dy, (p[:, 0] - self.x0) / self.dx])

    def pixel_to_tcp(
        self, rows: NDArray[np.float64], cols: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Points in {tcp} of fractional pixel positions, (n, 3) m."""
        r = np.atleast_1d(np.asarray(rows, dtype=np.float64))
        c = np.atleast_1d(np.asarray(cols, dtype=np.float64))
        return np.column_stack(
            [self.x0 + c * self.dx, np.zeros(np.broadcast(r, c).shape), self.z0 + r * self.dy]
        )
