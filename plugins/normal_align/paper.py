"""The paper's signal chain for one contact rotation (Jiang et al. 2021, Fig. 6, eqs. 12-20).

raw wrench (sensor frame, sensor clock)
  -> robot clock (``+ sensor_clock_offset``), resampled to a uniform grid
  -> Kalman filter, ``A = H = I``, ``Q = 1e-4``, ``R = 1e-6`` (per axis)
  -> FIR low-pass, cut-off from the cumulative PSD (86 %), group delay of eq. (18)
     removed from the timestamps
  -> weight and offset compensation into {tcp}, eq. (19), with the pose at each
     (corrected) sample time
  -> FCRF, eq. (20)
  -> sine fit, eqs. (12, 13), of the lateral component (``tcp F_y`` for the
     out-of-plane rotation about ``x_tcp``, ``tcp F_x`` for the in-plane rotation
     about ``y_tcp``)
  -> ``t_f`` and ``R(t_f)`` by Slerp of the recorded poses, eq. (14).

Decisions where the paper is silent or inconsistent (all in :class:`PaperConfig`):

* Cut-off: the cumulative-PSD rule of Sec. IV-C (:func:`normal_align.filters.psd_cutoff`)
  on the mean-removed lateral force after the Kalman filter (before compensation,
  as in Fig. 6), clamped to ``cutoff_bounds_hz`` (default 1..10 Hz, which contains
  the paper's 5 Hz).  The raw rule is unstable on a fan rotation (spectral leakage
  of the ramp against white noise; 1..28 Hz across noise seeds on synthetic data,
  see :func:`~normal_align.filters.psd_cutoff`) and a 51-tap FIR has a transition
  band of about 5 Hz anyway.  Both numbers are in ``details``.
* FIR length ``S = 51`` (0.30 s of group delay at 83 Hz).  The paper gives none.
* ``t_f``: ``zero_crossing="force"`` (default) takes the zero of the fitted curve,
  ``"phase"`` the phase zero of eq. (14) literally; they differ by the fitted bias
  ``p1`` and the literal reading is biased by several degrees on tan-shaped data
  over an asymmetric range (see :mod:`normal_align.model`).
* A back-and-forth record (``command.back_and_forth``) is cut at the turnaround
  and only its first leg is used: the paper's rotations go one way.
* ``zero_crossing_std`` in :class:`~normal_align.result.FitQuality` is the
  covariance-based std of ``t_f`` times the angular rate at ``t_f``, inflated by
  ``sqrt(fs / (2 cutoff))`` because the low-pass correlates neighbouring residuals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from normal_align.calibration import LoadModel
from normal_align.compensation import FCRF_THRESHOLD, fcrf_scale
from normal_align.filters import (
    KALMAN_Q,
    KALMAN_R,
    fir_lowpass,
    kalman_filter,
    kalman_steady_state_gain,
    psd_cutoff,
    resample_uniform,
    zero_phase_lowpass,
)
from normal_align.model import ETA_BOUNDS, ModelFit, fit_sine, sine_model
from normal_align.result import FitQuality, RotationEstimate
from usacq.geometry import PoseTrajectory, as_transform
from usacq.io.alignment_log import RotationRecord

__all__ = [
    "PaperConfig",
    "RotationSignals",
    "estimate_rotation_paper",
    "lateral_index",
    "preprocess_rotation",
    "rotation_angles",
]

_AXIS_INDEX = {"x": 0, "y": 1}
# Lateral force component marking the zero crossing: F_y for a rotation about x_tcp,
# F_x for a rotation about y_tcp.
_LATERAL_INDEX = {"x": 1, "y": 0}


@dataclass(frozen=True)
class PaperConfig:
    """Constants of the paper's chain (paper values where it gives them).

    Attributes
    ----------
    kalman_q, kalman_r : float, N^2
        Process and measurement noise of the Kalman filter (1e-4, 1e-6).
    energy_fraction : float
        Cumulative-PSD fraction that sets the cut-off (0.86).
    psd_method : {"periodogram", "welch"}
    psd_detrend : {"constant", "linear"}
    cutoff_hz : float or None, Hz
        Fixed cut-off; None to use the PSD rule.
    cutoff_bounds_hz : (float, float), Hz
        Clamp on the PSD-chosen cut-off.
    numtaps : int
        FIR length ``S`` (odd).
    fir_window : str
    lowpass : {"fir", "zero_phase"}
        ``"fir"``: causal FIR plus the eq. (18) shift (the paper);
        ``"zero_phase"``: Butterworth forward-backward with the same cut-off.
    zero_phase_order : int
    fcrf_threshold : float
        ``T1`` of eq. (20) (the paper gives none; 1.2).
    eta_bounds : (float, float), rad
        ``(eta_min, eta_max)`` of eq. (13).
    p3_bounds : (float, float)
        Bounds on ``p3`` relative to ``omega / (2 pi)``.
    zero_crossing : {"force", "phase"}
        Which ``t_f`` to take (see module notes).
    min_r_squared : float
        Below this the verdict is ``"repeat"``.
    fs : float or None, Hz
        Uniform resampling rate; the nominal rate of the wrench stream when None.
    """

    kalman_q: float = KALMAN_Q
    kalman_r: float = KALMAN_R
    energy_fraction: float = 0.86
    psd_method: Literal["periodogram", "welch"] = "periodogram"
    psd_detrend: Literal["constant", "linear"] = "constant"
    cutoff_hz: float | None = None
    cutoff_bounds_hz: tuple[float, float] = (1.0, 10.0)
    numtaps: int = 51
    fir_window: str = "hamming"
    lowpass: Literal["fir", "zero_phase"] = "fir"
    zero_phase_order: int = 4
    fcrf_threshold: float = FCRF_THRESHOLD
    eta_bounds: tuple[float, float] = ETA_BOUNDS
    p3_bounds: tuple[float, float] = (0.5, 2.0)
    zero_crossing: Literal["force", "phase"] = "force"
    min_r_squared: float = 0.9
    fs: float | None = None

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.cutoff_bounds_hz)
        if not (0 < lo <= hi):
            raise ValueError(
                f"cutoff_bounds_hz: expected 0 < low <= high, got {self.cutoff_bounds_hz}"
            )
        if self.lowpass not in ("fir", "zero_phase"):
            raise ValueError(f"lowpass: expected 'fir' or 'zero_phase', got {self.lowpass!r}")
        if self.zero_crossing not in ("force", "phase"):
            raise ValueError(
                f"zero_crossing: expected 'force' or 'phase', got {self.zero_crossing!r}"
            )
        if not (0 < self.energy_fraction <= 1):
            raise ValueError(f"energy_fraction: expected in (0, 1], got {self.energy_fraction}")
        if self.cutoff_hz is not None and not self.cutoff_hz > 0:
            raise ValueError(f"cutoff_hz: expected > 0 Hz or None, got {self.cutoff_hz}")
        if not (0 <= self.min_r_squared <= 1):
            raise ValueError(f"min_r_squared: expected in [0, 1], got {self.min_r_squared}")

    def as_dict(self) -> dict[str, object]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class RotationSignals:
    """A contact rotation after the Fig. 6 pre-processing (up to FCRF).

    Attributes
    ----------
    kind : {"out_of_plane", "in_plane"}
    axis : {"x", "y"}
        TCP rotation axis.
    lateral : int
        Index of the lateral force component (1 = F_y for axis x, 0 = F_x for axis y).
    times : (n,) float, s, robot clock
        Sample times after the group-delay correction.
    forces_tcp : (n, 3) float, N
        Reaction force in {tcp} after eq. (19).
    fcrf : (n, 3) float, N
        After eq. (20).
    fcrf_scaled : (n,) bool
        Samples eq. (20) rescaled.
    tcp2base : (n, 4, 4) float
        Pose at each sample time.
    angles : (n,) float, rad
        Rotation angle about ``axis`` relative to the first pose of the record.
    trajectory : PoseTrajectory
        The recorded poses used (the first leg of a back-and-forth record).
    fs : float, Hz
    cutoff_hz : float, Hz
        Cut-off used.
    cutoff_psd_hz : float, Hz
        What the PSD rule gave (NaN when ``cutoff_hz`` was fixed).
    delay : float, s
        Group delay removed (eq. 18).
    numtaps : int
    """

    kind: str
    axis: str
    lateral: int
    times: NDArray[np.float64]
    forces_tcp: NDArray[np.float64]
    fcrf: NDArray[np.float64]
    fcrf_scaled: NDArray[np.bool_]
    tcp2base: NDArray[np.float64]
    angles: NDArray[np.float64]
    trajectory: PoseTrajectory
    fs: float
    cutoff_hz: float
    cutoff_psd_hz: float
    delay: float
    numtaps: int

    @property
    def lateral_force(self) -> NDArray[np.float64]:
        """(n,) the lateral FCRF component, N."""
        return self.fcrf[:, self.lateral]


def lateral_index(axis: str) -> int:
    """Lateral force component of a rotation about ``axis``: 1 (F_y) for x, 0 (F_x) for y."""
    if axis not in _LATERAL_INDEX:
        raise ValueError(f"axis: expected 'x' or 'y', got {axis!r}")
    return _LATERAL_INDEX[axis]


def rotation_angles(tcp2base: ArrayLike, first_pose: ArrayLike, axis: str) -> NDArray[np.float64]:
    """Rotation angle about the TCP ``axis`` of each pose relative to ``first_pose``, rad.

    The rotation vector of ``R_0^T R_i`` projected on the axis (exact for a pure
    rotation about that axis).

    Parameters
    ----------
    tcp2base : (n, 4, 4) float
    first_pose : (4, 4) float
    axis : {"x", "y"}
    """
    if axis not in _AXIS_INDEX:
        raise ValueError(f"axis: expected 'x' or 'y', got {axis!r}")
    poses = np.asarray(tcp2base, dtype=np.float64)
    r0 = as_transform(first_pose, "first_pose")[:3, :3]
    rel = np.einsum("ji,njk->nik", r0, poses[:, :3, :3])
    return np.asarray(Rotation.from_matrix(rel).as_rotvec()[:, _AXIS_INDEX[axis]])


def _check_record(record: RotationRecord) -> tuple[str, str]:
    if not isinstance(record, RotationRecord):
        raise ValueError(f"record: expected RotationRecord, got {type(record).__name__}")
    kind, axis = record.command.kind, record.command.axis
    if kind not in ("out_of_plane", "in_plane"):
        raise ValueError(f"record: expected an 'out_of_plane' or 'in_plane' rotation, got {kind!r}")
    if axis not in _AXIS_INDEX:
        raise ValueError(f"record: rotation axis must be 'x' or 'y', got {axis!r}")
    return kind, axis


def _first_leg(
    record: RotationRecord, axis: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pose times and poses, cut at the turnaround of a back-and-forth record."""
    t, poses = record.pose_time, record.tcp2base
    if record.command.back_and_forth:
        ang = rotation_angles(poses, poses[0], axis)
        turn = int(np.argmax(np.abs(ang)))
        if turn >= 1:
            t, poses = t[: turn + 1], poses[: turn + 1]
    return t, poses


def preprocess_rotation(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: ArrayLike,
    sensor_clock_offset: float = 0.0,
    config: PaperConfig | None = None,
) -> RotationSignals:
    """Run the Fig. 6 chain up to the FCRF (eq. 20) on one contact rotation.

    Parameters
    ----------
    record : RotationRecord
        ``out_of_plane`` (about ``x_tcp``) or ``in_plane`` (about ``y_tcp``).
    load : LoadModel
        From :mod:`normal_align.calibration`.
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + sensor_clock_offset``.
    config : PaperConfig, optional

    Returns
    -------
    RotationSignals
    """
    cfg = config or PaperConfig()
    kind, axis = _check_record(record)
    if not isinstance(load, LoadModel):
        raise ValueError(f"load: expected LoadModel, got {type(load).__name__}")
    s2t = as_transform(sensor2tcp, "sensor2tcp")
    if not math.isfinite(sensor_clock_offset):
        raise ValueError(f"sensor_clock_offset: expected a finite value, got {sensor_clock_offset}")
    lat = _LATERAL_INDEX[axis]

    pose_t, poses = _first_leg(record, axis)
    traj = PoseTrajectory(pose_t, poses, name=f"{kind} poses")
    t_robot = record.wrench_time + sensor_clock_offset
    keep = (t_robot >= pose_t[0]) & (t_robot <= pose_t[-1])
    need = cfg.numtaps + 8
    if np.count_nonzero(keep) < need:
        raise ValueError(
            f"record: only {int(np.count_nonzero(keep))} force samples overlap the pose stream "
            f"[{pose_t[0]:.3f}, {pose_t[-1]:.3f}] s, need at least {need} "
            f"(check sensor_clock_offset = {sensor_clock_offset} s)"
        )
    uni = resample_uniform(t_robot[keep], record.forces[keep], cfg.fs)

    # Kalman filter, A = H = I (Sec. IV-C).
    f_kf = kalman_filter(uni.values, q=cfg.kalman_q, r=cfg.kalman_r)

    # Cut-off from the cumulative PSD of the lateral force (Fig. 8c).
    if cfg.cutoff_hz is None:
        lateral_raw = (f_kf @ s2t[:3, :3].T)[:, lat]
        c_psd = psd_cutoff(
            lateral_raw,
            uni.fs,
            cfg.energy_fraction,
            method=cfg.psd_method,
            detrend=cfg.psd_detrend,
        )
        lo, hi = cfg.cutoff_bounds_hz
        cutoff = float(np.clip(c_psd, lo, hi))
    else:
        c_psd = float("nan")
        cutoff = float(cfg.cutoff_hz)
    cutoff = min(cutoff, 0.45 * uni.fs)

    # Low-pass; FIR with the eq. (18) group-delay correction.
    if cfg.lowpass == "fir":
        filt = fir_lowpass(uni.times, f_kf, cutoff, cfg.numtaps, fs=uni.fs, window=cfg.fir_window)
    else:
        filt = zero_phase_lowpass(uni.times, f_kf, cutoff, cfg.zero_phase_order, fs=uni.fs)
    times = filt.times
    at = traj.interpolate(times, extrapolate=True)

    # eq. (19), then eq. (20).
    f_tcp = load.compensate(filt.values, at, s2t)
    scale = fcrf_scale(f_tcp, cfg.fcrf_threshold)
    f_hat = f_tcp * scale[:, None]
    return RotationSignals(
        kind=kind,
        axis=axis,
        lateral=lat,
        times=times,
        forces_tcp=f_tcp,
        fcrf=f_hat,
        fcrf_scaled=scale != 1.0,
        tcp2base=at,
        angles=rotation_angles(at, record.tcp2base[0], axis),
        trajectory=traj,
        fs=uni.fs,
        cutoff_hz=cutoff,
        cutoff_psd_hz=float(c_psd),
        delay=filt.delay,
        numtaps=int(filt.numtaps or 0),
    )


def _angular_rate(sig: RotationSignals, t: float) -> float:
    rate = np.gradient(sig.angles, sig.times)
    return float(abs(np.interp(t, sig.times, rate)))


def estimate_rotation_paper(
    record: RotationRecord,
    load: LoadModel,
    sensor2tcp: ArrayLike,
    sensor_clock_offset: float = 0.0,
    config: PaperConfig | None = None,
) -> RotationEstimate:
    """The paper's normal estimate from one contact rotation (Fig. 6, eqs. 12-20).

    Parameters
    ----------
    record : RotationRecord
        ``out_of_plane`` (about ``x_tcp``, estimates ``N_o`` from ``tcp F_y``) or
        ``in_plane`` (about ``y_tcp``, estimates ``N_i`` from ``tcp F_x``).
    load : LoadModel
        Probe weight and sensor offset (eq. 16).
    sensor2tcp : (4, 4) float
    sensor_clock_offset : float, s
        ``robot_time = sensor_time + sensor_clock_offset``.
    config : PaperConfig, optional

    Returns
    -------
    RotationEstimate
        ``method="paper"``; ``tcp2base = R(t_f)`` (eq. 14) by Slerp of the recorded
        poses.  The verdict is ``"repeat"`` when the fit did not converge, ``R^2`` is
        below ``config.min_r_squared``, or ``t_f`` is undefined or outside the span of
        the samples fitted (the pose is then clamped to that span).
    """
    cfg = config or PaperConfig()
    sig = preprocess_rotation(record, load, sensor2tcp, sensor_clock_offset, cfg)
    fit: ModelFit = fit_sine(
        sig.times,
        sig.lateral_force,
        record.command.angular_velocity,
        eta_bounds=cfg.eta_bounds,
        origin=float(sig.times[0]),
        p3_bounds=cfg.p3_bounds,
    )
    if cfg.zero_crossing == "force":
        t_f, t_std = fit.force_zero, fit.force_zero_std
    else:
        t_f, t_std = fit.zero_crossing, fit.zero_crossing_std

    reasons: list[str] = []
    if not fit.converged:
        reasons.append(f"sine fit did not converge ({fit.message})")
    if not (fit.r_squared >= cfg.min_r_squared):
        reasons.append(f"sine fit R^2 = {fit.r_squared:.3f} below {cfg.min_r_squared}")
    t_lo, t_hi = float(sig.times[0]), float(sig.times[-1])
    if not math.isfinite(t_f):
        reasons.append("the fitted force does not cross zero on the model's monotonic branch")
        model = sine_model(fit.params, sig.times, fit.origin)
        t_use = float(sig.times[int(np.argmin(np.abs(model)))])
    elif not (t_lo <= t_f <= t_hi):
        reasons.append(f"t_f = {t_f:.3f} s outside the fitted span [{t_lo:.3f}, {t_hi:.3f}] s")
        t_use = float(np.clip(t_f, t_lo, t_hi))
    else:
        t_use = float(t_f)

    pose = sig.trajectory.interpolate([t_use], extrapolate=True)[0]  # eq. (14), Slerp
    angle = float(rotation_angles(pose[None], record.tcp2base[0], sig.axis)[0])
    inflate = math.sqrt(max(1.0, sig.fs / (2.0 * sig.cutoff_hz)))
    angle_std = t_std * _angular_rate(sig, t_use) * inflate
    quality = FitQuality(
        residual_rms=fit.residual_rms,
        r_squared=fit.r_squared,
        zero_crossing_std=float(angle_std) if math.isfinite(angle_std) else float("nan"),
        samples_used=fit.n_samples,
        verdict="repeat" if reasons else "ok",
        reasons=tuple(reasons),
    )
    details: dict[str, object] = {
        "fit": fit.as_dict(),
        "p1_N": fit.params[0],
        "p2_N": fit.params[1],
        "p3_Hz": fit.params[2],
        "p4_rad": fit.params[3],
        "zero_crossing": cfg.zero_crossing,
        "t_phase_zero_s": fit.zero_crossing,
        "t_force_zero_s": fit.force_zero,
        "t_f_s": float(t_f),
        "fs_Hz": sig.fs,
        "cutoff_Hz": sig.cutoff_hz,
        "cutoff_psd_Hz": sig.cutoff_psd_hz,
        "numtaps": sig.numtaps,
        "group_delay_s": sig.delay,
        "lowpass": cfg.lowpass,
        "kalman_gain": kalman_steady_state_gain(cfg.kalman_q, cfg.kalman_r),
        "fcrf_threshold": cfg.fcrf_threshold,
        "fcrf_scaled_fraction": float(np.mean(sig.fcrf_scaled)),
        "mean_axial_force_N": float(np.mean(sig.forces_tcp[:, 2])),
        "lateral_component": "F_y" if sig.lateral == 1 else "F_x",
        "std_inflation": inflate,
    }
    return RotationEstimate(
        kind=sig.kind,
        method="paper",
        tcp2base=pose,
        t_f=t_use,
        angle=angle,
        quality=quality,
        details=details,
    )
