"""Train the bone U-Net of :mod:`bone_eval.cnn` on simulated B-mode frames (reproducible).

Run::

    python -m usacq.train_cnn --out bone_eval/weights/unet_bone.pt
        [--frames 1800 --epochs 6 --crop 160 --seed 0 --batch 16 --threads 2 --workers 2]
        [--data frames.npz] [--val-data frames.npz] [--datasets] [--cache build/bone_cnn]

writes the weights and, next to them, a JSON report (``unet_bone.json``: loss curve,
data parameters, timings, per-epoch validation, Dice and surface precision / recall /
F1 / mean distance of the CNN and of the classical detector on every evaluation set) and
the training card (``unet_bone.md``, :func:`training_card`).

Data (:func:`build_sets`): the built-in generator (:func:`simulate_set`) draws sweeps of
12 frames, each a fresh simulator (scene, probe, imaging physics, tissue seed) and a
probe path on the skin near the bone-facing point, sliding 0.5 to 1.5 mm per frame along
or across the bone while the tilt drifts between two random values. :data:`TRAIN_SPEC`
varies the physics far beyond the simulator's defaults (centre frequency, bandwidth,
speckle cell, gain, dynamic range, TGC, noise, skin and fat or none, bone line thickness
and tail, imaging depth, linear and convex probes, tilts in and out of plane), and every
frame is resampled by its pixel spacing to the network's grid
(:data:`bone_eval.cnn.GRID_SPACING`) and cut (around the bone) or padded to 256 x 256,
as the detector sees frames: never squeezed. Targets are the simulator's annotated bone
area (``bone_mask``: the 1.5 mm band on the *visible* surface). Evaluation sets at
training time: ``heldout`` (:data:`HELDOUT_SPEC`, the same distribution, other sweeps
and tissue seeds), ``robustness`` (:data:`CONVEX_SPEC`, the convex probe at gains
outside the training range) and ``micro_convex`` (:data:`ROBUST_SPEC`, a probe no set
trains on). The held-out sources (physics beyond every range, an independent
simulator) are ``benchmarks/bone_cnn.py``'s, never this module's. ``--datasets`` trains on
``usacq.datasets``' ``bone_training`` instead (the default physics, squeezed frames: the
first release); ``--data`` / ``--val-data`` take ``frames.npz`` files (``images``
(N, 256, 256) uint8, ``masks`` bool, optional ``meta`` with ``dx_mm`` / ``dy_mm``).

Training: AdamW with a one-cycle learning rate, BCE + soft Dice on the bone-area
logits, on-the-fly augmentation in torch (:func:`augment`: geometry, an anechoic
standoff, reverberation, TGC, gain, dynamic range, gamma, PSF blur, noise, random
crops), the input normalised per frame by its grey-level percentiles (what the detector
does: ``normalisation = "percentile"`` in the weights). Everything is seeded (numpy,
torch, the augmentation generator, the data); with the same arguments and thread count
the weights are the same.
"""

from __future__ import annotations

import os

# A shared CPU: OpenMP threads that spin while waiting collapse throughput when other
# processes hold the cores (5x slower at 2 threads on a loaded 2-core box).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import dataclasses
import hashlib
import json
import math
import platform
import random
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from tqdm import tqdm

from bone_eval.cnn import (
    GRID_SPACING,
    INPUT_SIZE,
    NORMALISATIONS,
    CNNDetector,
    UNet,
    UNetConfig,
    check_inputs,
    count_parameters,
    low_pass,
    network_input,
    save_weights,
    surface_from_probability,
)
from usacq.io.frame_set import read_frame_set

__all__ = [
    "BEYOND_SPEC",
    "CONVEX_SPEC",
    "DEFAULT_PHYSICS_SPEC",
    "HELDOUT_SPEC",
    "MAX_PUSH_FRACTION",
    "PAPER_SCENES",
    "ROBUST_PROBE",
    "ROBUST_SPEC",
    "TRAIN_SPEC",
    "GENERATOR_VERSION",
    "SPECKLE_GRAIN",
    "DataSpec",
    "SimulatedSet",
    "TrainConfig",
    "augment",
    "dice_bce_loss",
    "evaluate_detector",
    "load_frames_npz",
    "main",
    "simulate_set",
    "tilt_series",
    "train",
    "training_card",
]

_SEED_BLOCK = 1_000_000


# --------------------------------------------------------------------------- data


#: The ranges of :class:`DataSpec` that :func:`_physics` draws per sweep, in drawing order
#: (the order fixes which random numbers each one takes: a seed's data depend on it).
_DRAWN_PHYSICS = (
    "fractional_bandwidth",
    "speckle_cell",
    "nominal_attenuation",
    "noise_db",
    "bone_tail",
    "bone_tail_level",
    "tissue_backscatter_db",
    "bone_facet_slope",
)


#: The scenes of the paper's experiments (its in-vivo regions and phantoms).
PAPER_SCENES: tuple[str, ...] = (
    "forearm",
    "upper_arm",
    "leg",
    "lower_back",
    "phantom_0",
    "phantom_5",
    "phantom_10",
    "phantom_15",
)


@dataclass(frozen=True)
class DataSpec:
    """Distribution of a simulated set (SI units; ranges are ``(low, high)``, uniform).

    Attributes
    ----------
    name : str
    probes : tuple of str
        ``"linear"``, ``"convex"`` or ``"micro_convex"`` (:data:`ROBUST_PROBE`).
    scenes : tuple of str
        ``usacq.sim.scenes`` names.
    seed_block : int
        Tissue seeds of this set are drawn in ``[seed_block * 1e6, (seed_block + 1) * 1e6)``.
    frames_per_sweep : int
    render_shape : (int, int)
        Frames are rendered at this size and resampled (``INTER_AREA``; a mask pixel is
        set where over half its area was) to 256 x 256, as ``usacq.datasets`` does
        (256 x 512 is the simulator's and the sessions' default frame).
    gain_db : tuple of (low, high) ranges
        The gain is drawn from one of them (chosen uniformly).
    dynamic_range_db : (low, high)
    frequency_scale : (low, high)
        Centre frequency over the probe's default.
    depth_linear, depth_convex : (low, high), m
        Imaging depth for linear and convex probes.
    out_of_plane_deg, in_plane_deg : float
        Largest tilt magnitudes.
    indentation : (low, high), m
        Push of the probe face past the skin, at most :data:`MAX_PUSH_FRACTION` of the
        depth to bone under the contact (thin tissue over bone gives little).
    step : (low, high), m
        Probe travel per frame.
    transverse : float
        Probability of a transverse view (heading + 90 deg).
    fractional_bandwidth : (low, high)
        Pulse bandwidth over the centre frequency (axial PSF length).
    speckle_cell : (low, high), m
        Size of the scatterer cells (speckle density); ``(0, 0)``: the simulator's default.
    nominal_attenuation : (low, high), dB/(cm MHz)
        Attenuation the TGC compensates (the tissue's own is the layers'): a residual
        depth gradient of either sign.
    noise_db : (low, high)
        Electronic noise, dB re a perfect reflector.
    bone_tail, bone_tail_level : (low, high)
        Bone line thickness (decay length, m) and the level of its tail.
    skin_db, fat_db : (low, high)
        Echogenicity of the skin and fat layers, dB.
    tissue_backscatter_db : (low, high)
        Mean speckle level of the reference tissue, dB re a perfect reflector: with the
        bone's echo fixed by its impedance, this sets the bone's contrast over the tissue
        (35 dB at the simulator's -40, 15 dB at -20).
    bone_facet_slope : (low, high), rad
        RMS micro-facet slope of the bone surface: how specular it is, i.e. how fast its
        echo falls with the angle of incidence.
    no_skin : float
        Probability that skin and fat look like muscle (no visible layers).
    grid : bool
        Resample every frame by its pixel spacing to :data:`bone_eval.cnn.GRID_SPACING`
        and cut or pad it to 256 x 256 there (rendered at about that pitch, its depth
        kept: a deep frame is cut around the bone), instead of squeezing the whole
        field of view to 256 x 256.
    """

    name: str
    probes: tuple[str, ...] = ("linear", "convex")
    scenes: tuple[str, ...] = PAPER_SCENES
    seed_block: int = 0
    frames_per_sweep: int = 12
    render_shape: tuple[int, int] = (256, 512)
    gain_db: tuple[tuple[float, float], ...] = ((-6.0, 6.0),)
    dynamic_range_db: tuple[float, float] = (50.0, 70.0)
    frequency_scale: tuple[float, float] = (0.75, 1.3)
    depth_linear: tuple[float, float] = (0.03, 0.065)
    depth_convex: tuple[float, float] = (0.06, 0.11)
    out_of_plane_deg: float = 20.0
    in_plane_deg: float = 12.0
    indentation: tuple[float, float] = (0.001, 0.005)
    step: tuple[float, float] = (0.0005, 0.0015)
    transverse: float = 0.3
    fractional_bandwidth: tuple[float, float] = (0.6, 0.6)
    speckle_cell: tuple[float, float] = (0.0, 0.0)
    nominal_attenuation: tuple[float, float] = (0.7, 0.7)
    noise_db: tuple[float, float] = (-100.0, -100.0)
    bone_tail: tuple[float, float] = (0.4e-3, 0.4e-3)
    bone_tail_level: tuple[float, float] = (0.35, 0.35)
    skin_db: tuple[float, float] = (6.0, 6.0)
    fat_db: tuple[float, float] = (-10.0, -10.0)
    tissue_backscatter_db: tuple[float, float] = (-40.0, -40.0)
    bone_facet_slope: tuple[float, float] = (math.radians(5.0), math.radians(5.0))
    no_skin: float = 0.0
    grid: bool = False

    def __post_init__(self) -> None:
        if not self.probes or any(p not in _PROBES for p in self.probes):
            raise ValueError(f"probes: expected names among {sorted(_PROBES)}, got {self.probes!r}")
        if not self.scenes:
            raise ValueError("scenes: expected at least one scene name")
        if self.frames_per_sweep < 1:
            raise ValueError(f"frames_per_sweep: expected >= 1, got {self.frames_per_sweep!r}")
        for key in ("dynamic_range_db", "frequency_scale", "depth_linear", "depth_convex",
                    "indentation", "step", *_DRAWN_PHYSICS, "skin_db", "fat_db"):
            lo, hi = getattr(self, key)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"{key}: expected (low, high) with low <= high, got {(lo, hi)}")
        if not self.gain_db or any(lo > hi for lo, hi in self.gain_db):
            raise ValueError(f"gain_db: expected (low, high) ranges, got {self.gain_db!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def key(self, n_frames: int, seed: int) -> str:
        """Cache key of ``n_frames`` frames of this spec with ``seed``."""
        blob = json.dumps([self.to_dict(), n_frames, seed, GENERATOR_VERSION], sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


GENERATOR_VERSION = 4
"""Version of the built-in generator (part of every cache key)."""

#: Probability per training frame of the pixel-scale speckle grain (:func:`augment`); 0 in
#: the shipped recipe (the variant ``grain`` of ``benchmarks/cnn_seeds.py`` uses 0.5).
SPECKLE_GRAIN = 0.0

#: Largest push of the probe face as a fraction of the depth to bone under it: the soft
#: tissue over a bone shortens by a third at most under a diagnostic contact force (the
#: simulator's contact gives 3-4 mm at 5 N over 15-50 mm of tissue; over the 4 mm above
#: a subcutaneous tibia a drawn 5 mm push would put the face into the bone).
MAX_PUSH_FRACTION = 0.35


def _push(scene: Any, indentation: float, xy: NDArray[np.float64]) -> float:
    """The drawn push, capped at :data:`MAX_PUSH_FRACTION` of the depth to bone at ``xy``."""
    depth = float(scene.depth_to_bone(np.asarray(xy, dtype=np.float64)[:2]))
    return min(float(indentation), MAX_PUSH_FRACTION * depth)


def _robust_probe() -> Any:
    from usacq.sim.ultrasound import ProbeModel

    return ProbeModel(
        name="MC9-4/20",
        kind="convex",
        elements=128,
        pitch=0.0002,
        radius=0.02,
        element_height=0.005,
        elevation_focus=0.03,
        max_active_elements=64,
        center_frequency=6.5e6,
        depth=0.06,
    )


#: The probe of the robustness set, not seen in training: micro-convex, 128 x 0.2 mm on a
#: 20 mm radius (73 deg fan), 5 mm elements, lens focus 30 mm, 6.5 MHz, 45-70 mm depth.
ROBUST_PROBE = "micro_convex"
_PROBES: dict[str, Callable[[], Any]] = {
    "linear": lambda: "linear",
    "convex": lambda: "convex",
    ROBUST_PROBE: _robust_probe,
}

#: The training distribution: linear and convex probes on the physical grid, with the
#: physics varied far beyond the simulator's defaults (centre frequency x0.6-1.45,
#: bandwidth, speckle cell 0.08-0.35 mm, gain +-8 dB, dynamic range 45-75 dB, TGC
#: compensating 0.4-1.1 dB/cm/MHz, noise, skin and fat echogenicity or no layers at all,
#: bone line 0.1-1 mm thick with a tail of 0-0.6, the bone's contrast over the tissue
#: 17-37 dB (tissue backscatter -42 to -24 dB), imaging depth 25-70 mm linear and
#: 50-90 mm convex, tilts up to 25 deg out of plane and 15 deg in plane). The bone
#: surface's specularity (``bone_facet_slope``) stays at the simulator's: trained on 2-9 deg
#: the network learnt that a bone's flanks fade, and marked fewer of the sloped points a
#: transverse registration needs (docs/bone_eval.md). Standoffs,
#: reverberation, depth shifts, in-plane rotation and blur are added by :func:`augment`.
#: The scenes are the paper's eight (bones 14-50 mm deep at the bone-facing contact;
#: frames with bone shallower than 10 mm are 0.4 % of the set); ``--scenes`` trains on
#: others, e.g. with ``shin`` (bone 3-6 mm deep), compared over training seeds by
#: ``benchmarks/cnn_seeds.py`` (``docs/bone_eval.md``: not adopted).
TRAIN_SPEC = DataSpec(
    name="varied",
    probes=("linear", "convex"),
    seed_block=0,
    gain_db=((-8.0, 8.0),),
    dynamic_range_db=(45.0, 75.0),
    frequency_scale=(0.6, 1.45),
    depth_linear=(0.025, 0.07),
    depth_convex=(0.05, 0.09),
    out_of_plane_deg=25.0,
    in_plane_deg=15.0,
    fractional_bandwidth=(0.4, 0.9),
    speckle_cell=(0.08e-3, 0.35e-3),
    nominal_attenuation=(0.4, 1.1),
    noise_db=(-100.0, -85.0),
    bone_tail=(0.1e-3, 1.0e-3),
    bone_tail_level=(0.0, 0.6),
    skin_db=(-2.0, 10.0),
    fat_db=(-16.0, -4.0),
    tissue_backscatter_db=(-42.0, -24.0),
    no_skin=0.25,
    grid=True,
)
#: Same distribution, other sweeps and tissue seeds.
HELDOUT_SPEC = dataclasses.replace(TRAIN_SPEC, name="heldout", seed_block=1)
#: The first shipped weights' training distribution (linear probe, the simulator's
#: default physics, frames squeezed to 256 x 256).
DEFAULT_PHYSICS_SPEC = DataSpec(name="train", probes=("linear",), seed_block=0)
#: The convex probe with gains outside the training range, unseen tissue seeds.
CONVEX_SPEC = dataclasses.replace(
    TRAIN_SPEC, name="convex", probes=("convex",), seed_block=2,
    gain_db=((-14.0, -9.0), (9.0, 14.0)),
)
#: The micro-convex robustness set (a probe no set trains on), the default physics.
ROBUST_SPEC = DataSpec(
    name="micro_convex",
    probes=(ROBUST_PROBE,),
    seed_block=3,
    gain_db=((-10.0, -7.0), (7.0, 10.0)),
    depth_convex=(0.045, 0.07),
    grid=True,
)
#: The physics beyond every training range (centre frequency x1.45-1.75, gain 8.5-12 dB
#: off, dynamic range 76-85 dB, speckle cell 0.35-0.5 mm, bone line 1-1.5 mm thick
#: with a tail level 0.6-0.8, louder noise), linear and convex, unseen tissue seeds.
BEYOND_SPEC = dataclasses.replace(
    TRAIN_SPEC,
    name="beyond",
    seed_block=4,
    frequency_scale=(1.45, 1.75),
    gain_db=((-12.0, -8.5), (8.5, 12.0)),
    dynamic_range_db=(76.0, 85.0),
    speckle_cell=(0.35e-3, 0.5e-3),
    bone_tail=(1.0e-3, 1.5e-3),
    bone_tail_level=(0.6, 0.8),
    noise_db=(-85.0, -78.0),
)


@dataclass(frozen=True)
class SimulatedSet:
    """Frames with their ground truth.

    Attributes
    ----------
    images : (N, H, W) uint8
    masks : (N, H, W) bool
        Annotated bone area.
    rows : (N, W) float
        Visible bone surface per column (``nan``: none).
    spacing : (N, 2) float, m
        ``(dx, dy)`` per frame.
    meta : list of dict
        Per frame: scene, probe, sweep, settings, tilts.
    """

    images: NDArray[np.uint8]
    masks: NDArray[np.bool_]
    rows: NDArray[np.float64]
    spacing: NDArray[np.float64]
    meta: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def save(self, path: str | os.PathLike[str]) -> Path:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".part.npz")
        np.savez_compressed(
            tmp,
            images=self.images,
            masks=np.packbits(self.masks, axis=-1),
            shape=np.array(self.masks.shape),
            rows=self.rows,
            spacing=self.spacing,
            meta=np.array(json.dumps(self.meta)),
        )
        tmp.replace(out)
        return out

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SimulatedSet:
        with np.load(path) as z:
            shape = tuple(int(v) for v in z["shape"])
            masks = np.unpackbits(z["masks"], axis=-1, count=shape[-1]).astype(bool)
            return cls(
                z["images"], masks, z["rows"], z["spacing"], json.loads(str(z["meta"]))
            )


_WORKER_CACHE: dict[str, Any] = {}


def _scene_and_point(name: str) -> tuple[Any, NDArray[np.float64]]:
    if name not in _WORKER_CACHE:
        from usacq.sim.scenes import load_scene
        from usacq.sim.ultrasound import bone_facing_point

        scene = load_scene(name)
        _WORKER_CACHE[name] = (scene, bone_facing_point(scene))
    return _WORKER_CACHE[name]  # type: ignore[no-any-return]


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _resample(
    image: NDArray[np.uint8], mask: NDArray[np.bool_]
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    h, w = INPUT_SIZE
    if image.shape == (h, w):
        return image, mask
    img = np.asarray(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    m = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
    return img, m


def _physics(
    spec: DataSpec, rng: np.random.Generator
) -> tuple[dict[str, float], dict[str, Any]]:
    """Draw the imaging physics of one sweep: settings and the layers' acoustics."""
    from usacq.sim.bmode.config import DEFAULT_LAYER_ACOUSTICS

    out = {key: _uniform(rng, getattr(spec, key)) for key in _DRAWN_PHYSICS}
    layers = dict(DEFAULT_LAYER_ACOUSTICS)
    skin_db, fat_db = _uniform(rng, spec.skin_db), _uniform(rng, spec.fat_db)
    if spec.no_skin > 0 and rng.random() < spec.no_skin:
        skin_db = fat_db = layers["muscle"].echogenicity_db
        layers["fat"] = dataclasses.replace(layers["fat"], striation=0.0)
    layers["skin"] = dataclasses.replace(layers["skin"], echogenicity_db=skin_db)
    layers["fat"] = dataclasses.replace(layers["fat"], echogenicity_db=fat_db)
    out["skin_db"], out["fat_db"] = skin_db, fat_db
    return out, layers


def _bmode_config(settings: dict[str, float], shape: tuple[int, int], layers: dict[str, Any]
                  ) -> Any:
    """The simulator's configuration of one sweep's drawn physics (:func:`_physics`)."""
    from usacq.sim.ultrasound import BModeConfig

    return BModeConfig(
        height=shape[0],
        width=shape[1],
        depth=settings["depth"],
        frequency=settings["frequency"],
        gain_db=settings["gain_db"],
        dynamic_range_db=settings["dynamic_range_db"],
        fractional_bandwidth=settings["fractional_bandwidth"],
        speckle_cell=settings["speckle_cell"] or None,
        nominal_attenuation=settings["nominal_attenuation"],
        noise_db=settings["noise_db"],
        bone_tail=settings["bone_tail"],
        bone_tail_level=settings["bone_tail_level"],
        tissue_backscatter_db=settings["tissue_backscatter_db"],
        bone_facet_slope=settings["bone_facet_slope"],
        layers=layers,
    )


def _on_grid(
    image: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    spacing: tuple[float, float],
    rng: np.random.Generator,
    *more: NDArray[np.bool_],
) -> tuple[Any, ...]:
    """A frame resampled by its spacing to the network's grid, cut or padded to 256 x 256.

    A frame deeper than 256 grid rows is cut to a window holding the bone of ``mask``
    and of the masks in ``more`` (random position), one wider than 256 columns to a
    random window; a smaller one is padded with zeros (no echo) below and to the right.
    Returns ``(image, mask, top, *more)``: ``top`` is the window's first row.
    """
    dx, dy = spacing
    h = max(int(round(image.shape[0] * dy / GRID_SPACING[1])), 1)
    w = max(int(round(image.shape[1] * dx / GRID_SPACING[0])), 1)
    masks = [mask, *more]
    if (h, w) != image.shape:
        shrink = h <= image.shape[0] and w <= image.shape[1]
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        image = np.asarray(cv2.resize(image, (w, h), interpolation=interp), dtype=np.uint8)
        masks = [
            cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
            for m in masks
        ]
    th, tw = INPUT_SIZE
    top = 0
    if h > th:
        lo, hi = 0, h - th
        rr = np.flatnonzero(np.any([m.any(axis=1) for m in masks], axis=0))
        if rr.size:  # keep the bone's rows and 2 mm of context above and below
            lo = int(np.clip(rr[-1] + 13 - th, 0, hi))
            hi = int(np.clip(rr[0] - 13, lo, hi))
        top = int(rng.integers(lo, hi + 1))
    left = int(rng.integers(0, w - tw + 1)) if w > tw else 0
    img = np.zeros((th, tw), dtype=np.uint8)
    cut_i = image[top : top + th, left : left + tw]
    img[: cut_i.shape[0], : cut_i.shape[1]] = cut_i
    outs = []
    for m in masks:
        msk = np.zeros((th, tw), dtype=bool)
        msk[: cut_i.shape[0], : cut_i.shape[1]] = m[top : top + th, left : left + tw]
        outs.append(msk)
    return (img, outs[0], top, *outs[1:])


def tilt_series(
    spec: DataSpec,
    tilts_deg: Sequence[float] = (0.0, 5.0, 10.0, 15.0, 20.0),
    poses: int = 8,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Frames of ``spec``'s physics at controlled tilts from the bone-facing contact.

    ``poses`` contacts (scene, probe, imaging physics and a point near the scene's
    bone-facing point drawn from ``SeedSequence([seed, spec.seed_block, 10000 + k])``),
    each imaged untilted and then tilted in the image plane and out of it by every
    angle of ``tilts_deg`` (the untilted frame is rendered once and listed for both).

    Returns
    -------
    list of dict
        Per frame: ``image`` (256, 256) uint8 on the grid, ``mask`` (visible bone band),
        ``full_mask`` (every bone surface on the plane, visible or not), ``spacing``
        (dx, dy) m, ``echo_db`` (mean bone echo over tissue, dB, over the columns where
        bone lies on the plane), and ``meta`` (scene, probe, axis, tilt_deg, settings,
        bone_depth_mm).
    """
    from usacq.sim.ultrasound import UltrasoundSimulator, contact_pose

    out: list[dict[str, Any]] = []
    for k in range(poses):
        rng = np.random.default_rng(np.random.SeedSequence([seed, spec.seed_block, 10_000 + k]))
        scene_name = str(spec.scenes[k % len(spec.scenes)])
        probe_name = str(spec.probes[int(rng.integers(len(spec.probes)))])
        convex = probe_name != "linear"
        base_freq = 3.5e6 if probe_name == "convex" else 6.5e6 if convex else 7.5e6
        g_lo, g_hi = spec.gain_db[int(rng.integers(len(spec.gain_db)))]
        settings = {
            "depth": _uniform(rng, spec.depth_convex if convex else spec.depth_linear),
            "frequency": base_freq * _uniform(rng, spec.frequency_scale),
            "gain_db": _uniform(rng, (g_lo, g_hi)),
            "dynamic_range_db": _uniform(rng, spec.dynamic_range_db),
        }
        extra, layers = _physics(spec, rng)
        settings.update(extra)
        scene, p0 = _scene_and_point(scene_name)
        shape = (
            (int(min(round(settings["depth"] / GRID_SPACING[1]), 480)),
             256 if probe_name == "linear" else 384)
            if spec.grid else (int(spec.render_shape[0]), int(spec.render_shape[1]))
        )
        config = _bmode_config(settings, shape, layers)
        sim = UltrasoundSimulator(
            scene, _PROBES[probe_name](), config,
            int(spec.seed_block * _SEED_BLOCK + rng.integers(_SEED_BLOCK)),
        )
        s2b = scene.scene2base[:3, :3]
        h0 = scene.probe_heading
        along = math.cos(h0) * s2b[:, 0] + math.sin(h0) * s2b[:, 1]
        point = p0 + rng.uniform(-0.01, 0.01) * along
        indent = _uniform(rng, spec.indentation)
        crop_rng = np.random.default_rng(int(rng.integers(2**31)))
        first: dict[str, Any] | None = None
        for axis in ("in_plane", "out_of_plane"):
            for t in tilts_deg:
                if t == 0 and first is not None:
                    out.append({**first, "meta": {**first["meta"], "axis": axis}})
                    continue
                a_in = math.radians(t) if axis == "in_plane" else 0.0
                a_out = math.radians(t) if axis == "out_of_plane" else 0.0
                try:
                    pose = contact_pose(
                        scene, _push(scene, indent, point), a_in, a_out, point[:2], h0
                    )
                except ValueError:
                    continue
                fr = sim.frame(pose, 0.0)
                state = crop_rng.bit_generator.state
                img, mask, top, full = _on_grid(
                    fr.image, fr.bone_mask, fr.pixel_spacing, crop_rng, fr.full_bone_mask
                )
                crop_rng.bit_generator.state = state  # the same window at every tilt
                contrast = fr.bone_contrast_db[np.isfinite(fr.bone_contrast_db)]
                surf = _metrics().surface_from_mask(full)
                depth_mm = (
                    float(np.nanmedian(surf) + top) * GRID_SPACING[1] * 1e3
                    if np.isfinite(surf).any() else None
                )
                rec = {
                    "image": img, "mask": mask, "full_mask": full, "spacing": GRID_SPACING,
                    "echo_db": float(contrast.mean()) if contrast.size else None,
                    "meta": {"pose": k, "scene": scene_name, "probe": probe_name,
                             "axis": axis, "tilt_deg": float(t), "bone_depth_mm": depth_mm,
                             **{key: float(v) for key, v in settings.items()}},
                }
                if t == 0:
                    first = rec
                out.append(rec)
    return out


def _simulate_sweep(spec: DataSpec, seed: int, index: int) -> dict[str, Any]:
    """One sweep of ``spec.frames_per_sweep`` frames; a pure function of its arguments."""
    from usacq.sim.ultrasound import UltrasoundSimulator, contact_pose

    rng = np.random.default_rng(np.random.SeedSequence([seed, spec.seed_block, index]))
    scene_name = str(spec.scenes[int(rng.integers(len(spec.scenes)))])
    probe_name = str(spec.probes[int(rng.integers(len(spec.probes)))])
    probe = _PROBES[probe_name]()
    convex = probe_name != "linear"
    base_freq = 3.5e6 if probe_name == "convex" else 6.5e6 if convex else 7.5e6
    g_lo, g_hi = spec.gain_db[int(rng.integers(len(spec.gain_db)))]
    settings = {
        "depth": _uniform(rng, spec.depth_convex if convex else spec.depth_linear),
        "frequency": base_freq * _uniform(rng, spec.frequency_scale),
        "gain_db": _uniform(rng, (g_lo, g_hi)),
        "dynamic_range_db": _uniform(rng, spec.dynamic_range_db),
    }
    tissue_seed = int(spec.seed_block * _SEED_BLOCK + rng.integers(_SEED_BLOCK))
    scene, p0 = _scene_and_point(scene_name)
    extra, layers = _physics(spec, rng)
    settings.update(extra)
    if spec.grid:  # render at about the grid's pitch: rows by depth, columns by aperture
        shape = (
            int(min(round(settings["depth"] / GRID_SPACING[1]), 480)),
            256 if probe_name == "linear" else 384,
        )
    else:
        shape = (int(spec.render_shape[0]), int(spec.render_shape[1]))
    config = _bmode_config(settings, shape, layers)
    sim = UltrasoundSimulator(scene, probe, config, tissue_seed)
    s2b = scene.scene2base[:3, :3]
    heading = scene.probe_heading + float(rng.normal(0.0, math.radians(8.0)))
    if rng.random() < spec.transverse:
        heading += math.pi / 2
    along = math.cos(scene.probe_heading) * s2b[:, 0] + math.sin(scene.probe_heading) * s2b[:, 1]
    n0 = scene.true_normal(p0)
    across = np.cross(n0, along)
    across /= np.linalg.norm(across)
    start = p0 + rng.uniform(-0.008, 0.008) * across + rng.uniform(-0.03, 0.03) * along
    direction = along if rng.random() < 0.6 else across
    step = _uniform(rng, spec.step) * (1.0 if rng.random() < 0.5 else -1.0)
    oop = rng.uniform(-spec.out_of_plane_deg, spec.out_of_plane_deg, 2)
    inp = rng.uniform(-spec.in_plane_deg, spec.in_plane_deg, 2)
    indent = _uniform(rng, spec.indentation)
    k = spec.frames_per_sweep
    images, masks, rows, spacing, meta = [], [], [], [], []
    for i in range(k):
        f = i / max(k - 1, 1)
        a_out = float(oop[0] + f * (oop[1] - oop[0]))
        a_in = float(inp[0] + f * (inp[1] - inp[0]))
        xy = start + i * step * direction
        try:
            pose = contact_pose(
                scene, _push(scene, indent, xy), math.radians(a_in), math.radians(a_out),
                xy[:2], heading,
            )
        except ValueError:  # off the scene's skin: end the sweep here
            break
        t = 0.04 * i
        fr = sim.frame(pose, t)
        if spec.grid:
            img, mask, top = _on_grid(fr.image, fr.bone_mask, fr.pixel_spacing, rng)[:3]
            spacing.append(GRID_SPACING)
        else:
            img, mask = _resample(fr.image, fr.bone_mask)
            top = 0
            dx, dy = fr.pixel_spacing
            spacing.append(
                (dx * fr.image.shape[1] / img.shape[1], dy * fr.image.shape[0] / img.shape[0])
            )
        images.append(img)
        masks.append(mask)
        surf = _metrics().surface_from_mask(mask)
        rows.append(surf)
        depth_mm = (
            float(np.nanmedian(surf) + top) * spacing[-1][1] * 1e3
            if np.isfinite(surf).any() else None
        )
        meta.append(
            {
                "sweep": index,
                "frame": i,
                "scene": scene_name,
                "probe": probe_name,
                "tissue_seed": tissue_seed,
                "out_of_plane_deg": a_out,
                "in_plane_deg": a_in,
                "transverse": bool(abs(heading - scene.probe_heading) > math.pi / 4),
                "bone_depth_mm": depth_mm,
                **{key: float(v) for key, v in settings.items()},
            }
        )
    return {"images": images, "masks": masks, "rows": rows, "spacing": spacing, "meta": meta}


def simulate_set(
    spec: DataSpec,
    n_frames: int,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    cache: str | os.PathLike[str] | None = None,
) -> SimulatedSet:
    """``n_frames`` simulated frames of ``spec``, deterministic in its arguments.

    Sweeps are drawn independently (sweep ``k`` from ``SeedSequence([seed, block, k])``),
    so the result does not depend on ``workers``. Sweeps that leave the skin end early;
    more sweeps are drawn until ``n_frames`` are reached.

    Parameters
    ----------
    spec : DataSpec
    n_frames : int
    seed : int
    workers : int
        Processes (1: in this process).
    progress : bool
        tqdm bar on stderr.
    cache : path, optional
        Folder: the set is stored there as ``<name>_<key>.npz`` and read back next time.
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames: expected an integer >= 1, got {n_frames!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    path = None
    if cache is not None:
        path = Path(cache) / f"{spec.name}_{spec.key(n_frames, seed)}.npz"
        if path.is_file():
            return SimulatedSet.load(path)
    parts: list[dict[str, Any]] = []
    got = 0
    bar = tqdm(total=n_frames, desc=f"simulate {spec.name}", unit="frame", disable=not progress)
    index = 0
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        while got < n_frames:
            need = math.ceil((n_frames - got) / spec.frames_per_sweep)
            idx = list(range(index, index + need))
            index += need
            results: Iterator[dict[str, Any]]
            if pool is None:
                results = (_simulate_sweep(spec, seed, i) for i in idx)
            else:
                results = pool.map(_simulate_sweep, [spec] * need, [seed] * need, idx)
            for res in results:
                take = min(len(res["images"]), n_frames - got)
                if take <= 0:
                    continue
                parts.append({k: v[:take] for k, v in res.items()})
                got += take
                bar.update(take)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown()
    out = SimulatedSet(
        images=np.stack([im for p in parts for im in p["images"]]).astype(np.uint8),
        masks=np.stack([m for p in parts for m in p["masks"]]).astype(bool),
        rows=np.stack([r for p in parts for r in p["rows"]]).astype(np.float64),
        spacing=np.array([s for p in parts for s in p["spacing"]], dtype=np.float64),
        meta=[m for p in parts for m in p["meta"]],
    )
    if path is not None:
        out.save(path)
    return out


def load_frames_npz(path: str | os.PathLike[str]) -> SimulatedSet:
    """Frames of a ``frames.npz`` (``usacq.datasets``: ``images``, ``masks``, ``meta``).

    The surface rows are the centres of the mask's first run per column
    (``bone_eval.metrics.surface_from_mask``: the band is centred on the surface); the
    spacing is read from ``meta["dx_mm"]`` / ``meta["dy_mm"]`` when present (else nan).
    """
    fs = read_frame_set(path)
    images, masks, meta = fs.images, fs.masks, fs.meta
    if images.shape[1:] != INPUT_SIZE:
        raise ValueError(
            f"{path}: images: expected (N, {INPUT_SIZE[0]}, {INPUT_SIZE[1]}) uint8, got "
            f"{images.shape} {images.dtype}"
        )
    n = images.shape[0]
    spacing = fs.spacing
    records: list[dict[str, Any]] = []
    if meta is not None and meta.dtype.names:
        names = meta.dtype.names
        records = [{k: meta[k][i].item() for k in names} for i in range(n)]
    rows = np.stack([_metrics().surface_from_mask(m) for m in masks])
    return SimulatedSet(images, masks, rows, spacing, records)


def _concat(sets: Sequence[SimulatedSet]) -> SimulatedSet:
    return SimulatedSet(
        np.concatenate([s.images for s in sets]),
        np.concatenate([s.masks for s in sets]),
        np.concatenate([s.rows for s in sets]),
        np.concatenate([s.spacing for s in sets]),
        [m for s in sets for m in s.meta],
    )


def have_datasets() -> bool:
    """Whether ``usacq.datasets.make_training_set`` is installed."""
    try:
        from usacq.datasets import make_training_set  # noqa: F401
    except ImportError:
        return False
    return True


def datasets_frames(
    name: str,
    n_frames: int,
    seed: int,
    cache: str | os.PathLike[str],
    progress: bool = False,
    **parameters: Any,
) -> SimulatedSet:
    """``usacq.datasets.make_training_set(name=name, ...)``, generated once into ``cache``.

    The folder is ``cache/<name>_n<N>_s<seed>_<hash of the resolved parameters>`` (the
    registered defaults included, so a change to the data set's definition never reads a
    stale cache); an existing ``frames.npz`` there is read back instead of generating again.
    """
    from usacq.datasets import get_dataset, make_training_set

    resolved = get_dataset(name).resolved(False, n_frames=n_frames, **parameters)
    blob = json.dumps(resolved, sort_keys=True, default=str).encode()
    tag = f"{name}_n{n_frames}_s{seed}_{hashlib.sha1(blob).hexdigest()[:8]}"
    folder = Path(cache) / tag
    npz = folder / "frames.npz"
    if not npz.is_file():
        npz = Path(
            make_training_set(
                folder, n_frames=n_frames, seed=seed, progress=progress, name=name, **parameters
            )
        )
    return load_frames_npz(npz)


def _default_seed(name: str, fallback: int) -> int:
    try:
        from usacq.datasets import get_dataset
    except ImportError:
        return fallback
    return int(get_dataset(name).seed)


def _job(kind: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> SimulatedSet:
    if kind == "datasets":
        return datasets_frames(*args, **kwargs)
    return simulate_set(*args, **kwargs)


def build_sets(
    n_frames: int,
    val_frames: int,
    seed: int,
    cache: str | os.PathLike[str],
    workers: int = 2,
    progress: bool = True,
    use_datasets: bool | None = None,
    train: bool = True,
    train_spec: DataSpec | None = None,
) -> dict[str, tuple[SimulatedSet, dict[str, Any]]]:
    """The training set and the three evaluation sets, generated in ``workers`` processes.

    By default (``use_datasets`` None or False), from the built-in generator: ``train``
    ``train_spec`` (default :data:`TRAIN_SPEC`; ``simulate_set`` in ``workers``
    processes), ``heldout``
    :data:`HELDOUT_SPEC`, ``robustness`` :data:`CONVEX_SPEC` and ``micro_convex``
    :data:`ROBUST_SPEC`, all on the network's grid.

    With ``use_datasets=True`` (``--datasets``; the first release's data, the default
    physics, squeezed frames):

    * ``train``: ``bone_training`` (linear probe; forearm, upper arm, leg, lower back;
      gain +-6 dB; speckle seeds ``[0, 1e6)``), in ``workers`` chunks of seeds
      ``seed * 1000 + k`` (chunks generate in parallel);
    * ``heldout``: the same distribution, seed ``seed * 1000 + 999`` (other poses and
      scenes) and speckle seeds ``[2e6, 3e6)`` (tissue never trained on);
    * ``robustness``: ``bone_heldout`` at its registered seed: the convex probe, gains
      6 to 12 dB outside nominal, speckle seeds ``[1e6, 2e6)``;
    * ``micro_convex``: :data:`ROBUST_SPEC` from :func:`simulate_set` (a third probe).

    ``train=False`` builds the evaluation sets only.

    Returns
    -------
    dict
        ``name -> (set, description)``.
    """
    ext = False if use_datasets is None else use_datasets
    jobs: dict[str, tuple[str, tuple[Any, ...], dict[str, Any], dict[str, Any]]] = {}
    chunks = max(1, min(workers, n_frames // 50 or 1)) if train else 0
    if ext:
        sizes = [n_frames // chunks + (k < n_frames % chunks) for k in range(chunks)]
        for k, n in enumerate(sizes):
            jobs[f"train:{k}"] = (
                "datasets",
                ("bone_training", n, seed * 1000 + k, cache),
                {"progress": progress and k == 0},
                {"source": "usacq.datasets", "name": "bone_training", "seed": seed * 1000 + k},
            )
        held = {"speckle_seeds": [2_000_000, 3_000_000]}
        jobs["heldout"] = (
            "datasets",
            ("bone_training", val_frames, seed * 1000 + 999, cache),
            held,
            {"source": "usacq.datasets", "name": "bone_training", "seed": seed * 1000 + 999,
             **held},
        )
        rseed = _default_seed("bone_heldout", 8)
        jobs["robustness"] = (
            "datasets",
            ("bone_heldout", val_frames, rseed, cache),
            {},
            {"source": "usacq.datasets", "name": "bone_heldout", "seed": rseed},
        )
    tspec = TRAIN_SPEC if train_spec is None else train_spec
    builtin_train: SimulatedSet | None = None
    if not ext and train:  # its own pool of ``workers`` processes
        builtin_train = simulate_set(tspec, n_frames, seed, workers, progress, cache)
    if not ext:
        for key, spec in (("heldout", HELDOUT_SPEC), ("robustness", CONVEX_SPEC)):
            jobs[key] = (
                "sim",
                (spec, val_frames, seed),
                {"workers": 1, "progress": False, "cache": cache},
                {"source": "usacq.train_cnn.simulate_set", **spec.to_dict(), "seed": seed},
            )
    jobs["micro_convex"] = (
        "sim",
        (ROBUST_SPEC, val_frames, seed),
        {"workers": 1, "progress": False, "cache": cache},
        {"source": "usacq.train_cnn.simulate_set", **ROBUST_SPEC.to_dict(), "seed": seed,
         "probe": asdict(_robust_probe())},
    )
    results: dict[str, SimulatedSet] = {}
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            futs = {k: pool.submit(_job, kind, a, kw) for k, (kind, a, kw, _) in jobs.items()}
            results = {k: f.result() for k, f in futs.items()}
    else:
        results = {k: _job(kind, a, kw) for k, (kind, a, kw, _) in jobs.items()}
    train_parts = [results[k] for k in jobs if k.startswith("train:")]
    out: dict[str, tuple[SimulatedSet, dict[str, Any]]] = {}
    if builtin_train is not None:
        out["train"] = (
            builtin_train,
            {"source": "usacq.train_cnn.simulate_set", **tspec.to_dict(), "seed": seed},
        )
    elif train_parts:
        out["train"] = (
            _concat(train_parts),
            {"chunks": [jobs[k][3] for k in jobs if k.startswith("train:")]},
        )
    for key in ("heldout", "robustness", "micro_convex"):
        out[key] = (results[key], jobs[key][3])
    return out


# --------------------------------------------------------------------------- augmentation


def augment(
    images: torch.Tensor,
    masks: torch.Tensor,
    gen: torch.Generator,
    crop: int | None = None,
    normalisation: str = "percentile",
    inputs: tuple[str, ...] = ("image",),
    speckle_grain: float = SPECKLE_GRAIN,
    input_blur_mm: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random appearance and geometry changes of a training batch (torch only).

    Parameters
    ----------
    images : (B, H, W) uint8
        Frames on the network's grid (:data:`bone_eval.cnn.GRID_SPACING`).
    masks : (B, H, W) bool
    gen : torch.Generator
        All draws come from it (reproducible).
    crop : int, optional
        Cut a random ``crop x crop`` window of every frame (a multiple of the network's
        stride); default the whole frame.
    normalisation : str
        :func:`bone_eval.cnn.normalise` mode applied last (as the detector does).
    inputs : tuple of str
        Input channels (:func:`bone_eval.cnn.network_input`), made last from the
        augmented frames (the filter maps see what the network sees).
    speckle_grain : float
        Probability of the pixel-scale speckle grain per frame; 0 draws nothing (the
        recipe before it, bit for bit).
    input_blur_mm : float
        The network's input filter (:func:`bone_eval.cnn.low_pass`), applied last to the
        whole frame, before the crop, as the detector applies it (0: none).

    Returns
    -------
    x : (B, C, h, w) float32, normalised
    y : (B, 1, h, w) float32 in {0, 1}

    Notes
    -----
    Geometry (image and mask together): horizontal flip (p 0.5); zoom 0.8-1.25, aspect
    +-15 %, rotation +-12 deg (in-plane tilt) and a shift of +-30 % in depth (bones
    shallower and deeper; p 0.7; borders fill black as outside a fan); an anechoic
    standoff (gel pad) of 1.5-10 mm pushed in above the frame (p 0.3: rows of faint
    noise, the frame moves down). Physics of appearance, inside the imaged area (grey >
    0): reverberation (p 0.25: a copy of the frame at twice the depth of its brightest
    shallow interface, 0.1-0.35 of its amplitude, added in linear amplitude), a TGC
    mismatch (a depth ramp of +-40 grey levels, p 0.5), gain as a grey offset of +-45
    levels, dynamic range (grey distance from white x 0.75-1.3), gamma 0.7-1.5, a
    pixel-scale speckle grain (p ``speckle_grain``: log-Rayleigh, 5.57 dB x 0.5-1 at a
    display range of 45-75 dB, i.e. 9-32 grey levels, cell 0-0.8 px), an anisotropic
    Gaussian PSF blur (p 0.35, sigma up to 1.2 rows axially and 2.5 columns laterally),
    Gaussian noise up to 12 levels (p 0.5).
    """
    b, h, w = images.shape
    g = images.to(torch.float32)[:, None]
    y = masks.to(torch.float32)[:, None]

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=gen)

    def p(prob: float) -> torch.Tensor:
        return torch.rand(b, generator=gen) < prob

    flip = p(0.5)
    g = torch.where(flip[:, None, None, None], g.flip(-1), g)
    y = torch.where(flip[:, None, None, None], y.flip(-1), y)
    geo = p(0.7)
    zoom = torch.where(geo, u(0.8, 1.25, b), torch.ones(b))
    aspect = torch.where(geo, u(0.85, 1.15, b), torch.ones(b))
    rot = torch.where(geo, u(-12.0, 12.0, b), torch.zeros(b)) * (math.pi / 180.0)
    sx, sy = 1.0 / (zoom * aspect.sqrt()), 1.0 / (zoom / aspect.sqrt())
    tx = torch.where(geo, u(-0.2, 0.2, b), torch.zeros(b))
    ty = torch.where(geo, u(-0.3, 0.3, b), torch.zeros(b))
    if bool(geo.any()):
        theta = torch.zeros(b, 2, 3)
        c, s_ = torch.cos(rot), torch.sin(rot)
        theta[:, 0, 0], theta[:, 0, 1] = sx * c, -sy * s_ * (h / w)
        theta[:, 1, 0], theta[:, 1, 1] = sx * s_ * (w / h), sy * c
        theta[:, 0, 2], theta[:, 1, 2] = tx, ty
        grid = F.affine_grid(theta, [b, 1, h, w], align_corners=False)
        g = F.grid_sample(g, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        y = (F.grid_sample(y, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
             >= 0.5).float()
    standoff = p(0.3)
    shift = (u(1.5e-3, 10e-3, b) / GRID_SPACING[1]).round().long()
    for i in torch.nonzero(standoff).flatten().tolist():
        k = int(shift[i])
        g[i, :, k:] = g[i, :, : h - k].clone()
        y[i, :, k:] = y[i, :, : h - k].clone()
        y[i, :, :k] = 0.0
        floor = float(u(1.0, 10.0, 1))
        g[i, :, :k] = floor * torch.rand(1, k, w, generator=gen)
        g[i, :, :k, :] *= (g[i, :, k : k + 1, :] > 0.5).float()  # only inside the fan
    inside = g > 0.5
    reverb = p(0.25)
    for i in torch.nonzero(reverb).flatten().tolist():
        amp = 10.0 ** ((g[i] / 255.0 - 1.0) * 3.0)  # 60 dB display: grey -> amplitude
        prof = amp[0, : h // 4].mean(dim=1)
        z0 = int(torch.argmax(prof)) + 1
        if 2 * z0 >= h:
            continue
        echo = torch.zeros_like(amp)
        echo[:, z0:] = amp[:, : h - z0]  # the interface's echo arrives again at 2 z0
        amp = amp + float(u(0.1, 0.35, 1)) * echo
        g[i] = torch.clamp(255.0 * (1.0 + torch.log10(amp) / 3.0), 0.0, 255.0)
    ramp = torch.linspace(-0.5, 0.5, h)[None, None, :, None]
    tgc = torch.where(p(0.5), u(-40.0, 40.0, b), torch.zeros(b))[:, None, None, None]
    g = g + tgc * ramp
    offset = u(-45.0, 45.0, b, 1, 1, 1)
    dr = u(0.75, 1.3, b, 1, 1, 1)
    gamma = u(0.7, 1.5, b, 1, 1, 1)
    v = 255.0 - (255.0 - g) * dr + offset
    v = 255.0 * (v.clamp(0.0, 255.0) / 255.0) ** gamma
    # speckle sampled at the pixel pitch: an envelope whose speckle cell is smaller than a
    # pixel (a fine PSF, point-sampled envelope) carries a pixel-scale log-Rayleigh grain,
    # 5.57 dB standard deviation (Burckhardt 1978), i.e. 255 * 5.57 / DR grey levels at a
    # display dynamic range DR of 45-75 dB; its cell 0-0.8 px (Gaussian-correlated)
    grain = p(speckle_grain) if speckle_grain > 0 else torch.zeros(b, dtype=torch.bool)
    for i in torch.nonzero(grain).flatten().tolist():
        ray = torch.sqrt(-torch.log(torch.rand(1, h, w, generator=gen).clamp_min(1e-12)))
        field = 20.0 * torch.log10(ray.clamp_min(1e-6))
        field = field - float(field.mean())
        cell = float(u(0.0, 0.8, 1))
        if cell > 0.2:
            kg = _gauss(cell)
            pad = kg.numel() // 2
            field = F.conv2d(F.pad(field[None], (pad, pad, 0, 0), mode="replicate"),
                             kg[None, None, None, :])
            field = F.conv2d(F.pad(field, (0, 0, pad, pad), mode="replicate"),
                             kg[None, None, :, None])[0]
            field = field * (5.57 / float(field.std().clamp_min(1e-6)))
        dr_db = float(u(45.0, 75.0, 1))
        v[i] = v[i] + (255.0 / dr_db) * field * float(u(0.5, 1.0, 1))
    for i in torch.nonzero(p(0.35)).flatten().tolist():
        sa, sl = float(u(0.3, 1.2, 1)), float(u(0.3, 2.5, 1))
        ka, kl = _gauss(sa), _gauss(sl)
        vi = F.conv2d(F.pad(v[i : i + 1], (0, 0, ka.numel() // 2, ka.numel() // 2),
                            mode="replicate"), ka[None, None, :, None])
        v[i : i + 1] = F.conv2d(F.pad(vi, (kl.numel() // 2, kl.numel() // 2, 0, 0),
                                      mode="replicate"), kl[None, None, None, :])
    noisy = (torch.rand(b, 1, 1, 1, generator=gen) < 0.5).float()
    sigma = u(0.0, 12.0, b, 1, 1, 1) * noisy
    v = v + sigma * torch.randn(v.shape, generator=gen)
    v = torch.where(inside, v.clamp(0.0, 255.0), torch.zeros_like(v))
    if input_blur_mm > 0:
        v = low_pass(v[:, 0], input_blur_mm)[:, None]
    if crop is not None and (crop < h or crop < w):
        ch, cw = min(crop, h), min(crop, w)
        r0 = torch.randint(0, h - ch + 1, (b,), generator=gen)
        c0 = torch.randint(0, w - cw + 1, (b,), generator=gen)
        v = torch.stack([v[i, :, r0[i] : r0[i] + ch, c0[i] : c0[i] + cw] for i in range(b)])
        y = torch.stack([y[i, :, r0[i] : r0[i] + ch, c0[i] : c0[i] + cw] for i in range(b)])
    return network_input(v[:, 0], normalisation, inputs), y


def _gauss(sigma: float) -> torch.Tensor:
    r = max(int(math.ceil(2.5 * sigma)), 1)
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def dice_bce_loss(logits: torch.Tensor, target: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """``BCE + (1 - soft Dice)``, Dice over the whole batch (frames without bone included)."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    dice = (2 * inter + smooth) / (p.sum() + target.sum() + smooth)
    return bce + (1 - dice)


# --------------------------------------------------------------------------- evaluation


def _metrics() -> Any:
    from bone_eval import metrics

    return metrics


def _aggregate(scores: Sequence[Any]) -> dict[str, Any]:
    """Micro precision / recall / F1 over all columns, frame means, mean distance."""
    det = sum(s.detected for s in scores)
    tru = sum(s.truth for s in scores)
    tp_det = sum(s.precision * s.detected for s in scores if s.detected)
    tp_tru = sum(s.recall * s.truth for s in scores if s.truth)
    p = tp_det / det if det else math.nan
    r = tp_tru / tru if tru else math.nan
    f1 = 2 * p * r / (p + r) if det and tru and p + r > 0 else 0.0 if det or tru else math.nan
    f1s = [s.f1 for s in scores if math.isfinite(s.f1)]
    msd = [s.mean_distance_mm for s in scores if math.isfinite(s.mean_distance_mm)]
    empty_ok = sum(1 for s in scores if s.truth == 0 and s.detected == 0)
    empty = sum(1 for s in scores if s.truth == 0)
    return {
        "frames": len(scores),
        "precision": _f(p),
        "recall": _f(r),
        "f1": _f(f1),
        "frame_mean_f1": _f(float(np.mean(f1s)) if f1s else math.nan),
        "mean_distance_mm": _f(float(np.mean(msd)) if msd else math.nan),
        "frames_without_bone": empty,
        "frames_without_bone_correct": empty_ok,
    }


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def evaluate_detector(
    detect: Callable[[NDArray[np.uint8], NDArray[np.float64]], NDArray[np.float64]],
    data: SimulatedSet,
    tolerance_mm: float = 1.0,
) -> dict[str, Any]:
    """Surface precision / recall / F1 (micro, over columns) and mean distance of a detector.

    ``detect(images (N, H, W), spacing (N, 2)) -> (N, W)`` rows.
    """
    m = _metrics()
    t0 = time.perf_counter()
    rows = detect(data.images, data.spacing)
    dt = time.perf_counter() - t0
    scores = [
        m.surface_scores(rows[i], data.rows[i], data.spacing[i], tolerance_mm)
        for i in range(len(data))
    ]
    out = _aggregate(scores)
    out["tolerance_mm"] = tolerance_mm
    out["ms_per_frame"] = 1e3 * dt / max(len(data), 1)
    return out


def _dice(prob: NDArray[np.float32], masks: NDArray[np.bool_], threshold: float) -> float:
    seg = prob >= threshold
    inter = np.logical_and(seg, masks).sum()
    tot = seg.sum() + masks.sum()
    return float(2 * inter / tot) if tot else 1.0


def _predict(
    model: UNet, images: NDArray[np.uint8], batch: int = 32, normalisation: str = "percentile",
    inputs: tuple[str, ...] = ("image",), input_blur_mm: float = 0.0,
) -> NDArray[np.float32]:
    model.eval()
    out = np.empty(images.shape, dtype=np.float32)
    with torch.inference_mode():
        for a in range(0, images.shape[0], batch):
            g = low_pass(torch.from_numpy(images[a : a + batch]), input_blur_mm)
            x = network_input(g, normalisation, inputs)
            out[a : a + x.shape[0]] = torch.sigmoid(model(x))[:, 0].numpy()
    return out


def _cnn_rows(prob: NDArray[np.float32], threshold: float) -> NDArray[np.float64]:
    return np.stack([surface_from_probability(p, threshold) for p in prob])


def validate(
    model: UNet, data: SimulatedSet, threshold: float = 0.5, normalisation: str = "percentile",
    inputs: tuple[str, ...] = ("image",), input_blur_mm: float = 0.0,
) -> dict[str, Any]:
    """Pixel Dice of the bone area and the surface scores of the model on a set.

    ``inputs``: the model's input channels (:func:`bone_eval.cnn.network_input`);
    ``input_blur_mm``: its input filter (:func:`bone_eval.cnn.low_pass`).
    """
    t0 = time.perf_counter()
    prob = _predict(model, data.images, normalisation=normalisation, inputs=inputs,
                    input_blur_mm=input_blur_mm)
    dt = time.perf_counter() - t0
    rows = _cnn_rows(prob, threshold)
    m = _metrics()
    scores = [m.surface_scores(rows[i], data.rows[i], data.spacing[i]) for i in range(len(data))]
    out = _aggregate(scores)
    out["dice"] = _dice(prob, data.masks, threshold)
    out["ms_per_frame"] = 1e3 * dt / max(len(data), 1)
    return out


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of :func:`train`."""

    epochs: int = 6
    batch: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    log_every: int = 10
    crop: int = 192
    normalisation: str = "percentile"
    inputs: tuple[str, ...] = ("image",)
    speckle_grain: float = SPECKLE_GRAIN
    input_blur_mm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", check_inputs(self.inputs))
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(
                f"normalisation: expected one of {NORMALISATIONS}, got {self.normalisation!r}"
            )
        if isinstance(self.crop, bool) or not isinstance(self.crop, int) or self.crop % 32:
            raise ValueError(f"crop: expected a multiple of 32 pixels, got {self.crop!r}")
        for key in ("epochs", "batch", "log_every", "crop"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{key}: expected an integer >= 1, got {v!r}")
        for key in ("lr", "weight_decay"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{key}: expected a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.input_blur_mm) and 0.0 <= self.input_blur_mm <= 2.0):
            raise ValueError(f"input_blur_mm: expected 0 .. 2 mm, got {self.input_blur_mm!r}")
        if not (math.isfinite(self.speckle_grain) and 0.0 <= self.speckle_grain <= 1.0):
            raise ValueError(
                f"speckle_grain: expected a probability in [0, 1], got {self.speckle_grain!r}"
            )


def seed_everything(seed: int) -> torch.Generator:
    """Seed python, numpy and torch; return the augmentation generator."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - for any library drawing from the global state
    torch.manual_seed(seed)
    gen = torch.Generator()
    gen.manual_seed(seed + 1)
    return gen


def train(
    data: SimulatedSet,
    config: TrainConfig,
    model_config: UNetConfig | None = None,
    val: SimulatedSet | None = None,
    progress: bool = True,
) -> tuple[UNet, dict[str, Any]]:
    """Train a :class:`UNet` on ``data``; returns the model and the history.

    The history holds the mean loss of every ``log_every`` steps, the per-epoch mean
    loss, the learning rate and (with ``val``) per-epoch validation Dice / F1.
    """
    gen = seed_everything(config.seed)
    model = UNet(model_config)
    if model.config.in_channels != len(config.inputs):
        raise ValueError(
            f"model_config.in_channels {model.config.in_channels} != {len(config.inputs)} "
            f"inputs {config.inputs}"
        )
    n = len(data)
    steps_per_epoch = max(n // config.batch, 1)
    total = steps_per_epoch * config.epochs
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=config.lr, total_steps=total, pct_start=0.15
    )
    images = torch.from_numpy(np.ascontiguousarray(data.images))
    masks = torch.from_numpy(np.ascontiguousarray(data.masks))
    hist: dict[str, Any] = {"step": [], "loss": [], "lr": [], "epoch_loss": [], "val": []}
    bar = tqdm(total=total, desc="train", unit="step", disable=not progress)
    t0 = time.perf_counter()
    step = 0
    for epoch in range(config.epochs):
        model.train()
        order = torch.randperm(n, generator=gen)
        run, ep_sum = [], 0.0
        for k in range(steps_per_epoch):
            idx = order[k * config.batch : (k + 1) * config.batch]
            x, y = augment(images[idx], masks[idx], gen, config.crop, config.normalisation,
                           config.inputs, config.speckle_grain, config.input_blur_mm)
            loss = dice_bce_loss(model(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            v = float(loss.detach())
            run.append(v)
            ep_sum += v
            if len(run) == config.log_every or k == steps_per_epoch - 1:
                hist["step"].append(step)
                hist["loss"].append(float(np.mean(run)))
                hist["lr"].append(float(sched.get_last_lr()[0]))
                run = []
            bar.set_postfix(epoch=epoch + 1, loss=f"{v:.3f}")
            bar.update(1)
        hist["epoch_loss"].append(ep_sum / steps_per_epoch)
        if val is not None:
            res = validate(model, val, normalisation=config.normalisation, inputs=config.inputs,
                           input_blur_mm=config.input_blur_mm)
            res["epoch"] = epoch + 1
            res["elapsed_s"] = time.perf_counter() - t0
            hist["val"].append({k: res[k] for k in ("epoch", "dice", "f1", "elapsed_s")})
            bar.write(
                f"epoch {epoch + 1}: loss {hist['epoch_loss'][-1]:.4f}  val dice "
                f"{res['dice']:.3f}  F1 {res['f1']}"
            )
    bar.close()
    hist["train_s"] = time.perf_counter() - t0
    hist["steps"] = step
    model.eval()
    return model, hist


# --------------------------------------------------------------------------- command line


def _classical() -> Any | None:
    try:
        from bone_eval.detectors import ClassicalDetector

        det = ClassicalDetector()
        det.detect(np.zeros((64, 64), dtype=np.uint8), (1.5e-4, 1.5e-4))
    except Exception:  # noqa: BLE001 - absent module or dependency: no comparison
        return None
    return det


def _rows_of(det: Any) -> Callable[[NDArray[np.uint8], NDArray[np.float64]], NDArray[np.float64]]:
    def run(images: NDArray[np.uint8], spacing: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([det.detect(images[i], tuple(spacing[i])) for i in range(len(images))])

    return run


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m usacq.train_cnn", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--out", required=True, type=Path, help="weights file to write (.pt)")
    ap.add_argument("--frames", type=int, default=1800, help="training frames (default 1800)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--val-frames", type=int, default=200, help="frames per evaluation set")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--workers", type=int, default=2, help="data generation processes")
    ap.add_argument("--data", type=Path, help="training frames.npz instead of generating")
    ap.add_argument("--val-data", type=Path,
                    help="held-out frames.npz; then no other evaluation set is generated")
    ap.add_argument("--datasets", action="store_true",
                    help="train on usacq.datasets' bone_training (the default physics, "
                         "frames squeezed to 256 x 256) instead of the varied built-in set")
    ap.add_argument("--crop", type=int, default=192,
                    help="training crop, pixels (a multiple of 32; default 192)")
    ap.add_argument("--cache", type=Path, default=Path("build/bone_cnn"),
                    help="folder for the generated sets (default build/bone_cnn)")
    ap.add_argument("--no-classical", action="store_true", help="skip the classical comparison")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--inputs", default="image",
                    help="comma-separated input channels, 'image' first, then any of "
                         "symmetry, shadow (the classical filter maps; default image)")
    ap.add_argument("--input-blur-mm", type=float, default=0.0,
                    help="the network's input filter: Gaussian low-pass of this standard "
                         "deviation (mm) before the normalisation, in training and at "
                         "inference (stored in the weights; default 0: none)")
    ap.add_argument("--speckle-grain", type=float, default=SPECKLE_GRAIN,
                    help="probability of the pixel-scale speckle grain augmentation per frame "
                         f"(default {SPECKLE_GRAIN:g}; 0: none)")
    ap.add_argument("--scenes", help="comma-separated usacq.sim scenes to train on instead of "
                    "TRAIN_SPEC's (e.g. to add shin)")
    a = ap.parse_args(argv)
    for key in ("frames", "epochs", "batch", "val_frames", "threads", "workers"):
        if getattr(a, key) < 1:
            ap.error(f"--{key.replace('_', '-')}: expected an integer >= 1")
    if not 0.0 <= a.input_blur_mm <= 2.0:
        ap.error(f"--input-blur-mm: expected 0 .. 2 mm, got {a.input_blur_mm!r}")
    if not 0.0 <= a.speckle_grain <= 1.0:
        ap.error(f"--speckle-grain: expected a probability in [0, 1], got {a.speckle_grain!r}")
    try:
        inputs = check_inputs([n.strip() for n in a.inputs.split(",") if n.strip()])
    except ValueError as exc:
        ap.error(f"--inputs: {exc}")
    train_spec = TRAIN_SPEC
    if a.scenes is not None:
        from usacq.sim.scenes import SceneError, check_scenes

        try:
            names = check_scenes(n.strip() for n in a.scenes.split(",") if n.strip())
        except SceneError as exc:
            ap.error(f"--scenes: {exc}")
        train_spec = dataclasses.replace(TRAIN_SPEC, scenes=names)
    torch.set_num_threads(a.threads)
    progress = not a.quiet
    t0 = time.perf_counter()
    if a.val_data is not None:
        sets = {"heldout": (load_frames_npz(a.val_data), {"source": str(a.val_data)})}
        if a.data is None:
            sets["train"] = build_sets(
                a.frames, 1, a.seed, a.cache, 1, progress, True if a.datasets else None,
                train_spec=train_spec,
            )["train"]
    else:
        sets = build_sets(
            a.frames, a.val_frames, a.seed, a.cache, a.workers, progress,
            True if a.datasets else None, train=a.data is None, train_spec=train_spec,
        )
    if a.data is not None:
        data, data_info = load_frames_npz(a.data), {"source": str(a.data)}
    else:
        data, data_info = sets.pop("train")
    val = sets["heldout"][0]
    t_data = time.perf_counter() - t0
    cfg = TrainConfig(epochs=a.epochs, batch=a.batch, lr=a.lr, seed=a.seed, crop=a.crop,
                      inputs=inputs, speckle_grain=a.speckle_grain,
                      input_blur_mm=a.input_blur_mm)
    mcfg = UNetConfig(in_channels=len(inputs))
    model, hist = train(data, cfg, mcfg, val, progress)
    norm = cfg.normalisation
    results: dict[str, Any] = {
        k: {"cnn": validate(model, s, normalisation=norm, inputs=cfg.inputs,
                            input_blur_mm=cfg.input_blur_mm)}
        for k, (s, _) in sets.items()
    }
    classical = None if a.no_classical else _classical()
    if classical is not None:
        for k, (s, _) in sets.items():
            results[k]["classical"] = evaluate_detector(_rows_of(classical), s)
    n_params = count_parameters(model)
    summary = {
        "parameters": n_params,
        "frames": len(data),
        "epochs": cfg.epochs,
        "seed": cfg.seed,
        **{f"{k}_f1": results[k]["cnn"]["f1"] for k in results},
    }
    out = save_weights(a.out, model, threshold=0.5, summary=summary, normalisation=norm,
                       inputs=cfg.inputs, input_blur_mm=cfg.input_blur_mm)
    # the shipped inference path (fused batch norm) on the held-out set
    det = CNNDetector(weights=out, device="cpu", num_threads=a.threads)
    results["heldout"]["cnn_detector"] = evaluate_detector(
        lambda im, sp: det.detect_batch(im, sp), val
    )
    report = {
        "command": " ".join(["python -m usacq.train_cnn", *(argv or sys.argv[1:])]),
        "weights": str(out),
        "weights_bytes": out.stat().st_size,
        "model": {"architecture": "UNet", **mcfg.to_dict(), "parameters": n_params,
                  "input_size": list(INPUT_SIZE), "normalisation": norm, "inputs": list(cfg.inputs),
                  "input_blur_mm": cfg.input_blur_mm, "grid_spacing_m": list(GRID_SPACING)},
        "training": {**asdict(cfg), "loss": "BCE + soft Dice (batch)",
                     "optimizer": "AdamW, one-cycle lr", "threads": a.threads,
                     "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                     "train_s": hist["train_s"], "steps": hist["steps"], "data_s": t_data,
                     "total_s": time.perf_counter() - t0},
        "data": {
            "train": {**data_info, "frames": len(data),
                      "frames_with_bone": _with_bone(data),
                      "bone_pixel_fraction": float(data.masks.mean())},
            **{k: {**info, "frames": len(s), "frames_with_bone": _with_bone(s)}
               for k, (s, info) in sets.items()},
            "ground_truth": "surface = centre of the first run of the annotated band per column "
                            "(bone_eval.metrics.surface_from_mask)",
        },
        "loss_curve": {"step": hist["step"], "loss": hist["loss"], "lr": hist["lr"],
                       "epoch_loss": hist["epoch_loss"]},
        "validation_per_epoch": hist["val"],
        "results": results,
        "environment": {"python": platform.python_version(), "torch": torch.__version__,
                        "numpy": np.__version__, "machine": platform.machine(),
                        "cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
    }
    rep = out.with_suffix(".json")
    rep.write_text(json.dumps(report, indent=2, allow_nan=False, default=_jsonable) + "\n")
    out.with_suffix(".md").write_text(training_card(report))
    print(json.dumps({"weights": str(out), "report": str(rep), "results": results}, indent=2))
    return 0


def training_card(report: dict[str, Any]) -> str:
    """The weights' training card (markdown) from :func:`main`'s JSON report."""
    tr, mo, data = report["training"], report["model"], report["data"]
    spec = data["train"]
    lines = [
        "# Training card: bone U-Net (`bone_eval/weights/unet_bone.pt`)",
        "",
        f"Rebuilt with `{report['command']}` (torch {report['environment']['torch']}, "
        f"{report['environment']['cpus']} CPUs, load {report['environment']['load_average']}).",
        "",
        "## Model",
        f"- U-Net, channels {mo['channels']}, bottleneck {mo['bottleneck']}, stem stride "
        f"{mo['stem_stride']}, {mo['norm']} norm, {mo['parameters']} parameters.",
        f"- Input: one grey channel on a {mo['grid_spacing_m'][0] * 1e3:g} x "
        f"{mo['grid_spacing_m'][1] * 1e3:g} mm grid (every frame is resampled there by its "
        "spacing, padded and tiled), "
        + (f"low-passed by a Gaussian of {mo['input_blur_mm']:g} mm (`bone_eval.cnn.low_pass`), "
           if mo.get("input_blur_mm", 0.0) > 0 else "")
        + "normalised per frame by "
        f"`{mo['normalisation']}` (1st and 99.5th grey-level percentiles to -1 and +1)"
        + ("." if list(mo.get("inputs", ["image"])) == ["image"] else
           f"; beside it the classical detector's filter maps {mo['inputs'][1:]} of the same "
           "frame, in [-1, 1] (`bone_eval.cnn.network_input`)."),
        "- Output: the probability of the annotated bone band (1.5 mm centred on the visible "
        "surface); the surface is the probability-weighted centre of the first run per column.",
        "",
        "## Data (only `usacq.sim`; no other image source is ever trained or tuned on)",
        f"- {spec['frames']} frames ({spec['frames_with_bone']} with bone), sweeps of the "
        "built-in generator `usacq.train_cnn.simulate_set` with `TRAIN_SPEC` (its scenes "
        "replaced where `--scenes` was given):",
    ]
    for key in ("probes", "scenes", "gain_db", "dynamic_range_db", "frequency_scale",
                "fractional_bandwidth", "speckle_cell", "nominal_attenuation", "noise_db",
                "bone_tail", "bone_tail_level", "skin_db", "fat_db", "tissue_backscatter_db",
                "bone_facet_slope", "no_skin", "depth_linear", "depth_convex",
                "out_of_plane_deg", "in_plane_deg"):
        if key in spec:
            lines.append(f"  - `{key}`: {spec[key]}")
    lines += [
        "- Augmentation (`usacq.train_cnn.augment`, torch only, per batch): flip, zoom, "
        "aspect, in-plane rotation +-12 deg, depth shift +-30 %, anechoic standoff 1.5-10 mm "
        "(p 0.3), reverberation (p 0.25), TGC ramp, gain, dynamic range, gamma, pixel-scale "
        f"speckle grain (p {tr.get('speckle_grain', 0.0):g}), anisotropic PSF blur, noise; "
        f"random {tr.get('crop')} x {tr.get('crop')} crops.",
        "",
        "## Training",
        f"- {tr['epochs']} epochs, batch {tr['batch']}, {tr['steps']} steps, {tr['optimizer']}, "
        f"lr {tr['lr']}, weight decay {tr['weight_decay']}, loss {tr['loss']}, seed "
        f"{tr['seed']}, {tr['threads']} threads: {tr['train_s'] / 60:.1f} min of training "
        f"after {tr['data_s'] / 60:.1f} min of data generation.",
        "",
        "## Results at training time (same generator, unseen tissue seeds)",
        "",
        "| set | frames | CNN F1 | CNN Dice | classical F1 |",
        "|---|---|---|---|---|",
    ]
    for k, r in report["results"].items():
        c = r.get("classical", {}).get("f1")
        lines.append(
            f"| {k} | {r['cnn']['frames']} | {_fmt(r['cnn']['f1'])} | "
            f"{_fmt(r['cnn'].get('dice'))} | {_fmt(c)} |"
        )
    lines += [
        "",
        "Held-out sources (physics beyond these ranges, another probe, an independent "
        "simulator): `docs/results/bone_cnn.md` (`benchmarks/bone_cnn.py`).",
        "",
    ]
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3f}"


def _with_bone(s: SimulatedSet) -> int:
    return int(s.masks.any(axis=(1, 2)).sum())


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple | set):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


if __name__ == "__main__":
    raise SystemExit(main())
