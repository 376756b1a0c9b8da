"""Aligned sweeps on the in-process simulator, recorded to PLUS sequence files."""

import os
import time

import numpy as np
import pytest

from usacq.acquisition import Session, SweepConfig
from usacq.devices.base import DeviceError
from usacq.io import read_sequence
from usacq.plugins import PluginError, PluginHost


class FrameCounter:
    name = "counter"

    def __init__(self):
        self.frames = 0
        self.after = 0

    def on_frame(self, ctx, frame):
        self.frames += 1

    def after_sweep(self, ctx):
        self.after += 1


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from normal_align.plugin import NormalAlignPlugin

    out = tmp_path_factory.mktemp("rec")
    counter = FrameCounter()
    host = PluginHost(plugins=[NormalAlignPlugin(), counter])
    with Session.simulated("phantom_5", seed=2, output_dir=str(out), plugins=host) as s:
        s.config.plugin_settings["normal_align"] = {"protocol": "fast"}
        result = s.sweep(SweepConfig(length=0.006, speed=0.006, force=5.0))
    return result, counter


def test_sweep_records_every_frame_with_pose_and_wrench(recorded):
    result, counter = recorded
    seq = read_sequence(result.path)
    assert result.frames == len(seq.frames) == counter.frames >= 15
    assert counter.after == 1
    t = seq.timestamps
    assert np.all(np.diff(t) > 0)
    assert set(seq.transform_names) >= {"ProbeToReference", "ImageToProbe"}
    poses = np.stack([f.transforms["ProbeToReference"] for f in seq.frames])
    travel = np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3])
    assert travel == pytest.approx(0.006, abs=0.0015)
    assert "SensorWrench" in seq.frames[0].fields
    assert result.ground_truth is not None and result.ground_truth.is_file()
    gt = np.load(result.ground_truth)
    assert int(gt["shape"][0]) == result.frames


def test_sweep_is_preceded_by_the_alignment(recorded):
    result, _ = recorded
    outcome = result.plugin_results["normal_align"]["outcome"]
    assert outcome.estimate.error < np.radians(2.0)
    assert result.plugin_results["normal_align"]["log_path"].endswith(".h5")


@pytest.mark.parametrize("start", ["centered", "contact"])
def test_sweep_is_centred_on_the_aligned_point_under_force_tracking(tmp_path, start):
    with Session.simulated(
        "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost(plugins=[])
    ) as s:
        world = s.extras["world"]
        contact = world.contact_point_base
        result = s.sweep(SweepConfig(length=0.006, speed=0.006, start=start))
        assert world.robot.force_control == "tracking"
    seq = read_sequence(result.path)
    poses = np.stack([f.transforms["ProbeToReference"] for f in seq.frames])
    first, last = poses[0, :2, 3], poses[-1, :2, 3]
    assert np.linalg.norm(last - first) == pytest.approx(0.006, abs=0.0015)
    begin = 0.5 * (first + last) if start == "centered" else first
    assert np.linalg.norm(begin - contact[:2]) < 1e-3


def test_sweep_config_is_checked_before_any_motion():
    with pytest.raises(ValueError, match=r"SweepConfig.speed: expected 0.0001 <= speed <= 0.05"):
        SweepConfig(speed=-0.005)
    # slower than 0.1 mm/s: a speed in m/s where mm/s were asked
    with pytest.raises(ValueError, match=r"SweepConfig.speed: .* got 5e-06"):
        SweepConfig(speed=5e-6)
    with pytest.raises(ValueError, match="SweepConfig.length"):
        SweepConfig(length=1.0)
    with pytest.raises(ValueError, match="normal_tracking needs force_control"):
        SweepConfig(force_control="spring", normal_tracking=True)


def test_a_failing_plugin_keeps_nothing_half_done(tmp_path):
    class Broken:
        name = "broken"

        def before_sweep(self, ctx):
            raise DeviceError("robot not homed")

    with Session.simulated(
        "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost(plugins=[Broken()])
    ) as s:
        with pytest.raises(PluginError, match="robot not homed"):
            s.sweep(SweepConfig(length=0.004, speed=0.004))
    assert not list(tmp_path.glob("*.igs.mha"))


def test_live_view_reaches_slicer_while_recording(tmp_path):
    from usacq.acquisition.config import SessionConfig
    from usacq.igtl import Client

    with Session.simulated(
        "phantom_0",
        seed=1,
        output_dir=str(tmp_path),
        plugins=PluginHost(plugins=[]),
        config=SessionConfig(live_port=0),
    ) as s:
        from usacq.acquisition.live import SlicerLink

        s.live = SlicerLink(0).start()
        s._closers.append(s.live.close)
        with Client("127.0.0.1", s.live.port) as slicer:
            assert slicer.wait_connected(5.0)
            assert s.live.wait_for_clients(1, 5.0)
            result = s.sweep(SweepConfig(length=0.003, speed=0.003))
            got = []
            deadline = time.monotonic() + 10
            while len(got) < 2 * result.frames and time.monotonic() < deadline:
                try:
                    got.append(slicer.receive(timeout=1.0).device_name)
                except Exception:
                    break
    assert "Image_Reference" in got and "ProbeToReference" in got


def test_a_spacing_change_mid_sweep_keeps_each_frame_s_geometry(tmp_path):
    # the file has one ElementSpacing; a frame imaged at another pixel size keeps its true
    # geometry through ImageToProbe (only the first frame's spacing used to be recorded)
    from dataclasses import replace as dc_replace

    with Session.simulated(
        "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost(plugins=[])
    ) as s:
        inner = s.images

        class Zoomed:
            def drain(self):
                out = []
                for f in inner.drain():
                    if f.frame_number % 2:
                        f = dc_replace(f, spacing=(f.spacing[0] * 2, f.spacing[1] * 1.5))
                    out.append(f)
                return out

        s.images = Zoomed()
        result = s.sweep(SweepConfig(length=0.003, speed=0.003))
    seq = read_sequence(result.path)
    sx0, sy0 = seq.header.element_spacing
    changed = 0
    for f in seq.frames:
        sx, sy = f.fields["PixelSpacing"]
        m = f.transforms["ImageToProbe"][:3, :3]
        # pixel (1, 1) at header spacing, through ImageToProbe, lands where the frame's
        # own pixel size puts it
        np.testing.assert_allclose(np.linalg.norm(m[:, 0]) * sx0, sx, rtol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(m[:, 1]) * sy0, sy, rtol=1e-9)
        changed += not np.isclose(sx, sx0)
    assert 0 < changed < len(seq.frames)


def test_live_volume_reaches_slicer_from_the_configuration(tmp_path):
    # [live] volume = true: the session compounds the sweep as it records and sends it
    from usacq.acquisition.config import LiveVolumeConfig, SessionConfig, parse_config
    from usacq.acquisition.live import SlicerLink
    from usacq.igtl import Client

    cfg = parse_config({"live": {"volume": True, "volume_spacing_mm": 1.0, "volume_every": 4}})
    assert cfg.live_volume == LiveVolumeConfig(True, 1e-3, 0.06, 4)
    with Session.simulated(
        "phantom_0",
        seed=1,
        output_dir=str(tmp_path),
        plugins=PluginHost(plugins=[]),
        config=SessionConfig(live_volume=cfg.live_volume),
    ) as s:
        s.live = SlicerLink(0).start()
        s._closers.append(s.live.close)
        with Client("127.0.0.1", s.live.port) as slicer:
            assert slicer.wait_connected(5.0) and s.live.wait_for_clients(1, 5.0)
            s.sweep(SweepConfig(length=0.003, speed=0.003))
            s.live.flush(10.0)
            names = []
            deadline = time.monotonic() + 10
            while "Volume_Reference" not in names and time.monotonic() < deadline:
                try:
                    names.append(slicer.receive(timeout=1.0).device_name)
                except Exception:
                    break
    assert "Volume_Reference" in names


def test_sweeps_never_overwrite_and_refuse_a_leftover_partial_before_motion(tmp_path):
    # a second sweep into the same folder silently overwrote sweep_001; a leftover
    # .partial failed only after the alignment
    with Session.simulated(
        "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost(plugins=[])
    ) as s:
        (tmp_path / "sweep_001.igs.mha").write_text("an earlier recording")
        (tmp_path / "sweep_002.igs.mha.partial").mkdir()
        first = s.sweep(SweepConfig(length=0.003, speed=0.003))
        assert first.path.name == "sweep_003.igs.mha"
        assert (tmp_path / "sweep_001.igs.mha").read_text() == "an earlier recording"
        t0 = s.robot.now()
        with pytest.raises(FileExistsError, match="overwrite=True"):
            s.sweep(SweepConfig(length=0.003, speed=0.003), output=first.path)
        (tmp_path / "x.igs.mha.partial").mkdir()
        with pytest.raises(FileExistsError, match="partial recording of an interrupted sweep"):
            s.sweep(SweepConfig(length=0.003, speed=0.003), output=tmp_path / "x.igs.mha")
        assert s.robot.now() == t0  # refused before any motion


class LogWriter:
    """Writes its log where the session says, as an aligning plugin does."""

    name = "logwriter"

    def before_sweep(self, ctx):
        path = ctx.extras["alignment_log"]
        assert not os.path.exists(path)
        with open(path, "w") as f:
            f.write("log")
        ctx.results[self.name] = {"log_path": path}


def test_each_sweep_s_alignment_log_is_paired_by_number_and_none_overwritten(tmp_path):
    # a second 'usacq sweep' into the same folder wrote sweep_002 but alignment_001.h5
    # again, over the first sweep's log
    (tmp_path / "alignment_001.h5").write_text("an earlier usacq align")
    plan = SweepConfig(length=0.003, speed=0.003)
    paths = []
    for _ in range(2):  # two sessions: two processes writing into one folder
        with Session.simulated(
            "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost([LogWriter()])
        ) as s:
            r = s.sweep(plan)
        paths.append((r.path.name, os.path.basename(r.plugin_results["logwriter"]["log_path"])))
    assert paths == [
        ("sweep_002.igs.mha", "alignment_002.h5"), ("sweep_003.igs.mha", "alignment_003.h5")
    ]
    assert (tmp_path / "alignment_001.h5").read_text() == "an earlier usacq align"
    with Session.simulated(
        "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost([LogWriter()])
    ) as s:
        assert s.align()["logwriter"]["log_path"].endswith("alignment_004.h5")
        (tmp_path / "alignment_005.h5").write_text("x")
        # a sweep that does not align writes no log: its number is the first one free
        assert s.sweep(plan, align=False).path.name == "sweep_001.igs.mha"
    assert (tmp_path / "alignment_005.h5").read_text() == "x"


def test_frames_carry_the_requested_tilt_and_the_alignment(recorded):
    # What bone_eval reads from a real recording: the tilt asked of normal_align and the
    # alignment's normal and verdict, on every frame (hook recording_fields).
    result, _ = recorded
    est = result.plugin_results["normal_align"]["outcome"].estimate
    for f in read_sequence(result.path).frames:
        assert f.fields["TiltSetpoint"].tolist() == [0.0] and f.fields["TiltAxis"] == "x"
        assert f.fields["AlignmentVerdict"] == est.verdict
        assert np.allclose(f.fields["AlignmentNormal"], est.normal_base)


def test_plugin_recording_fields_are_checked_before_any_motion(tmp_path):
    class Fields:
        def __init__(self, name, fields):
            self.name, self.fields = name, fields

        def recording_fields(self, ctx):
            return self.fields

    cases = [
        ([Fields("a", {"Tilt": [1.0]}), Fields("b", {"Tilt": "x"})], "already given by plugin 'a'"),
        ([Fields("a", {"ForceSetpoint": [1.0]})], "written by the session itself"),
        ([Fields("a", {"Bad name": 1.0})], "a name of letters"),
        ([Fields("a", {"Note": "two\nlines"})], "line break"),
    ]
    for plugins, message in cases:
        with Session.simulated(
            "phantom_0", seed=0, output_dir=str(tmp_path), plugins=PluginHost(plugins=plugins)
        ) as s:
            start = s.robot.current_pose()
            with pytest.raises(PluginError, match=message):
                s.sweep(SweepConfig(length=0.004, speed=0.004), align=False)
            assert np.allclose(s.robot.current_pose(), start)
    assert not list(tmp_path.glob("*.igs.mha"))


def test_an_identified_mounting_is_applied_to_the_session_or_refused_whole():
    from usacq.devices.force_coupling import CoupledForceSensor
    from usacq.rig import RigError

    with Session.simulated("phantom_0", seed=1) as s:
        raw = s.sensor
        s2t = np.array(s.rig.sensor2tcp)
        turned = s2t.copy()
        c, sn = np.cos(0.01), np.sin(0.01)
        turned[:3, :3] = s2t[:3, :3] @ np.array([[1, 0, 0], [0, c, -sn], [0, sn, c]])
        with pytest.raises(RigError, match="force_coupling: expected a symmetric"):
            s.apply_mounting(turned, [[1, 0.01, 0], [0, 1, 0], [0, 0, 1]])
        assert s.sensor is raw and s.rig.force_coupling is None  # nothing changed
        p = np.eye(3) + 0.002 * np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]])
        s.apply_mounting(turned, p)
        assert isinstance(s.sensor, CoupledForceSensor) and s.sensor.sensor is raw
        np.testing.assert_allclose(s.rig.sensor2tcp, turned)
        np.testing.assert_allclose(s.rig.force_coupling, p)
        s.apply_mounting(turned, np.eye(3))  # again: the raw sensor, read once through P
        assert s.sensor.sensor is raw


def test_the_alignment_log_of_a_simulated_session_holds_the_truth_under_the_final_tcp(tmp_path):
    # The protocols move the TCP (onto the centre of pressure; the contact creeps on a
    # limb): the log is judged against the truth where the probe ended, as the online
    # error is, so that align-offline reports the same error.
    from normal_align.estimate import estimate_normal
    from normal_align.plugin import NormalAlignPlugin
    from usacq.geometry import angle_between
    from usacq.io.alignment_log import read_alignment_log

    host = PluginHost(plugins=[NormalAlignPlugin()])
    with Session.simulated("forearm", seed=3, output_dir=str(tmp_path), plugins=host) as s:
        s.config.plugin_settings["normal_align"] = {"protocol": "fast"}
        res = s.align()["normal_align"]
        world = s.extras["world"]
        final = world.true_normal_base()
        start = s.extras["true_normal_base"]
    outcome = res["outcome"]
    log = read_alignment_log(res["log_path"])
    np.testing.assert_allclose(log.true_normal_base, final, atol=1e-12)
    first = np.array(log.attributes["true_normal_at_first_contact"].split(), dtype=float)
    np.testing.assert_allclose(first, start, atol=1e-8)
    assert outcome.estimate.error == pytest.approx(
        float(angle_between(outcome.estimate.normal_base, final))
    )
    offline = estimate_normal(log, method="improved")
    assert offline.error == pytest.approx(outcome.estimate.error, abs=1e-6)
