"""Settings, tissue acoustics and the frame record of the B-mode simulator."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.sim.bmode.raycast import ENGINES

__all__ = ["DEFAULT_LAYER_ACOUSTICS", "BModeConfig", "BModeFrame", "LayerAcoustics", "check_number"]


@dataclass(frozen=True)
class LayerAcoustics:
    """Acoustic properties of one tissue layer.

    Attributes
    ----------
    echogenicity_db : float
        Mean backscattered intensity relative to the reference soft tissue, dB.
    attenuation : float, dB/(cm MHz)
    impedance : float, Rayl (kg m^-2 s^-1)
    striation : float
        Peak amplitude gain of thin bright septa parallel to the skin (muscle
        perimysium in a longitudinal view); 0 for a homogeneous layer.
    """

    echogenicity_db: float
    attenuation: float
    impedance: float
    striation: float = 0.0

    def __post_init__(self) -> None:
        e, a, z = float(self.echogenicity_db), float(self.attenuation), float(self.impedance)
        if not math.isfinite(e):
            raise ValueError(f"echogenicity_db: not finite: {self.echogenicity_db!r}")
        if not (math.isfinite(a) and a >= 0):
            raise ValueError(f"attenuation: expected >= 0 dB/cm/MHz, got {self.attenuation!r}")
        if not (math.isfinite(z) and z > 0):
            raise ValueError(f"impedance: expected > 0 Rayl, got {self.impedance!r}")
        object.__setattr__(self, "echogenicity_db", e)
        object.__setattr__(self, "attenuation", a)
        object.__setattr__(self, "impedance", z)
        st = float(self.striation)
        if not (math.isfinite(st) and st >= 0):
            raise ValueError(f"striation: expected >= 0, got {self.striation!r}")
        object.__setattr__(self, "striation", st)


#: Layer acoustics by scene layer name (``"default"`` for any other name).  Impedances
#: and attenuations are literature values (Duck 1990, *Physical Properties of Tissue*;
#: Szabo 2004, *Diagnostic Ultrasound Imaging*, App. B; gel-wax phantoms: Maggi et al.
#: 2013); echogenicities are appearance choices (dermis bright, fat dark, muscle mid-grey).
DEFAULT_LAYER_ACOUSTICS: Mapping[str, LayerAcoustics] = MappingProxyType(
    {
        "skin": LayerAcoustics(6.0, 1.2, 1.69e6),
        "fat": LayerAcoustics(-10.0, 0.6, 1.38e6),
        "muscle": LayerAcoustics(0.0, 1.0, 1.70e6, striation=3.0),
        "gel_wax": LayerAcoustics(-4.0, 0.5, 1.46e6),
        "default": LayerAcoustics(0.0, 0.7, 1.63e6),
    }
)


def check_number(
    v: object,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    strict: bool = False,
    allow_none: bool = False,
) -> float | None:
    """Validate a finite number (``None`` passes when ``allow_none``); ValueError names it."""
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"{name}: not finite: {v!r}")
    if lo is not None and (x <= lo if strict else x < lo):
        raise ValueError(f"{name}: expected {'>' if strict else '>='} {lo}, got {v!r}")
    if hi is not None and x > hi:
        raise ValueError(f"{name}: expected <= {hi}, got {v!r}")
    return x


@dataclass(frozen=True)
class BModeConfig:
    """Imaging settings and model constants (SI units; ``None``: the probe's default).

    Attributes
    ----------
    height, width : int
        Output image size, pixels (rows = depth).
    lines : int or None
        Scan lines (default: twice the number of elements).
    depth : float or None, m
        Imaging depth from the face.
    frequency : float or None, Hz
        Centre frequency: sets the wavelength (axial and lateral resolution, roughness)
        and the attenuation.
    fractional_bandwidth : float
        -6 dB pulse-echo bandwidth over the centre frequency.
    speed_of_sound : float, m/s
    gain_db : float
        Overall receive gain.
    dynamic_range_db : float
        Displayed range below white.
    tgc_db_per_cm : float or None
        Time-gain compensation slope per cm of depth (default: compensates the two-way
        attenuation of ``nominal_attenuation`` at the centre frequency).
    nominal_attenuation : float, dB/(cm MHz)
    tgc_max_db : float
        Range of the TGC amplifier: the depth gain saturates there.
    transmit_focus : float or None, m
        Default: half the depth.
    transmit_f_number, receive_f_number : float
    elevation_rays : int
        Elevation sub-rays per line (odd).
    axial_oversampling : float
        Internal axial spacing is at most ``sigma_z / axial_oversampling``.
    speckle_cell : float or None, m
        Size of the tissue-fixed scatterer cells (default: the lateral line spacing at
        the focus, between one and three internal axial samples).
    tissue_backscatter_db : float
        Mean speckle intensity of the reference tissue (``echogenicity_db = 0``) at the
        transmit focus, dB re a perfect specular reflector.
    layers : mapping of str to LayerAcoustics
        By scene layer name; must contain ``"default"``.
    bone_impedance : float, Rayl
        Cortical bone, about 7.8e6 (Duck 1990).
    bone_roughness : float, m
        RMS height of the bone surface (Kirchhoff coherent fraction).
    bone_facet_slope : float, rad
        RMS micro-facet slope of the bone surface (width of the specular lobe).
    interface_facet_slope : float, rad
        The same for soft-tissue interfaces (fascia), which are smooth (no diffuse part).
    bone_waviness : float, rad
        RMS tilt of the bone surface normal by a smooth tissue-fixed random field
        (correlation ~2 mm): mm-scale undulation of the cortex, which modulates the
        specular echo along the bone line.
    bone_tail : float, m
        Decay length of the echo tail just under the bone surface (reverberation in the
        cortex), which gives the bone line its thickness.
    bone_tail_level : float
        Amplitude of that tail relative to the surface echo.
    noise_db : float
        Electronic noise power before TGC, dB re a perfect reflector.
    gel_gap : float, m
        Largest gap between face and skin still coupled (gel); beyond it no signal.
    visibility_db : float
        A bone echo is "visible" (ground truth) when its mean intensity over the slice
        exceeds the mean tissue speckle at that depth by this much.
    annotation_thickness : float, m
        Thickness of the annotated bone band.
    keep_envelope : bool
        Return the beam-grid envelope (before TGC and compression) with each frame.
    engine : {"auto", "numpy", "trimesh"}
        Ray engine (:mod:`usacq.sim.bmode.raycast`).
    """

    height: int = 256
    width: int = 512
    lines: int | None = None
    depth: float | None = None
    frequency: float | None = None
    fractional_bandwidth: float = 0.6
    speed_of_sound: float = 1540.0
    gain_db: float = 0.0
    dynamic_range_db: float = 60.0
    tgc_db_per_cm: float | None = None
    nominal_attenuation: float = 0.7
    tgc_max_db: float = 50.0
    transmit_focus: float | None = None
    transmit_f_number: float = 2.5
    receive_f_number: float = 1.5
    elevation_rays: int = 5
    axial_oversampling: float = 1.0
    speckle_cell: float | None = None
    tissue_backscatter_db: float = -40.0
    layers: Mapping[str, LayerAcoustics] = field(default_factory=lambda: DEFAULT_LAYER_ACOUSTICS)
    bone_impedance: float = 7.8e6
    bone_roughness: float = 4e-6
    bone_facet_slope: float = math.radians(5.0)
    interface_facet_slope: float = math.radians(5.0)
    bone_waviness: float = math.radians(2.0)
    bone_tail: float = 0.4e-3
    bone_tail_level: float = 0.35
    noise_db: float = -100.0
    gel_gap: float = 1e-3
    visibility_db: float = 6.0
    annotation_thickness: float = 1.5e-3
    keep_envelope: bool = False
    engine: str = "auto"

    def __post_init__(self) -> None:
        for key in ("height", "width"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 8:
                raise ValueError(f"{key}: expected an integer >= 8, got {v!r}")
        if self.lines is not None and (
            isinstance(self.lines, bool) or not isinstance(self.lines, int) or self.lines < 2
        ):
            raise ValueError(f"lines: expected an integer >= 2 or None, got {self.lines!r}")
        j = self.elevation_rays
        if isinstance(j, bool) or not isinstance(j, int) or j < 1 or j % 2 == 0:
            raise ValueError(f"elevation_rays: expected an odd integer >= 1, got {j!r}")
        positive = (
            "fractional_bandwidth",
            "speed_of_sound",
            "dynamic_range_db",
            "transmit_f_number",
            "receive_f_number",
            "axial_oversampling",
            "bone_impedance",
            "annotation_thickness",
        )
        for key in positive:
            object.__setattr__(self, key, check_number(getattr(self, key), key, 0.0, strict=True))
        for key in ("depth", "frequency", "transmit_focus", "speckle_cell"):
            v = check_number(getattr(self, key), key, 0.0, strict=True, allow_none=True)
            object.__setattr__(self, key, v)
        for key in ("gain_db", "tissue_backscatter_db", "noise_db", "visibility_db"):
            object.__setattr__(self, key, check_number(getattr(self, key), key))
        for key in (
            "nominal_attenuation",
            "tgc_max_db",
            "bone_roughness",
            "gel_gap",
            "bone_tail",
            "bone_tail_level",
        ):
            object.__setattr__(self, key, check_number(getattr(self, key), key, 0.0))
        tgc = check_number(self.tgc_db_per_cm, "tgc_db_per_cm", allow_none=True)
        object.__setattr__(self, "tgc_db_per_cm", tgc)
        wav = check_number(self.bone_waviness, "bone_waviness", 0.0, math.radians(30.0))
        object.__setattr__(self, "bone_waviness", wav)
        for key in ("bone_facet_slope", "interface_facet_slope"):
            v = check_number(getattr(self, key), key, 0.0, math.radians(45.0), strict=True)
            object.__setattr__(self, key, v)
        if self.fractional_bandwidth >= 2:
            raise ValueError(
                f"fractional_bandwidth: expected < 2, got {self.fractional_bandwidth!r}"
            )
        if not isinstance(self.layers, Mapping) or "default" not in self.layers:
            raise ValueError(
                f"layers: expected a mapping with a 'default' entry, got {self.layers!r}"
            )
        for name, la in self.layers.items():
            if not isinstance(la, LayerAcoustics):
                raise ValueError(f"layers[{name!r}]: expected LayerAcoustics, got {la!r}")
        object.__setattr__(self, "layers", MappingProxyType(dict(self.layers)))
        if self.engine not in ENGINES:
            raise ValueError(f"engine: expected one of {ENGINES}, got {self.engine!r}")
        if not isinstance(self.keep_envelope, bool):
            raise ValueError(f"keep_envelope: expected a bool, got {self.keep_envelope!r}")

    def __hash__(self) -> int:
        return hash(tuple(getattr(self, f.name) for f in fields(self) if f.name != "layers"))

    def layer(self, name: str) -> LayerAcoustics:
        """Acoustics of a scene layer (the ``"default"`` entry for unknown names)."""
        return self.layers.get(name, self.layers["default"])


@dataclass(frozen=True, eq=False)
class BModeFrame:
    """One simulated B-mode frame with its geometric ground truth.

    Attributes
    ----------
    image : (H, W) uint8
        Log-compressed, scan-converted B-mode image; row 0 at the probe face.
    pixel_spacing : (float, float), m
        ``(dx, dy)``: metres per column and per row.
    image2tcp : (4, 4) float
        A2B transform; pixel ``(r, c)`` is the image-frame point ``(c dx, r dy, 0)``.
    tcp2base : (4, 4) float
        Probe pose the frame was rendered at.
    timestamp : float, s
    bone_rows : (W,) float
        Visible bone surface: fractional row of the first bone hit in each column,
        ``nan`` where no bone is visible.
    bone_mask : (H, W) bool
        Annotated bone area: a band of ``annotation_thickness`` centred on ``bone_rows``.
    g_left, g_right : int or None
        ``G_l`` and ``G_r`` of eq. 1: first and last column of ``bone_mask``.
    full_bone_rows : (W,) float
        Every bone surface on the image plane, visible or not.
    full_bone_mask : (H, W) bool
        Band around ``full_bone_rows``.
    bone_contrast_db : (W,) float
        Mean bone echo over the slice relative to the tissue speckle at its depth, dB,
        where ``full_bone_rows`` is defined (``nan`` elsewhere).
    coupled : (W,) bool
        Columns whose scan line is acoustically coupled to the skin.
    envelope : (n, L) float32 or None
        Beam-grid envelope (depth samples x lines) before TGC and compression, when
        ``BModeConfig.keep_envelope``.
    """

    image: NDArray[np.uint8]
    pixel_spacing: tuple[float, float]
    image2tcp: NDArray[np.float64]
    tcp2base: NDArray[np.float64]
    timestamp: float
    bone_rows: NDArray[np.float64]
    bone_mask: NDArray[np.bool_]
    g_left: int | None
    g_right: int | None
    full_bone_rows: NDArray[np.float64]
    full_bone_mask: NDArray[np.bool_]
    bone_contrast_db: NDArray[np.float64]
    coupled: NDArray[np.bool_]
    envelope: NDArray[np.float32] | None = None

    @property
    def image2base(self) -> NDArray[np.float64]:
        """``tcp2base @ image2tcp``."""
        return self.tcp2base @ self.image2tcp

    def pixel_to_tcp(self, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float64]:
        """Points in {tcp} of (fractional) pixel positions, (n, 3) m."""
        r = np.atleast_1d(np.asarray(rows, dtype=np.float64))
        c = np.atleast_1d(np.asarray(cols, dtype=np.float64))
        r, c = np.broadcast_arrays(r, c)
        dx, dy = self.pixel_spacing
        pts = np.column_stack([c * dx, r * dy, np.zeros(r.shape), np.ones(r.shape)])
        return (pts @ self.image2tcp.T)[:, :3]
