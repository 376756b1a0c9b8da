"""Loopback end to end: ``usacq sim serve`` in a subprocess, a Session over the network."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from usacq.acquisition import Session, SweepConfig
from usacq.devices.base import DeviceError
from usacq.io import read_sequence


@pytest.fixture
def served(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "usacq.cli",
            "sim",
            "serve",
            "--scene",
            "phantom_5",
            "--robot-port",
            "0",
            "--netft-port",
            "0",
            "--netft-http-port",
            "0",
            "--image-port",
            "0",
            "--duration",
            "120",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        if not line:
            pytest.fail(f"usacq sim serve did not start: {proc.stderr.read()}")
        cfg = json.loads(line)["config"]
        toml = [f'[session]\noutput_dir = "{tmp_path / "rec"}"\n', "[plugins]\nenabled = []\n"]
        # The served simulator on a loaded test machine: gaps beyond the 50 ms watchdogs,
        # and a robot clock that falls seconds behind the host's when its process is
        # starved (a clock jump to the monitor, docs/safety.md): not what these test.
        toml.append(
            "[safety]\npose_timeout_ms = 2000\nforce_timeout_ms = 2000\n"
            "clock_tolerance_ms = 3600000\n"
        )
        for section, table in cfg.items():
            toml.append(f"[{section}]")
            for k, v in table.items():
                toml.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}")
            toml.append("")
        path = tmp_path / "lab.toml"
        path.write_text("\n".join(toml))
        yield proc, path
    finally:
        proc.kill()
        proc.wait(10)


def test_sweep_over_the_network_records_every_frame_in_order(served):
    _, lab = served
    with Session.from_config(lab) as s:
        assert not s.in_process
        result = s.sweep(SweepConfig(length=0.004, speed=0.004, force=5.0))
    seq = read_sequence(result.path)
    assert result.frames == len(seq.frames) >= 10
    assert np.all(np.diff(seq.timestamps) > 0)
    travel = np.linalg.norm(
        seq.frames[-1].transforms["ProbeToReference"][:3, 3]
        - seq.frames[0].transforms["ProbeToReference"][:3, 3]
    )
    assert 0.002 < travel < 0.006
    assert "SensorWrench" in seq.frames[0].fields


def test_peer_disconnecting_mid_sweep_keeps_the_recording(served):
    proc, lab = served
    with Session.from_config(lab) as s:
        out = s.config.output_dir
        t0 = time.monotonic()

        def kill_later(msg):
            if msg.startswith("sweep"):
                subprocess.Popen(
                    [
                        sys.executable,
                        "-c",
                        f"import os,time,signal; time.sleep(1.5); os.kill({proc.pid}, 9)",
                    ]
                )

        with pytest.raises(DeviceError):
            s.sweep(SweepConfig(length=0.03, speed=0.005), on_progress=kill_later)
        assert time.monotonic() - t0 < 60
    files = list((lab.parent / "rec").glob("*.igs.mha"))
    assert files, f"nothing kept in {out}"
    assert len(read_sequence(files[0]).frames) >= 1


def test_network_session_takes_the_configured_mounting_and_calibration_file(served, tmp_path):
    # A real rig's mounting comes from [mounting], never from the simulator's constants;
    # the Net F/T calibration from a file when one is configured.
    _, path = served
    xml = tmp_path / "netftapi2.xml"
    xml.write_text(
        "<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000000</cfgcpt>"
        "<scfgfu>N</scfgfu><scfgtu>Nm</scfgtu></netft>"
    )
    lab = path.read_text().replace(
        "[force_sensor]", f'[force_sensor]\ncalibration_file = "{xml}"'
    )
    lab += (
        "\n[mounting]\n"
        "sensor2tcp_mm = [0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, -150, 0, 0, 0, 1]\n"
        "tcp2flange_mm = [0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1, 190, 0, 0, 0, 1]\n"
    )
    path.write_text(lab)
    with Session.from_config(path) as s:
        assert s.rig.sensor2tcp[2, 3] == pytest.approx(-0.150)
        assert s.rig.transform("sensor", "flange")[2, 3] == pytest.approx(0.040)
        assert s.sensor.calibration.counts_per_force == 1e6


def test_missing_calibration_file_is_a_one_line_config_error(served, tmp_path):
    from usacq.acquisition import ConfigError

    _, path = served
    lab = path.read_text().replace(
        "[force_sensor]", f'[force_sensor]\ncalibration_file = "{tmp_path / "none.xml"}"'
    )
    path.write_text(lab)
    with pytest.raises(ConfigError, match=r"force_sensor.calibration_file: cannot read"):
        Session.from_config(path)


@pytest.mark.slow  # the free-air calibration, the fast protocol and a sweep in real time: ~50 s
def test_tilted_sweep_on_the_configured_devices_from_the_written_config(tmp_path, capsys):
    # hardware first-class in the CLI: 'usacq sim serve --write-config' writes the lab.toml
    # that 'usacq sweep --config' (no --sim) uses, as it would on the real robot; the whole
    # path of a lab session on the real network peers in real time: the free-air
    # calibration, the fast protocol with a tilt, the sweep.  The recording then evaluates
    # in the tilt study from its recorded fields alone: the network gives no simulator's
    # .gt.npz and the file is not named after its tilt.  ('usacq align --config' and its
    # output: tests/test_cli.py, on the in-process simulator.)
    import math

    from bone_eval import tilt_study
    from usacq.cli import main
    from usacq.io.alignment_log import read_alignment_log
    from usacq.io.ground_truth import ground_truth_path
    from usacq.sim.scenes import load_scene

    lab = tmp_path / "lab.toml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "usacq.cli", "sim", "serve", "--scene", "forearm",
         "--robot-port", "0", "--netft-port", "0", "--netft-http-port", "0",
         "--image-port", "0", "--duration", "240", "--write-config", str(lab)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline(), proc.stderr.read()
        text = lab.read_text()
        assert '[robot]\nbackend = "igtl"' in text and 'enabled = ["normal_align"]' in text
        text = text.replace("[probe]", f'[session]\noutput_dir = "{tmp_path / "rec"}"\n\n[probe]')
        # as for ``served``: the real-time simulator on a loaded test machine misses the
        # lab's 50 ms watchdogs (and the 1 s heartbeat) now and then (docs/safety.md); not
        # what this tests
        text = text.replace("[force_sensor]", "heartbeat_s = 5.0\n\n[force_sensor]")
        text += (
            '\n[plugins.normal_align]\ntilt_deg = 10.0\n'
            "\n[safety]\npose_timeout_ms = 2000\nforce_timeout_ms = 2000\n"
            "image_timeout_ms = 5000\nclock_tolerance_ms = 3600000\n"
        )
        lab.write_text(text)
        argv = ["sweep", "--config", str(lab), "--protocol", "fast", "--length", "4",
                "--speed", "4", "--start", "contact", "--json", "--quiet"]
        code = main(argv)
        assert code == 0, capsys.readouterr().err
        out = json.loads(capsys.readouterr().out)
    finally:
        proc.kill()
        proc.wait(10)
    kinds = [r.command.kind for r in read_alignment_log(out["alignment"]["log"]).rotations]
    assert kinds.count("free_air") == 2 and "out_of_plane" in kinds and "in_plane" in kinds
    path = Path(out["sequence"])
    assert out["frames"] >= 5 and out["ground_truth"] is None
    assert not ground_truth_path(path).exists()
    seq = read_sequence(path)
    f0 = seq.frames[0].fields
    assert f0["TiltSetpoint"][0] == pytest.approx(math.radians(10.0))
    # the verdict as the alignment gave it ("repeat" when a loaded machine spoilt a fit)
    assert f0["TiltAxis"] == "x" and f0["AlignmentVerdict"] in ("ok", "repeat")
    normal = np.asarray(f0["AlignmentNormal"], dtype=float)
    assert np.linalg.norm(normal) == pytest.approx(1.0)
    # the sweep starts where the alignment ended: the skin's true normal under the TCP
    true = load_scene("forearm").true_normal(seq.frames[0].transforms["ProbeToReference"][:3, 3])
    assert math.degrees(math.acos(min(1.0, abs(float(normal @ true))))) < 3.0
    report = tmp_path / "evaluation"  # never the working directory's default bone_eval_out
    res = tilt_study([path], "classical", out_dir=report, progress=False, confidence=False)
    (sw,) = res.sweeps
    assert sw.tilt_deg == pytest.approx(10.0) and sw.tilt_source == "field TiltSetpoint"
    assert sw.ground_truth_source == "none" and sw.annotated == 0 and sw.with_bone == 0
    assert sw.alignment_verdict == f0["AlignmentVerdict"] and sw.tilt_axis == "x"
    # the probe sat 10 deg off the normal the alignment estimated
    assert sw.estimated_tilt_deg == pytest.approx(10.0, abs=1.0)
    assert res.tilts[0].evaluated == len(seq) and res.tilts[0].detection_rate > 0.5
    assert "not lambda_c" in (report / "tilt_study.md").read_text()
    # an existing file is never overwritten without --overwrite
    assert main(["sim", "serve", "--write-config", str(lab)]) == 2
    assert "exists (--overwrite replaces it)" in capsys.readouterr().err


def _lab_toml(path, ports, out):
    """A lab.toml pointing at in-process peers; [safety] relaxed as for ``served`` (and
    the image watchdog: the renderer shares this process and its two cores)."""
    toml = [
        f'[session]\noutput_dir = "{out}"\n',
        "[plugins]\nenabled = []\n",
        "[safety]\npose_timeout_ms = 2000\nforce_timeout_ms = 2000\nimage_timeout_ms = 2000\n"
        "clock_tolerance_ms = 3600000\n",
    ]
    for section, table in ports.as_config().items():
        toml.append(f"[{section}]")
        for k, v in table.items():
            toml.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}")
        toml.append("")
    path.write_text("\n".join(toml))
    return path


def test_robot_stream_lost_mid_sweep_then_a_new_session_reconnects(tmp_path):
    # docs/safety.md, "Faults": the bridge connection drops mid-sweep (a cable pulled):
    # the robot side interrupts the motion itself, the sweep ends with DeviceError, the
    # recording reloads with every frame up to the loss; a new Session reconnects.
    from usacq.sim.serve import SimServer

    frame_period = 1 / 20.0
    server = SimServer("phantom_5", speed=1.0, frame_rate=1 / frame_period)
    cut: dict[str, float] = {}
    sweeping = {"session": None}

    def pull_the_cable(t: float) -> None:
        s = sweeping["session"]
        if "t" not in cut and s is not None and s.safety.phase == "sweep":
            cut["t"] = t + 1.5
            server.robot_peer.schedule_disconnect(cut["t"])

    server.robot_peer.add_step_listener(pull_the_cable)
    with server:  # starts it
        lab = _lab_toml(tmp_path / "lab.toml", server.ports, tmp_path / "rec")
        with Session.from_config(lab) as s:
            sweeping["session"] = s
            with pytest.raises(DeviceError) as info:
                s.sweep(SweepConfig(length=0.03, speed=0.01, force=5.0))
            sweeping["session"] = None
        assert not server.robot_peer.busy and not server.world.robot.in_force_mode
        path, count = info.value.recorded
        seq = read_sequence(path)
        assert len(seq.frames) == count >= 3
        # Up to the loss, nothing missing in between: the renderer shares this process
        # and a loaded machine's cores, so frames come at 5-20 Hz and the last ones may
        # still be in the pipeline when the poses stop (no pose after them: not paired).
        t = np.asarray(seq.timestamps)
        assert np.all(np.diff(t) > 0) and np.all(np.diff(t) < 0.3)
        assert cut["t"] - 0.5 <= t[-1] <= cut["t"] + 0.1
        with Session.from_config(lab) as s:  # reconnecting: the robot side serves again
            result = s.sweep(SweepConfig(length=0.004, speed=0.004, force=5.0))
        assert result.frames >= 2 and result.path != path
        assert len(read_sequence(result.path).frames) == result.frames
