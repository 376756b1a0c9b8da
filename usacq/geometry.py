"""Frames, poses and their validation.

Every rigid transform in usacq is a 4x4 homogeneous ``float64`` matrix named
``A2B``: it maps coordinates expressed in frame ``A`` into frame ``B``
(``p_B = A2B @ p_A``).  Composition reads left to right in the names:
``tcp2base = flange2base @ tcp2flange``.

Frames used throughout (see ``docs/frames.md``):

``base``    robot base, z up.
``flange``  robot flange (end of joint 7).
``sensor``  F/T sensor measurement frame, mounted on the flange.
``tcp``     probe tool centre point: centre of the probe face, z along the probe
            axis pointing *into* the tissue, x along the probe's long axis (the
            transducer array), y across it (elevation).
``image``   ultrasound image frame (pixels scaled to metres).

All lengths are metres and all angles radians inside the library; convert at the
edges (command line, file formats that specify mm).

Uses only numpy and scipy: nothing in usacq is imported here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "SENSOR2TCP_ROTATION_PAPER",
    "PoseTrajectory",
    "angle_between",
    "as_pixel_spacing",
    "as_rotation_matrix",
    "as_transform",
    "as_transforms",
    "as_unit_vector",
    "as_vector3",
    "invert_transform",
    "make_transform",
    "rotate_about_point",
    "transform_from_mm",
    "transform_points",
    "transform_to_mm",
    "transform_wrench",
]

#: Rotation ``sensor -> tcp`` of the paper's mounting (Jiang et al. 2021, below eq. 16):
#: ``tcp_s R = [0 1 0; -1 0 0; 0 0 1]``, so ``F_tcp = R @ F_sensor``.
SENSOR2TCP_ROTATION_PAPER: NDArray[np.float64] = np.array(
    [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
)
SENSOR2TCP_ROTATION_PAPER.setflags(write=False)

_ORTHO_TOL = 1e-6

#: Millimetres per metre: files and wires speak mm (PLUS, OpenIGTLink), we speak m.
MM_PER_M = 1000.0


def as_pixel_spacing(value: object, name: str = "spacing") -> tuple[float, float]:
    """The pixel size of a 2-D image, ``(dx, dy)`` along columns and rows, m: the one check
    (two finite numbers > 0) of every reader and writer of frames.

    Raises
    ------
    ValueError
        Naming ``name`` and the value.
    """
    try:
        values = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (dx, dy) in m, got {value!r}") from None
    if values.shape != (2,) or not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"{name}: expected (dx, dy) > 0 in m, got {value!r}")
    return float(values[0]), float(values[1])


def transform_to_mm(transform: ArrayLike) -> NDArray[np.float64]:
    """A copy of a (..., 4, 4) transform with its translation in mm (from m)."""
    out = np.array(transform, dtype=np.float64)
    out[..., :3, 3] *= MM_PER_M
    return out


def transform_from_mm(transform: ArrayLike) -> NDArray[np.float64]:
    """A copy of a (..., 4, 4) transform with its translation in m (from mm)."""
    out = np.array(transform, dtype=np.float64)
    out[..., :3, 3] /= MM_PER_M
    return out


def _as_float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers, got {type(value).__name__}") from exc
    return arr


def _check_finite(arr: NDArray[np.float64], name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name}: {bad} non-finite value(s) (NaN or inf)")


def as_vector3(value: ArrayLike, name: str = "vector") -> NDArray[np.float64]:
    """Validate a 3-vector.

    Parameters
    ----------
    value : (3,) array_like
    name : str
        Used in the error message.

    Returns
    -------
    (3,) float64 ndarray, a copy.
    """
    arr = _as_float_array(value, name)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {arr.shape}")
    _check_finite(arr, name)
    return arr.copy()


def as_unit_vector(value: ArrayLike, name: str = "direction") -> NDArray[np.float64]:
    """Validate a direction and normalise it.

    Raises
    ------
    ValueError
        If the vector is not a finite (3,) vector or has (near) zero length.
    """
    arr = as_vector3(value, name)
    norm = float(np.linalg.norm(arr))
    if norm < 1e-12:
        raise ValueError(f"{name}: zero-length vector cannot be a direction")
    return arr / norm


def as_rotation_matrix(value: ArrayLike, name: str = "rotation") -> NDArray[np.float64]:
    """Validate a proper rotation matrix (orthonormal, det = +1).

    Parameters
    ----------
    value : (3, 3) array_like
    """
    arr = _as_float_array(value, name)
    if arr.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {arr.shape}")
    _check_finite(arr, name)
    err = float(np.max(np.abs(arr.T @ arr - np.eye(3))))
    if err > _ORTHO_TOL:
        raise ValueError(f"{name}: not orthonormal (max |R^T R - I| = {err:.2e})")
    if np.linalg.det(arr) < 0:
        raise ValueError(f"{name}: determinant is negative (a reflection, not a rotation)")
    return arr.copy()


def _check_transform_stack(arr: NDArray[np.float64], name: str) -> None:
    _check_finite(arr, name)
    bottom = arr[..., 3, :]
    if not np.allclose(bottom, [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
    rot = arr[..., :3, :3]
    gram = np.einsum("...ji,...jk->...ik", rot, rot)
    err = np.max(np.abs(gram - np.eye(3)), axis=(-2, -1))
    if np.any(err > _ORTHO_TOL):
        idx = int(np.argmax(err)) if err.ndim else 0
        where = f" (first at index {idx})" if err.ndim else ""
        raise ValueError(
            f"{name}: rotation part not orthonormal, max |R^T R - I| = {float(np.max(err)):.2e}"
            f"{where}"
        )
    if np.any(np.linalg.det(rot) < 0):
        raise ValueError(f"{name}: rotation part has negative determinant (reflection)")


def as_transform(value: ArrayLike, name: str = "transform") -> NDArray[np.float64]:
    """Validate one homogeneous transform.

    Parameters
    ----------
    value : (4, 4) array_like
        Rigid transform ``A2B``.

    Returns
    -------
    (4, 4) float64 ndarray, a copy.
    """
    arr = _as_float_array(value, name)
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {arr.shape}")
    _check_transform_stack(arr, name)
    return arr.copy()


def as_transforms(value: ArrayLike, name: str = "transforms") -> NDArray[np.float64]:
    """Validate a stack of homogeneous transforms.

    Parameters
    ----------
    value : (n, 4, 4) array_like

    Returns
    -------
    (n, 4, 4) float64 ndarray, a copy.
    """
    arr = _as_float_array(value, name)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected shape (n, 4, 4), got {arr.shape}")
    _check_transform_stack(arr, name)
    return arr.copy()


def make_transform(
    rotation: ArrayLike | Rotation | None = None, translation: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Build a 4x4 transform from a rotation and a translation.

    Parameters
    ----------
    rotation : (3, 3) array_like or scipy Rotation, optional
        Identity when omitted.
    translation : (3,) array_like, optional, m
        Zero when omitted.
    """
    out = np.eye(4)
    if rotation is not None:
        if isinstance(rotation, Rotation):
            out[:3, :3] = rotation.as_matrix()
        else:
            out[:3, :3] = as_rotation_matrix(rotation)
    if translation is not None:
        out[:3, 3] = as_vector3(translation, "translation")
    return out


def invert_transform(a2b: ArrayLike) -> NDArray[np.float64]:
    """Return ``b2a`` for a rigid ``a2b``; works on (4, 4) and (n, 4, 4)."""
    t = np.asarray(a2b, dtype=np.float64)
    out = np.zeros_like(t)
    rot_t = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(a2b: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Map points from frame A to frame B.

    Parameters
    ----------
    a2b : (4, 4) array_like
    points : (n, 3) or (3,) array_like, m
    """
    t = np.asarray(a2b, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


def transform_wrench(a2b: ArrayLike, wrench: ArrayLike) -> NDArray[np.float64]:
    """Express a wrench measured in frame A about A's origin in frame B about B's origin.

    ``f_B = R f_A`` and ``tau_B = R tau_A + p x (R f_A)`` where ``R, p`` are the
    rotation and translation of ``a2b``.

    Parameters
    ----------
    a2b : (4, 4) array_like
    wrench : (6,) or (n, 6) array_like
        ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N m.

    Returns
    -------
    ndarray of the same shape as ``wrench``.
    """
    t = np.asarray(a2b, dtype=np.float64)
    w = np.asarray(wrench, dtype=np.float64)
    rot, p = t[:3, :3], t[:3, 3]
    f = w[..., :3] @ rot.T
    tau = w[..., 3:] @ rot.T + np.cross(p, f)
    return np.concatenate([f, tau], axis=-1)


def angle_between(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64] | float:
    """Angle between directions, radians, numerically stable near 0 and pi.

    Parameters
    ----------
    a, b : (..., 3) array_like
        Need not be unit length; broadcast against each other.
    """
    va = np.asarray(a, dtype=np.float64)
    vb = np.asarray(b, dtype=np.float64)
    cross = np.linalg.norm(np.cross(va, vb), axis=-1)
    dot = np.sum(va * vb, axis=-1)
    ang = np.arctan2(cross, dot)
    return float(ang) if np.ndim(ang) == 0 else ang


def rotate_about_point(
    a2b: ArrayLike, rotation: Rotation, point_b: ArrayLike
) -> NDArray[np.float64]:
    """Rotate a pose about a point, both expressed in frame B.

    Parameters
    ----------
    a2b : (4, 4) array_like
        Pose of frame A in frame B.
    rotation : scipy Rotation
        Rotation expressed in frame B.
    point_b : (3,) array_like, m
        Fixed point of the rotation in frame B.
    """
    t = as_transform(a2b, "a2b")
    c = as_vector3(point_b, "point_b")
    rot = rotation.as_matrix()
    out = np.eye(4)
    out[:3, :3] = rot @ t[:3, :3]
    out[:3, 3] = rot @ (t[:3, 3] - c) + c
    return out


class PoseTrajectory:
    """Time-stamped poses with interpolation (Slerp for rotation, linear for position).

    Parameters
    ----------
    times : (n,) array_like, s
        Strictly increasing timestamps, n >= 2.
    a2b : (n, 4, 4) array_like
        Pose at each timestamp.
    name : str
        Used in error messages.
    """

    def __init__(self, times: ArrayLike, a2b: ArrayLike, name: str = "poses") -> None:
        t = _as_float_array(times, f"{name}.times")
        if t.ndim != 1:
            raise ValueError(f"{name}.times: expected shape (n,), got {t.shape}")
        _check_finite(t, f"{name}.times")
        poses = as_transforms(a2b, f"{name}.transforms")
        if poses.shape[0] != t.shape[0]:
            raise ValueError(f"{name}: {t.shape[0]} timestamps but {poses.shape[0]} transforms")
        if t.shape[0] < 2:
            raise ValueError(f"{name}: need at least 2 poses to interpolate, got {t.shape[0]}")
        steps = np.diff(t)
        if np.any(steps <= 0):
            i = int(np.argmax(steps <= 0))
            raise ValueError(
                f"{name}.times: not strictly increasing at index {i + 1} "
                f"({t[i]:.6f} -> {t[i + 1]:.6f})"
            )
        self._times = t
        self._poses = poses
        self._slerp = Slerp(t, Rotation.from_matrix(poses[:, :3, :3]))

    @property
    def times(self) -> NDArray[np.float64]:
        """(n,) s, read-only view."""
        v = self._times.view()
        v.setflags(write=False)
        return v

    @property
    def transforms(self) -> NDArray[np.float64]:
        """(n, 4, 4), read-only view."""
        v = self._poses.view()
        v.setflags(write=False)
        return v

    def __len__(self) -> int:
        return int(self._times.shape[0])

    def interpolate(self, t: ArrayLike, extrapolate: bool = False) -> NDArray[np.float64]:
        """Poses at arbitrary times.

        Parameters
        ----------
        t : (m,) array_like, s
        extrapolate : bool
            When False (default) times outside ``[times[0], times[-1]]`` raise;
            when True they are clamped to the nearest end pose.

        Returns
        -------
        (m, 4, 4) float64 ndarray.
        """
        q = np.atleast_1d(np.asarray(t, dtype=np.float64))
        lo, hi = self._times[0], self._times[-1]
        if extrapolate:
            q = np.clip(q, lo, hi)
        elif np.any((q < lo) | (q > hi)):
            raise ValueError(
                f"interpolation times outside [{lo:.6f}, {hi:.6f}] s "
                f"(got {float(q.min()):.6f} .. {float(q.max()):.6f})"
            )
        out = np.zeros((q.shape[0], 4, 4))
        out[:, :3, :3] = self._slerp(q).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(q, self._times, self._poses[:, k, 3])
        out[:, 3, 3] = 1.0
        return out
