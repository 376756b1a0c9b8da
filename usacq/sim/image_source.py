"""The simulated ultrasound machine: an ImageSource rendering B-mode along the true path.

Frames are rendered lazily on :meth:`SimImageSource.drain`, at the machine's frame
rate, at the probe pose the simulated robot really had at each frame time (the
world's ground-truth history, not the noisy pose reports), so a sweep recorded from
the simulator carries frames that match the motion, with their ground truth (bone
surface, annotated bone area, G_l, G_r) in ``ImageFrame.extras``.

A drain is two steps, which a served simulator runs in different places
(:mod:`usacq.sim.render_pool`): :meth:`SimImageSource.due` reads the world (cheap:
the frame times due and the true poses then, as :class:`FrameRequest` records; it
must run where the world is not being stepped) and :func:`render_frame` renders one
request (expensive, a pure function of the request and the :class:`RenderSpec`, so
any process holding the same spec renders the same image).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from usacq.devices.base import ImageFrame
from usacq.rig import ProbeGeometry
from usacq.sim.bmode import BModeConfig, UltrasoundSimulator
from usacq.sim.history import StateHistory
from usacq.sim.scenes import Scene
from usacq.sim.world import SimWorld

__all__ = ["FrameRequest", "RenderSpec", "SimImageSource", "render_frame"]


@dataclass(frozen=True)
class FrameRequest:
    """A frame that is due: what rendering it needs from the world.

    Attributes
    ----------
    frame_number : int
        1 for the first frame of the source, one more per frame due.
    time : float, s
        Acquisition time on the robot clock (the moment imaged).
    tcp2base : (4, 4) float
        True probe pose at ``time`` (A2B, m).
    """

    frame_number: int
    time: float
    tcp2base: NDArray[np.float64]


@dataclass(frozen=True)
class RenderSpec:
    """Everything that determines the images: build the same simulator anywhere.

    Picklable (for worker processes): the B-mode configuration is kept as its
    constructor arguments.

    Attributes
    ----------
    scene : Scene
    probe : ProbeGeometry or str
    config : dict
        Keyword arguments of :class:`~usacq.sim.bmode.BModeConfig`.
    seed : int
    latency : float, s
        Added to the acquisition time to stamp a frame.
    """

    scene: Scene
    probe: ProbeGeometry | str
    config: dict[str, Any]
    seed: Any
    latency: float

    @staticmethod
    def config_kwargs(config: BModeConfig | None) -> dict[str, Any]:
        """``config`` as plain constructor arguments (mappings as dicts)."""
        cfg = BModeConfig() if config is None else config
        if not isinstance(cfg, BModeConfig):
            raise ValueError(f"config: expected a BModeConfig, got {type(cfg).__name__}")
        out = {}
        for f in dataclasses.fields(cfg):
            if f.init:
                v = getattr(cfg, f.name)
                out[f.name] = dict(v) if isinstance(v, MappingProxyType) else v
        return out

    def build(self) -> UltrasoundSimulator:
        """The simulator these settings define (slow: meshes, kernels, tables)."""
        return UltrasoundSimulator(self.scene, self.probe, BModeConfig(**self.config), self.seed)


def render_frame(
    simulator: UltrasoundSimulator,
    request: FrameRequest,
    latency: float = 0.0,
    ground_truth: bool = True,
) -> ImageFrame:
    """Render one due frame.

    Parameters
    ----------
    simulator : UltrasoundSimulator
    request : FrameRequest
    latency : float, s
        Added to ``request.time`` for the frame's timestamp.
    ground_truth : bool
        Put the ground truth (bone rows and masks, G_l, G_r) in ``extras``; without
        it ``extras`` holds ``true_tcp2base`` only (what a served frame needs).

    Returns
    -------
    ImageFrame
        Stamped ``request.time + latency``.
    """
    pose = request.tcp2base
    f = simulator.frame(pose, float(request.time))
    extras: dict[str, Any] = {"true_tcp2base": pose}
    if ground_truth:
        extras.update(
            bone_rows=f.bone_rows,
            bone_mask=f.bone_mask,
            g_left=f.g_left,
            g_right=f.g_right,
            full_bone_mask=f.full_bone_mask,
        )
    return ImageFrame(
        image=f.image,
        timestamp=float(request.time) + latency,
        spacing=(float(f.pixel_spacing[0]), float(f.pixel_spacing[1])),
        image2probe=f.image2tcp,
        frame_number=request.frame_number,
        device="Image_Probe",
        extras=extras,
    )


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
    lazy : bool
        Build the renderer on first use instead of now (a served source renders in
        worker processes and never needs it here).
    """

    def __init__(
        self,
        world: SimWorld,
        frame_rate: float = 20.0,
        config: BModeConfig | None = None,
        seed: int = 0,
        latency: float = 0.0,
        *,
        lazy: bool = False,
    ) -> None:
        if not (np.isfinite(frame_rate) and 0 < frame_rate <= 200):
            raise ValueError(f"frame_rate: expected 0 < rate <= 200 Hz, got {frame_rate}")
        if not (np.isfinite(latency) and 0 <= latency < 1):
            raise ValueError(f"latency: expected 0 <= latency < 1 s, got {latency}")
        self.world = world
        self.config = config
        self.seed = seed
        self.frame_rate = float(frame_rate)
        self.latency = float(latency)
        self._simulator: UltrasoundSimulator | None = None
        if not lazy:
            self._simulator = self.spec().build()
        self._history: StateHistory = world.history
        self._cursor = self._history.register(world.now())
        self._next_time = world.now()
        self._count = 0
        self._stalls: list[tuple[float, float]] = []

    def inject_stall(self, start: float, duration: float) -> None:
        """Deliver no frame acquired in ``[start, start + duration)`` (robot clock, s): a
        stalled image stream, for tests."""
        if not (np.isfinite(start) and duration > 0):
            raise ValueError(
                f"stall: expected a finite start and duration > 0, got {start}, {duration}"
            )
        self._stalls.append((float(start), float(start) + float(duration)))

    def _stalled(self, t: float) -> bool:
        return any(a <= t < b for a, b in self._stalls)

    def skip(self) -> None:
        """Forget the frames up to now (e.g. during the alignment, before a sweep)."""
        self._next_time = self.world.now()
        self._history.release(self._cursor, self._next_time)

    @property
    def simulator(self) -> UltrasoundSimulator:
        """The renderer (built on first use: a served source renders elsewhere)."""
        if self._simulator is None:
            self._simulator = self.spec().build()
        return self._simulator

    def spec(self) -> RenderSpec:
        """What determines this source's images (for rendering in another process)."""
        return RenderSpec(
            self.world.scene,
            self.world.probe,
            RenderSpec.config_kwargs(self.config),
            self.seed,
            self.latency,
        )

    @property
    def next_time(self) -> float:
        """Acquisition time of the next frame, s (robot clock)."""
        return self._next_time

    def latest_frame_time(self) -> float | None:
        """Stamp of the latest frame acquired by now (rendered or not), s (robot clock
        plus the latency); ``None`` before the first."""
        now = self.world.now()
        period = 1.0 / self.frame_rate
        if now >= self._next_time:
            t = self._next_time + period * np.floor((now - self._next_time) / period)
        elif self._count:
            t = self._next_time - period
        else:
            return None
        while self._stalls and self._stalled(float(t)) and t >= self._next_time - period:
            t -= period  # the last frame before the stall
        return float(t) + self.latency

    def due(self) -> list[FrameRequest]:
        """The frames due since the last call, oldest first, without rendering them.

        Reads the world (its clock and history): call it between two servo steps.
        """
        now = self.world.now()
        period = 1.0 / self.frame_rate
        n = int(np.floor((now - self._next_time) / period)) + 1 if now >= self._next_time else 0
        if n <= 0:
            return []
        times = np.asarray(self._next_time + period * np.arange(n), dtype=np.float64)
        pos = self._history.interpolate(times, StateHistory.POSITION)
        rot = self._history.interpolate(times, StateHistory.ROTATION).reshape(-1, 3, 3)
        rot = Rotation.from_matrix(rot).as_matrix()  # re-orthonormalise the blend
        requests = []
        for k, t in enumerate(times):
            if self._stalls and self._stalled(float(t)):
                continue
            pose = np.eye(4)
            pose[:3, :3] = rot[k]
            pose[:3, 3] = pos[k]
            self._count += 1
            requests.append(FrameRequest(self._count, float(t), pose))
        self._next_time = float(times[-1]) + period
        self._history.release(self._cursor, self._next_time)
        return requests

    def render(self, request: FrameRequest) -> ImageFrame:
        """Render one request of :meth:`due` in this process."""
        return render_frame(self.simulator, request, self.latency)

    def drain(self) -> list[ImageFrame]:
        """Render every frame due since the last call, oldest first."""
        return [self.render(r) for r in self.due()]
