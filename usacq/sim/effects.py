"""The simulator's switchboard of non-idealities, and its seeded random streams.

Every effect that makes the real problem hard is one field of :class:`SimEffects`
(a frozen dataclass): set it to zero / ``False`` to switch it off.
:meth:`SimEffects.ideal` switches all of them off for analytic tests (gravity on
the probe stays: it is physics, not a non-ideality; switch it off explicitly with
``dataclasses.replace(SimEffects.ideal(), gravity=False)``).

Randomness comes from :func:`rng_streams`: one ``numpy.random.Generator`` per
noise source, spawned from one seed, so switching one effect off does not change
the random numbers another effect draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["RNG_STREAMS", "SimEffects", "rng_streams"]


@dataclass(frozen=True)
class SimEffects:
    """Which non-idealities the simulator includes, and how strong they are.

    Attributes
    ----------
    ft_noise_force : float, N
        Standard deviation of white Gaussian noise per force axis (ATI Gamma ~0.05 N).
    ft_noise_torque : float, N m
        Standard deviation per torque axis.
    ft_quantisation : bool
        Round to the sensor's counts (resolution set by the sensor configuration,
        1/80 N and 1/4000 N m by default).
    ft_saturation : bool
        Clip at the sensing range (Gamma SI-32-2.5: 32 N in x/y, 100 N in z, 2.5 N m).
    ft_offset : bool
        A constant offset of the raw reading (preload of the mounting, sensor bias),
        drawn once per seed; the reason load identification is needed.
    ft_drift : float, N/s
        Standard deviation of the per-axis linear drift rate of the offset (thermal
        drift), drawn once per seed; torques drift at ``ft_drift * 0.05 m``.
    ft_vibration : float, N
        Amplitude of the vibration the robot servo puts on the sensor (three tones
        between a few Hz and tens of Hz); torques scaled by 0.05 m.
    ft_jitter : float, s
        Standard deviation of the time-stamp jitter of F/T samples.
    ft_clock_offset : float, s
        Offset of the sensor clock: ``sensor_time = offset + (1 + rate_error) * robot_time``.
    ft_rate_error : float
        Relative rate error of the sensor clock (2e-5 = 20 ppm).
    latency : float, s
        Effective delay of the force stream relative to the pose stream: a sample
        stamped ``t`` holds the wrench at ``t - latency``.  The paper's speed study
        suggests up to ~0.3 s of effective lag on the real system.
    pose_noise_position : float, m
        Standard deviation of the reported TCP position per axis.
    pose_noise_rotation : float, rad
        Standard deviation of the reported orientation per axis (small rotation vector).
    servo_bandwidth : float, Hz
        Natural frequency of the second-order lag (damping 0.7) with which the arm
        tracks its commanded path; ``inf`` tracks perfectly.
    friction : float
        Coulomb friction coefficient between probe and skin (gel: small).  Only acts
        when ``shear_stiffness > 0``; ``inf`` is perfect stick.
    shear_stiffness : float
        Tangential foundation stiffness as a fraction of the local normal stiffness
        (0 = no tangential force: frictionless springs along the tissue normal).
    tissue_damping : float, s
        Kelvin-Voigt relaxation time of the tissue: pressure ``k (d + tau dd/dt)``.
    breathing : bool
        Let scenes with a breathing motion (``lower_back``) move.
    gravity : bool
        Gravity on the probe (weight in the F/T reading).
    ft_mount_error : float, rad
        Standard deviation per axis of the rotation between the sensor's nominal
        mounting (the paper's ``tcp_s R``) and the true one (a printed holder is good
        to about a degree), drawn once per seed.  It leaks the axial contact force into
        the lateral reading: ``F_c sin(error)``, a bias the paper's method cannot tell
        from a tilt.
    ft_crosstalk : float
        Standard deviation of the off-diagonal terms of the force calibration matrix
        (ATI specifies cross-talk of a few percent of full scale), drawn once per seed.
    """

    ft_noise_force: float = 0.05
    ft_noise_torque: float = 0.002
    ft_quantisation: bool = True
    ft_saturation: bool = True
    ft_offset: bool = True
    ft_drift: float = 5e-4
    ft_vibration: float = 0.02
    ft_jitter: float = 0.001
    ft_clock_offset: float = 0.0
    ft_rate_error: float = 2e-5
    latency: float = 0.03
    pose_noise_position: float = 5e-5
    pose_noise_rotation: float = math.radians(0.01)
    servo_bandwidth: float = 6.0
    friction: float = 0.03
    shear_stiffness: float = 0.3
    tissue_damping: float = 0.05
    breathing: bool = True
    gravity: bool = True
    ft_mount_error: float = math.radians(1.0)
    ft_crosstalk: float = 0.005

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(f.default, bool):
                if not isinstance(v, bool | np.bool_):
                    raise ValueError(f"SimEffects.{f.name}: expected a bool, got {v!r}")
                object.__setattr__(self, f.name, bool(v))
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"SimEffects.{f.name}: expected a number, got {v!r}") from None
            if math.isnan(x):
                raise ValueError(f"SimEffects.{f.name}: got NaN")
            if f.name == "ft_clock_offset":
                if not math.isfinite(x):
                    raise ValueError(f"SimEffects.{f.name}: expected a finite offset, got {x}")
            elif f.name in ("servo_bandwidth", "friction"):
                if not x > 0 and not (f.name == "friction" and x == 0):
                    raise ValueError(f"SimEffects.{f.name}: expected > 0, got {x}")
            elif not (math.isfinite(x) and x >= 0):
                raise ValueError(f"SimEffects.{f.name}: expected a finite value >= 0, got {x}")
            if f.name == "ft_rate_error" and x > 1e-2:
                raise ValueError(f"SimEffects.ft_rate_error: expected <= 1e-2, got {x}")
            object.__setattr__(self, f.name, x)

    @classmethod
    def ideal(cls) -> SimEffects:
        """Everything off: noiseless, driftless, no latency, exact clocks, perfect
        tracking, frictionless elastic contact, no breathing.  Gravity stays on."""
        return cls(
            ft_noise_force=0.0,
            ft_noise_torque=0.0,
            ft_quantisation=False,
            ft_saturation=False,
            ft_offset=False,
            ft_drift=0.0,
            ft_vibration=0.0,
            ft_jitter=0.0,
            ft_clock_offset=0.0,
            ft_rate_error=0.0,
            latency=0.0,
            pose_noise_position=0.0,
            pose_noise_rotation=0.0,
            servo_bandwidth=math.inf,
            friction=0.0,
            shear_stiffness=0.0,
            tissue_damping=0.0,
            breathing=False,
            gravity=True,
            ft_mount_error=0.0,
            ft_crosstalk=0.0,
        )

    def as_dict(self) -> dict[str, float | bool]:
        """Field name to value (JSON-friendly, ``inf`` kept as float)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: Names of the random streams, in spawn order (append new ones at the end so that
#: existing streams keep their numbers).
RNG_STREAMS: tuple[str, ...] = (
    "ft_noise",
    "ft_params",
    "ft_jitter",
    "ft_bias",
    "pose_noise",
    "scene",
)


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """One independent generator per noise source, all from ``seed``.

    Parameters
    ----------
    seed : int
        >= 0.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    children = np.random.SeedSequence(int(seed)).spawn(len(RNG_STREAMS))
    return {name: np.random.default_rng(ss) for name, ss in zip(RNG_STREAMS, children, strict=True)}
