"""A force sensor read through the rig's identified axis coupling.

A calibrated F/T sensor still couples its force axes by a few tenths of a percent, and
its holder turns them by up to a degree; both leak the axial contact force into the
lateral reading the alignment uses.  The rotation belongs to the mounting
(``sensor2tcp``); the rest is a symmetric matrix ``P`` (the sensor reads ``P f`` for a
force ``f`` along its own axes), identified once per mounting from static poses
(``normal_align.sensor_calibration``, ``usacq calibrate-sensor``) and stated in
``[mounting] force_coupling``.  :class:`CoupledForceSensor` applies ``P^-1`` to every
force sample as it is drained, so that every estimator, log and recording downstream
sees corrected forces (torques pass unchanged).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from usacq.devices.base import ForceSensor, WrenchBatch
from usacq.rig import check_force_coupling

__all__ = ["CoupledForceSensor"]

class CoupledForceSensor:
    """``sensor`` with its forces corrected by ``P^-1`` (module docstring).

    Parameters
    ----------
    sensor : ForceSensor
    force_coupling : (3, 3) float
        ``P`` (:func:`usacq.rig.check_force_coupling`).
    """

    def __init__(self, sensor: ForceSensor, force_coupling: ArrayLike) -> None:
        self.sensor = sensor
        self.force_coupling = check_force_coupling(force_coupling)
        self._inverse_t = np.linalg.inv(self.force_coupling).T

    def correct(self, forces: ArrayLike) -> np.ndarray:
        """Raw force samples ``(N, 3)`` of the wrapped sensor, corrected by ``P^-1``."""
        return np.asarray(forces, dtype=np.float64) @ self._inverse_t

    def drain(self) -> WrenchBatch:
        batch = self.sensor.drain()
        if len(batch) == 0:
            return batch
        w = np.array(batch.wrench, dtype=np.float64, copy=True)
        w[:, :3] = self.correct(w[:, :3])
        return WrenchBatch(batch.times, w)

    def bias(self) -> None:
        self.sensor.bias()

    def __getattr__(self, name: str) -> object:
        # Anything else of the wrapped sensor (its clock, its faults) stays reachable.
        return getattr(self.sensor, name)
