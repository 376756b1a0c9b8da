"""Named, seeded generators of the simulated data sets, each with a dataset card.

Python API::

    from usacq import datasets

    for info in datasets.list_datasets():
        print(info.name, info.size, info.time, info.summary)
    folder = datasets.make("tilt_study_forearm_linear", "data")  # data/tilt_study_forearm_linear/
    npz = datasets.make_training_set("data/bones", n_frames=500, seed=3)
    images, masks, meta = datasets.load_training_set(npz)

Command line: ``usacq datasets list [--json]`` / ``usacq datasets make NAME [--out DIR]
[--seed N] [--quick] [--no-progress]`` (:mod:`usacq.cli`); ``docs/datasets.md`` has the
overview and every data set has a card, ``datasets/<name>/README.md``.

Two kinds of generator:

``tilt_study``
    The bone-imaging tilt study of Jiang et al. (IEEE TIE 2021, Sec. II, Fig. 3): for each
    tilt ``theta_t`` a fresh simulated session (:meth:`usacq.acquisition.Session.simulated`)
    on a region, the ``normal_align`` plugin aligns the probe onto the surface normal and
    tilts it by ``theta_t`` (about ``x_tcp``: out of plane, the paper's case; or ``y_tcp``),
    then a compliant sweep at 5 N records a PLUS sequence (``<region>_tiltNN.igs.mha``),
    its ground truth (``.gt.npz``) and the alignment log (``.alignment.h5``).
``frames``
    Frames and bone masks straight from :class:`usacq.sim.bmode.UltrasoundSimulator` (no
    robot): random poses around bone-facing contact points of several scenes, random
    tilts, gains, frequencies and speckle seeds, resampled to a fixed size, in one
    ``frames.npz`` (for training and testing a CNN bone segmenter).

Every generator is deterministic under its seed (files carry no wall-clock time: the
alignment logs' ``created`` and the ``.npz`` entries are stamped ``SOURCE_DATE_EPOCH`` or
1980-01-01, so a seed gives byte-identical files) and writes ``out_dir/<name>/`` with a
``manifest.json`` (parameters, seed, software versions, per-file size and sha256).  A
folder is built beside the destination (``.<name>.<random>.partial``) and moved into place
when complete; an existing destination is replaced only if it is an earlier generation of
the same data set (our ``manifest.json``, for that name) holding nothing that manifest does
not list; anything else is refused before any work and nothing is deleted.

Decisions (the paper leaves them open; each is a parameter, recorded in the manifest):

* **View and sweep direction.**  The 50 mm sweep runs along the limb, where "the forearm
  surface is seen as flat" (Sec. II), and along the TCP axis the tilt turns about, which
  stays tangent to the skin: a tilt about the other axis would incline the sweep by
  ``theta_t`` (force tracking follows it, but the image plane would then cut the bone
  obliquely; the paper's eq. 15 spring lost contact within 50 mm at 20 deg).  So
  ``view="auto"`` gives, for the paper's out-of-plane tilt (about ``x_tcp``), the probe's
  long axis along the limb (the scenes' suggested heading: a longitudinal view of the
  long bone) and a sweep along ``x_tcp``; for an in-plane tilt
  (``tilt_axis="y"``), the probe across the limb (transverse view) and a sweep along
  ``y_tcp``.  Across a forearm the 50 mm face spans most of the limb and the simulated
  in-plane estimate is worse (5 deg against 1-2 deg).
* **Contact point.**  :func:`bone_contact_point` scans the cross-section at the middle of
  the sweep for the skin point whose inward normal meets the named bone head-on (the
  crest of the radius / tibia / humerus), so that ``theta_t = 0`` images the bone at
  normal incidence; the sweep starts half its length before that station.
* **Placement.**  Over the crest of the radius the skin slopes by about 36 deg; with the
  forearm and leg scenes at their bundled placement (0.65 m and 0.55 m in front of the
  simulated arm, limb axis along base y) that orientation is outside the arm's workspace,
  so these studies place the same scene (same anatomy, meshes rebuilt) at 0.35 m with the limb
  axis reversed (``placement``), where the alignment and every tilt are reachable.
* **Tilt direction.**  ``theta_t`` is applied with the sign ``tilt_sign`` (+1): the other
  side would add the skin slope to the tilt and leave the workspace at 20 deg.
* **Same tissue in every sweep.**  All sweeps of a study use the study's seed (same
  scatterers, same sensor noise, same start pose): the sweeps differ by ``theta_t`` only.
* **195 frames over 50 mm.**  The sweep runs at ``length * rate / (frames - 1)``
  (5.155 mm/s at 20 Hz); the session records the still frames before and after the
  motion too, and the file keeps the ``frames`` consecutive frames from the last still
  one (``manifest.json`` gives the span actually covered).  ``evaluate = [i0, i1)`` is
  the central ``middle_fraction`` of the frames: all of them by default (the paper
  evaluated "the middle of each sweep", ``middle_fraction = 0.5``; cropping would hide
  frames that lost contact, which the tilt study counts instead).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DATASETS",
    "MANIFEST_VERSION",
    "META_DTYPE",
    "BoneContact",
    "DatasetInfo",
    "bone_contact_point",
    "get_dataset",
    "list_datasets",
    "load_training_set",
    "describe",
    "make",
    "make_training_set",
    "study_scene",
    "verify_manifest",
]

#: Version of the ``manifest.json`` layout.
MANIFEST_VERSION = 1

_REPO_ROOT = Path(__file__).resolve().parents[1]

DEG = math.pi / 180.0


# --------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class DatasetInfo:
    """A named data set: what it is and how its generator is called.

    Attributes
    ----------
    name : str
    summary : str
        One line.
    kind : {"tilt_study", "frames"}
        Which generator builds it.
    parameters : mapping
        Generator parameters (JSON-friendly; angles in degrees, lengths in metres).
    seed : int
        Default seed.
    size : str
        Approximate size on disk of the full data set.
    time : str
        Approximate generation time of the full data set (one core of the 2-core
        development machine).
    card : str
        Path of the dataset card, relative to the repository root.
    quick : mapping
        Parameter overrides of the tiny version (``make(..., quick=True)``: tests, CI).
    """

    name: str
    summary: str
    kind: str
    parameters: Mapping[str, Any] = field(compare=False)
    seed: int
    size: str
    time: str
    card: str
    quick: Mapping[str, Any] = field(compare=False, default_factory=dict)

    @property
    def card_path(self) -> Path:
        """Absolute path of the card in this checkout."""
        return _REPO_ROOT / self.card

    def resolved(self, quick: bool = False, **overrides: Any) -> dict[str, Any]:
        """Parameters of a run: defaults, then the quick overrides, then ``overrides``.

        Raises
        ------
        ValueError
            For a parameter this data set does not have.
        """
        unknown = sorted(set(overrides) - set(self.parameters))
        if unknown:
            raise ValueError(
                f"{self.name}: unknown parameter(s) {unknown}; known: {sorted(self.parameters)}"
            )
        out = _thaw(self.parameters)
        if quick:
            out.update(_thaw(self.quick))
        out.update(overrides)
        return out


def _freeze(d: Mapping[str, Any]) -> Mapping[str, Any]:
    return MappingProxyType(dict(d))


def _thaw(d: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(dict(d)))  # a deep, JSON-normalised copy


def _tilt_study(
    name: str,
    region: str,
    probe: str,
    bone: str,
    placement: dict[str, Any] | None,
    summary: str,
    size: str,
    duration: str,
    **changes: Any,
) -> DatasetInfo:
    params: dict[str, Any] = {
        "region": region,
        "probe": probe,
        "bone": bone,
        "tilts_deg": [0.0, 5.0, 10.0, 15.0, 20.0],
        "tilt_axis": "x",
        "tilt_sign": 1,
        "frames": 195,
        "sweep_length_m": 0.05,
        "frame_rate_hz": 20.0,
        "force_n": 5.0,
        "protocol": "precise",
        "view": "auto",
        "placement": placement,
        "initial_offsets_deg": [-6.0, 4.0],
        "middle_fraction": 1.0,
        "max_slope_deg": 45.0,
        **changes,
    }
    # 10 frames at the speed of the full sweep (9 frame periods of 50 mm / 194)
    quick = {"tilts_deg": [0.0, 10.0], "frames": 10, "sweep_length_m": 0.05 * 9 / 194}
    return DatasetInfo(
        name,
        summary,
        "tilt_study",
        _freeze(params),
        seed=2021,
        size=size,
        time=duration,
        card=f"datasets/{name}/README.md",
        quick=_freeze(quick),
    )


_SCENES_WITH_BONE = ["forearm", "upper_arm", "leg", "lower_back"]

_FRAMES_COMMON: dict[str, Any] = {
    "n_frames": 2000,
    "scenes": _SCENES_WITH_BONE,
    "probes": ["linear"],
    "size": [256, 256],
    "render_shape": [256, 512],
    "frames_per_config": 25,
    "gain_db": [[-6.0, 6.0]],
    "frequency_mhz": {"linear": [6.0, 9.0], "convex": [2.5, 4.5]},
    "speckle_seeds": [0, 1_000_000],
    "tilt_max_deg": 30.0,
    "transverse_fraction": 0.4,
    "heading_jitter_deg": 15.0,
    "along_mm": 30.0,
    "across_mm": 4.0,
    "indentation_mm": [1.5, 4.0],
}

_HELDOUT_CHANGES: dict[str, Any] = {
    "n_frames": 400,
    "probes": ["convex"],
    "gain_db": [[-12.0, -6.0], [6.0, 12.0]],
    "speckle_seeds": [1_000_000, 2_000_000],
}

DATASETS: Mapping[str, DatasetInfo] = MappingProxyType(
    {
        d.name: d
        for d in (
            _tilt_study(
                "tilt_study_forearm_linear",
                "forearm",
                "linear",
                "radius",
                {"origin": [0.35, 0.0, 0.125], "yaw_deg": -90.0},
                "Jiang et al. 2021 Fig. 3: forearm (radius), linear probe, 5 N, 50 mm sweeps of "
                "195 frames at theta_t = 0, 5, 10, 15, 20 deg out of plane",
                "133 MB",
                "2 min",
            ),
            _tilt_study(
                "tilt_study_forearm_convex",
                "forearm",
                "convex",
                "radius",
                {"origin": [0.35, 0.0, 0.125], "yaw_deg": -90.0},
                "The Fig. 3 protocol with the convex probe (C5-2/60) on the forearm",
                "133 MB",
                "2 min",
            ),
            _tilt_study(
                "tilt_study_forearm_radius",
                "forearm_radius",
                "linear",
                "radius",
                {"origin": [0.35, 0.0, 0.125], "yaw_deg": -90.0},
                "The Fig. 3 protocol over the distal radius of the forearm_radius scene (an "
                "anatomically shaped radius, not a cylinder), linear probe, longitudinal view",
                "128 MB",
                "2-5 min",
            ),
            _tilt_study(
                "tilt_study_forearm_radius_transverse",
                "forearm_radius",
                "linear",
                "radius",
                {"origin": [0.35, 0.0, 0.125], "yaw_deg": -90.0},
                "Transverse sweeps along the distal radius of the forearm_radius scene, "
                "linear probe, tilted in plane by 0-20 deg (the registration study's second view)",
                "128 MB",
                "2-5 min",
                view="transverse",
                tilt_axis="y",
            ),
            _tilt_study(
                "tilt_study_upper_arm",
                "upper_arm",
                "linear",
                "humerus",
                None,
                "The Fig. 3 protocol on the upper arm (humerus), linear probe",
                "133 MB",
                "2 min",
            ),
            _tilt_study(
                "tilt_study_leg",
                "leg",
                "linear",
                "tibia",
                {"origin": [0.35, 0.0, 0.105], "yaw_deg": -90.0},
                "The Fig. 3 protocol on the lower leg (tibia), linear probe",
                "133 MB",
                "2 min",
            ),
            DatasetInfo(
                "bone_training",
                "CNN training set: 2000 frames + bone masks (256 x 256) from the B-mode "
                "simulator on forearm, upper arm, leg and lower back, linear probe",
                "frames",
                _freeze(_FRAMES_COMMON),
                seed=7,
                size="78 MB",
                time="5.5 min",
                card="datasets/bone_training/README.md",
                quick=_freeze({"n_frames": 4, "frames_per_config": 2}),
            ),
            DatasetInfo(
                "bone_heldout",
                "Held-out robustness split: 400 frames with the convex probe, gains outside "
                "the training range and disjoint speckle seeds",
                "frames",
                _freeze({**_FRAMES_COMMON, **_HELDOUT_CHANGES}),
                seed=8,
                size="7 MB",
                time="1 min",
                card="datasets/bone_heldout/README.md",
                quick=_freeze({"n_frames": 4, "frames_per_config": 2}),
            ),
        )
    }
)


def list_datasets() -> list[DatasetInfo]:
    """Every registered data set, in registry order."""
    return list(DATASETS.values())


def get_dataset(name: str) -> DatasetInfo:
    """The data set called ``name``; ValueError lists the known names."""
    try:
        return DATASETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown data set {name!r}; known: {', '.join(DATASETS)}") from None


# --------------------------------------------------------------------------- make


def make(
    name: str,
    out_dir: str | os.PathLike[str],
    *,
    seed: int | None = None,
    quick: bool = False,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """Generate a registered data set into ``out_dir/<name>/``.

    Parameters
    ----------
    name : str
        One of :func:`list_datasets`.
    out_dir : path-like
        Parent folder (created).
    seed : int, optional
        Default: the data set's seed.
    quick : bool
        The tiny version (a couple of sweeps / frames) for tests and CI.
    progress : bool
        Show progress bars (tqdm, on stderr).
    **overrides
        Parameters to change (see ``DatasetInfo.parameters``); recorded in the manifest.

    Returns
    -------
    Path
        The data set folder.

    Raises
    ------
    ValueError
        Unknown name (the message lists the names) or parameter.
    FileExistsError
        If ``out_dir/<name>`` exists and is not an earlier generation of this data set: it
        is not a folder, its ``manifest.json`` is missing or not ours (unreadable, another
        name or layout), or it holds anything that manifest does not list.  Nothing is
        deleted then.
    ValueError
        If ``out_dir`` is not a folder and cannot be created.
    """
    info = get_dataset(name)
    params = info.resolved(quick, **overrides)
    s = info.seed if seed is None else _check_seed(seed)
    parent = Path(out_dir)
    dest = parent / info.name
    _check_replaceable(dest, info.name)
    _make_parent(parent)
    try:
        work = Path(tempfile.mkdtemp(prefix=f".{info.name}.", suffix=".partial", dir=parent))
    except OSError as exc:
        raise ValueError(f"output folder {parent}: cannot write in it ({exc.strerror})") from None
    old: Path | None = None
    try:
        summary = _generate(info, work, params, s, quick, progress)
        _check_replaceable(dest, info.name)  # again: files may have appeared meanwhile
        if dest.is_dir():
            old = Path(tempfile.mkdtemp(prefix=f".{info.name}.", suffix=".old", dir=parent))
            os.replace(dest, old / info.name)
        os.replace(work, dest)
    except BaseException:
        if old is not None and not dest.exists():
            os.replace(old / info.name, dest)  # put the earlier generation back
            old.rmdir()
        shutil.rmtree(work, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old)  # only the files the earlier manifest listed (checked above)
    if progress:
        print(f"{summary} -> {dest}", file=sys.stderr)
    return dest


def _make_parent(parent: Path) -> None:
    """Create ``out_dir`` or say in one line why it cannot be (before any work)."""
    existing = parent
    while not (existing.exists() or existing.is_symlink()) and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise ValueError(f"output folder {parent}: {existing} is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"output folder {parent}: cannot create it ({exc.strerror})") from None
    if not parent.is_dir():
        raise ValueError(f"output folder {parent}: not a folder")


def _check_replaceable(dest: Path, name: str) -> None:
    """Refuse ``dest`` unless it is absent, empty or an earlier generation of ``name``.

    An earlier generation has our ``manifest.json`` (readable, this ``manifest_version`` and
    ``name``) and nothing besides the files that manifest lists.
    """
    if not (dest.exists() or dest.is_symlink()):
        return
    hint = "choose another --out or move them away"
    if dest.is_symlink() or not dest.is_dir():
        raise FileExistsError(f"{dest} exists and is not a folder; choose another --out")
    entries = sorted(dest.iterdir())
    if not entries:
        return
    mf = dest / "manifest.json"
    if not mf.is_file() or mf.is_symlink():
        raise FileExistsError(
            f"{dest} exists and is not a generated data set (no manifest.json); "
            "choose another --out or remove it"
        )
    try:
        manifest = json.loads(mf.read_text(encoding="utf-8"))
        ok = (
            isinstance(manifest, dict)
            and manifest.get("manifest_version") == MANIFEST_VERSION
            and manifest.get("name") == name
            and isinstance(manifest.get("files"), list)
        )
        listed = {e["path"] for e in manifest["files"]} if ok else set()
        ok = ok and all(isinstance(p, str) for p in listed)
    except (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError):
        ok = False
    if not ok:
        raise FileExistsError(
            f"{dest}: its manifest.json is not one of ours for {name!r}; "
            "choose another --out or remove it"
        )
    folders = {p.rsplit("/", i)[0] for p in listed for i in range(1, p.count("/") + 1)}
    unlisted = []
    for root, dirs, files in os.walk(dest):
        here = Path(root)
        keep = []
        for n in sorted(dirs) + sorted(files):
            full = here / n
            rel = full.relative_to(dest).as_posix()
            if full.is_dir() and not full.is_symlink():
                if rel in folders:
                    keep.append(n)
                    continue
            elif rel == "manifest.json" or rel in listed:
                continue
            unlisted.append(rel + ("/" if full.is_dir() else ""))
        dirs[:] = [d for d in dirs if d in keep]
    if unlisted:
        more = f" and {len(unlisted) - 5} more" if len(unlisted) > 5 else ""
        shown = ", ".join(sorted(unlisted)[:5]) + more
        raise FileExistsError(
            f"{dest} holds files its manifest.json does not list ({shown}); "
            f"regenerating would delete them: {hint}"
        )


def make_training_set(
    out_dir: str | os.PathLike[str],
    n_frames: int = 2000,
    seed: int | None = None,
    *,
    progress: bool = True,
    name: str = "bone_training",
    **parameters: Any,
) -> Path:
    """Frames and bone masks for a CNN segmenter, written to ``out_dir/frames.npz``.

    Parameters
    ----------
    out_dir : path-like
        Folder (created); receives ``frames.npz`` and ``manifest.json``.
    n_frames : int
    seed : int, optional
        Draws every scene, pose, gain, frequency and speckle seed (default: the set's).
    progress : bool
    name : {"bone_training", "bone_heldout"}
        The registered set whose parameters are the defaults.
    **parameters
        Any parameter of that set (``scenes``, ``probes``, ``size``, ``gain_db``,
        ``frequency_mhz``, ``speckle_seeds``, ``tilt_max_deg``...; see the card).

    Returns
    -------
    Path
        ``out_dir/frames.npz``: ``images`` (N, H, W) uint8, ``masks`` (N, H, W) bool (the
        visible, annotated bone band: ``BModeFrame.bone_mask``), ``full_masks`` (N, H, W)
        bool (every bone on the image plane, visible or not), ``meta`` (N,) structured
        (:data:`META_DTYPE`).  Read it with :func:`load_training_set` or ``np.load``.
    """
    info = get_dataset(name)
    if info.kind != "frames":
        raise ValueError(f"{name}: not a frame data set; use one of bone_training, bone_heldout")
    params = info.resolved(False, n_frames=n_frames, **parameters)
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    s = info.seed if seed is None else _check_seed(seed)
    summary = _generate(info, folder, params, s, False, progress)
    if progress:
        print(f"{summary} -> {folder}", file=sys.stderr)
    return folder / "frames.npz"


def load_training_set(
    path: str | os.PathLike[str],
) -> tuple[NDArray[np.uint8], NDArray[np.bool_], NDArray[Any]]:
    """``(images, masks, meta)`` of a ``frames.npz`` (or of the folder holding one)."""
    from usacq.io.frame_set import read_frame_set

    fs = read_frame_set(path)
    if fs.meta is None:
        raise ValueError(f"{path}: a usacq training set carries per-frame meta records")
    return fs.images, fs.masks, fs.meta


def verify_manifest(folder: str | os.PathLike[str]) -> list[str]:
    """Check every file of a data set against its manifest; the problems found (none: ``[]``)."""
    root = Path(folder)
    manifest = json.loads((root / "manifest.json").read_text(encoding="utf-8"))
    problems = []
    for entry in manifest["files"]:
        f = root / entry["path"]
        if not f.is_file():
            problems.append(f"{entry['path']}: missing")
            continue
        if f.stat().st_size != entry["bytes"]:
            problems.append(f"{entry['path']}: {f.stat().st_size} bytes, manifest {entry['bytes']}")
        elif _sha256(f) != entry["sha256"]:
            problems.append(f"{entry['path']}: sha256 differs from the manifest")
    return problems


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or int(seed) < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    return int(seed)


def _generate(
    info: DatasetInfo,
    folder: Path,
    params: dict[str, Any],
    seed: int,
    quick: bool,
    progress: bool,
) -> str:
    """Write the data and ``manifest.json`` into ``folder``; a one-line summary."""
    name, kind = info.name, info.kind
    t0 = time.perf_counter()
    if kind == "tilt_study":
        details, written = _make_tilt_study(folder, name, params, seed, progress)
    elif kind == "frames":
        details, written = _make_frames(folder, name, params, seed, progress)
    else:  # pragma: no cover - the registry only holds the two kinds
        raise ValueError(f"{name}: unknown generator kind {kind!r}")
    elapsed = time.perf_counter() - t0
    files = sorted(folder / f for f in written)
    regenerate = f"usacq datasets make {name}"
    if seed != info.seed:
        regenerate += f" --seed {seed}"
    if quick:
        regenerate += " --quick"
    if params != info.resolved(quick):
        regenerate = (
            f"usacq.datasets.make({name!r}, out_dir, seed={seed}, quick={quick}, **changes)"
        )
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "name": name,
        "kind": kind,
        "card": info.card,
        "seed": seed,
        "quick": quick,
        "parameters": params,
        "software": _software(),
        "licence": "CC0-1.0 (simulated data, no subjects involved)",
        "regenerate": regenerate,
        "details": details,
        "files": [
            {
                "path": p.relative_to(folder).as_posix(),
                "bytes": p.stat().st_size,
                "sha256": _sha256(p),
            }
            for p in files
        ],
    }
    _write_json(folder / "manifest.json", manifest)
    total = sum(p.stat().st_size for p in files)
    return f"{name}: {len(files)} files, {total / 1e6:.1f} MB in {elapsed:.0f} s"


def _software() -> dict[str, str]:
    import cv2
    import scipy

    import usacq

    return {
        "usacq": usacq.__version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "opencv": cv2.__version__,
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(functools.partial(f.read, 1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _fixed_time() -> float:
    """The time stamped inside generated files: ``SOURCE_DATE_EPOCH`` or 1980-01-01 UTC.

    Files carry no wall-clock time, so that a seed gives byte-identical files."""
    try:
        return max(315532800.0, float(os.environ.get("SOURCE_DATE_EPOCH", "")))
    except ValueError:
        return 315532800.0  # 1980-01-01, the earliest time a zip entry can hold


def _savez(path: Path, **arrays: NDArray[Any]) -> None:
    """``np.savez_compressed`` with a fixed entry time (byte-reproducible), atomically."""
    import zipfile

    stamp = time.gmtime(_fixed_time())[:6]
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as z:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=stamp)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)


@contextlib.contextmanager
def _bar(total: int, desc: str, enabled: bool, unit: str = "it") -> Iterator[Any]:
    from tqdm import tqdm

    with tqdm(total=total, desc=desc, unit=unit, disable=not enabled, leave=True) as bar:
        yield bar


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class BoneContact:
    """A skin point over a bone, from :func:`bone_contact_point`.

    Attributes
    ----------
    point_base : (3,) float, m
        Skin point at rest, base frame.
    normal_base : (3,) float
        Outward skin normal there.
    incidence_deg : float
        Angle between the inward normal and the bone surface normal where it meets the
        bone (0: head-on; ``nan``: no bone below).
    slope_deg : float
        Angle of the skin normal from vertical.
    bone : str or None
        The bone searched for (``None``: any).
    """

    point_base: NDArray[np.float64]
    normal_base: NDArray[np.float64]
    incidence_deg: float
    slope_deg: float
    bone: str | None


def bone_contact_point(
    scene: Any,
    bone: str | None = None,
    station: float = 0.0,
    half_width: float = 0.035,
    samples: int = 141,
    max_slope_deg: float = 45.0,
) -> BoneContact:
    """The skin point across the limb whose inward normal meets ``bone`` most nearly head-on.

    Like :func:`usacq.sim.bmode.bone_facing_point`, but over the whole cross-section
    (``+-half_width`` across the suggested heading), at a ``station`` along it, for one
    named bone, and among skin points sloping at most ``max_slope_deg``.

    Parameters
    ----------
    scene : usacq.sim.scenes.Scene
    bone : str, optional
        Name of a bone of the scene (default: any bone).
    station : float, m
        Offset of the scanned cross-section from the suggested contact point, along the
        suggested probe heading.
    half_width : float, m
    samples : int
    max_slope_deg : float

    Raises
    ------
    ValueError
        For an unknown bone name, or if no scanned skin point sees the bone.
    """
    import trimesh

    from usacq.sim.bmode.raycast import MeshCaster

    meshes = scene.bone_meshes()
    if bone is not None and bone not in meshes:
        raise ValueError(f"{scene.name}: no bone {bone!r}; bones: {sorted(meshes)}")
    if not meshes:
        raise ValueError(f"{scene.name}: the scene has no bone")
    chosen = [meshes[bone]] if bone is not None else list(meshes.values())
    mesh = trimesh.util.concatenate(chosen) if len(chosen) > 1 else chosen[0]
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{scene.name}: bone meshes are not triangle meshes")
    p0 = scene.contact_point_base
    n0 = scene.true_normal(p0)
    s2b = scene.scene2base[:3, :3]
    h = scene.probe_heading
    hint = math.cos(h) * s2b[:, 0] + math.sin(h) * s2b[:, 1]
    across = np.cross(n0, hint)
    across /= np.linalg.norm(across)
    centre = p0[:2] + station * hint[:2] / max(float(np.linalg.norm(hint[:2])), 1e-12)
    offs = np.linspace(-half_width, half_width, samples)
    pts, nrm = [], []
    for o in offs:
        try:
            p, n = scene.surface_point_and_normal(centre + o * across[:2], breathing=False)
        except ValueError:
            continue
        if math.degrees(math.acos(min(1.0, float(n[2])))) <= max_slope_deg:
            pts.append(p)
            nrm.append(n)
    if not pts:
        raise ValueError(f"{scene.name}: no skin point within {max_slope_deg} deg of level")
    pa, na = np.array(pts), np.array(nrm)
    hits = MeshCaster(mesh, "numpy").cast(pa, -na, 0.2)
    hit = hits.face[:, 0] >= 0
    if not np.any(hit):
        raise ValueError(f"{scene.name}: no scanned skin point sees {bone or 'a bone'}")
    cos = np.where(hit, np.einsum("ij,ij->i", hits.normals[:, 0], na), -2.0)
    k = int(np.argmax(cos))
    return BoneContact(
        pa[k],
        na[k],
        math.degrees(math.acos(min(1.0, float(cos[k])))),
        math.degrees(math.acos(min(1.0, float(na[k][2])))),
        bone,
    )


@functools.lru_cache(maxsize=8)
def _placed_scene(region: str, origin: tuple[float, float, float], yaw_deg: float) -> Any:
    from usacq.sim.scenes import check_scenes, scene_from_dict

    check_scenes(region)
    text = resources.files("usacq.sim").joinpath("scenes", f"{region}.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["placement"] = {"origin": list(origin), "yaw_deg": float(yaw_deg)}
    return scene_from_dict(data, f"{region} (placement {list(origin)}, yaw {yaw_deg} deg)")


def study_scene(region: str, placement: Mapping[str, Any] | None = None) -> Any:
    """The scene of a tilt study: a bundled scene, at another ``placement`` if given.

    ``placement = {"origin": [x, y, z], "yaw_deg": a}`` (m, deg) replaces the scene's
    ``[placement]`` table (where the region lies in front of the simulated arm); the
    anatomy, tissue and meshes are those of the bundled scene, rebuilt there.
    """
    from usacq.sim.scenes import load_scene

    if placement is None:
        return load_scene(region)
    origin = tuple(float(v) for v in placement["origin"])
    if len(origin) != 3:
        raise ValueError(f"placement.origin: expected 3 numbers, got {placement['origin']!r}")
    return _placed_scene(region, (origin[0], origin[1], origin[2]), float(placement["yaw_deg"]))


# --------------------------------------------------------------------------- tilt study


def _free_air_calibration(region: str, probe: str, seed: int) -> tuple[Any, tuple[Any, ...]]:
    """The free-air load identification (eq. 16/17) of the probe, done once per study.

    Done above the region at its bundled placement, where the arm has room for the
    +-20 deg rotations; the simulated sensor's preload, drift and weight depend on the
    seed only, so the identification holds in the study's world of the same seed (whose
    protocol also refreshes the offset in air before touching).
    """
    from normal_align.procedure import calibrate_in_free_air
    from usacq.sim.world import SimWorld

    world = SimWorld.create(region, probe, seed=seed, clearance=0.05)
    return calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange, 0.0
    )


def _alignment_plugin(free_air: tuple[Any, ...] = ()) -> Any:
    """normal_align, keeping the free-air records of a calibration done elsewhere in its
    logs."""
    from normal_align.plugin import NormalAlignPlugin

    return NormalAlignPlugin(free_air_records=free_air)


def _check_study(p: dict[str, Any]) -> None:
    if p["probe"] not in ("linear", "convex"):
        raise ValueError(f"probe: expected 'linear' or 'convex', got {p['probe']!r}")
    if p["tilt_axis"] not in ("x", "y"):
        raise ValueError(f"tilt_axis: expected 'x' (out of plane) or 'y', got {p['tilt_axis']!r}")
    if p["view"] not in ("auto", "longitudinal", "transverse"):
        raise ValueError(
            f"view: expected 'auto', 'longitudinal' or 'transverse', got {p['view']!r}"
        )
    if _study_view(p) != ("longitudinal" if p["tilt_axis"] == "x" else "transverse") and any(
        float(t) > 0 for t in p["tilts_deg"]
    ):
        raise ValueError(
            f"view {p['view']!r} with tilt_axis {p['tilt_axis']!r}: the sweep runs along the "
            "limb, and a tilt about the other TCP axis inclines it to the skin; the compliant "
            "control (a 500 N/m spring along z_tcp) then loses contact within 50 mm. Tilt "
            "out of plane ('x') in the longitudinal view, in plane ('y') in the transverse one"
        )
    if p["tilt_sign"] not in (1, -1):
        raise ValueError(f"tilt_sign: expected 1 or -1, got {p['tilt_sign']!r}")
    tilts = p["tilts_deg"]
    if not tilts or any(not (0 <= float(t) <= 30) for t in tilts) or len(set(tilts)) != len(tilts):
        raise ValueError(f"tilts_deg: expected distinct angles in [0, 30] deg, got {tilts!r}")
    if not (isinstance(p["frames"], int) and p["frames"] >= 2):
        raise ValueError(f"frames: expected an integer >= 2, got {p['frames']!r}")
    for key in ("sweep_length_m", "frame_rate_hz", "force_n"):
        if not float(p[key]) > 0:
            raise ValueError(f"{key}: expected > 0, got {p[key]!r}")
    if not 0 < float(p["middle_fraction"]) <= 1:
        raise ValueError(f"middle_fraction: expected (0, 1], got {p['middle_fraction']!r}")


def _study_view(p: dict[str, Any]) -> str:
    """``"auto"``: the view whose sweep axis (along the limb) is the tilt axis."""
    if p["view"] != "auto":
        return str(p["view"])
    return "longitudinal" if p["tilt_axis"] == "x" else "transverse"


def _study_prefix(p: dict[str, Any], tilt: float) -> str:
    axis = "" if p["tilt_axis"] == "x" else "inplane_"
    t = f"{tilt:04.1f}".replace(".", "p") if float(tilt) != int(tilt) else f"{int(tilt):02d}"
    return f"{p['region']}_{axis}tilt{t}"


def _make_tilt_study(
    folder: Path, name: str, p: dict[str, Any], seed: int, progress: bool
) -> tuple[dict[str, Any], list[str]]:
    from usacq.sim.world import aligned_rotation

    _check_study(p)
    n = int(p["frames"])
    rate = float(p["frame_rate_hz"])
    full_length = float(p["sweep_length_m"])
    # n frames span the sweep: (n - 1) frame periods at the sweep speed
    speed = full_length * rate / (n - 1)
    length = full_length
    scene = study_scene(p["region"], p["placement"])
    transverse = _study_view(p) == "transverse"
    heading = scene.probe_heading + (math.pi / 2 if transverse else 0.0)
    direction = "y" if transverse else "x"
    # the bone-facing point is the middle of the sweep; the sweep starts half a length before
    mid = bone_contact_point(scene, p["bone"], max_slope_deg=float(p["max_slope_deg"]))
    s2b = scene.scene2base[:3, :3]
    hint = s2b @ np.array([math.cos(heading), math.sin(heading), 0.0])
    rot = aligned_rotation(mid.normal_base, hint)
    axis = rot[:, 1 if transverse else 0]
    start_xy = mid.point_base[:2] - 0.5 * length * axis[:2] / np.linalg.norm(axis[:2])
    start_scene = scene.base2scene[:2, :2] @ start_xy + scene.base2scene[:2, 3]
    placed = dataclasses.replace(scene, contact_xy_scene=np.asarray(start_scene, dtype=float))
    tilt_in0, tilt_out0 = (float(v) * DEG for v in p["initial_offsets_deg"])
    calibration = _free_air_calibration(p["region"], p["probe"], seed)
    sweeps: list[dict[str, Any]] = []
    with _bar(len(p["tilts_deg"]), name, progress, unit="sweep") as bar:
        for tilt in p["tilts_deg"]:
            prefix = _study_prefix(p, float(tilt))
            bar.set_postfix_str(prefix)
            sweeps.append(
                _record_tilt(
                    folder,
                    prefix,
                    placed,
                    p,
                    float(tilt),
                    seed,
                    speed,
                    length,
                    direction,
                    heading,
                    (tilt_in0, tilt_out0),
                    calibration,
                    functools.partial(_postfix, bar, prefix),
                )
            )
            bar.update(1)
    cal = calibration[0]
    written = [f for sw in sweeps for f in sw["files"].values()]
    details = {
        "view": _study_view(p),
        "calibration": {
            "where": f"free air above {p['region']} at its bundled placement, same seed",
            "method": cal.method,
            "latency_s": cal.latency,
            "fitness_n": cal.fitness,
            "weight_base_n": [float(v) for v in cal.load.weight_base],
            "offset_sensor_n": [float(v) for v in cal.load.offset_sensor],
        },
        "sweep_speed_m_s": speed,
        "sweep_recorded_length_m": length,
        "sweep_direction_tcp": direction,
        "heading_deg": math.degrees(heading),
        "contact": {
            "middle_point_base": mid.point_base.tolist(),
            "middle_normal_base": mid.normal_base.tolist(),
            "incidence_on_bone_deg": mid.incidence_deg,
            "skin_slope_deg": mid.slope_deg,
            "start_point_scene_xy": [float(v) for v in start_scene],
        },
        "sweeps": sweeps,
    }
    return details, written


def _record_tilt(
    folder: Path,
    prefix: str,
    scene: Any,
    p: dict[str, Any],
    tilt: float,
    seed: int,
    speed: float,
    length: float,
    direction: str,
    heading: float,
    offsets: tuple[float, float],
    calibration: tuple[Any, tuple[Any, ...]],
    say: Callable[[str], None],
) -> dict[str, Any]:
    from usacq.acquisition import Session
    from usacq.acquisition.config import ImageSourceConfig, SessionConfig, SimConfig, SweepConfig
    from usacq.plugins import PluginHost
    from usacq.sim.world import tilt_offsets

    work = folder / f".{prefix}.session"
    work.mkdir()
    settings = {
        "protocol": p["protocol"],
        "tilt_deg": p["tilt_sign"] * tilt,
        "tilt_axis": p["tilt_axis"],
    }
    cfg = SessionConfig(
        output_dir=str(work),
        probe=p["probe"],
        image_source=ImageSourceConfig(frame_rate=float(p["frame_rate_hz"])),
        sim=SimConfig(scene=p["region"], seed=seed, tilt_in=offsets[0], tilt_out=offsets[1]),
        plugins_enabled=("normal_align",),
        plugin_settings={"normal_align": settings},
    )
    session = Session.simulated(
        scene,
        p["probe"],
        seed=seed,
        config=cfg,
        plugins=PluginHost([_alignment_plugin(calibration[1])]),
        heading=heading,
    )
    session.extras["source"] = f"sim:{p['region']} probe={p['probe']} seed={seed} ({prefix})"
    session.extras["normal_align.calibration"] = calibration[0]
    with session:
        world = session.extras["world"]
        result = session.sweep(
            SweepConfig(
                length=length,
                speed=speed,
                force=float(p["force_n"]),
                direction=direction,
                start="contact",
            ),
            output=work / "sweep.igs.mha",
            on_progress=say,
        )
        end = world.true_offsets()
    align = result.plugin_results.get("normal_align", {})
    outcome = align.get("outcome")
    truth = session.extras["true_normal_base"]
    start = tilt_offsets(outcome.final_tcp2base[:3, :3], truth) if outcome is not None else None
    info = _trim_sweep(work, folder, prefix, int(p["frames"]), float(p["middle_fraction"]))
    if outcome is not None:
        # the plugin's log, with a fixed creation time (byte-reproducible)
        import datetime as _dt

        from usacq.io import write_alignment_log

        created = _dt.datetime.fromtimestamp(_fixed_time(), _dt.UTC).isoformat(timespec="seconds")
        log = dataclasses.replace(outcome.log, created=created)
        write_alignment_log(folder / f"{prefix}.alignment.h5", log)
        info["files"]["alignment_log"] = f"{prefix}.alignment.h5"
    shutil.rmtree(work)
    info.update(
        {
            "tilt_deg": tilt,
            "requested_tilt_deg": p["tilt_sign"] * tilt,
            "tilt_axis": p["tilt_axis"],
            "frames_recorded": result.frames,
            "alignment_error_deg": (
                None
                if outcome is None or outcome.estimate.error is None
                else math.degrees(outcome.estimate.error)
            ),
            "true_offsets_at_start_deg": _offsets_deg(start),
            "true_offsets_at_end_deg": _offsets_deg(end),
            "true_normal_base": [float(v) for v in truth],
        }
    )
    return info


def _postfix(bar: Any, prefix: str, message: str) -> None:
    bar.set_postfix_str(f"{prefix}: {message.strip()[:50]}")


def _offsets_deg(o: Any) -> dict[str, float] | None:
    if o is None:
        return None
    return {
        "in_plane": math.degrees(o.tilt_in),
        "out_of_plane": math.degrees(o.tilt_out),
        "total": math.degrees(o.total),
    }


def _trim_sweep(work: Path, folder: Path, prefix: str, n: int, middle: float) -> dict[str, Any]:
    """Keep ``n`` consecutive frames from the last still one before the motion."""
    from usacq.io import read_sequence, write_sequence
    from usacq.io.ground_truth import read_ground_truth, select_ground_truth, write_ground_truth

    seq = read_sequence(work / "sweep.igs.mha", mmap=False)
    pos = np.array([f.transforms["ProbeToReference"][:3, 3] for f in seq.frames])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    # the motion starts after the last frame whose step to the next is below a quarter of
    # the typical step (pose noise of the still frames is far below that)
    typical = float(np.median(steps)) if len(steps) else 0.0
    moving = np.flatnonzero(steps > 0.25 * typical) if typical > 0 else np.zeros(0, dtype=int)
    first = int(moving[0]) if len(moving) else 0
    i0 = max(0, min(first, len(seq.frames) - n))
    keep = list(range(i0, min(i0 + n, len(seq.frames))))
    frames = [dataclasses.replace(seq.frames[i], frame_number=k) for k, i in enumerate(keep)]
    mha = f"{prefix}.igs.mha"
    write_sequence(folder / mha, frames, seq.header, overwrite=True)
    files = {"sequence": mha}
    gt_src = work / "sweep.gt.npz"
    visible = None
    if gt_src.is_file():
        truth = read_ground_truth(gt_src)
        if len(truth) != len(seq.frames):
            raise RuntimeError(
                f"{prefix}: ground truth has {len(truth)} frames, the sequence "
                f"{len(seq.frames)}"
            )
        kept = select_ground_truth(truth, keep)
        write_ground_truth(folder / f"{prefix}.gt.npz", kept)
        files["ground_truth"] = f"{prefix}.gt.npz"
        width = int(kept.bone_mask.shape[2])
        g_l, g_r = kept.g_left, kept.g_right
        visible = np.where(g_l >= 0, (g_r - g_l + 1) / width, 0.0)
    k = len(keep)
    m0 = int(round(k * (1 - middle) / 2))
    m1 = max(m0 + 1, k - m0)
    span = float(np.linalg.norm(pos[keep[-1]] - pos[keep[0]]))
    out: dict[str, Any] = {
        "files": files,
        "frames": k,
        "first_recorded_frame": i0,
        "span_m": span,
        "evaluate": [m0, m1],
    }
    if visible is not None:
        out["visible_extent_middle_mean"] = float(np.mean(visible[m0:m1]))
    return out


# --------------------------------------------------------------------------- frames

#: Per-frame record of a ``frames.npz``.
META_DTYPE = np.dtype(
    [
        ("scene", "U16"),
        ("probe", "U8"),
        ("view", "U12"),
        ("heading_deg", "f4"),
        ("tilt_deg", "f4"),
        ("tilt_in_deg", "f4"),
        ("tilt_out_deg", "f4"),
        ("gain_db", "f4"),
        ("frequency_mhz", "f4"),
        ("speckle_seed", "i8"),
        ("config_index", "i4"),
        ("time_s", "f4"),
        ("indentation_mm", "f4"),
        ("along_mm", "f4"),
        ("across_mm", "f4"),
        ("dx_mm", "f4"),
        ("dy_mm", "f4"),
        ("bone_fraction", "f4"),
    ]
)


def _check_frames(p: dict[str, Any]) -> None:
    from usacq.sim.scenes import SceneError, check_scenes

    if not (isinstance(p["n_frames"], int) and p["n_frames"] >= 1):
        raise ValueError(f"n_frames: expected an integer >= 1, got {p['n_frames']!r}")
    if not (isinstance(p["frames_per_config"], int) and p["frames_per_config"] >= 1):
        raise ValueError(
            f"frames_per_config: expected an integer >= 1, got {p['frames_per_config']!r}"
        )
    try:
        check_scenes(p["scenes"])
    except SceneError as exc:
        raise ValueError(f"scenes: {exc}") from None
    badp = [q for q in p["probes"] if q not in ("linear", "convex")]
    if not p["probes"] or badp:
        raise ValueError(f"probes: expected a subset of ['linear', 'convex'], got {p['probes']!r}")
    for key in ("size", "render_shape"):
        v = p[key]
        if len(v) != 2 or any(not (isinstance(x, int) and x >= 8) for x in v):
            raise ValueError(f"{key}: expected [height, width] integers >= 8, got {v!r}")
    gains = p["gain_db"]
    if not gains or any(len(g) != 2 or not g[0] <= g[1] for g in gains):
        raise ValueError(f"gain_db: expected a list of [low, high] intervals, got {gains!r}")
    lo, hi = p["speckle_seeds"]
    if not 0 <= lo < hi:
        raise ValueError(f"speckle_seeds: expected [low, high) with 0 <= low < high, got {lo, hi}")
    for probe in p["probes"]:
        f = p["frequency_mhz"].get(probe)
        if f is None or len(f) != 2 or not 0 < f[0] <= f[1]:
            raise ValueError(f"frequency_mhz[{probe!r}]: expected [low, high] MHz, got {f!r}")


def _uniform_intervals(rng: np.random.Generator, intervals: Sequence[Sequence[float]]) -> float:
    widths = np.array([b - a for a, b in intervals], dtype=float)
    if widths.sum() <= 0:
        return float(intervals[int(rng.integers(len(intervals)))][0])
    k = int(rng.choice(len(intervals), p=widths / widths.sum()))
    a, b = intervals[k]
    return float(rng.uniform(a, b))


def _resample(
    image: NDArray[np.uint8], mask: NDArray[np.bool_], full: NDArray[np.bool_], size: Sequence[int]
) -> tuple[NDArray[np.uint8], NDArray[np.bool_], NDArray[np.bool_]]:
    """INTER_AREA to ``size`` = (H, W); a mask pixel is set where over half its area was."""
    import cv2

    h, w = int(size[0]), int(size[1])
    if image.shape == (h, w):
        return image, mask, full
    img = np.asarray(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    m = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
    f = cv2.resize(full.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
    return img, m, f


def _make_frames(
    folder: Path, name: str, p: dict[str, Any], seed: int, progress: bool
) -> tuple[dict[str, Any], list[str]]:
    from usacq.sim.bmode import BModeConfig, UltrasoundSimulator, contact_pose
    from usacq.sim.scenes import load_scene

    _check_frames(p)
    rng = np.random.default_rng(seed)
    n = int(p["n_frames"])
    per = int(p["frames_per_config"])
    h, w = (int(v) for v in p["size"])
    rh, rw = (int(v) for v in p["render_shape"])
    scenes = list(p["scenes"])
    probes = list(p["probes"])
    images = np.zeros((n, h, w), dtype=np.uint8)
    masks = np.zeros((n, h, w), dtype=bool)
    full = np.zeros((n, h, w), dtype=bool)
    meta = np.zeros(n, dtype=META_DTYPE)
    contacts: dict[str, BoneContact] = {}  # per scene, computed on first use
    i = 0
    config_index = 0
    with _bar(n, name, progress, unit="frame") as bar:
        while i < n:
            scene_name = scenes[int(rng.integers(len(scenes)))]
            probe = probes[int(rng.integers(len(probes)))]
            gain = _uniform_intervals(rng, p["gain_db"])
            f_lo, f_hi = p["frequency_mhz"][probe]
            freq = float(rng.uniform(f_lo, f_hi))
            speckle = int(rng.integers(int(p["speckle_seeds"][0]), int(p["speckle_seeds"][1])))
            scene = load_scene(scene_name)
            sim = UltrasoundSimulator(
                scene,
                probe,
                BModeConfig(height=rh, width=rw, gain_db=gain, frequency=freq * 1e6),
                seed=speckle,
            )
            bar.set_postfix_str(f"{scene_name} {probe} {gain:+.1f} dB {freq:.1f} MHz")
            if scene_name not in contacts:
                contacts[scene_name] = bone_contact_point(scene, max_slope_deg=45.0)
            c = contacts[scene_name]
            s2b = scene.scene2base[:3, :3]
            hd = scene.probe_heading
            hint = math.cos(hd) * s2b[:, 0] + math.sin(hd) * s2b[:, 1]
            across = np.cross(c.normal_base, hint)
            across /= np.linalg.norm(across)
            for _ in range(min(per, n - i)):
                for _attempt in range(20):
                    transverse = bool(rng.random() < float(p["transverse_fraction"]))
                    jitter = float(rng.uniform(-1, 1)) * float(p["heading_jitter_deg"])
                    heading = hd + (math.pi / 2 if transverse else 0.0) + jitter * DEG
                    theta = float(rng.uniform(0.0, float(p["tilt_max_deg"])))
                    phi = float(rng.uniform(0.0, 2 * math.pi))
                    t_in, t_out = theta * math.cos(phi), theta * math.sin(phi)
                    along = float(rng.uniform(-1, 1)) * float(p["along_mm"])
                    side = float(rng.uniform(-1, 1)) * float(p["across_mm"])
                    ind = float(rng.uniform(*p["indentation_mm"]))
                    xy = c.point_base[:2] + (along * hint[:2] + side * across[:2]) * 1e-3
                    try:
                        pose = contact_pose(
                            scene, ind * 1e-3, t_in * DEG, t_out * DEG, point=xy, heading=heading
                        )
                        break
                    except ValueError:
                        continue
                else:  # pragma: no cover - the ranges stay on the skin of every scene
                    raise RuntimeError(f"{scene_name}: no valid contact pose in 20 draws")
                t = 0.05 * i
                fr = sim.frame(pose, t)
                img, m, fm = _resample(fr.image, fr.bone_mask, fr.full_bone_mask, (h, w))
                images[i], masks[i], full[i] = img, m, fm
                sx = fr.pixel_spacing[0] * fr.image.shape[1] / w
                sy = fr.pixel_spacing[1] * fr.image.shape[0] / h
                cols = np.any(fr.bone_mask, axis=0)
                meta[i] = (
                    scene_name,
                    probe,
                    "transverse" if transverse else "longitudinal",
                    math.degrees(heading - hd),
                    theta,
                    t_in,
                    t_out,
                    gain,
                    freq,
                    speckle,
                    config_index,
                    t,
                    ind,
                    along,
                    side,
                    sx * 1e3,
                    sy * 1e3,
                    float(np.mean(cols)),
                )
                i += 1
                bar.update(1)
            config_index += 1
    from usacq.io.frame_set import FrameSet, frame_set_arrays

    _savez(folder / "frames.npz", **frame_set_arrays(FrameSet(images, masks, full, meta)))
    details = {
        "frames": n,
        "configs": config_index,
        "shape": [n, h, w],
        "with_visible_bone": int(np.count_nonzero(masks.any(axis=(1, 2)))),
        "contacts": {
            s: {
                "point_base": c.point_base.tolist(),
                "incidence_on_bone_deg": c.incidence_deg,
                "skin_slope_deg": c.slope_deg,
            }
            for s, c in contacts.items()
        },
    }
    return details, ["frames.npz"]


# --------------------------------------------------------------------------- listing


def describe(info: DatasetInfo) -> dict[str, Any]:
    """A data set's registry entry as JSON-friendly values (``usacq datasets list --json``)."""
    return {
        "name": info.name,
        "kind": info.kind,
        "summary": info.summary,
        "seed": info.seed,
        "size": info.size,
        "time": info.time,
        "card": info.card,
        "parameters": _thaw(info.parameters),
    }
