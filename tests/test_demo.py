"""usacq demo: the main job end to end on the simulator (a short sweep, coarse voxels),
its folder, its report, and what happens when a step fails."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from usacq.demo import DemoOptions, new_run_dir, run_demo
from usacq.io.alignment_log import read_alignment_log
from usacq.progress import Progress


def test_every_run_gets_a_new_folder(tmp_path):
    a = new_run_dir(tmp_path / "demo")
    (a / "report.html").write_text("first")
    b = new_run_dir(tmp_path / "demo")
    assert (a.name, b.name) == ("run_001", "run_002")
    assert (a / "report.html").read_text() == "first"


def test_the_demo_runs_every_step_and_writes_its_report(tmp_path, monkeypatch, capsys):
    from usacq.cli import main

    monkeypatch.chdir(tmp_path)
    rc = main(["demo", "--quick", "--length", "6", "--out", "out"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    run = tmp_path / "out" / "run_001"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["ok"] is True
    steps = {s["name"]: s for s in summary["steps"]}
    assert list(steps) == [
        "connect", "sensor", "calibrate", "align", "sweep", "compound", "evaluate", "register"
    ]
    assert all(s["status"] == "ok" for s in steps.values())
    # the sensor's mounting identified first (seed 0's sensor leaks 3.9 % into y through
    # its nominal mounting), and the alignment read the sensor through it
    sensor = steps["sensor"]["numbers"]
    assert max(sensor["leak_before_percent"]) > 1.0 and sensor["leak_known_to_percent"] < 0.2
    log = read_alignment_log(summary["files"]["alignment_log"])
    assert log.attributes["sensor_calibrated"] == "true"
    assert steps["align"]["numbers"]["verdict"] in ("ok", "repeat")
    assert bool(steps["align"]["numbers"]["reasons"]) == (
        steps["align"]["numbers"]["verdict"] == "repeat"
    )
    # numbers that mean something, checked against the simulator's truth
    assert steps["align"]["numbers"]["true_error_deg"] < 3.0
    assert abs(steps["align"]["numbers"]["tilt_reached_deg"]) < 3.0
    assert steps["sweep"]["numbers"]["frames"] > 10
    assert abs(steps["sweep"]["numbers"]["contact_force_mean_N"] - 5.0) < 0.5
    assert steps["evaluate"]["numbers"]["mean_lambda_c"] > 0.5
    assert steps["register"]["numbers"]["points_to_true_surface_rms_mm"] < 2.0
    for role in ("sweep", "volume", "alignment_log", "registration", "report"):
        assert Path(summary["files"][role]).exists(), role
    html = (run / "report.html").read_text()
    assert "every step succeeded" in html and "data:image/png;base64," in html
    assert "usacq demo --out out --scene forearm --quick --length 6" in html
    # progress on stderr: a line per step with the elapsed time
    for k in range(1, 9):
        assert f"step {k}/8" in captured.err
    assert "every step succeeded (8/8 steps ok)" in captured.out
    # a second run never touches the first
    assert not (tmp_path / "out" / "run_002").exists()


def test_a_failed_step_is_reported_and_the_rest_skipped(tmp_path):
    run = run_demo(DemoOptions(scene="no_such_scene"), tmp_path / "r", Progress(enabled=False))
    assert not run.ok
    assert run.step("connect").status == "failed"
    assert "unknown scene 'no_such_scene'" in run.step("connect").error
    assert all(s.status == "skipped" for s in run.steps[1:])
    html = (tmp_path / "r" / "report.html").read_text()
    assert "not every step succeeded" in html and "unknown scene" in html
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["ok"] is False


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--scene", "moon"], "--scene: unknown scene 'moon'"),
        (["--length", "400"], "--length: expected 1 <= length <= 300 mm, got 400"),
        # metres given where mm are asked: SweepConfig's message was in metres
        (["--length", "0.05"], "got 0.05 (the unit is mm)"),
        (["--speed", "-1"], "--speed: expected a positive number"),
        (["--gui", "--port", "0"], "--port: expected 1..65535, got 0"),
    ],
)
def test_bad_options_are_one_line_and_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    from usacq.cli import main

    monkeypatch.chdir(tmp_path)
    rc = main(["demo", *argv, "--out", "out"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert message in err[-1] and len(err[-1]) < 200
    assert not (tmp_path / "out").exists()  # checked before any folder is made


def test_nominal_mounting_skips_the_sensor_calibration_and_is_reproduced(tmp_path):
    from usacq.demo.cli import _options, add_parser

    sub = argparse.ArgumentParser().add_subparsers()
    parser = add_parser(sub)
    opts = _options(parser.parse_args(["--quick", "--nominal-mounting"]))
    assert opts.sensor_calibration is False
    assert opts.command("out") == "usacq demo --out out --scene forearm --quick --nominal-mounting"
    assert DemoOptions().sensor_calibration is True
    # the step says so and hands the load calibration the sensor as it is
    run = run_demo(
        opts, tmp_path / "r", Progress(enabled=False),
        only=lambda name: name in ("connect", "sensor", "calibrate"),
    )
    assert run.step("sensor").status == "ok"
    assert "nominal mounting" in run.step("sensor").summary
    assert run.step("calibrate").status == "ok"
    assert "leak_before_percent" not in run.step("sensor").numbers  # nothing identified
