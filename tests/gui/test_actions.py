"""The GUI's actions without a browser: motion locked until every device reports fresh
data, STOP through the session's emergency stop and the safety monitor, the tees that
keep every sample for the recording."""

from __future__ import annotations

import pytest

pytest.importorskip("cv2")


@pytest.fixture
def acq(tmp_path):
    from usacq.acquisition import Session
    from usacq.gui.actions import Acquisition, SessionSource
    from usacq.gui.feed import DeviceFeed

    a = Acquisition(SessionSource(scene="phantom_5", output_dir=str(tmp_path)))
    assert a.can_run("align") == "not connected"
    session = Session.simulated("phantom_5", output_dir=str(tmp_path))
    a.session = session
    a.feed = DeviceFeed(session, a.state, exclusive=a._exclusive)  # pump not started
    yield a
    a.close()


def test_motion_is_locked_until_every_device_reports_fresh_data(acq):
    assert not acq.devices_fresh()
    for action in ("calibrate", "align", "tilt", "sweep"):
        assert acq.can_run(action) == "waiting for fresh data from every device"
    acq.session.robot.wait(0.2)  # simulated time runs: every device delivers
    acq.feed.pump()
    assert acq.devices_fresh()
    assert acq.can_run("align") is None
    assert acq.can_run("tilt") == "align first"
    assert acq.can_run("compound") == "no sweep yet"


def test_stop_is_the_sessions_emergency_stop_until_reset(acq):
    acq.session.robot.wait(0.2)
    acq.feed.pump()
    assert acq.safety_stop() is None
    acq.stop()
    assert acq.safety_stop() is not None  # at once, before the monitor's next check
    try:
        acq.session.robot.wait(0.05)  # in-process: the monitor checks as time runs
    except Exception as exc:  # noqa: BLE001 - the stop may end the wait
        assert "STOP pressed in the GUI" in str(exc)
    assert acq.session.safety.wait_stopped(1.0)
    assert "STOP pressed in the GUI" in acq.safety_stop()
    assert acq.session.safety.tripped
    assert acq.can_run("sweep") == "safety stop: reset the safety first"
    acq.reset_safety()
    assert acq.safety_stop() is None and acq.can_run("sweep") is None


def test_the_tees_keep_every_sample_for_the_acquisition(acq):
    robot = acq.session.robot  # the tee
    robot.wait(0.3)
    acq.feed.pump()  # what the page sees ...
    snap = acq.state.snapshot()
    assert snap["pose"] is not None and len(snap["force_t"]) > 0
    robot.wait(0.2)
    poses = robot.drain_poses()  # ... and the acquisition still gets every pose
    wrenches = acq.session.sensor.drain()
    assert len(poses) >= 45 and len(wrenches) >= 35  # 0.5 s at ~100 Hz / ~84 Hz
    t = poses.times
    assert (t[1:] > t[:-1]).all()


def test_the_sensor_calibration_action_reads_the_sensor_through_what_it_found(tmp_path):
    from dataclasses import replace

    from usacq.acquisition import Session, SessionConfig
    from usacq.devices.force_coupling import CoupledForceSensor
    from usacq.gui.actions import Acquisition, SessionSource
    from usacq.gui.feed import DeviceFeed

    # the static poses take about 100 s of robot time: B-mode at 5 Hz keeps the test short
    cfg = SessionConfig()
    cfg = replace(cfg, image_source=replace(cfg.image_source, frame_rate=5.0))
    acq = Acquisition(SessionSource(scene="phantom_5", output_dir=str(tmp_path)))
    acq.session = Session.simulated("phantom_5", config=cfg, output_dir=str(tmp_path))
    acq.feed = DeviceFeed(acq.session, acq.state, exclusive=acq._exclusive)
    try:
        raw = acq.session.sensor  # the page's tee over the device
        plugin = acq._plugin()
        acq.session.robot.wait(0.3)
        acq.feed.pump()
        assert acq.can_run("sensor") is None
        assert acq.submit("sensor", dwell=0.5) is None
        assert acq.wait(120.0)
        values = acq.state.snapshot()["values"]
        assert values.get("error") is None
        sensor = acq.session.sensor
        assert isinstance(sensor, CoupledForceSensor) and sensor.sensor is raw
        assert acq.session.rig.force_coupling is not None
        assert "sensor calibrated" in values["calibration"]
        assert plugin.calibration is None  # the load is identified again, through it
        log = "\n".join(acq.state.snapshot()["log"])
        assert "force_coupling = [" in log and "sensor2tcp_mm = [" in log
    finally:
        acq.close()


def test_on_a_labs_devices_the_sensor_calibration_needs_the_operators_word(acq):
    from usacq.gui.actions import SessionSource
    from usacq.progress import Progress

    acq.source = SessionSource(config="lab.toml")
    with pytest.raises(RuntimeError, match="hang it in free air, 0.15 m clear"):
        acq._do_sensor(Progress(enabled=False))
    assert acq.session.rig.force_coupling is None  # nothing moved, nothing changed


def test_a_sensor_read_through_the_configurations_coupling_is_not_calibrated_again(tmp_path):
    # lab.toml's force_coupling is applied under the page's tee: a calibration through it
    # would print a coupling relative to it, not the one to paste into lab.toml
    import numpy as np

    from usacq.acquisition import Session
    from usacq.gui.actions import Acquisition, SessionSource
    from usacq.gui.feed import DeviceFeed
    from usacq.progress import Progress

    a = Acquisition(SessionSource(scene="phantom_5", output_dir=str(tmp_path)))
    session = Session.simulated("phantom_5", output_dir=str(tmp_path))
    session.apply_mounting(session.rig.sensor2tcp, np.eye(3))  # as lab.toml's [mounting]
    a.session = session
    a.feed = DeviceFeed(session, a.state, exclusive=a._exclusive)
    try:
        with pytest.raises(RuntimeError, match="remove force_coupling from lab.toml"):
            a._do_sensor(Progress(enabled=False))
    finally:
        a.close()


def test_the_force_plot_reads_through_a_coupling_applied_after_the_page_opened(tmp_path):
    # the page's sensor calibration wraps the tee in the identified coupling: the session
    # reads corrected forces, and the plot must show the same (it drew the raw ones)
    import time

    import numpy as np

    from usacq.acquisition import Session
    from usacq.devices.base import WrenchBatch
    from usacq.gui.feed import DeviceFeed
    from usacq.gui.state import LiveState

    session = Session.simulated("phantom_5", output_dir=str(tmp_path))
    state = LiveState()
    feed = DeviceFeed(session, state)  # pump not started
    try:
        coupling = np.array([[1.0, 0.004, 0.03], [0.004, 1.0, -0.02], [0.03, -0.02, 1.0]])
        session.apply_mounting(session.rig.sensor2tcp, coupling)
        raw = np.array([[0.0, 0.0, -5.0, 0.0, 0.0, 0.0]])
        feed._publish_forces(WrenchBatch(np.array([1.0]), raw), now=time.monotonic())
        shown = state.snapshot()["force_tcp"][-1]
        r = np.asarray(session.rig.sensor2tcp)[:3, :3]
        expected = -(np.linalg.solve(coupling, raw[0, :3]) @ r.T)
        np.testing.assert_allclose(shown, expected, atol=1e-12)
        assert abs(shown[0] - -(raw[0, :3] @ r.T)[0]) > 0.1  # the raw x would be 0.15 N off
    finally:
        feed.close()
        session.close()
