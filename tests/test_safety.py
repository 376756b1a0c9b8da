"""The host's safety monitor and the faults of docs/safety.md, on the in-process simulator.

One simulated session (phantom_0, no alignment plugin) serves every test: each injects
one fault into the simulated devices while a short sweep records, and checks the
documented reaction (docs/safety.md, "Faults") and that the recording reloads with every
frame before the fault.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from usacq.acquisition import ConfigError, Session, SweepConfig
from usacq.acquisition.config import parse_config
from usacq.acquisition.safety import SafetyLimits, SafetyStop
from usacq.io import read_sequence, recover_sequence
from usacq.io.partial import partial_recording_dir
from usacq.plugins import PluginHost
from usacq.sim.ft_sensor import FTFault

FRAME_PERIOD = 1 / 10.0  # the simulated ultrasound machine's rate here (fewer to render)


class StopWitness:
    """A plugin that records the stops it is told of."""

    name = "witness"

    def __init__(self) -> None:
        self.stops: list[SafetyStop] = []
        self.after = 0

    def on_safety_stop(self, context, stop):
        self.stops.append(stop)

    def after_sweep(self, context):
        self.after += 1


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    witness = StopWitness()
    out = tmp_path_factory.mktemp("safety")
    cfg = parse_config({"image_source": {"frame_rate_hz": 1 / FRAME_PERIOD}})
    s = Session.simulated(
        "phantom_0",
        seed=0,
        config=replace(cfg, output_dir=str(out)),
        plugins=PluginHost(plugins=[witness]),
    )
    s.witness = witness
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def fresh(session):
    """The session, cleared of any stop and limit change, with its fault hooks removed."""
    session.reset_safety()
    session.safety.limits = session.config.safety
    session.witness.stops.clear()
    listeners = []
    session.at_sweep = lambda delay, inject: _at_sweep(session, delay, inject, listeners)
    yield session
    robot = session.extras["world"].robot
    for fn in listeners:
        robot.remove_step_listener(fn)
    world = session.extras["world"]
    world.sensor._faults.clear()
    session.images._stalls.clear()
    if robot._clock_jumps:
        robot._clock_jumps.clear()
        try:
            robot.wait(0.05)  # stamps as before the jump again (the next test resets)
        except SafetyStop:
            pass


def _at_sweep(session, delay, inject, listeners):
    """Call ``inject(t)`` with ``t`` = ``delay`` s of robot time after the recording began."""
    robot = session.extras["world"].robot
    state: dict[str, float] = {}

    def listener(t):
        if "t" not in state and session.safety.phase == "sweep":
            state["t"] = t + delay
            inject(t + delay)

    robot.add_step_listener(listener)
    listeners.append(listener)
    return state


def _sweep(s, length=0.008, speed=0.008):
    return s.sweep(SweepConfig(length=length, speed=speed, start="contact"))


def _stopped_sweep(s, match):
    with pytest.raises(SafetyStop, match=match) as info:
        _sweep(s)
    stop = info.value
    world = s.extras["world"]
    assert not world.robot.in_force_mode  # held in position control
    assert world.robot._motion is None
    assert s.witness.stops and s.witness.stops[-1] is stop  # the plugins were told
    return stop


def _kept_before(stop, fault_time, slack=0.12):
    """The recording reloads, and holds every frame from its start up to the fault."""
    path, count = stop.recorded
    seq = read_sequence(path)
    assert len(seq.frames) == count >= 2
    t = np.asarray(seq.timestamps)
    assert np.all(np.diff(t) < 1.5 * FRAME_PERIOD)  # no frame missing in between
    assert t[-1] >= fault_time - slack  # up to the fault
    assert t[-1] <= fault_time + 0.3
    return seq


def test_a_clean_sweep_stays_within_the_default_limits(fresh):
    result = _sweep(fresh)
    peaks = fresh.safety.peaks
    lim = fresh.safety.limits
    assert result.frames >= 8
    assert 4.0 < peaks.force < lim.max_force
    assert peaks.speed < lim.max_speed and peaks.angular_speed < lim.max_angular_speed
    assert peaks.gaps["pose"] <= lim.pose_timeout and peaks.gaps["force"] <= lim.force_timeout
    assert peaks.gaps["image"] <= lim.image_timeout
    assert not fresh.safety.tripped and not fresh.witness.stops


@pytest.mark.parametrize(
    ("kind", "duration", "match"),
    [
        ("dropout", 0.2, "no finite F/T sample"),
        ("nan", 0.2, "no finite F/T sample"),
        ("spike", 0.05, "contact force .* above 15 N on 2 consecutive"),
        ("bias", math.inf, "contact force .* above 15 N"),
    ],
)
def test_force_sensor_faults_stop_the_sweep_and_keep_the_frames(fresh, kind, duration, match):
    sensor = fresh.extras["world"].sensor
    state = fresh.at_sweep(0.3, lambda t: sensor.inject(FTFault(kind, t, duration)))
    stop = _stopped_sweep(fresh, match)
    assert stop.source == ("watchdog" if kind in ("dropout", "nan") else "limit")
    _kept_before(stop, state["t"])


@pytest.mark.parametrize("kind", ["spike", "nan"])
def test_a_single_bad_force_sample_is_counted_not_acted_on(fresh, kind):
    sensor = fresh.extras["world"].sensor
    before = (fresh.safety.peaks.spikes, fresh.safety.peaks.non_finite)
    fresh.at_sweep(0.3, lambda t: sensor.inject(FTFault(kind, t, 1e-3)))
    result = _sweep(fresh)
    assert not fresh.safety.tripped
    after = (fresh.safety.peaks.spikes, fresh.safety.peaks.non_finite)
    assert after[0 if kind == "spike" else 1] == before[0 if kind == "spike" else 1] + 1
    seq = read_sequence(result.path)
    wrench = np.array([f.fields["SensorWrench"] for f in seq.frames], dtype=float)
    assert np.all(np.isfinite(wrench))  # the bad sample is not interpolated into a frame


def test_an_image_stream_stalling_stops_the_sweep(fresh):
    images = fresh.images
    state = fresh.at_sweep(0.3, lambda t: images.inject_stall(t, 1.0))
    stop = _stopped_sweep(fresh, "no image frame for")
    _kept_before(stop, state["t"])


def test_a_robot_clock_jump_stops_the_sweep(fresh):
    robot = fresh.extras["world"].robot
    state = fresh.at_sweep(0.3, lambda t: robot.inject_clock_jump(t, 2.0))
    stop = _stopped_sweep(fresh, "clock jump")
    _kept_before(stop, state["t"], slack=0.15)


def test_emergency_stop_from_another_caller_ends_the_sweep(fresh):
    state = fresh.at_sweep(0.3, lambda t: None)
    robot = fresh.extras["world"].robot

    def press(t):
        if "t" in state and t >= state["t"]:
            fresh.emergency_stop("STOP pressed", "gui")

    robot.add_step_listener(press)
    try:
        stop = _stopped_sweep(fresh, "STOP pressed")
    finally:
        robot.remove_step_listener(press)
    assert stop.source == "gui"
    _kept_before(stop, state["t"])
    with pytest.raises(SafetyStop):  # refused until reset
        fresh.robot.move_linear(np.array([0.0, 0.0, -0.001]), 0.01)
    fresh.reset_safety()
    fresh.robot.move_linear(np.array([0.0, 0.0, -0.001]), 0.01)


@pytest.mark.parametrize(
    ("change", "motion", "match"),
    [
        ({"max_speed": 0.03}, ("move_linear", [0.0, 0.0, -0.02], 0.05), "TCP speed"),
        ({"max_angular_speed": 0.1}, ("rotate", "z", 0.3, 0.3), "angular speed"),
        ({"workspace_margin": 0.004}, ("move_linear", [0.0, 0.0, -0.01], 0.01), "workspace"),
    ],
)
def test_motion_limits_stop_the_robot(fresh, change, motion, match):
    s = fresh
    s.safety.limits = replace(s.safety.limits, **change)
    s.safety._box = None
    if "workspace_margin" in change:
        p = s.robot.current_pose()[:3, 3]
        m = change["workspace_margin"]
        s.safety._box = (p - m, p + m)
    s.robot.exit_force_mode()
    name, *args = motion
    with pytest.raises(SafetyStop, match=match):
        getattr(s.robot, name)(np.asarray(args[0]) if name == "move_linear" else args[0], *args[1:])
    assert s.extras["world"].robot._motion is None
    s.reset_safety()
    s.safety.limits = s.config.safety
    start = s.robot.device.true_pose()
    s.safety._box = None
    s.robot.move_to(start, 0.01)


def test_the_tilt_in_contact_is_bounded_during_an_alignment(fresh):
    s = fresh
    s.safety.limits = replace(s.safety.limits, max_tilt=math.radians(5.0))
    s.safety.begin("alignment")
    try:
        s.robot.enter_force_mode(5.0)
        with pytest.raises(SafetyStop, match="tilt .* from where the probe touched"):
            s.robot.rotate("x", math.radians(8.0), 0.1)
    finally:
        s.safety.begin("idle")
    assert s.safety.peaks.tilt > math.radians(5.0)
    s.reset_safety()
    s.robot.rotate("x", -math.radians(5.0), 0.1)


def test_a_sweep_beyond_the_limits_is_refused_before_any_motion(fresh):
    robot = fresh.extras["world"].robot
    t0 = robot.now()
    fresh.safety.limits = replace(fresh.safety.limits, max_speed=0.004)
    fresh.config = replace(fresh.config, safety=fresh.safety.limits)
    try:
        with pytest.raises(ConfigError, match="max_speed_mm_s"):
            _sweep(fresh)
        with pytest.raises(ConfigError, match="max_force_n"):
            fresh.sweep(SweepConfig(length=0.01, speed=0.003, force=16.0))
    finally:
        fresh.config = replace(fresh.config, safety=SafetyLimits())
    assert robot.now() == t0


def test_safety_limits_are_validated_with_the_configuration():
    cfg = parse_config({"safety": {"max_force_n": 8, "pose_timeout_ms": 20}}, "lab.toml")
    assert cfg.safety.max_force == 8.0 and cfg.safety.pose_timeout == pytest.approx(0.02)
    for bad, where in (
        ({"max_force_n": 0}, "safety.max_force_n"),
        ({"workspace_min_mm": [0, 0]}, "safety.workspace_min_mm"),
        ({"workspace_min_mm": [0, 0, 0]}, "workspace_min and workspace_max together"),
        ({"max_tilt": 10}, "unknown key"),
    ):
        with pytest.raises(ConfigError, match=where):
            parse_config({"safety": bad}, "lab.toml")


_KILLED = """
import sys
from usacq.acquisition import Session, SweepConfig
from usacq.plugins import PluginHost

class Slow:
    name = "slow"
    def on_frame(self, context, frame):
        if frame.frame_number == 12:
            print("12 frames written", flush=True)
            import time; time.sleep(60)

host = PluginHost(plugins=[Slow()])
with Session.simulated("phantom_0", output_dir=sys.argv[1], plugins=host) as s:
    s.sweep(SweepConfig(length=0.012, speed=0.006, start="contact"))
"""


def test_a_killed_process_leaves_a_recoverable_recording(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().startswith("12 frames written")
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    dest = tmp_path / "sweep_001.igs.mha"
    assert not dest.exists() and partial_recording_dir(dest).is_dir()
    recover_sequence(partial_recording_dir(dest), dest)
    seq = read_sequence(dest)
    assert len(seq.frames) == 13  # every frame written before the kill
    assert np.all(np.diff(seq.timestamps) < 1.5 * FRAME_PERIOD)


_DISK_FULL = """
import resource, sys
from usacq.acquisition import Session, SweepConfig
from usacq.plugins import PluginHost

with Session.simulated("phantom_0", output_dir=sys.argv[1], plugins=PluginHost(plugins=[])) as s:
    limit = int(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # the disk fills
    try:
        s.sweep(SweepConfig(length=0.02, speed=0.006, start="contact"))
    except OSError as exc:
        print("OSError", exc.errno, "; ".join(getattr(exc, "__notes__", [])), flush=True)
        sys.exit(3)
"""


def test_a_disk_filling_during_recording_keeps_what_was_written(tmp_path):
    frame_bytes = 640 * 480  # about: the recording outgrows the limit after a few frames
    proc = subprocess.run(
        [sys.executable, "-c", _DISK_FULL, str(tmp_path), str(12 * frame_bytes)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert proc.stdout.startswith("OSError 27")  # EFBIG: the file size limit
    dest = tmp_path / "sweep_001.igs.mha"
    partial = partial_recording_dir(dest)
    if not dest.exists():  # the final file could not be assembled: recover it elsewhere
        assert partial.is_dir()
        recover_sequence(partial_recording_dir(dest), dest)
    seq = read_sequence(dest)
    assert len(seq.frames) >= 3
    assert np.all(np.diff(seq.timestamps) < 1.5 * FRAME_PERIOD)


def test_sigint_stops_a_cli_sweep_with_one_line(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "usacq.cli", "sweep", "--sim", "phantom_0", "--protocol",
         "fast", "--out", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        # the alignment is under way once the load calibration is announced
        deadline = time.monotonic() + 60
        lines = []
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            lines.append(line)
            if not line or "free-air" in line or "rotation" in line or "normal" in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGINT, "".join(lines) + err
    last = err.strip().splitlines()[-1]
    assert last.startswith("usacq sweep: stopped: ") and "SIGINT" in last
    assert "Traceback" not in err


class _Clocked:
    """Fake devices on one hand-driven clock: the robot's poses and the F/T samples,
    the F/T stamps ``lag`` s behind (a lag that grows with a starved process)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.lag = 0.0
        self.stops = 0

    def now(self) -> float:
        return self.t

    def latest_pose(self):
        return self.t, np.eye(4)

    def latest_wrench(self):
        return self.t - self.lag, np.zeros(6)

    def latest_frame_time(self):
        return self.t

    def stop(self) -> None:
        self.stops += 1


def test_a_slow_clock_drift_is_followed_and_a_step_stops():
    from usacq.acquisition.safety import CLOCK_DRIFT, SafetyMonitor

    dev = _Clocked()
    monitor = SafetyMonitor(SafetyLimits(), dev, dev, dev, in_process=True)
    monitor.poll()
    # the F/T clock falls 2 s behind over 20 s (0.1 s per s, below CLOCK_DRIFT): far
    # beyond the 0.5 s tolerance in all, never a step
    assert 0.1 < CLOCK_DRIFT
    for _ in range(2000):
        dev.t += 0.01
        dev.lag += 0.001
        monitor.poll()
    assert not monitor.tripped and dev.stops == 0
    dev.t += 0.01
    dev.lag += 1.0  # a step of 1 s
    monitor.poll()
    assert monitor.tripped and dev.stops == 1
    assert monitor.source == "watchdog" and "clock jump" in (monitor.reason or "")
