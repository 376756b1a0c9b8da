"""Simulated ATI Gamma force/torque sensor on the flange, behind the probe.

What a sample holds (eq. 16 of the paper, with ``+ sF_off``):

``sF_m = sF_r + s_bR bW + sF_off(t) + vibration + noise``, quantised to counts,
clipped at the sensing range, minus the tare of the last :meth:`SimForceSensor.bias`.

* ``sF_r``: the contact wrench on the probe, moved from the TCP to the sensor
  origin (``sensor2tcp``: rotation ``[0 1 0; -1 0 0; 0 0 1]``, origin
  ``ProbeGeometry.length`` behind the TCP along the probe axis);
* ``s_bR bW``: the probe's weight ``bW = [0, 0, -m g]`` in {base} seen in the sensor
  frame, with its moment about the sensor origin (centre of mass on the probe axis);
* ``sF_off(t)``: preload offset plus a slow linear drift;
* a vibration from the robot servo (three tones) and white Gaussian noise.

Timing: the sensor samples at 83 Hz on its own clock
(``sensor_time = offset + (1 + rate_error) robot_time``); each stamp carries
jitter; the content of a sample stamped ``t`` is the wrench at ``t - latency``
(an effective delay of the force stream relative to the pose stream).

Samples are generated lazily from the :class:`~usacq.sim.history.StateHistory`
when :meth:`SimForceSensor.drain` is called, all at once (vectorised); the noise
streams are drawn in sample order, so the data do not depend on how often one
drains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from usacq.devices.base import WrenchBatch
from usacq.geometry import as_transform, as_vector3
from usacq.rig import ProbeGeometry
from usacq.sim.effects import SimEffects
from usacq.sim.history import StateHistory

__all__ = ["FT_FAULTS", "GRAVITY", "FTFault", "FTSensorConfig", "ProbeLoad", "SimForceSensor"]

#: Sensor faults :meth:`SimForceSensor.inject` can simulate (``docs/safety.md``).
FT_FAULTS = ("dropout", "spike", "nan", "bias")

#: Standard gravity, m/s^2.
GRAVITY = 9.81


@dataclass(frozen=True)
class ProbeLoad:
    """Mass properties of what hangs on the sensor (probe plus fixture).

    Attributes
    ----------
    mass : float, kg
    com_sensor : (3,) float, m
        Centre of mass in the sensor frame.
    """

    mass: float
    com_sensor: tuple[float, float, float]

    def __post_init__(self) -> None:
        m = float(self.mass)
        if not (math.isfinite(m) and m >= 0):
            raise ValueError(f"ProbeLoad.mass: expected >= 0 kg, got {m}")
        c = as_vector3(self.com_sensor, "ProbeLoad.com_sensor")
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "com_sensor", (float(c[0]), float(c[1]), float(c[2])))

    @classmethod
    def for_probe(cls, probe: ProbeGeometry) -> ProbeLoad:
        """The paper's loads: ``bW = [0 0 -3.05] N`` (linear, 0.311 kg) and
        ``[0 0 -4.33] N`` (convex, 0.441 kg); centre of mass on the probe axis at
        45 % of the sensor-to-TCP distance."""
        mass = 3.05 / GRAVITY if probe.kind == "linear" else 4.33 / GRAVITY
        return cls(mass, (0.0, 0.0, 0.45 * probe.length))

    @property
    def weight_base(self) -> NDArray[np.float64]:
        """``bW = [0, 0, -m g]``, N."""
        return np.array([0.0, 0.0, -self.mass * GRAVITY])


@dataclass(frozen=True)
class FTFault:
    """A sensor fault for tests, over the robot-clock window ``[start, start + duration)``.

    Attributes
    ----------
    kind : {"dropout", "spike", "nan", "bias"}
        ``dropout``: no samples; ``spike``: ``value`` added to the samples (a window
        shorter than a sample period: the first sample at or after ``start`` alone);
        ``nan``: every value NaN;
        ``bias``: ``value`` added from ``start`` on (a jump of the offset).
    start : float, s
    duration : float, s
    value : (6,) float, N and N m
    """

    kind: str
    start: float
    duration: float = math.inf
    value: tuple[float, float, float, float, float, float] = (0.0, 0.0, 30.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in FT_FAULTS:
            raise ValueError(f"FTFault.kind: expected one of {FT_FAULTS}, got {self.kind!r}")
        if not (math.isfinite(self.start) and self.duration > 0):
            raise ValueError(f"FTFault: expected a finite start and duration > 0, got {self}")


@dataclass(frozen=True)
class FTSensorConfig:
    """Properties of the sensor itself (the switchable effects are in SimEffects).

    Attributes
    ----------
    rate : float, Hz
        Nominal sample rate on the sensor clock (the paper reads 83 Hz).
    counts_per_force : float, counts/N
        Resolution 1/80 N.
    counts_per_torque : float, counts/(N m)
        Resolution 1/4000 N m.
    force_range : (3,) float, N
        Sensing range (Gamma SI-32-2.5).
    torque_range : (3,) float, N m
    vibration_frequencies : tuple of float, Hz
        Servo vibration tones.
    offset_force : float, N
        Standard deviation of the per-axis preload offset drawn per seed.
    offset_torque : float, N m
    bias_samples : int
        Readings averaged by :meth:`SimForceSensor.bias`.
    """

    rate: float = 83.0
    counts_per_force: float = 80.0
    counts_per_torque: float = 4000.0
    force_range: tuple[float, float, float] = (32.0, 32.0, 100.0)
    torque_range: tuple[float, float, float] = (2.5, 2.5, 2.5)
    vibration_frequencies: tuple[float, ...] = (7.3, 17.9, 33.1)
    offset_force: float = 1.0
    offset_torque: float = 0.05
    bias_samples: int = 16

    def __post_init__(self) -> None:
        for key in ("rate", "counts_per_force", "counts_per_torque"):
            v = float(getattr(self, key))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FTSensorConfig.{key}: expected > 0, got {v}")
        if any(not f > 0 for f in self.force_range + self.torque_range):
            raise ValueError(
                f"FTSensorConfig: ranges must be > 0, got {self.force_range}, {self.torque_range}"
            )
        if any(not (math.isfinite(f) and f > 0) for f in self.vibration_frequencies):
            raise ValueError(
                "FTSensorConfig.vibration_frequencies: expected values > 0 Hz, got "
                f"{self.vibration_frequencies}"
            )
        if self.bias_samples < 1:
            raise ValueError(f"FTSensorConfig.bias_samples: expected >= 1, got {self.bias_samples}")


class SimForceSensor:
    """An F/T sensor streaming on its own clock; implements ``usacq.devices.base.ForceSensor``.

    Parameters
    ----------
    history : StateHistory
        Ground truth written by the robot.
    clock : callable
        Returns the current robot time (s), the simulator's reference clock.
    sensor2tcp : (4, 4) array_like
    load : ProbeLoad
    effects : SimEffects
    rngs : dict of numpy Generator
        Streams ``ft_noise``, ``ft_params``, ``ft_jitter``, ``ft_bias``.
    config : FTSensorConfig, optional
    """

    def __init__(
        self,
        history: StateHistory,
        clock: Callable[[], float],
        sensor2tcp: ArrayLike,
        load: ProbeLoad,
        effects: SimEffects,
        rngs: dict[str, np.random.Generator],
        config: FTSensorConfig | None = None,
    ) -> None:
        self._hist = history
        self._clock = clock
        self.sensor2tcp = as_transform(sensor2tcp, "sensor2tcp")
        self.load = load
        self.effects = effects
        self.config = config or FTSensorConfig()
        self._rng_noise = rngs["ft_noise"]
        self._rng_jitter = rngs["ft_jitter"]
        self._rng_bias = rngs["ft_bias"]
        par = rngs["ft_params"]
        c = self.config
        e = effects
        # Parameters drawn once per seed (always drawn, so that switching one effect
        # off does not change the others).
        off = par.normal(size=6) * np.array([c.offset_force] * 3 + [c.offset_torque] * 3)
        drift = par.normal(size=6) * np.array([1.0, 1.0, 1.0, 0.05, 0.05, 0.05])
        n_tones = len(c.vibration_frequencies)
        phases = par.uniform(0.0, 2.0 * math.pi, size=(n_tones, 6))
        weights = par.uniform(0.5, 1.0, size=(n_tones, 6)) / n_tones
        self._offset0 = off if e.ft_offset else np.zeros(6)
        self._drift = drift * e.ft_drift
        self._vib_phase = phases
        self._vib_amp = weights * e.ft_vibration * np.array([1.0, 1.0, 1.0, 0.05, 0.05, 0.05])
        self._vib_omega = 2.0 * math.pi * np.asarray(c.vibration_frequencies)
        self._noise_std = np.array([e.ft_noise_force] * 3 + [e.ft_noise_torque] * 3)
        self._counts = np.array([c.counts_per_force] * 3 + [c.counts_per_torque] * 3)
        self._range = np.array(c.force_range + c.torque_range)
        self._rate_true = c.rate * (1.0 + e.ft_rate_error)  # samples per robot second
        # Drawn after the parameters above so that their values do not change.
        mount = par.normal(size=3) * e.ft_mount_error
        xtalk = par.normal(size=(3, 3)) * e.ft_crosstalk
        np.fill_diagonal(xtalk, 0.0)
        self._crosstalk = np.eye(3) + xtalk
        # Fixed mounting: tcp -> sensor.  The true sensor frame is the nominal one
        # turned by the mounting error (what the estimator is told is the nominal).
        r_err = Rotation.from_rotvec(mount).as_matrix()
        r_s2t = self.sensor2tcp[:3, :3] @ r_err
        self._r_s2t = r_s2t.copy()
        # TCP origin in the sensor frame.
        self._tcp_in_sensor = -r_s2t.T @ self.sensor2tcp[:3, 3]
        self._com = np.asarray(load.com_sensor, dtype=np.float64)
        self._mg = load.mass * GRAVITY if e.gravity else 0.0
        self._tare = np.zeros(6)
        self._next = 0  # next sample index
        self._last_stamp = -math.inf
        self._pending: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
        self._latest: tuple[float, NDArray[np.float64]] | None = None
        self._faults: list[FTFault] = []
        self._cursor = history.register(0.0)

    # ---- clocks
    @property
    def clock_offset(self) -> float:
        """``robot_time - sensor_time`` at robot time 0 (the nominal offset), s."""
        return -self.effects.ft_clock_offset

    def sensor_to_robot_time(self, sensor_time: ArrayLike) -> NDArray[np.float64]:
        """True mapping of sensor-clock stamps (without jitter) to robot time, s."""
        s = np.asarray(sensor_time, dtype=np.float64)
        return (s - self.effects.ft_clock_offset) / (1.0 + self.effects.ft_rate_error)

    def robot_to_sensor_time(self, robot_time: ArrayLike) -> NDArray[np.float64]:
        """Sensor clock reading at robot time ``robot_time``, s."""
        t = np.asarray(robot_time, dtype=np.float64)
        return self.effects.ft_clock_offset + (1.0 + self.effects.ft_rate_error) * t

    # ---- model
    def true_wrench(self, robot_time: ArrayLike, with_offset: bool = False) -> NDArray[np.float64]:
        """Noise-free wrench in the sensor frame (contact + weight [+ offset]) at robot times.

        No latency, no vibration, no quantisation, no tare.

        Parameters
        ----------
        robot_time : (k,) array_like, s
        with_offset : bool
            Add the offset and its drift.

        Returns
        -------
        (k, 6) float
        """
        t = np.atleast_1d(np.asarray(robot_time, dtype=np.float64))
        w = self._model(t)
        if with_offset:
            w += self._offset0 + self._drift * t[:, None]
        return w

    def _model(self, t_phys: NDArray[np.float64]) -> NDArray[np.float64]:
        """Contact + gravity in the sensor frame at physical times, (k, 6)."""
        h = self._hist
        wr = h.interpolate(t_phys, StateHistory.WRENCH)
        rot = h.interpolate(t_phys, StateHistory.ROTATION)
        r = self._r_s2t
        # Row-vector form: v_s = R_t2s v_tcp = v_tcp @ R_s2t.
        f = wr[:, :3] @ r
        tau = wr[:, 3:] @ r + np.cross(self._tcp_in_sensor, f)
        if self._mg:
            # Weight in {tcp}: R_tcp2base^T [0, 0, -m g] = -m g * (third row of R).
            g_tcp = -self._mg * rot[:, 6:9]
            g_s = g_tcp @ r
            f = f + g_s
            tau = tau + np.cross(self._com, g_s)
        f = f @ self._crosstalk.T
        return np.concatenate([f, tau], axis=1)

    def _reading(
        self, t_phys: NDArray[np.float64], t_robot: NDArray[np.float64], noise: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        w = self._model(t_phys)
        w += self._offset0 + self._drift * t_robot[:, None]
        if self.effects.ft_vibration > 0:
            ph = t_robot[:, None] * self._vib_omega[None, :]  # (k, tones)
            for j in range(ph.shape[1]):
                w += self._vib_amp[j] * np.sin(ph[:, j : j + 1] + self._vib_phase[j])
        w += noise
        return w

    def _digitise(self, w: NDArray[np.float64]) -> NDArray[np.float64]:
        """Counts (quantisation), saturation; returns the value in N and N m."""
        e = self.effects
        if e.ft_quantisation:
            w = np.rint(w * self._counts) / self._counts
        if e.ft_saturation:
            w = np.clip(w, -self._range, self._range)
        return w

    def _generate_until(self, now: float) -> None:
        k_end = int(math.floor(now * self._rate_true + 1e-9))  # last sample acquired by now
        if k_end < self._next:
            return
        k = np.arange(self._next, k_end + 1)
        self._next = k_end + 1
        e = self.effects
        t_acq = k / self._rate_true  # robot clock
        stamps = e.ft_clock_offset + k / self.config.rate
        if e.ft_jitter > 0:
            jit = self._rng_jitter.normal(size=k.size) * e.ft_jitter
            np.clip(jit, -0.3 / self.config.rate, 0.3 / self.config.rate, out=jit)
            stamps = stamps + jit
        noise = self._rng_noise.normal(size=(k.size, 6)) * self._noise_std
        w = self._digitise(self._reading(t_acq - e.latency, t_acq, noise)) - self._tare
        if self._faults:
            stamps, w = self._apply_faults(t_acq, stamps, w)
        self._hist.release(self._cursor, (k_end + 1) / self._rate_true - e.latency)
        if not stamps.size:
            return
        self._pending.append((stamps, w))
        self._latest = (float(stamps[-1]), w[-1].copy())

    def inject(self, fault: FTFault) -> None:
        """Simulate ``fault`` on the samples acquired in its window (tests, benchmarks)."""
        if not isinstance(fault, FTFault):
            raise ValueError(f"fault: expected an FTFault, got {fault!r}")
        self._faults.append(fault)

    def _apply_faults(
        self, t: NDArray[np.float64], stamps: NDArray[np.float64], w: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        keep = np.ones(t.size, dtype=bool)
        w = w.copy()
        for f in self._faults:
            inside = (t >= f.start) & (t < f.start + f.duration)
            inside |= (t >= f.start) & (t - 1.0 / self._rate_true < f.start)  # the first one
            if f.kind == "dropout":
                keep &= ~inside
            elif f.kind == "nan":
                w[inside] = np.nan
            else:  # spike, bias
                w[inside] += np.asarray(f.value)
        return stamps[keep], w[keep]

    # ---- ForceSensor protocol
    def drain(self) -> WrenchBatch:
        """All samples acquired since the previous call (sensor clock stamps), oldest first."""
        self._generate_until(self._clock())
        if not self._pending:
            return WrenchBatch(np.zeros(0), np.zeros((0, 6)))
        times = np.concatenate([p[0] for p in self._pending])
        wrench = np.concatenate([p[1] for p in self._pending])
        self._pending.clear()
        return WrenchBatch(times, wrench)

    def latest_wrench(self) -> tuple[float, NDArray[np.float64]] | None:
        """The latest sample acquired by now without draining it: (sensor-clock stamp s,
        (6,) wrench), or ``None`` before the first."""
        self._generate_until(self._clock())
        if self._latest is None:
            return None
        return self._latest[0], self._latest[1].copy()

    def bias(self) -> None:
        """Tare: subsequent samples read zero at the current load (like the Net F/T bias).

        Samples acquired before the call keep the old tare.  The tare is the mean of
        ``bias_samples`` readings at the current instant, quantised.
        """
        now = self._clock()
        self._generate_until(now)
        n = self.config.bias_samples
        noise = (self._rng_bias.normal(size=(n, 6)) * self._noise_std).mean(axis=0, keepdims=True)
        t = np.array([now])
        w = self._reading(t - self.effects.latency, t, noise)
        self._tare = self._digitise(w)[0]

    @property
    def tare(self) -> NDArray[np.float64]:
        """(6,) current tare, N and N m."""
        return self._tare.copy()

    @property
    def offset(self) -> NDArray[np.float64]:
        """(6,) true offset at robot time 0 (preload), before any tare, N and N m."""
        return self._offset0.copy()
