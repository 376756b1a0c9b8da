"""The built-in simulator: scenes, contact, F/T sensor, robot, ultrasound.

The physical simulator (see ``docs/simulator.md``)::

    from usacq.sim import SimWorld, SimEffects
    world = SimWorld.create("phantom_5", probe="linear", seed=0, effects=SimEffects())
    world.robot    # usacq.devices.base.Robot
    world.sensor   # usacq.devices.base.ForceSensor

Modules: :mod:`~usacq.sim.scenes` (tissue), :mod:`~usacq.sim.contact` (probe face
on tissue), :mod:`~usacq.sim.ft_sensor` (ATI Gamma), :mod:`~usacq.sim.kinematics`
(iiwa 7 R800), :mod:`~usacq.sim.robot` (servo loop, force control),
:mod:`~usacq.sim.effects` (switchable non-idealities), :mod:`~usacq.sim.world`
(composition), :mod:`~usacq.sim.history` (ground truth record),
:mod:`~usacq.sim.timing` (real-time factor).

The names below are imported lazily, so that ``import usacq.sim.<module>`` of a
light module does not load trimesh and scipy.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ContactModel",
    "ContactParams",
    "FTSensorConfig",
    "NetFTPeer",
    "ProbeLoad",
    "RobotConfig",
    "RobotPeer",
    "Scene",
    "SimEffects",
    "SimForceSensor",
    "SimImageSource",
    "SimRobot",
    "SimWorld",
    "TrialSpec",
    "UltrasoundPeer",
    "UltrasoundSimulator",
    "available_scenes",
    "check_scenes",
    "load_scene",
    "run_trial",
]

_WHERE = {
    "ContactModel": "contact",
    "ContactParams": "contact",
    "FTSensorConfig": "ft_sensor",
    "NetFTPeer": "netft_peer",
    "ProbeLoad": "ft_sensor",
    "RobotConfig": "robot",
    "RobotPeer": "robot_peer",
    "Scene": "scenes",
    "SimEffects": "effects",
    "SimForceSensor": "ft_sensor",
    "SimImageSource": "image_source",
    "SimRobot": "robot",
    "SimWorld": "world",
    "TrialSpec": "trials",
    "UltrasoundPeer": "ultrasound_peer",
    "UltrasoundSimulator": "ultrasound",
    "run_trial": "trials",
    "available_scenes": "scenes",
    "check_scenes": "scenes",
    "load_scene": "scenes",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"usacq.sim.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'usacq.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
