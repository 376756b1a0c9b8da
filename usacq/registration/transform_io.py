"""Registration outputs that 3D Slicer loads: an ITK transform file and the points.

Slicer reads an ITK transform file (``.h5``, ``.tfm``, ``.txt``) in LPS millimetres and as
a *resampling* transform (``FromParent``): the file holds the inverse of the motion
Slicer applies to the nodes placed under it.  :func:`write_transform` therefore writes
``inverse(F S model2reference S^-1 F)`` with ``S`` metres to mm and ``F = diag(-1, -1, 1)``
(the reference frame is Slicer's RAS, as for the live view and the volumes), so that a
model (bone mesh) node placed under the loaded transform moves onto the registered
points.  :func:`read_transform` undoes it.  :func:`write_points` writes the registered
points as CSV (``x, y, z`` in mm, reference frame = RAS) and, for ``.fcsv``, as a
Slicer markups fiducial file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.compound.files import input_problem, write_atomically

__all__ = ["read_transform", "write_points", "write_transform"]

_F = np.diag([-1.0, -1.0, 1.0, 1.0])
_S = np.diag([1000.0, 1000.0, 1000.0, 1.0])


def _to_file(model2reference: NDArray[np.float64]) -> NDArray[np.float64]:
    lps = _F @ _S @ model2reference @ np.linalg.inv(_S) @ _F
    return np.asarray(np.linalg.inv(lps), dtype=np.float64)


def write_transform(
    path: str | os.PathLike[str], model2reference: ArrayLike, *, overwrite: bool = False
) -> Path:
    """Write ``model2reference`` (4x4, m) as an ITK affine transform file for Slicer."""
    import SimpleITK as sitk

    p = Path(path)
    if p.suffix.lower() not in (".h5", ".hdf5", ".tfm", ".txt", ".mat"):
        raise ValueError(f"{p}: expected a .h5, .tfm, .txt or .mat transform file")
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p}: exists (use overwrite)")
    m = _to_file(np.asarray(model2reference, dtype=np.float64))
    t = sitk.AffineTransform(3)
    t.SetMatrix(tuple(float(v) for v in m[:3, :3].ravel()))
    t.SetTranslation(tuple(float(v) for v in m[:3, 3]))
    return write_atomically(p, lambda tmp: sitk.WriteTransform(t, str(tmp)))


def _itk_reason(exc: Exception) -> str:
    """The gist of a SimpleITK exception (its text after ``ITK ERROR: Class(0x...):``)."""
    text = " ".join(str(exc).split())
    m = re.search(r"ITK ERROR: \S+?\(0x[0-9a-fA-F]+\): (.*)", text)
    gist = (m.group(1) if m else text).split(" Tried to create")[0]
    return gist if len(gist) <= 160 else gist[:157] + "..."


def _check_itk_hdf5(p: Path) -> None:
    """Refuse an HDF5 file that holds no ITK transform before ITK reads it (and prints)."""
    import h5py

    try:
        with h5py.File(p, "r") as f:
            has_group = "TransformGroup" in f
    except OSError:
        raise ValueError(f"{p}: not an ITK transform file (not a readable HDF5 file)") from None
    if not has_group:
        raise ValueError(
            f"{p}: not an ITK transform file (an HDF5 file without ITK's TransformGroup)"
        )


def read_transform(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """``model2reference`` (4x4, m) from a file written by :func:`write_transform`.

    Any ITK file of one 3D affine-like transform (affine, rigid, similarity...) is read.

    Raises
    ------
    FileNotFoundError
        No such file (or a directory): checked first, so HDF5 prints no diagnostics.
    ValueError
        Not an ITK transform file, or not one 3D transform with a matrix; one line naming
        the file.
    """
    import SimpleITK as sitk

    p = Path(path)
    if (problem := input_problem(p)) is not None:
        raise FileNotFoundError(problem)
    if p.suffix.lower() in (".h5", ".hdf5"):
        _check_itk_hdf5(p)
    try:
        t = sitk.ReadTransform(str(p)).Downcast()
    except RuntimeError as exc:
        raise ValueError(f"{p}: not an ITK transform file ({_itk_reason(exc)})") from None
    if t.GetDimension() != 3 or not hasattr(t, "GetMatrix"):
        raise ValueError(f"{p}: holds a {t.GetName()}, not one 3D affine transform")
    m = np.eye(4)
    m[:3, :3] = np.reshape(t.GetMatrix(), (3, 3))
    # ITK: y = A (x - c) + c + t
    c = np.asarray(t.GetCenter(), dtype=np.float64)
    m[:3, 3] = np.asarray(t.GetTranslation()) + c - m[:3, :3] @ c
    lps = np.linalg.inv(m)
    return np.asarray(np.linalg.inv(_S) @ _F @ lps @ _F @ _S, dtype=np.float64)


def write_points(
    path: str | os.PathLike[str], points: ArrayLike, *, overwrite: bool = False
) -> Path:
    """Points (n, 3) m, reference frame, as CSV (mm) or a Slicer ``.fcsv`` (RAS, mm)."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p}: exists (use overwrite)")
    mm = np.asarray(points, dtype=np.float64).reshape(-1, 3) * 1000.0
    if p.suffix.lower() == ".fcsv":
        lines = [
            "# Markups fiducial file version = 4.11",
            "# CoordinateSystem = RAS",
            "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID",
        ]
        lines += [
            f"{i},{x:.4f},{y:.4f},{z:.4f},0,0,0,1,1,1,0,P{i},," for i, (x, y, z) in enumerate(mm)
        ]
        text = "\n".join(lines) + "\n"
    else:
        text = "x_mm,y_mm,z_mm\n" + "".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in mm)

    def write(tmp: Path) -> None:
        tmp.write_text(text)

    return write_atomically(p, write)
