"""Baselines the paper compares against, on the same input as :mod:`normal_align.paper`.

Reaction-force method (Table II; refs. [20], [21])
    With frictionless contact the tissue pushes along its normal, so the
    compensated reaction force in {base} points along ``N``:
    ``N = F / |F|``.  Refs. [20, 21] read the force at the pose the probe is
    in; here it is the mean of the (filtered, eq. 19 compensated) reaction force
    over the first ``window`` seconds of the rotation, i.e. at the start pose,
    before the fan rotation has moved the probe.  No rotation is needed at all:
    that is the method's appeal and, with friction or a soft contact, its
    weakness (Table II: 6 to 16 deg on the phantom).

Minimum-lateral-force search (ref. [25], RA-L 2020)
    The earlier force-deviation approach: during the fan rotation take the pose at
    which the filtered ``|lateral force|`` is smallest.  It uses the samples near
    the crossing only, so it is as noisy as one filtered sample.

Both run the paper's pre-processing (:func:`normal_align.paper.preprocess_rotation`:
Kalman, FIR with the eq. (18) correction, eq. 19, eq. 20) and return a
:class:`~normal_align.result.RotationEstimate` so they plug into the same composition
and reporting as the paper's method.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from normal_align.calibration import LoadModel
from normal_align.paper import PaperConfig, preprocess_rotation, rotation_angles
from normal_align.result import FitQuality, RotationEstimate
from usacq.geometry import make_transform
from usacq.io.alignment_log import RotationRecord

__all__ = [
    "MIN_CONTACT_FORCE",
    "estimate_rotation_min_force",
    "estimate_rotation_reaction_force",
    "reaction_force_normal",
]

#: Mean reaction force below which there is no usable contact, N.
MIN_CONTACT_FORCE = 0.5


def reaction_force_normal(
    forces_tcp: ArrayLike, tcp2base: ArrayLike
) -> tuple[NDArray[np.float64], float, float]:
    """Normal from reaction forces, ``N = F / |F|`` of the mean base-frame force.

    Parameters
    ----------
    forces_tcp : (n, 3) float, N
        Compensated reaction forces (tissue on probe) in {tcp}.
    tcp2base : (n, 4, 4) float
        Pose at each sample.

    Returns
    -------
    normal : (3,) float
        Unit outward normal in {base}.
    magnitude : float, N
        ``|mean F|``.
    angular_std : float, rad
        Standard error of the direction: RMS angle of the per-sample directions from
        ``normal`` divided by ``sqrt(n)`` (independent samples assumed).
    """
    f = np.asarray(forces_tcp, dtype=np.float64)
    poses = np.asarray(tcp2base, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"forces_tcp: expected shape (n, 3) with n >= 1, got {f.shape}")
    if poses.shape != (f.shape[0], 4, 4):
        raise ValueError(f"tcp2base: expected shape ({f.shape[0]}, 4, 4), got {poses.shape}")
    f_base = np.einsum("nij,nj->ni", poses[:, :3, :3], f)
    mean = f_base.mean(axis=0)
    mag = float(np.linalg.norm(mean))
    if mag == 0.0:
        raise ValueError("forces_tcp: mean reaction force is zero, no direction")
    normal = mean / mag
    norms = np.linalg.norm(f_base, axis=1)
    ok = norms > 0
    cosang = np.clip((f_base[ok] @ normal) / norms[ok], -1.0, 1.0)
    ang = np.arccos(cosang)
    std = float(np.sqrt(np.mean(ang**2)) / math.sqrt(max(int(np.count_nonzero(ok)), 1)))
    return normal, mag, std


def _aligned(pose: NDArray[np.float64], normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """Turn ``pose`` about its TCP by the smallest rotation that puts ``z_tcp`` on ``-normal``."""
    z = pose[:3, 2]
    target = -normal
    axis = np.cross(z, target)
    s = float(np.linalg.norm(axis))
    ang = math.atan2(s, float(z @ target))
    turn = Rotation.from_rotvec(axis / s * ang) if s > 1e-12 else Rotation.identity()
    return make_transform(turn.as_matrix() @ pose[:3, :3], pose[:3, 3])


def _crossing_angle(
    first_pose: NDArray[np.float64], axis: str, normal: NDArray[np.float64]
) -> float:
    """Angle about ``axis`` from ``first_pose`` at which ``normal`` has no lateral component.

    With ``v = R_0^T N`` (about ``-z_tcp`` near alignment): about x the y component of
    ``Rx(phi)^T v`` vanishes at ``tan(phi) = -v_y / v_z``, about y the x component of
    ``Ry(phi)^T v`` at ``tan(phi) = v_x / v_z``; the branch near 0 is taken.
    """
    v = first_pose[:3, :3].T @ normal
    if axis == "x":
        return math.atan2(v[1], -v[2])
    return math.atan2(-v[0], -v[2])


def estimate_rotation_reaction_force(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: ArrayLike,
    sensor_clock_offset: float = 0.0,
    config: PaperConfig | None = None,
    window: float = 1.0,
) -> RotationEstimate:
    """Reaction-force baseline: ``N = F / |F|`` at the start pose of the rotation.

    Parameters
    ----------
    record : RotationRecord
        An ``out_of_plane`` or ``in_plane`` rotation (only its first ``window`` seconds
        are used).
    load : LoadModel
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
    config : PaperConfig, optional
        Pre-processing constants.
    window : float, s
        Length of the averaging window from the first filtered sample.

    Returns
    -------
    RotationEstimate
        ``method="reaction_force"``; ``tcp2base`` is the pose at the middle of the
        window turned about the TCP so that ``z_tcp = -N``; ``angle`` is the rotation
        angle about the record's axis at which ``N`` would have no lateral component;
        ``quality.r_squared`` is NaN (no model).  Verdict ``"repeat"`` when the mean
        reaction force is below :data:`MIN_CONTACT_FORCE`.
    """
    if not (math.isfinite(window) and window > 0):
        raise ValueError(f"window: expected a finite duration > 0 s, got {window}")
    sig = preprocess_rotation(record, load, sensor2tcp, sensor_clock_offset, config)
    use = sig.times <= sig.times[0] + window
    if np.count_nonzero(use) < 2:
        use[:2] = True
    normal, mag, std = reaction_force_normal(sig.forces_tcp[use], sig.tcp2base[use])
    # The low-pass correlates neighbouring samples: fewer independent ones than samples.
    std *= math.sqrt(max(1.0, sig.fs / (2.0 * sig.cutoff_hz)))
    mid = int(np.flatnonzero(use)[np.count_nonzero(use) // 2])
    pose = _aligned(sig.tcp2base[mid], normal)
    reasons = []
    if mag < MIN_CONTACT_FORCE:
        reasons.append(f"mean reaction force {mag:.2f} N below {MIN_CONTACT_FORCE} N (no contact)")
    f_base = np.einsum("nij,nj->ni", sig.tcp2base[use, :3, :3], sig.forces_tcp[use])
    resid = f_base - f_base.mean(axis=0)
    quality = FitQuality(
        residual_rms=float(np.sqrt(np.mean(np.sum(resid**2, axis=1)))),
        r_squared=float("nan"),
        zero_crossing_std=std,
        samples_used=int(np.count_nonzero(use)),
        verdict="repeat" if reasons else "ok",
        reasons=tuple(reasons),
    )
    return RotationEstimate(
        kind=sig.kind,
        method="reaction_force",
        tcp2base=pose,
        t_f=float(sig.times[mid]),
        angle=_crossing_angle(record.tcp2base[0], sig.axis, normal),
        quality=quality,
        details={
            "window_s": float(window),
            "mean_force_N": mag,
            "normal_base": [float(v) for v in normal],
            "cutoff_Hz": sig.cutoff_hz,
            "numtaps": sig.numtaps,
        },
    )


def estimate_rotation_min_force(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: ArrayLike,
    sensor_clock_offset: float = 0.0,
    config: PaperConfig | None = None,
    local_fit_window: float = math.radians(2.0),
) -> RotationEstimate:
    """Minimum-lateral-force baseline (ref. [25]): the pose of smallest ``|lateral FCRF|``.

    Parameters
    ----------
    record : RotationRecord
        ``out_of_plane`` (``tcp F_y``) or ``in_plane`` (``tcp F_x``).
    load : LoadModel
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
    config : PaperConfig, optional
        Pre-processing constants (Kalman, FIR, FCRF).
    local_fit_window : float, rad
        Half-width (in rotation angle) of the straight-line fit around the minimum
        that gives the slope and noise for ``quality`` (not for the estimate).

    Returns
    -------
    RotationEstimate
        ``method="min_force"``.  ``quality.residual_rms`` is the RMS residual of the
        local line, ``r_squared`` its R^2, ``zero_crossing_std`` that RMS divided by
        the local slope (rad).  Verdict ``"repeat"`` when the lateral force does not
        change sign or its minimum lies on the first or last sample.
    """
    if not (math.isfinite(local_fit_window) and local_fit_window > 0):
        raise ValueError(f"local_fit_window: expected an angle > 0 rad, got {local_fit_window}")
    sig = preprocess_rotation(record, load, sensor2tcp, sensor_clock_offset, config)
    lat = sig.lateral_force
    i = int(np.argmin(np.abs(lat)))
    reasons = []
    if not (np.any(lat > 0) and np.any(lat < 0)):
        reasons.append("lateral force does not change sign: the normal is not inside the sweep")
    if i == 0 or i == lat.shape[0] - 1:
        reasons.append("minimum |lateral force| at the end of the sweep")
    near = np.abs(sig.angles - sig.angles[i]) <= local_fit_window
    if np.count_nonzero(near) >= 3:
        slope, icpt = np.polyfit(sig.angles[near], lat[near], 1)
        resid = lat[near] - (slope * sig.angles[near] + icpt)
        rms = float(np.sqrt(np.mean(resid**2)))
        sst = float(np.sum((lat[near] - lat[near].mean()) ** 2))
        r2 = 1.0 - float(np.sum(resid**2)) / sst if sst > 0 else float("nan")
        std = rms / abs(slope) if slope != 0 else float("nan")
    else:
        rms, r2, std = float("nan"), float("nan"), float("nan")
    quality = FitQuality(
        residual_rms=rms,
        r_squared=r2,
        zero_crossing_std=float(std),
        samples_used=int(lat.shape[0]),
        verdict="repeat" if reasons else "ok",
        reasons=tuple(reasons),
    )
    pose = sig.tcp2base[i]
    return RotationEstimate(
        kind=sig.kind,
        method="min_force",
        tcp2base=pose.copy(),
        t_f=float(sig.times[i]),
        angle=float(rotation_angles(pose[None], record.tcp2base[0], sig.axis)[0]),
        quality=quality,
        details={
            "min_abs_lateral_N": float(abs(lat[i])),
            "cutoff_Hz": sig.cutoff_hz,
            "numtaps": sig.numtaps,
            "lateral_component": "F_y" if sig.lateral == 1 else "F_x",
        },
    )
