"""Logs a user converts from their own robot: what is refused, with one line, and why."""

import json
import math
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from normal_align.estimate import calibrate, estimate_normal
from normal_align.improved import estimate_rotation_improved
from usacq.cli import main
from usacq.io.alignment_log import (
    AlignmentLog,
    AlignmentLogError,
    read_alignment_log,
    write_alignment_log,
)

FIG5 = Path(__file__).resolve().parents[2] / "datasets" / "samples" / "fig5_phantom5_linear.h5"

#: Turning {tcp} by 180 deg about x_tcp: z_tcp then points out of the tissue.
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def fig5() -> AlignmentLog:
    return read_alignment_log(FIG5)


def _flipped(log: AlignmentLog, rotations=None) -> AlignmentLog:
    """The same recording with a TCP whose z axis points out of the tissue (the
    mounting turned with it; its translation left unknown, zero)."""
    s2t = FLIP @ log.sensor2tcp
    s2t[:3, 3] = 0.0
    recs = tuple(replace(r, tcp2base=r.tcp2base @ FLIP) for r in (rotations or log.rotations))
    return replace(log, sensor2tcp=s2t, rotations=recs)


def _one_line_exit_2(argv, capsys) -> str:
    """Exit 2 with the error as one line (the last on stderr, after any progress
    lines), never a traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    line = err.splitlines()[-1]
    assert line.startswith("usacq align-offline: ")
    return line


@pytest.mark.parametrize("method", ["improved", "paper", "min-force"])
def test_tcp_z_out_of_the_tissue_is_refused_at_read_time(fig5, tmp_path, capsys, method):
    path = write_alignment_log(tmp_path / "flipped.h5", _flipped(fig5))
    err = _one_line_exit_2(["align-offline", str(path), "--method", method], capsys)
    assert "+z_tcp" in err and "rotations/002" in err


def test_tcp_z_out_of_the_tissue_is_refused_with_a_separate_calibration(fig5, tmp_path, capsys):
    flipped = _flipped(fig5)
    free = [r for r in flipped.rotations if r.command.kind == "free_air"]
    contact = [r for r in flipped.rotations if r.command.kind != "free_air"]
    cal_path = write_alignment_log(tmp_path / "air.h5", replace(flipped, rotations=tuple(free)))
    log_path = write_alignment_log(tmp_path / "c.h5", replace(flipped, rotations=tuple(contact)))
    for method in ("improved", "paper", "min-force"):
        argv = ["align-offline", str(log_path), "--calibration", str(cal_path), "--method", method]
        err = _one_line_exit_2(argv, capsys)
        assert "compensated axial reaction pushes along +z_tcp" in err


def test_improved_on_a_flipped_rotation_raises_a_value_error_not_a_polyfit_crash(fig5):
    cal = calibrate(fig5, "improved")
    rec = fig5.rotation("out_of_plane")
    flipped = replace(rec, tcp2base=rec.tcp2base @ FLIP)
    s2t = FLIP @ (cal.sensor2tcp if cal.sensor2tcp is not None else fig5.sensor2tcp)
    with pytest.raises(ValueError, match="z_tcp points out of the tissue"):
        estimate_rotation_improved(flipped, cal.load, s2t, fig5.sensor_clock_offset, cal.latency)


def test_separate_free_air_log_gives_the_same_estimate(fig5, tmp_path, capsys):
    free = tuple(r for r in fig5.rotations if r.command.kind == "free_air")
    contact = tuple(r for r in fig5.rotations if r.command.kind != "free_air")
    cal_path = write_alignment_log(tmp_path / "air.h5", replace(fig5, rotations=free))
    log_path = write_alignment_log(tmp_path / "c.h5", replace(fig5, rotations=contact))
    assert main(["align-offline", str(log_path), "--calibration", str(cal_path), "--json"]) == 0
    split = json.loads(capsys.readouterr().out)
    assert main(["align-offline", str(FIG5), "--json"]) == 0
    whole = json.loads(capsys.readouterr().out)
    assert split["normal_base"] == pytest.approx(whole["normal_base"], abs=1e-12)
    # Without it, the error says how to give one.
    err = _one_line_exit_2(["align-offline", str(log_path)], capsys)
    assert "--calibration FREE_AIR_LOG" in err


def test_calibration_log_without_free_air_is_named(tmp_path, fig5, capsys):
    contact = tuple(r for r in fig5.rotations if r.command.kind != "free_air")
    log_path = write_alignment_log(tmp_path / "c.h5", replace(fig5, rotations=contact))
    err = _one_line_exit_2(["align-offline", str(FIG5), "--calibration", str(log_path)], capsys)
    assert "c.h5" in err and "free_air" in err


def _edit(src, dst, fn):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "r+") as f:
        fn(f)
    return dst


def test_angular_velocity_in_deg_per_s_is_refused(tmp_path, capsys):
    def to_deg(f):
        g = f["rotations/002"]
        g.attrs["angular_velocity"] = math.degrees(float(g.attrs["angular_velocity"]))

    path = _edit(FIG5, tmp_path / "deg.h5", to_deg)
    err = _one_line_exit_2(["align-offline", str(path)], capsys)
    assert "rotations/002" in err and "deg/s given as rad/s" in err


def test_commanded_speed_that_the_poses_do_not_show_is_refused(tmp_path, capsys):
    def slow(f):
        g = f["rotations/002"]
        g.attrs["angular_velocity"] = float(g.attrs["angular_velocity"]) / 10

    path = _edit(FIG5, tmp_path / "slow.h5", slow)
    err = _one_line_exit_2(["align-offline", str(path)], capsys)
    assert "rotations/002.angular_velocity" in err and "poses rotate at" in err


def test_non_monotonic_times_are_refused(tmp_path, capsys):
    def shuffle(f):
        t = f["rotations/002/wrench_time"][()]
        t[10], t[11] = t[11], t[10]
        del f["rotations/002/wrench_time"]
        f["rotations/002"].create_dataset("wrench_time", data=t)

    path = _edit(FIG5, tmp_path / "t.h5", shuffle)
    err = _one_line_exit_2(["align-offline", str(path)], capsys)
    assert "rotations/002/wrench_time" in err and "not strictly increasing at sample 11" in err


def test_sensor2tcp_given_the_wrong_way_round_is_refused(tmp_path, capsys):
    def invert(f):
        t = f["sensor2tcp"][()]
        inv = np.eye(4)
        inv[:3, :3] = t[:3, :3].T
        inv[:3, 3] = -t[:3, :3].T @ t[:3, 3]
        del f["sensor2tcp"]
        f.create_dataset("sensor2tcp", data=inv)

    with h5py.File(FIG5) as f:
        z = f["sensor2tcp"][()][2, 3]
    assert z < 0
    path = _edit(FIG5, tmp_path / "inv.h5", invert)
    err = _one_line_exit_2(["align-offline", str(path)], capsys)
    assert "sensor2tcp" in err and "tcp2sensor" in err


def test_fields_no_estimator_reads_are_optional(tmp_path, capsys):
    def strip(f):
        del f["probe"], f["tcp2flange"]
        for key in ("source", "created", "software_version"):
            del f.attrs[key]
        for g in f["rotations"].values():
            for key in ("start_angle", "end_angle", "back_and_forth"):
                del g.attrs[key]

    path = _edit(FIG5, tmp_path / "min.h5", strip)
    log = read_alignment_log(path)
    assert log.probe is None and log.tcp2flange is None
    fast = ["--json", "--method", "reaction-force"]
    assert main(["align-offline", str(path), *fast]) == 0
    lean = json.loads(capsys.readouterr().out)
    assert main(["align-offline", str(FIG5), *fast]) == 0
    full = json.loads(capsys.readouterr().out)
    assert lean["normal_base"] == pytest.approx(full["normal_base"], abs=1e-12)
    # And it writes back.
    back = read_alignment_log(write_alignment_log(tmp_path / "again.h5", log))
    assert back.probe is None


def test_estimate_normal_refuses_a_flipped_log_given_a_calibration(fig5):
    flipped = _flipped(fig5)
    cal = calibrate(flipped, "lstsq")
    contact = tuple(r for r in flipped.rotations if r.command.kind != "free_air")
    with pytest.raises(ValueError, match=r"\+z_tcp"):
        estimate_normal(replace(flipped, rotations=contact), "paper", calibration=cal)


def test_reader_error_is_an_alignment_log_error(tmp_path, fig5):
    path = write_alignment_log(tmp_path / "flipped.h5", _flipped(fig5))
    with pytest.raises(AlignmentLogError, match="flipped.h5: rotations/002"):
        read_alignment_log(path)
