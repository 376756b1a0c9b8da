"""Result records shared by every normal estimator.

Sign conventions (see ``docs/frames.md``): ``z_tcp`` points along the probe axis
*into* the tissue; the surface normal ``N`` points *out of* the tissue, so the
probe is aligned when ``z_tcp = -N``.  The reaction force is the force the tissue
exerts on the probe (what the F/T sensor measures after load compensation); its
z component in {tcp} is about ``-F_c``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "NORMAL_BOUND",
    "SYSTEMATIC_METHODS",
    "FitQuality",
    "NormalEstimate",
    "RotationEstimate",
    "Verdict",
]

Verdict = Literal["ok", "repeat"]

#: The error an "ok" normal vouches for, at two sigma of its composed uncertainty (rad).
NORMAL_BOUND = math.radians(1.0)

#: Methods whose rotations' ``zero_crossing_std`` is their whole error model, systematic
#: terms included (``normal_align.moments``, M8).  Their normal is "ok" only when the
#: rotations' uncertainties composed are within :data:`NORMAL_BOUND` at two sigma; the
#: other methods' uncertainties are statistical only, and their normal's verdict stays
#: that of their rotations (the paper's own criterion for its chain).
SYSTEMATIC_METHODS = ("improved",)


@dataclass(frozen=True)
class FitQuality:
    """How much to trust one rotation's estimate.

    Attributes
    ----------
    residual_rms : float, N
        RMS of the model residual over the samples used.
    r_squared : float
        Coefficient of determination of the model fit.
    zero_crossing_std : float, rad
        One-sigma uncertainty of the rotation angle at the zero crossing.
    samples_used : int
    verdict : {"ok", "repeat"}
        ``"repeat"`` when the rotation should be performed again.
    reasons : tuple of str
        Why the verdict is ``"repeat"`` (empty when ``"ok"``).
    """

    residual_rms: float
    r_squared: float
    zero_crossing_std: float
    samples_used: int
    verdict: Verdict = "ok"
    reasons: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, object]:
        return {
            "residual_rms_N": self.residual_rms,
            "r_squared": self.r_squared,
            "zero_crossing_std_deg": float(np.degrees(self.zero_crossing_std)),
            "samples_used": self.samples_used,
            "verdict": self.verdict,
            "reasons": list(self.reasons),
        }


@dataclass(frozen=True)
class RotationEstimate:
    """The estimate from one fan rotation.

    Attributes
    ----------
    kind : {"out_of_plane", "in_plane"}
    method : str
    tcp2base : (4, 4) float
        Pose at the zero crossing, ``R(t_f)`` of eq. (14) (interpolated).
    t_f : float, s
        Robot-clock time of the zero crossing.
    angle : float, rad
        Rotation angle about the rotation axis at the zero crossing, relative to the
        first pose of the rotation.
    quality : FitQuality
    details : dict
        Method-specific numbers (fit parameters, latency used, ...), JSON-serialisable.
    """

    kind: str
    method: str
    tcp2base: NDArray[np.float64]
    t_f: float
    angle: float
    quality: FitQuality
    details: dict[str, object] = field(default_factory=dict)

    @property
    def probe_axis_base(self) -> NDArray[np.float64]:
        """(3,) ``z_tcp`` of the pose at the zero crossing, in {base}."""
        return np.asarray(self.tcp2base[:3, 2], dtype=np.float64)

    @property
    def normal_base(self) -> NDArray[np.float64]:
        """(3,) the normal this rotation alone implies (``-z_tcp`` at ``t_f``)."""
        return -self.probe_axis_base


@dataclass(frozen=True)
class NormalEstimate:
    """The surface normal from one or two rotations.

    Attributes
    ----------
    normal_base : (3,) float
        Unit outward surface normal in {base}.
    method : str
    rotations : tuple of RotationEstimate
    target_tcp2base : (4, 4) float
        Pose to move to: probe axis on ``-normal_base`` (optionally tilted by the
        requested ``theta_t``), rotated about the contact point.
    error : float or None, rad
        Angle to the ground truth when the log carries one.
    """

    normal_base: NDArray[np.float64]
    method: str
    rotations: tuple[RotationEstimate, ...]
    target_tcp2base: NDArray[np.float64]
    error: float | None = None

    @property
    def std(self) -> float:
        """One-sigma uncertainty of the normal's direction, rad: the rotations'
        ``zero_crossing_std`` composed (root sum of squares: the rotations constrain
        orthogonal directions of the normal); nan where a rotation has none."""
        return math.sqrt(sum(r.quality.zero_crossing_std**2 for r in self.rotations))

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the verdict is ``"repeat"``: each rotation's reasons (``"kind: reason"``)
        and, for :data:`SYSTEMATIC_METHODS`, the composed bound; empty when "ok"."""
        out = [
            f"{r.kind.replace('_', '-')}: {reason}"
            for r in self.rotations
            for reason in r.quality.reasons
        ]
        if self.method in SYSTEMATIC_METHODS and not 2.0 * self.std <= NORMAL_BOUND:
            out.append(
                f"normal: two sigma of the rotations' composed uncertainty "
                f"{math.degrees(2.0 * self.std):.2f} deg exceeds "
                f"{math.degrees(NORMAL_BOUND):.2f} deg"
            )
        return tuple(out)

    @property
    def verdict(self) -> Verdict:
        """``"repeat"`` when a rotation's is; for :data:`SYSTEMATIC_METHODS` also when
        twice the composed uncertainty (:attr:`std`) exceeds :data:`NORMAL_BOUND`: two
        rotations each "ok" at 0.5 deg leave the normal 0.7 deg at one sigma."""
        if any(r.quality.verdict == "repeat" for r in self.rotations):
            return "repeat"
        if self.method in SYSTEMATIC_METHODS and not 2.0 * self.std <= NORMAL_BOUND:
            return "repeat"
        return "ok"
