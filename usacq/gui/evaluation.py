"""Results of the last sweep for the page: its compounded volume's slices and lambda_c.

Both work on the recorded file, as the command line does (``usacq compound``,
``bone-eval``).  A sweep recorded over the network carries no ground truth (the images
came over OpenIGTLink); on the simulator its bone annotation is rendered here from the
scene at the recorded poses and written as the sweep's ``.gt.npz`` sidecar, the truth
lambda_c is measured against (the scene's bone, never the detector's output).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from usacq.progress import Progress

__all__ = ["compound_sweep", "evaluate_sweep", "slice_images", "write_scene_ground_truth"]


def compound_sweep(
    sweep: str | os.PathLike[str],
    out: str | os.PathLike[str],
    progress: Progress,
    spacing: float = 5e-4,
) -> Any:
    """Compound ``sweep`` (PNN, mean, holes filled) and write ``out`` (``.nrrd``, with its
    alpha volume); returns the :class:`usacq.compound.CompoundedVolume`."""
    from usacq.compound import alpha_path, compound, write_volume
    from usacq.io.sequence import read_sequence

    n = len(read_sequence(sweep).frames)
    with progress.bar(n, "compound") as bar:
        vol = compound(sweep, spacing=spacing, method="pnn", fill=True, progress=bar.update)
    write_volume(out, vol.values, vol.grid)
    write_volume(alpha_path(out), vol.alpha, vol.grid)
    progress(f"  {vol.report.summary()}")
    return vol


def slice_images(values: NDArray[Any], width: int = 260, height: int = 200) -> dict[str, bytes]:
    """PNGs of the middle slice across each axis of a volume (grey values scaled to its
    range), keyed ``"i"``, ``"j"``, ``"k"``, each scaled to fit ``width`` x ``height``
    pixels (its aspect kept: a short sweep's slice is a narrow strip, not a tall image)."""
    v = np.asarray(values, dtype=np.float64)
    lo, hi = np.nanmin(v), np.nanmax(v)
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    out = {}
    for axis, name in enumerate("ijk"):
        sl = np.take(v, v.shape[axis] // 2, axis=axis)
        img = np.nan_to_num((sl - lo) * scale).clip(0, 255).astype(np.uint8).T
        h, w = img.shape
        if w and h:
            f = min(width / w, height / h)
            img = cv2.resize(
                img,
                (max(1, round(w * f)), max(1, round(h * f))),
                interpolation=cv2.INTER_NEAREST,
            )
        ok, buf = cv2.imencode(".png", img)
        out[name] = bytes(buf) if ok else b""
    return out


def write_scene_ground_truth(
    sweep: str | os.PathLike[str], scene: str, probe: str, seed: int, progress: Progress
) -> Path:
    """Render the bone annotation of every recorded frame from the simulated ``scene`` at
    its recorded pose and write the sweep's ``.gt.npz`` sidecar; returns its path."""
    from usacq.io.ground_truth import GroundTruthFrames, ground_truth_path, write_ground_truth
    from usacq.io.sequence import read_sequence
    from usacq.sim.bmode.simulator import UltrasoundSimulator
    from usacq.sim.scenes import load_scene

    seq = read_sequence(sweep)
    progress("  rendering the bone annotation from the scene at the recorded poses")
    sim = UltrasoundSimulator(load_scene(scene), probe, None, seed)
    keys: dict[str, list[Any]] = {k: [] for k in ("mask", "full", "rows", "gl", "gr", "t")}
    with progress.bar(len(seq.frames), "ground truth") as bar:
        for f in seq.frames:
            g = sim.frame(f.transforms["ProbeToReference"], f.timestamp)
            keys["mask"].append(g.bone_mask)
            keys["full"].append(g.full_bone_mask)
            keys["rows"].append(g.bone_rows)
            keys["gl"].append(-1 if g.g_left is None else g.g_left)
            keys["gr"].append(-1 if g.g_right is None else g.g_right)
            keys["t"].append(f.timestamp)
            bar.update()
    return write_ground_truth(
        ground_truth_path(Path(sweep)),
        GroundTruthFrames(
            np.stack(keys["mask"]),
            np.stack(keys["full"]),
            np.stack(keys["rows"]),
            np.asarray(keys["gl"]),
            np.asarray(keys["gr"]),
            np.asarray(keys["t"]),
        ),
    )


def evaluate_sweep(
    sweep: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    tilt_deg: float,
    progress: Progress,
) -> dict[str, Any]:
    """lambda_c of every frame (classical detector) against the sidecar's bone; returns
    the per-frame values, the histogram of Fig. 3 and the sweep's summary."""
    from bone_eval import tilt_study
    from bone_eval.metrics import lambda_histogram

    # lambda_c against the sidecar's bone: the detector's confidence (a second pass over
    # every frame, for sweeps without ground truth) is not shown here
    result = tilt_study(
        [sweep], "classical", tilts=[tilt_deg], out_dir=out_dir, progress=False, confidence=False
    )
    lam = np.array([f.lambda_c for f in result.frames], dtype=np.float64)
    fractions, with_bone, no_bone = lambda_histogram(lam)
    s = result.sweeps[0]
    return {
        "lambda_c": lam,
        "histogram": [float(v) for v in fractions],
        "with_bone": int(with_bone),
        "no_bone": int(no_bone),
        "mean": float(s.mean_lambda_c),
        "outputs": {k: str(v) for k, v in result.outputs.items()},
    }
