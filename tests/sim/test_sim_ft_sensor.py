"""Simulated F/T sensor: weight, mounting, quantisation, rate, clocks, latency, bias, noise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from usacq.devices.base import ForceSensor
from usacq.geometry import SENSOR2TCP_ROTATION_PAPER
from usacq.rig import ProbeGeometry
from usacq.sim.effects import SimEffects, rng_streams
from usacq.sim.ft_sensor import GRAVITY, FTSensorConfig, ProbeLoad, SimForceSensor
from usacq.sim.history import StateHistory
from usacq.sim.world import mounting

PROBE = ProbeGeometry.linear_l14_5()
IDEAL = SimEffects.ideal()


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _history(
    rot: np.ndarray, wrench=(0, 0, 0, 0, 0, 0), duration=2.0, dt=0.005, step_at=None, step=None
):
    h = StateHistory()
    for k in range(int(round(duration / dt)) + 1):
        t = k * dt
        w = np.asarray(wrench, dtype=float)
        if step_at is not None and t >= step_at:
            w = w + np.asarray(step, dtype=float)
        h.append(t, np.zeros(3), rot, w)
    return h


def _sensor(h, effects=IDEAL, seed=0, load=None, config=None):
    clock = Clock()
    s2t, _ = mounting(PROBE)
    s = SimForceSensor(
        h, clock, s2t, load or ProbeLoad.for_probe(PROBE), effects, rng_streams(seed), config
    )
    return s, clock


def test_implements_the_protocol():
    s, _ = _sensor(_history(np.eye(3)))
    assert isinstance(s, ForceSensor)


def test_paper_loads():
    assert ProbeLoad.for_probe(ProbeGeometry.linear_l14_5()).weight_base[2] == pytest.approx(-3.05)
    assert ProbeLoad.for_probe(ProbeGeometry.convex_c5_2()).weight_base[2] == pytest.approx(-4.33)
    assert ProbeLoad.for_probe(PROBE).mass == pytest.approx(0.311, abs=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weight_in_the_sensor_frame_is_mg_rotated(seed):
    """No contact: the reading is s_bR [0, 0, -m g] and its moment about the sensor origin."""
    rot = Rotation.random(random_state=seed).as_matrix()  # tcp2base
    s, clock = _sensor(_history(rot))
    clock.t = 1.0
    w = s.drain().wrench
    load = ProbeLoad.for_probe(PROBE)
    sensor2base = rot @ SENSOR2TCP_ROTATION_PAPER
    f = sensor2base.T @ np.array([0.0, 0.0, -load.mass * GRAVITY])
    tau = np.cross(load.com_sensor, f)
    assert np.allclose(w[:, :3], f, atol=1e-12)
    assert np.allclose(w[:, 3:], tau, atol=1e-12)
    assert np.linalg.norm(w[0, :3]) == pytest.approx(3.05)


def test_contact_wrench_moves_to_the_sensor_origin():
    f_tcp = np.array([0.3, -0.2, -5.0])
    s, clock = _sensor(
        _history(np.eye(3), wrench=np.r_[f_tcp, 0, 0, 0]),
        effects=dataclasses.replace(IDEAL, gravity=False),
    )
    clock.t = 0.5
    w = s.drain().wrench[-1]
    r = SENSOR2TCP_ROTATION_PAPER
    assert np.allclose(r @ w[:3], f_tcp)  # F_tcp = tcp_s R F_s
    lever = np.array([0.0, 0.0, PROBE.length])  # TCP in the sensor frame
    assert np.allclose(w[3:], np.cross(lever, r.T @ f_tcp))


def test_quantisation_step():
    eff = dataclasses.replace(SimEffects(), latency=0.0)
    s, clock = _sensor(_history(np.eye(3), duration=3.0), effects=eff)
    clock.t = 3.0
    w = s.drain().wrench
    assert np.allclose(w[:, :3] * 80, np.rint(w[:, :3] * 80), atol=1e-9)
    assert np.allclose(w[:, 3:] * 4000, np.rint(w[:, 3:] * 4000), atol=1e-8)
    steps = np.unique(np.round(np.abs(np.diff(w[:, 2])) * 80))
    assert steps.min() >= 0 and np.all(steps == np.round(steps))
    assert np.std(w[:, 0]) == pytest.approx(0.05, rel=0.25)  # noise still there


def test_sample_rate_and_clock():
    eff = dataclasses.replace(IDEAL, ft_clock_offset=12.5, ft_rate_error=1e-3)
    s, clock = _sensor(_history(np.eye(3), duration=10.0), effects=eff)
    clock.t = 10.0
    b = s.drain()
    robot_times = s.sensor_to_robot_time(b.times)
    assert len(b) == int(math.floor(10.0 * 83.0 * (1 + 1e-3))) + 1
    assert np.allclose(np.diff(b.times), 1 / 83.0)  # regular on the sensor's own clock
    assert np.mean(np.diff(robot_times)) == pytest.approx(1 / (83.0 * 1.001), rel=1e-9)
    assert b.times[0] == pytest.approx(12.5)
    assert s.robot_to_sensor_time(robot_times[-1]) == pytest.approx(b.times[-1])
    assert s.clock_offset == -12.5
    assert robot_times[-1] <= 10.0


def test_jitter_keeps_stamps_increasing():
    eff = dataclasses.replace(IDEAL, ft_jitter=0.002)
    s, clock = _sensor(_history(np.eye(3), duration=5.0), effects=eff)
    clock.t = 5.0
    t = s.drain().times
    d = np.diff(t)
    assert np.all(d > 0)
    assert np.std(d) > 1e-3


def test_latency_delays_the_force_stream():
    step = (0, 0, -2.0, 0, 0, 0)
    eff = dataclasses.replace(IDEAL, gravity=False, latency=0.1)
    s, clock = _sensor(_history(np.eye(3), duration=2.0, step_at=1.0, step=step), effects=eff)
    clock.t = 2.0
    b = s.drain()
    seen = b.times[np.argmax(b.wrench[:, 2] < -1.0)]
    assert 1.1 <= seen < 1.1 + 1 / 83 + 0.006


def test_drain_returns_each_sample_once_and_chunking_does_not_matter():
    eff = SimEffects()
    a, ca = _sensor(_history(np.eye(3), duration=3.0), effects=eff, seed=4)
    b, cb = _sensor(_history(np.eye(3), duration=3.0), effects=eff, seed=4)
    ca.t = 3.0
    whole = a.drain()
    parts = []
    for t in np.linspace(0.1, 3.0, 17):
        cb.t = float(t)
        parts.append(b.drain())
    cb.t = 3.0
    assert len(b.drain()) == 0
    from usacq.devices.base import WrenchBatch

    joined = WrenchBatch.concatenate(parts)
    assert np.array_equal(joined.times, whole.times)
    assert np.array_equal(joined.wrench, whole.wrench)


def test_bias_zeroes_the_current_load():
    eff = dataclasses.replace(SimEffects(), ft_drift=0.0, ft_vibration=0.0)
    s, clock = _sensor(_history(np.eye(3), duration=4.0), effects=eff, seed=3)
    clock.t = 1.0
    before = s.drain().wrench
    assert np.abs(before[:, 2].mean()) > 0.5  # weight + offset
    s.bias()
    clock.t = 4.0
    after = s.drain().wrench
    assert np.all(np.abs(after[:, :3].mean(axis=0)) < 0.03)
    assert np.all(np.abs(after[:, 3:].mean(axis=0)) < 0.003)


def test_offset_and_drift_are_seeded_and_switchable():
    on = dataclasses.replace(IDEAL, ft_offset=True, ft_drift=1e-3)
    s1, c1 = _sensor(_history(np.eye(3), duration=10.0), effects=on, seed=5)
    s2, c2 = _sensor(_history(np.eye(3), duration=10.0), effects=on, seed=5)
    s3, c3 = _sensor(_history(np.eye(3), duration=10.0), effects=on, seed=6)
    assert np.array_equal(s1.offset, s2.offset) and not np.array_equal(s1.offset, s3.offset)
    c1.t = 10.0
    w = s1.drain().wrench
    truth = s1.true_wrench(np.array([0.0]))[0]
    assert np.allclose(w[0], truth + s1.offset, atol=1e-9)
    slope = (w[-1] - w[0]) / 10.0
    assert np.any(np.abs(slope[:3]) > 1e-4)  # drifts
    off, _ = _sensor(_history(np.eye(3)), effects=IDEAL, seed=5)
    assert np.all(off.offset == 0)


def test_saturation_clips_at_the_range():
    eff = dataclasses.replace(IDEAL, gravity=False, ft_saturation=True)
    s, clock = _sensor(_history(np.eye(3), wrench=(0, 0, -150, 0, 0, 0)), effects=eff)
    clock.t = 0.2
    assert np.all(s.drain().wrench[:, 2] == -100.0)


def test_config_validates():
    with pytest.raises(ValueError, match="rate"):
        FTSensorConfig(rate=0.0)
    with pytest.raises(ValueError, match="bias_samples"):
        FTSensorConfig(bias_samples=0)
    with pytest.raises(ValueError, match="mass"):
        ProbeLoad(-1.0, (0.0, 0.0, 0.1))
