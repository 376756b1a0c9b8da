"""The simulated ultrasound machine: an ImageSource rendering B-mode along the true path.

Frames are rendered lazily on :meth:`SimImageSource.drain`, at the machine's frame
rate, at the probe pose the simulated robot really had at each frame time (the
world's ground-truth history, not the noisy pose reports), so a sweep recorded from
the simulator carries frames that match the motion, with their ground truth (bone
surface, annotated bone area, G_l, G_r) in ``ImageFrame.extras``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from usacq.devices.base import ImageFrame
from usacq.sim.bmode import BModeConfig, UltrasoundSimulator
from usacq.sim.history import StateHistory
from usacq.sim.world import SimWorld

__all__ = ["SimImageSource"]


class SimImageSource:
    """ImageSource of a :class:`~usacq.sim.world.SimWorld`.

    Parameters
    ----------
    world : SimWorld
    frame_rate : float, Hz
    config : BModeConfig, optional
    seed : int
        Tissue scatterers and electronic noise.
    latency : float, s
        Frames are stamped this much after the moment they image (a real scanner's
        processing delay; the session's temporal calibration removes it).
    """

    def __init__(
        self,
        world: SimWorld,
        frame_rate: float = 20.0,
        config: BModeConfig | None = None,
        seed: int = 0,
        latency: float = 0.0,
    ) -> None:
        if not (np.isfinite(frame_rate) and 0 < frame_rate <= 200):
            raise ValueError(f"frame_rate: expected 0 < rate <= 200 Hz, got {frame_rate}")
        if not (np.isfinite(latency) and 0 <= latency < 1):
            raise ValueError(f"latency: expected 0 <= latency < 1 s, got {latency}")
        self.world = world
        self.simulator = UltrasoundSimulator(world.scene, world.probe, config, seed)
        self.frame_rate = float(frame_rate)
        self.latency = float(latency)
        self._history: StateHistory = world.history
        self._cursor = self._history.register(world.now())
        self._next_time = world.now()
        self._count = 0

    def skip(self) -> None:
        """Forget the frames up to now (e.g. during the alignment, before a sweep)."""
        self._next_time = self.world.now()
        self._history.release(self._cursor, self._next_time)

    def drain(self) -> list[ImageFrame]:
        """Render every frame due since the last call, oldest first."""
        now = self.world.now()
        period = 1.0 / self.frame_rate
        n = int(np.floor((now - self._next_time) / period)) + 1 if now >= self._next_time else 0
        if n <= 0:
            return []
        times = np.asarray(self._next_time + period * np.arange(n), dtype=np.float64)
        pos = self._history.interpolate(times, StateHistory.POSITION)
        rot = self._history.interpolate(times, StateHistory.ROTATION).reshape(-1, 3, 3)
        rot = Rotation.from_matrix(rot).as_matrix()  # re-orthonormalise the blend
        frames = []
        for k, t in enumerate(times):
            pose = np.eye(4)
            pose[:3, :3] = rot[k]
            pose[:3, 3] = pos[k]
            f = self.simulator.frame(pose, float(t))
            self._count += 1
            frames.append(
                ImageFrame(
                    image=f.image,
                    timestamp=float(t) + self.latency,
                    spacing=(float(f.pixel_spacing[0]), float(f.pixel_spacing[1])),
                    image2probe=f.image2tcp,
                    frame_number=self._count,
                    device="Image_Probe",
                    extras={
                        "true_tcp2base": pose,
                        "bone_rows": f.bone_rows,
                        "bone_mask": f.bone_mask,
                        "g_left": f.g_left,
                        "g_right": f.g_right,
                        "full_bone_mask": f.full_bone_mask,
                    },
                )
            )
        self._next_time = float(times[-1]) + period
        self._history.release(self._cursor, self._next_time)
        return frames
