"""The usacq command line on the committed sample logs."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from usacq.cli import main

SAMPLES = Path(__file__).resolve().parents[1] / "datasets" / "samples"
FIG5 = SAMPLES / "fig5_phantom5_linear.h5"
PROGRESS = re.compile(r"^\[\s*\d+\.\d s\] ")


def _error_lines(err: str) -> list[str]:
    """stderr without the progress lines (``[  1.2 s] ...``): what went wrong."""
    return [line for line in err.strip().splitlines() if not PROGRESS.match(line)]


def test_align_offline_prints_normal_and_error(capsys):
    assert main(["align-offline", str(FIG5)]) == 0
    out = capsys.readouterr().out
    assert "normal (base)" in out
    assert "deg to the ground truth" in out
    # A one-way rotation cannot tell friction from a tilt (normal_align.md, the verdict).
    assert "verdict       repeat" in out
    assert "one-way friction, which a rotation forth and back cancels" in out


def test_align_offline_json_is_parseable_and_accurate(capsys):
    assert main(["align-offline", str(FIG5), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "improved"
    assert d["error_deg"] < 0.2
    kinds = [r["kind"] for r in d["rotations"]]
    assert kinds == ["out_of_plane", "in_plane"]
    assert all(r["partial_error_deg"] < 0.2 for r in d["rotations"])
    assert d["calibration"]["latency_s"] == pytest.approx(0.05, abs=0.01)


def test_align_offline_plot_writes_png(tmp_path, capsys):
    png = tmp_path / "fit.png"
    assert main(["align-offline", str(FIG5), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a name without a suffix: matplotlib adds .png, and the report says so (it named
    # the path given)
    capsys.readouterr()
    assert main(["align-offline", str(FIG5), "--plot", str(tmp_path / "fit2"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(tmp_path / "fit2.png")
    assert (tmp_path / "fit2.png").is_file()


@pytest.mark.parametrize(
    ("plot", "message"),
    [
        ("{d}", "--plot {d}: is a folder"),
        ("{d}/no/fit.png", "the folder {d}/no does not exist"),
        ("{d}/fit.txt", "'.txt' is not an image format matplotlib writes"),
    ],
)
def test_align_offline_plot_path_is_checked_before_the_estimate(tmp_path, capsys, plot, message):
    # a traceback (or a plot written elsewhere) after the whole estimate
    d = str(tmp_path)
    assert main(["align-offline", str(FIG5), "--plot", plot.format(d=d)]) == 2
    captured = capsys.readouterr()
    err = _error_lines(captured.err)
    assert len(err) == 1 and message.format(d=d) in err[0], err
    assert captured.out == "" and list(tmp_path.iterdir()) == []


def test_tilt_is_applied_to_the_target(capsys):
    assert main(["align-offline", str(FIG5), "--json", "--tilt", "10"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["error_deg"] < 0.2  # the normal itself is unchanged by the tilt request


def test_bad_log_gives_one_line_error_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(FIG5.read_bytes()[:5000])
    assert main(["align-offline", str(bad)]) == 2
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1, err
    assert err[0].startswith("usacq align-offline: ") and "bad.h5" in err[0]


def test_missing_file_exit_2(tmp_path, capsys):
    assert main(["align-offline", str(tmp_path / "none.h5")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_console_script_runs_as_a_process():
    r = subprocess.run(
        [sys.executable, "-m", "usacq.cli", "align-offline", str(FIG5), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["verdict"] == "repeat"


def test_datasets_list_and_make_errors(capsys):
    assert main(["datasets", "list"]) == 0
    assert "tilt_study_forearm_linear" in capsys.readouterr().out
    assert main(["datasets", "make", "nope"]) == 2
    assert "unknown data set 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--length", "-10"], "--length: expected 1 <= length <= 300 mm, got -10"),
        # metres where the command line takes mm: a 0.05 mm sweep was recorded silently
        (["--length", "0.05"], "got 0.05 (the unit is mm)"),
        (["--speed", "1000"], "--speed: expected 0.1 <= speed <= 50 mm/s, got 1000"),
        # m/s where the command line takes mm/s
        (["--speed", "0.005"], "got 0.005 (the unit is mm/s)"),
        (["--force", "0"], "--force"),
        (["--force-control", "spring", "--normal-tracking"], "--normal-tracking needs"),
    ],
)
def test_sweep_options_are_checked_before_motion(tmp_path, capsys, args, message):
    out = tmp_path / "rec"
    assert main(["sweep", "--sim", "phantom_0", "--out", str(out), *args]) == 2
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1 and message in err[0], err
    assert not list(out.glob("*")) if out.exists() else True


def test_identify_mounting_refuses_a_log_whose_rotations_cannot_identify_it(tmp_path, capsys):
    # from one free-air rotation the fit keeps the log's own mounting: it was printed as
    # "identified ... turned 0.00 deg" with a [mounting] table to paste
    from dataclasses import replace

    from usacq.io.alignment_log import read_alignment_log, write_alignment_log

    log = read_alignment_log(FIG5)
    kept = tuple(r for r in log.rotations if r.command.axis != "x" or r.command.kind != "free_air")
    one = write_alignment_log(tmp_path / "one.h5", replace(log, rotations=kept))
    assert main(["identify-mounting", str(one)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = _error_lines(captured.err)
    assert len(err) == 1 and err[0].startswith(f"usacq identify-mounting: {one}: "), err
    assert "cannot be identified" in err[0] and "none about x_tcp" in err[0]
    # a bad file is named once (it was twice: 'empty.h5: empty.h5: ...')
    bad = tmp_path / "empty.h5"
    bad.write_bytes(b"")
    assert main(["identify-mounting", str(bad)]) == 2
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].count(str(bad)) == 1, err


def test_identify_mounting_recovers_the_simulated_mounting_error(tmp_path, capsys):
    # the simulated sensor sits turned from its nominal mounting (SimEffects.ft_mount_error);
    # the free-air rotations of an alignment log identify it, and the command prints the
    # [mounting] table a lab.toml takes
    import math
    import tomllib

    import numpy as np

    from usacq.acquisition.config import parse_config
    from usacq.sim.world import SimWorld

    log = tmp_path / "a.h5"
    assert main(["align", "--sim", "phantom_0", "--protocol", "fast", "--out", str(log)]) == 0
    out = capsys.readouterr().out
    # results say what they mean: the verdict with the rotations swept again, the tilt
    # actually reached against the one requested
    verdict = r"^verdict +(ok|repeat|fail) \((no rotation|\d+ rotation\(s\)) swept again"
    assert re.search(verdict, out, re.M), out
    assert re.search(r"^tilt +[\d.]+ deg reached .*requested 0 deg\)$", out, re.M)
    # a log is never overwritten unless asked (it was, silently)
    assert main(["align", "--sim", "phantom_0", "--out", str(log)]) == 2
    assert "exists (--overwrite replaces it)" in capsys.readouterr().err
    assert main(["identify-mounting", str(log)]) == 0
    text = capsys.readouterr().out
    table = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    rig = parse_config(tomllib.loads(table)).rig()
    truth = SimWorld.create("phantom_0", "linear", seed=0).sensor._r_s2t

    def turn(r: np.ndarray) -> float:
        return math.degrees(math.acos(min(1.0, (np.trace(r.T @ truth) - 1) / 2)))

    nominal = SimWorld.create("phantom_0", "linear", seed=0).sensor2tcp[:3, :3]
    assert turn(nominal) > 1.5
    assert turn(rig.sensor2tcp[:3, :3]) < 0.35 * turn(nominal)
    assert main(["identify-mounting", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5" in capsys.readouterr().err


def test_sweep_with_a_config_honours_out(tmp_path, capsys):
    # --out was silently ignored with --config (the recording went to [session] output_dir)
    lab = tmp_path / "lab.toml"
    lab.write_text(
        f'[session]\noutput_dir = "{tmp_path / "configured"}"\n'
        '[sim]\nscene = "phantom_0"\n[plugins]\nenabled = []\n'
    )
    out = tmp_path / "given"
    assert main(["sweep", "--config", str(lab), "--out", str(out), "--length", "3",
                 "--speed", "3", "--json"]) == 0
    assert list(out.glob("sweep_001.igs.mha")) and not (tmp_path / "configured").exists()


def test_calibrate_sensor_identifies_the_simulated_mounting_and_coupling(capsys):
    # seed 2's sensor leaks 2.4 % / 3.4 % of the axial force (mounting and coupling);
    # the printed [mounting] table, read back as a rig, removes all but 0.2 % of it
    import tomllib

    import numpy as np

    from usacq.acquisition.config import parse_config
    from usacq.sim.world import SimWorld

    assert main(["calibrate-sensor", "--sim", "phantom_0", "--seed", "2", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"leaked 2\.\d\d % / 3\.\d\d % of the axial force", text), text
    table = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    rig = parse_config(tomllib.loads(table)).rig()
    world = SimWorld.create("phantom_0", "linear", seed=2)
    sensor = world.sensor
    # the simulator reads C R^T f_tcp (R = the true sensor2tcp rotation); a rig maps a
    # reading back by its sensor2tcp (and P^-1): the lateral part of an axial force is left
    read = sensor._crosstalk @ sensor._r_s2t.T
    nominal = world.sensor2tcp[:3, :3] @ read
    identified = rig.sensor2tcp[:3, :3] @ np.linalg.inv(rig.force_coupling) @ read
    assert np.abs(nominal[:2, 2]).max() > 0.03
    assert np.abs(identified[:2, 2]).max() < 2e-3


def test_calibrate_sensor_refuses_before_any_motion(tmp_path, capsys):
    cfg = tmp_path / "lab.toml"
    cfg.write_text('[sim]\nscene = "phantom_0"\n')
    assert main(["calibrate-sensor", "--config", str(cfg)]) == 2
    assert "pass --clear" in capsys.readouterr().err
    assert main(["calibrate-sensor", "--sim", "phantom_0", "--dwell", "0"]) == 2
    assert "--dwell: expected 0-60 s, got 0.0" in capsys.readouterr().err
    assert main(["calibrate-sensor", "--sim", "mars"]) == 2
    assert "unknown scene 'mars'" in capsys.readouterr().err


def test_align_says_why_it_is_not_ok_and_a_calibrated_sensor_vouches(capsys):
    # the simulator's sensor is mounted off its nominal mounting: read through the nominal
    # one, the verdict cannot vouch for 1 deg and says what would (docs/normal_align.md,
    # "The verdict"); calibrated first, the thorough protocol's normal is "ok"
    args = ["align", "--sim", "phantom_5", "--protocol", "thorough", "--json", "--quiet"]
    assert main(args) == 0
    nominal = json.loads(capsys.readouterr().out)
    assert nominal["verdict"] == "repeat"
    assert any("usacq calibrate-sensor" in r for r in nominal["reasons"]), nominal["reasons"]
    assert main([*args, "--sensor-calibration"]) == 0
    calibrated = json.loads(capsys.readouterr().out)
    assert calibrated["verdict"] == "ok" and calibrated["reasons"] == []
    assert calibrated["e_normal"] < 1.0
    assert main(["align", "--config", "lab.toml", "--sensor-calibration"]) == 2
    assert "--sensor-calibration is for --sim" in capsys.readouterr().err


def test_align_with_a_config_prints_the_normal_and_copies_its_log(tmp_path, capsys):
    # 'usacq align --config' on the configured devices: here lab.toml's backend is the
    # in-process simulator (over the network peers: tests/test_acquisition_network.py)
    import math

    import numpy as np

    lab = tmp_path / "lab.toml"
    lab.write_text(
        f'[session]\noutput_dir = "{tmp_path / "rec"}"\n'
        '[sim]\nscene = "phantom_5"\n[plugins]\nenabled = ["normal_align"]\n'
    )
    log = tmp_path / "a.h5"
    log.write_text("an earlier log")
    argv = ["align", "--config", str(lab), "--protocol", "fast", "--tilt", "5", "--json",
            "--quiet", "--out", str(log), "--overwrite"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    n = np.asarray(out["normal_base"])
    true = np.array([0.0, math.sin(math.radians(5.0)), math.cos(math.radians(5.0))])
    assert math.degrees(math.acos(min(1.0, abs(float(n @ true))))) < 2.0
    assert out["config"] == str(lab) and out["protocol"] == "fast"
    assert out["verdict"] in ("ok", "repeat") and out["error_deg"] < 2.0
    assert out["log"] == str(log) and log.is_file()
    assert out["tilt_requested_deg"] == 5.0
    assert out["tilt_from_estimate_deg"] == pytest.approx(5.0, abs=0.5)
    # the plugin not enabled: said before any motion
    lab.write_text('[sim]\nscene = "phantom_5"\n[plugins]\nenabled = []\n')
    assert main(["align", "--config", str(lab), "--quiet"]) == 2
    assert "the normal_align plugin is not enabled" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sim", "serve", "--frame-rate", "0"], "usacq sim serve: --frame-rate: expected 1-100 Hz"),
        (
            ["gui", "--sim", "forearm", "--frame-rate", "500"],
            "usacq gui: --frame-rate: expected 1-100 Hz, got 500",
        ),
    ],
)
def test_a_frame_rate_out_of_range_is_refused_before_anything_starts(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_the_served_simulator_leaves_the_gui_s_port_free():
    """`usacq sim serve --write-config lab.toml` then `usacq gui --config lab.toml` (the
    documented workflow): both took port 8080 (the Net F/T web page and the GUI's)."""
    from usacq.cli import _build_parser

    parser = _build_parser()
    served = parser.parse_args(["sim", "serve"])
    gui = parser.parse_args(["gui", "--config", "lab.toml"])
    ports = {served.robot_port, served.netft_port, served.netft_http_port, served.image_port}
    assert gui.port not in ports


def test_gui_checks_its_config_before_serving(tmp_path, capsys):
    """A typo in lab.toml was found only after the page was served (`usacq sweep` refuses
    the same file at once)."""
    lab = tmp_path / "lab.toml"
    lab.write_text('[robot]\nbackend = "igtl"\nprot = 18945\n')
    assert main(["gui", "--config", str(lab)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("usacq gui: ") and "robot: unknown key(s) ['prot']" in err[-1]
