"""Synthetic tracked sweeps of known phantoms, for the compounding and registration tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from usacq.io.sequence import SequenceHeader, TrackedFrame, TrackedSequence

SPACING = (1e-4, 1e-4)  # m per column, per row
IMAGE2PROBE = np.array([[1.0, 0, 0, -3.2e-3], [0, 0, -1.0, 0], [0, 1.0, 0, 0.5e-3], [0, 0, 0, 1.0]])


def probe_poses(n: int, step: float = 1e-4, tilt_deg: float = 7.0) -> NDArray[np.float64]:
    """(n, 4, 4) ProbeToReference: a sweep along y, the probe tilted about x and y."""
    out = np.tile(np.eye(4), (n, 1, 1))
    r = Rotation.from_euler("xyz", [180.0 + tilt_deg, 0.6 * tilt_deg, 3.0], degrees=True)
    for i in range(n):
        out[i, :3, :3] = r.as_matrix()
        out[i, :3, 3] = [0.40, 0.02 + i * step, 0.12]
    return out


def image2reference(probe2ref: NDArray[np.float64]) -> NDArray[np.float64]:
    return probe2ref @ IMAGE2PROBE


def pixel_points(m: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.float64]:
    """(H, W, 3) reference position of each pixel of a frame at image2reference ``m``."""
    h, w = shape
    rr, cc = np.mgrid[0:h, 0:w]
    local = np.stack([cc * SPACING[0], rr * SPACING[1], 0 * rr, 1 + 0 * rr], axis=-1)
    return (local @ m.T)[..., :3]


def sweep(
    phantom: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    n: int = 40,
    shape: tuple[int, int] = (48, 64),
    step: float = 1e-4,
    dtype: type = np.uint8,
) -> TrackedSequence:
    """Frames whose pixels are ``phantom(points (H, W, 3))`` at their reference position."""
    poses = probe_poses(n, step)
    frames = []
    images = []
    for i in range(n):
        img = np.asarray(phantom(pixel_points(image2reference(poses[i]), shape))).astype(dtype)
        images.append(img)
    stack = np.stack(images)
    for i in range(n):
        frames.append(
            TrackedFrame(
                stack[i],
                timestamp=0.05 * i,
                frame_number=i,
                transforms={"ProbeToReference": poses[i], "ImageToProbe": IMAGE2PROBE},
            )
        )
    header = SequenceHeader(element_spacing=SPACING)
    return TrackedSequence(header, stack, tuple(frames))


def sphere(centre: NDArray[np.float64], radius: float) -> Callable[..., NDArray[np.float64]]:
    def f(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where(np.linalg.norm(p - centre, axis=-1) <= radius, 250.0, 20.0)

    return f


def point_grid(
    points: NDArray[np.float64], r: float = 1.5e-4
) -> Callable[..., NDArray[np.float64]]:
    def f(p: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.zeros(p.shape[:-1])
        for q in points:
            out = np.maximum(out, np.where(np.linalg.norm(p - q, axis=-1) <= r, 255.0, 0.0))
        return out

    return f


def plane(
    point: NDArray[np.float64], normal: NDArray[np.float64]
) -> Callable[..., NDArray[np.float64]]:
    """Bright (200) below the plane, 40 above: a bone-like step at the surface."""
    nn = normal / np.linalg.norm(normal)

    def f(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where((p - point) @ nn < 0.0, 200.0, 40.0)

    return f


def sweep_centre(
    n: int = 40, shape: tuple[int, int] = (48, 64), step: float = 1e-4
) -> NDArray[np.float64]:
    """Reference position of the middle pixel of the middle frame."""
    poses = probe_poses(n, step)
    return pixel_points(image2reference(poses[n // 2]), shape)[shape[0] // 2, shape[1] // 2]
