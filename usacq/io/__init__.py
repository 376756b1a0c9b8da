"""File formats: alignment logs (HDF5), later sweeps and volumes."""

from usacq.io.alignment_log import (
    AlignmentLog,
    AlignmentLogError,
    ProbeGeometry,
    RotationCommand,
    RotationRecord,
    read_alignment_log,
    write_alignment_log,
)

__all__ = [
    "AlignmentLog",
    "AlignmentLogError",
    "ProbeGeometry",
    "RotationCommand",
    "RotationRecord",
    "read_alignment_log",
    "write_alignment_log",
]
