"""B-mode ultrasound image simulator (convolutional ray tracing through scene meshes).

See ``docs/ultrasound_sim.md`` for the model, its formulas and sources.  The public
entry point is :class:`UltrasoundSimulator`; ``usacq.sim.ultrasound`` re-exports the
same names.
"""

from usacq.sim.bmode.config import DEFAULT_LAYER_ACOUSTICS, BModeConfig, BModeFrame, LayerAcoustics
from usacq.sim.bmode.poses import bone_facing_point, contact_pose
from usacq.sim.bmode.probe import BeamSet, ImageGrid, ProbeModel
from usacq.sim.bmode.psf import Pulse, hilbert_envelope, rf_line
from usacq.sim.bmode.raycast import Hits, MeshCaster
from usacq.sim.bmode.reflection import (
    ReceiveAperture,
    SurfaceEcho,
    intensity_reflection,
    surface_echo,
)
from usacq.sim.bmode.simulator import UltrasoundSimulator
from usacq.sim.bmode.speckle import ScattererField

__all__ = [
    "DEFAULT_LAYER_ACOUSTICS",
    "BModeConfig",
    "BModeFrame",
    "BeamSet",
    "Hits",
    "ImageGrid",
    "LayerAcoustics",
    "MeshCaster",
    "ProbeModel",
    "Pulse",
    "ReceiveAperture",
    "ScattererField",
    "SurfaceEcho",
    "UltrasoundSimulator",
    "bone_facing_point",
    "contact_pose",
    "hilbert_envelope",
    "intensity_reflection",
    "rf_line",
    "surface_echo",
]
