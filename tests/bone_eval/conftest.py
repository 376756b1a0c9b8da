"""Fixtures for bone_eval: synthetic frames and small simulated sweeps.

``write_sim_sweep`` records a sweep the way ``usacq.acquisition.Session`` does (a PLUS
sequence with ``ProbeToReference`` / ``ImageToProbe`` per frame and the ``.gt.npz``
sidecar with the same keys and packing), but renders the frames directly with
``UltrasoundSimulator`` at the bone-facing point of the forearm, tilted out of plane:
a few seconds instead of a full aligned session.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

SAMPLE_TILTS = (0, 15)
SAMPLE_FRAMES = 6


@functools.lru_cache(maxsize=2)
def simulator(width: int = 512, height: int = 256, seed: int = 1) -> Any:
    from usacq.sim.bmode import BModeConfig, UltrasoundSimulator
    from usacq.sim.scenes import load_scene

    scene = load_scene("forearm")
    return UltrasoundSimulator(scene, "linear", BModeConfig(height=height, width=width), seed=seed)


def bone_pose(tilt_deg: float, indentation: float = 0.0025) -> np.ndarray:
    from usacq.sim.bmode import bone_facing_point, contact_pose

    scene = simulator().scene
    return contact_pose(
        scene,
        indentation,
        out_of_plane=math.radians(tilt_deg),
        point=bone_facing_point(scene),
    )


def write_sim_sweep(
    path: str | os.PathLike[str],
    tilt_deg: float,
    frames: int,
    *,
    step: float = 2e-4,
    axis: int = 1,
    frame_rate: float = 30.0,
    tilt_field: bool = False,
    gt: bool = True,
    orientation: str = "MF",
) -> Path:
    """Record ``frames`` simulated frames stepping ``step`` m along a TCP axis (1: ``y_tcp``).

    ``orientation``: the PLUS ``UltrasoundImageOrientation`` the frames (and their ground
    truth) are stored in, flipped from the simulator's ``MF``.
    """
    flip_rows, flip_cols = orientation[1] == "N", orientation[0] == "U"

    def stored(a: np.ndarray) -> np.ndarray:
        a = a[::-1] if flip_rows else a
        return np.ascontiguousarray(a[:, ::-1] if flip_cols else a)

    def stored_rows(r: np.ndarray, h: int) -> np.ndarray:
        r = (h - 1) - r if flip_rows else r
        return np.ascontiguousarray(r[::-1] if flip_cols else r)

    from usacq.io.sequence import SequenceHeader, TrackedFrame, write_sequence

    sim = simulator()
    pose0 = bone_pose(tilt_deg)
    tracked = []
    truth: dict[str, list[Any]] = {
        k: [] for k in ("bone_mask", "full_bone_mask", "bone_rows", "g_left", "g_right", "t")
    }
    spacing = (1e-4, 1e-4)
    for i in range(frames):
        pose = pose0.copy()
        pose[:3, 3] += (i - frames // 2) * step * pose0[:3, axis]
        t = 10.0 + i / frame_rate
        fr = sim.frame(pose, t)
        spacing = fr.pixel_spacing
        fields: dict[str, Any] = {"ForceSetpoint": [5.0]}
        if tilt_field:
            fields["TiltSetpoint"] = [math.radians(tilt_deg)]
        tracked.append(
            TrackedFrame(
                image=stored(fr.image),
                timestamp=t,
                frame_number=i,
                transforms={"ProbeToReference": pose, "ImageToProbe": fr.image2tcp},
                fields=fields,
            )
        )
        truth["bone_mask"].append(stored(fr.bone_mask))
        truth["full_bone_mask"].append(stored(fr.full_bone_mask))
        truth["bone_rows"].append(stored_rows(fr.bone_rows, fr.image.shape[0]))
        g_l = -1 if fr.g_left is None else fr.g_left
        g_r = -1 if fr.g_right is None else fr.g_right
        if flip_cols and g_l >= 0:
            g_l, g_r = fr.image.shape[1] - 1 - g_r, fr.image.shape[1] - 1 - g_l
        truth["g_left"].append(g_l)
        truth["g_right"].append(g_r)
        truth["t"].append(t)
    out = Path(path)
    header = SequenceHeader(image_orientation=orientation, element_spacing=spacing)
    write_sequence(out, tracked, header, overwrite=True)
    if gt:
        masks = np.stack(truth["bone_mask"])
        np.savez_compressed(
            out.with_name(out.name.replace(".igs.mha", "") + ".gt.npz"),
            bone_mask=np.packbits(masks, axis=-1),
            full_bone_mask=np.packbits(np.stack(truth["full_bone_mask"]), axis=-1),
            shape=np.array(masks.shape),
            bone_rows=np.stack(truth["bone_rows"]),
            g_left=np.array(truth["g_left"]),
            g_right=np.array(truth["g_right"]),
            timestamp=np.array(truth["t"]),
        )
    return out


@pytest.fixture(name="write_sim_sweep")
def _write_sim_sweep() -> Any:
    """:func:`write_sim_sweep` for tests that need their own sweep."""
    return write_sim_sweep


@pytest.fixture(scope="session")
def sample_sweeps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two tiny simulated sweeps, ``forearm_tilt00`` and ``forearm_tilt15``."""
    folder = tmp_path_factory.mktemp("bone_sweeps")
    return [
        write_sim_sweep(folder / f"forearm_tilt{t:02d}.igs.mha", t, SAMPLE_FRAMES)
        for t in SAMPLE_TILTS
    ]


@pytest.fixture(scope="session")
def sim_frame() -> Any:
    """One simulated frame over the crest of the radius at normal incidence."""
    return simulator().frame(bone_pose(0.0), 0.0)
