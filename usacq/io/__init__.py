"""File formats: alignment logs (HDF5) and tracked-frame sequences (PLUS .igs.mha)."""

from usacq.io.alignment_log import (
    AlignmentLog,
    AlignmentLogError,
    RotationCommand,
    RotationRecord,
    read_alignment_log,
    write_alignment_log,
)
from usacq.io.sequence import (
    RecoveryWarning,
    SequenceError,
    SequenceHeader,
    SequenceWriter,
    TrackedFrame,
    TrackedSequence,
    frames_transform,
    inspect_partial,
    iter_frames,
    read_sequence,
    recover_sequence,
    write_sequence,
)

__all__ = [
    "RecoveryWarning",
    "SequenceError",
    "SequenceHeader",
    "SequenceWriter",
    "TrackedFrame",
    "TrackedSequence",
    "frames_transform",
    "inspect_partial",
    "iter_frames",
    "read_sequence",
    "recover_sequence",
    "write_sequence",
    "AlignmentLog",
    "AlignmentLogError",
    "RotationCommand",
    "RotationRecord",
    "read_alignment_log",
    "write_alignment_log",
]
