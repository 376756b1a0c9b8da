"""Rigid registration of ultrasound bone points to a bone model (CT / MRI mesh or the simulator's).

* :mod:`usacq.registration.points`: bone points in the reference frame, from each frame's
  detected bone curve (``bone_eval``) or from a compounded volume;
* :mod:`usacq.registration.icp`: several starts, then robust point-to-plane ICP
  (:func:`register`), with fitness, inlier ratio and the fit's information matrix;
* :mod:`usacq.registration.metrics`: TRE at landmarks, distance to the true surface, the
  error in the motions the data constrain;
* :mod:`usacq.registration.transform_io`: an ITK transform file and points for 3D Slicer.

See ``docs/compound.md`` ("Bone registration").
"""

from usacq.registration.icp import MeshModel, Registration, register
from usacq.registration.metrics import (
    landmarks_near,
    observable_error,
    random_rigid,
    surface_distance,
    target_registration_error,
)
from usacq.registration.points import (
    BonePoints,
    bone_points_from_sweep,
    bone_points_from_volume,
    points_from_rows,
)
from usacq.registration.transform_io import read_transform, write_points, write_transform

__all__ = [
    "BonePoints",
    "MeshModel",
    "Registration",
    "bone_points_from_sweep",
    "bone_points_from_volume",
    "landmarks_near",
    "observable_error",
    "points_from_rows",
    "random_rigid",
    "read_transform",
    "register",
    "surface_distance",
    "target_registration_error",
    "write_points",
    "write_transform",
]
