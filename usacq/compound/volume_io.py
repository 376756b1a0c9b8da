"""Volumes to and from files that 3D Slicer places where the sweep was.

Convention (``docs/formats.md``, "Volumes"): the reference frame (the robot base for
usacq's sweeps) *is* Slicer's RAS, in mm, as for the live view (``usacq.acquisition.live``
sends poses in robot-base mm, which Slicer reads as RAS).  Files are LPS, as Slicer and
ITK store them, so a reference point ``p`` (m) is written as
``LPS = (-1000 p_x, -1000 p_y, 1000 p_z)`` mm: the file's direction matrix is
``diag(-1, -1, 1)``, its origin the LPS position of voxel ``(0, 0, 0)``'s centre, its
spacing the voxel size in mm.  ``.nrrd`` is written with pynrrd
(``space: left-posterior-superior``), ``.mha``/``.mhd``/``.nii.gz`` with SimpleITK; both
are read back by SimpleITK, ITK, pynrrd and Slicer with the same geometry.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from usacq.compound.files import write_atomically
from usacq.compound.grid import VolumeGrid

__all__ = [
    "LPS_FROM_REFERENCE",
    "alpha_path",
    "read_volume",
    "write_volume",
]

#: Reference (m) -> file LPS (mm) linear part: x, y flipped, scaled to mm.
LPS_FROM_REFERENCE = np.diag([-1000.0, -1000.0, 1000.0])

_ITK_SUFFIXES = (".mha", ".mhd", ".nii", ".nii.gz")


def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".nrrd") or name.endswith(".nhdr"):
        return "nrrd"
    if name.endswith(_ITK_SUFFIXES):
        return "itk"
    raise ValueError(f"{path}: unknown volume format (expected .nrrd, .mha, .mhd, .nii or .nii.gz)")


def alpha_path(path: str | os.PathLike[str]) -> Path:
    """Where the alpha (coverage) volume of ``path`` goes: ``NAME.alpha.<ext>``."""
    p = Path(path)
    name = p.name
    for ext in (".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".nii"):
        if name.lower().endswith(ext):
            return p.with_name(name[: -len(ext)] + ".alpha" + name[-len(ext) :])
    raise ValueError(f"{path}: unknown volume format")


def write_volume(
    path: str | os.PathLike[str],
    values: NDArray[np.generic],
    grid: VolumeGrid,
    *,
    overwrite: bool = False,
    compress: bool = True,
) -> Path:
    """Write ``values`` (nx, ny, nz) on ``grid`` as ``.nrrd`` / ``.mha`` / ``.nii.gz``, LPS.

    Written to a temporary file beside ``path`` and renamed into place.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``overwrite`` is False.
    ValueError
        Unknown extension, or ``values`` not of ``grid.shape``.
    OSError
        The folder is missing or the write failed (the message names ``path``).
    """
    p = Path(path)
    kind = _kind(p)
    arr = np.asarray(values)
    if arr.shape != grid.shape:
        raise ValueError(f"values: shape {arr.shape} is not the grid's {grid.shape}")
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p}: exists (use overwrite)")
    s_mm = grid.spacing * 1000.0
    origin = LPS_FROM_REFERENCE @ np.asarray(grid.origin)
    direction = np.diag([-1.0, -1.0, 1.0])

    def write(tmp: Path) -> None:
        if kind == "nrrd":
            import nrrd

            header = {
                "space": "left-posterior-superior",
                "space directions": direction * s_mm,
                "space origin": origin,
                "kinds": ["domain", "domain", "domain"],
                "encoding": "gzip" if compress else "raw",
            }
            nrrd.write(str(tmp), np.ascontiguousarray(arr), header, index_order="F")
        else:
            import SimpleITK as sitk

            img = sitk.GetImageFromArray(np.ascontiguousarray(arr.transpose(2, 1, 0)))
            img.SetSpacing((s_mm, s_mm, s_mm))
            img.SetOrigin(tuple(float(v) for v in origin))
            img.SetDirection(tuple(float(v) for v in direction.ravel()))
            if p.suffix.lower() != ".mhd":
                sitk.WriteImage(img, str(tmp), useCompression=compress)
                return
            # A detached header names its data file after itself: write both under the
            # output's own name in a folder beside it, move the data into place, and the
            # header to ``tmp`` (renamed into place last, so it never names missing data).
            with tempfile.TemporaryDirectory(dir=p.parent, prefix=f".{p.name}.") as d:
                sitk.WriteImage(img, str(Path(d) / p.name), useCompression=compress)
                for f in Path(d).iterdir():
                    if f.name != p.name:
                        os.replace(f, p.parent / f.name)
                os.replace(Path(d) / p.name, tmp)

    write_atomically(p, write)
    return p


def read_volume(path: str | os.PathLike[str]) -> tuple[NDArray[np.generic], VolumeGrid]:
    """Read a volume written by :func:`write_volume` (or any axis-aligned LPS volume).

    Returns ``(values (nx, ny, nz), grid)`` with the grid in the reference frame (m).

    Raises
    ------
    ValueError
        The volume is not isotropic, or its axes are not those of the reference frame
        (``diag(-1, -1, 1)`` in LPS; a volume with another direction would need
        resampling, which this reader does not do).
    """
    import SimpleITK as sitk

    img = sitk.ReadImage(str(path))
    arr = sitk.GetArrayFromImage(img).transpose(2, 1, 0)
    sp = np.array(img.GetSpacing())
    d = np.array(img.GetDirection()).reshape(3, 3)
    if not np.allclose(sp, sp[0], rtol=1e-6):
        raise ValueError(f"{path}: spacing {sp.tolist()} mm is not isotropic")
    if not np.allclose(d, np.diag([-1.0, -1.0, 1.0]), atol=1e-6):
        raise ValueError(f"{path}: direction {d.tolist()} is not the reference frame's axes")
    origin = np.linalg.solve(LPS_FROM_REFERENCE, np.array(img.GetOrigin()))
    grid = VolumeGrid(
        (float(origin[0]), float(origin[1]), float(origin[2])),
        float(sp[0]) / 1000.0,
        (int(arr.shape[0]), int(arr.shape[1]), int(arr.shape[2])),
    )
    return arr, grid
