"""Alignment-log format: round trip, atomic writes, and every validation rule."""

import math
import os

import h5py
import numpy as np
import pytest

from usacq.io.alignment_log import (
    FORMAT_VERSION,
    AlignmentLog,
    AlignmentLogError,
    RotationCommand,
    RotationRecord,
    read_alignment_log,
    write_alignment_log,
)
from usacq.rig import ProbeGeometry, RigError
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log


@pytest.fixture(scope="module")
def log():
    return synthesize_log(SyntheticLogConfig(), seed=3)


@pytest.fixture
def path(tmp_path, log):
    p = tmp_path / "log.h5"
    write_alignment_log(p, log)
    return p


def test_round_trip_is_lossless(path, log):
    back = read_alignment_log(path)
    assert back.probe == log.probe
    assert len(back.rotations) == len(log.rotations)
    for a, b in zip(back.rotations, log.rotations, strict=True):
        assert a.command == b.command
        np.testing.assert_array_equal(a.wrench, b.wrench)
        np.testing.assert_array_equal(a.wrench_time, b.wrench_time)
        np.testing.assert_array_equal(a.tcp2base, b.tcp2base)
    np.testing.assert_array_equal(back.true_normal_base, log.true_normal_base)
    assert back.sensor_clock_offset == log.sensor_clock_offset
    assert back.attributes["generator"] == "usacq.sim.analytic"
    assert back.software_version == log.software_version


def test_file_opens_with_plain_h5py_and_documents_units(path):
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "usacq-alignment-log"
        assert int(f.attrs["format_version"]) == FORMAT_VERSION
        g = f["rotations/001"]
        assert g["wrench"].shape[1] == 6
        assert "sensor frame" in g["wrench"].attrs["unit"]


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path, log, monkeypatch):
    dest = tmp_path / "log.h5"
    write_alignment_log(dest, log)
    before = dest.read_bytes()

    def boom(*_a, **_k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_alignment_log(dest, log)
    assert dest.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.h5"]


def test_truncated_file_gives_clear_error(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(AlignmentLogError, match=r"log\.h5: "):
        read_alignment_log(path)


def test_missing_file(tmp_path):
    with pytest.raises(AlignmentLogError, match="no such file"):
        read_alignment_log(tmp_path / "nope.h5")


def test_not_a_usacq_log(tmp_path):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(AlignmentLogError, match="not a usacq alignment log"):
        read_alignment_log(p)


def test_future_version_rejected(path):
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(AlignmentLogError, match="unsupported version"):
        read_alignment_log(path)


def _edit(path, key, data):
    with h5py.File(path, "r+") as f:
        del f[key]
        f[key] = data


def test_misshaped_wrench_names_the_field(path):
    with h5py.File(path, "r") as f:
        w = f["rotations/002/wrench"][()]
    _edit(path, "rotations/002/wrench", w[:, :5])
    with pytest.raises(AlignmentLogError, match=r"rotations/002/wrench: expected shape \(m, 6\)"):
        read_alignment_log(path)


def test_nan_in_wrench_names_sample(path):
    with h5py.File(path, "r") as f:
        w = f["rotations/002/wrench"][()]
    w[17, 2] = np.nan
    _edit(path, "rotations/002/wrench", w)
    with pytest.raises(AlignmentLogError, match="non-finite value at sample 17, column 2"):
        read_alignment_log(path)


def test_non_monotonic_time_names_the_field(path):
    with h5py.File(path, "r") as f:
        t = f["rotations/002/pose_time"][()]
    t[40] = t[39]
    _edit(path, "rotations/002/pose_time", t)
    with pytest.raises(
        AlignmentLogError, match="rotations/002/pose_time: .*not strictly increasing at sample 40"
    ):
        read_alignment_log(path)


def test_count_mismatch(path):
    with h5py.File(path, "r") as f:
        t = f["rotations/000/wrench_time"][()]
    _edit(path, "rotations/000/wrench_time", t[:-3])
    with pytest.raises(AlignmentLogError, match="rotations/000/wrench: .* samples but"):
        read_alignment_log(path)


def test_missing_dataset(path):
    with h5py.File(path, "r+") as f:
        del f["rotations/001/tcp2base"]
    with pytest.raises(AlignmentLogError, match="rotations/001/tcp2base: missing dataset"):
        read_alignment_log(path)


def test_bad_pose_rejected(path):
    with h5py.File(path, "r") as f:
        p = f["rotations/001/tcp2base"][()]
    p[5, :3, :3] *= 2.0
    _edit(path, "rotations/001/tcp2base", p)
    with pytest.raises(
        AlignmentLogError, match="rotations/001/tcp2base: rotation part not orthonormal"
    ):
        read_alignment_log(path)


def test_bad_command_attribute(path):
    with h5py.File(path, "r+") as f:
        f["rotations/001"].attrs["axis"] = "w"
    # The file's name of the field, not the reader's (command.axis).
    with pytest.raises(AlignmentLogError, match=r"rotations/001\.axis: expected one of"):
        read_alignment_log(path)


def test_records_validate_on_construction():
    cmd = RotationCommand("out_of_plane", "x", -0.1, 0.1, 0.025, 5.0)
    with pytest.raises(AlignmentLogError, match="angular_velocity: expected > 0"):
        RotationCommand("out_of_plane", "x", -0.1, 0.1, 0.0, 5.0)
    with pytest.raises(AlignmentLogError, match="kind: expected one of"):
        RotationCommand("sideways", "x", -0.1, 0.1, 0.1, 5.0)
    with pytest.raises(RigError, match="probe.kind"):
        ProbeGeometry("p", "phased", 0.05, 0.01, math.inf, 0.001, 0.2)
    with pytest.raises(AlignmentLogError, match="at least 2 samples"):
        RotationRecord(cmd, np.zeros(1), np.eye(4)[None], np.arange(3.0), np.zeros((3, 6)))
    rec = RotationRecord(
        cmd, np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)), np.arange(3.0), np.zeros((3, 6))
    )
    with pytest.raises(ValueError):
        rec.wrench[0, 0] = 1.0  # records are immutable
    with pytest.raises(AlignmentLogError, match="at least one rotation"):
        AlignmentLog(ProbeGeometry.linear_l14_5(), np.eye(4), np.eye(4), ())
    with pytest.raises(AlignmentLogError, match="true_normal_base: zero-length"):
        AlignmentLog(
            ProbeGeometry.linear_l14_5(), np.eye(4), np.eye(4), (rec,), true_normal_base=[0, 0, 0]
        )


def test_rotation_lookup(log):
    assert log.rotation("out_of_plane").command.axis == "x"
    assert log.rotation("in_plane").command.axis == "y"
    assert log.has("free_air")
    only = AlignmentLog(log.probe, log.sensor2tcp, log.tcp2flange, log.rotations[:1])
    with pytest.raises(KeyError, match="no 'in_plane' rotation"):
        only.rotation("in_plane")


def test_a_static_contact_reading_round_trips_and_a_version_2_file_still_reads(tmp_path, log):
    """Version 3 adds ``static_contact`` (held still in contact: speed 0, the force set);
    a version-2 file (no such record) is read as before."""
    from dataclasses import replace

    rec = log.rotations[-1]
    held = RotationRecord(RotationCommand("static_contact", "z", 0.0, 0.0, 0.0, 5.0),
                          rec.pose_time[:10], np.repeat(rec.tcp2base[:1], 10, axis=0),
                          rec.wrench_time[:20], rec.wrench[:20])
    p = tmp_path / "v3.h5"
    write_alignment_log(p, replace(log, rotations=(*log.rotations, held)))
    back = read_alignment_log(p)
    assert back.rotations[-1].command == held.command
    with h5py.File(p, "r+") as f:
        assert int(f.attrs["format_version"]) == 3
        del f[f"rotations/{len(log.rotations):03d}"]
        f.attrs["format_version"] = 2
    assert len(read_alignment_log(p).rotations) == len(log.rotations)
    with pytest.raises(AlignmentLogError, match="angular_velocity"):
        RotationCommand("out_of_plane", "x", 0.0, 0.0, 0.0, 5.0)
