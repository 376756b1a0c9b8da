"""B-mode ultrasound simulator: the public names of :mod:`usacq.sim.bmode`.

``UltrasoundSimulator(scene, probe, config, seed).frame(tcp2base, t) -> BModeFrame``;
see ``docs/ultrasound_sim.md``.
"""

from usacq.sim.bmode import (
    DEFAULT_LAYER_ACOUSTICS,
    BModeConfig,
    BModeFrame,
    LayerAcoustics,
    ProbeModel,
    UltrasoundSimulator,
    bone_facing_point,
    contact_pose,
)

__all__ = [
    "DEFAULT_LAYER_ACOUSTICS",
    "BModeConfig",
    "BModeFrame",
    "LayerAcoustics",
    "ProbeModel",
    "UltrasoundSimulator",
    "bone_facing_point",
    "contact_pose",
]
