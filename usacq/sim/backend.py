"""The in-process simulator as a backend (``usacq.backends`` entry point ``sim``).

It owns every role at once: one :class:`~usacq.sim.world.SimWorld` drives the robot and
the F/T sensor, and :class:`~usacq.sim.image_source.SimImageSource` renders its B-mode
frames; motions advance simulated time in the caller's thread (``in_process``).  It
registers itself like a third-party backend, so the acquisition never imports it.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from usacq.devices.base import DeviceSet
from usacq.rig import Rig

__all__ = ["SimBackend"]


class SimBackend:
    """``open_all(config, scene=..., probe=..., seed=..., **world_options)``."""

    name = "sim"
    roles = ("robot", "force_sensor", "image_source")

    def open_all(
        self,
        config: Any,
        scene: str | None = None,
        probe: str | None = None,
        seed: int | None = None,
        scene_sweep_direction: bool = False,
        **world_options: Any,
    ) -> DeviceSet:
        """Robot, F/T sensor and ultrasound machine of one simulated world.

        Parameters
        ----------
        config : usacq.acquisition.SessionConfig
            ``[sim]`` gives the scene, seed and start offsets unless passed here.
        scene, probe, seed : optional
            Override the configuration's.
        scene_sweep_direction : bool
            Sweep along the scene's ``sweep_direction`` (along the limb) instead of the
            configuration's.
        world_options
            Passed to :meth:`SimWorld.create` (``tilt_in``, ``tilt_out``, ``clearance``,
            ``heading``, ``effects``, ...).
        """
        from usacq.sim.image_source import SimImageSource
        from usacq.sim.world import SimWorld

        scene = config.sim.scene if scene is None else scene
        probe = config.probe if probe is None else probe
        seed = config.sim.seed if seed is None else seed
        world = SimWorld.create(
            scene,
            probe,
            seed=seed,
            tilt_in=world_options.pop("tilt_in", config.sim.tilt_in),
            tilt_out=world_options.pop("tilt_out", config.sim.tilt_out),
            clearance=world_options.pop("clearance", 0.03),
            **world_options,
        )
        changes: dict[str, Any] = {"probe": probe}
        if scene_sweep_direction:
            # the scene knows which way a sweep stays on its anatomy (along a limb)
            changes["sweep"] = replace(config.sweep, direction=world.scene.sweep_direction)
        images = SimImageSource(world, frame_rate=config.image_source.frame_rate, seed=seed)
        # The simulated sensor's true mounting is the seed's draw; the software uses the
        # nominal one unless the configuration states an identified one (``[mounting]``
        # from ``usacq calibrate-sensor`` on the same scene and seed).
        rig = Rig(
            world.probe,
            world.sensor2tcp if config.sensor2tcp is None else config.sensor2tcp,
            world.tcp2flange,
            config.image_calibration,
            config.force_sensor.clock_offset,
            config.image_source.temporal_calibration,
            force_coupling=config.force_coupling,
        )
        extras = {
            "true_normal_base": world.scene.true_normal(world.contact_point_base),
            # the truth under the TCP as it is now (after an alignment moved the TCP, e.g.
            # onto the centre of pressure): what the alignment's log records
            "true_normal_now": world.true_normal_base,
            "source": f"sim:{scene} probe={probe} seed={seed}",
            "world": world,
        }
        return DeviceSet(
            world.robot, world.sensor, images, rig, extras, in_process=True, config_changes=changes
        )
