"""The tilt study and its report on two tiny simulated sweeps; the command line.

(A sweep recorded over the network peers, evaluated from its recorded fields alone:
tests/test_acquisition_network.py.)
"""

from __future__ import annotations

import csv
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from bone_eval.cli import main
from bone_eval.ground_truth import GroundTruthError, ground_truth_path, load_ground_truth
from bone_eval.report import CSV_COLUMNS
from bone_eval.tilt_study import (
    TiltMismatchWarning,
    TiltStudyError,
    alignment_log_path,
    resolve_tilt,
    select_middle,
    tilt_from_name,
    tilt_study,
)
from usacq.io.sequence import read_sequence


def copy_sweep(src: Path, dst: Path, gt: bool = True) -> Path:
    shutil.copy(src, dst)
    if gt:
        shutil.copy(ground_truth_path(src), ground_truth_path(dst))
    return dst


# ----------------------------------------------------------------------------- pieces


@pytest.mark.parametrize(
    ("name", "tilt"),
    [
        ("forearm_tilt05.igs.mha", 5.0),
        ("forearm_tilt20.igs.mha", 20.0),
        ("Tilt_7p5.igs.mha", 7.5),
        ("x-tilt-12.5.igs.mha", 12.5),
        ("sweep_001.igs.mha", None),
    ],
)
def test_tilt_from_name(name: str, tilt: float | None) -> None:
    assert tilt_from_name(name) == tilt


def test_ground_truth_reads_the_session_format(sample_sweeps: list[Path]) -> None:
    seq = read_sequence(sample_sweeps[0])
    gt = load_ground_truth(ground_truth_path(sample_sweeps[0]), tuple(seq.images.shape))  # type: ignore[arg-type]
    assert gt.shape == seq.images.shape
    assert np.allclose(gt.timestamp, seq.timestamps)
    i = 2
    cols = np.flatnonzero(gt.bone_mask[i].any(axis=0))
    assert (gt.g_left[i], gt.g_right[i]) == (cols[0], cols[-1])
    assert np.nanmax(np.abs(gt.surface("full", i) - gt.bone_rows[i])) < 1.0
    with pytest.raises(GroundTruthError, match="belongs to another recording"):
        load_ground_truth(ground_truth_path(sample_sweeps[0]), (3, 10, 10))


def test_ground_truth_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no ground-truth sidecar"):
        load_ground_truth(tmp_path / "x.gt.npz")
    bad = tmp_path / "bad.gt.npz"
    np.savez(bad, shape=np.array([1, 2, 8]))
    with pytest.raises(GroundTruthError, match="missing key"):
        load_ground_truth(bad)


def test_damaged_sidecars_are_named_in_one_line(
    sample_sweeps: list[Path], tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    whole = ground_truth_path(sample_sweeps[0]).read_bytes()
    damaged = bytearray(whole)
    damaged[200:-200] = b"U" * (len(whole) - 400)  # the zip directory survives
    cases = {
        "empty": (b"", "empty file"),
        "truncated": (whole[: len(whole) // 2], "truncated npz archive"),
        "text": (b"not an archive\n", "not an npz archive"),
        "damaged": (bytes(damaged), "damaged npz archive"),
    }
    for name, (content, message) in cases.items():
        p = copy_sweep(sample_sweeps[0], tmp_path / f"{name}_tilt00.igs.mha", gt=False)
        ground_truth_path(p).write_bytes(content)
        with pytest.raises(GroundTruthError, match=message):
            load_ground_truth(ground_truth_path(p))
        assert main(["tilt-study", str(p), "--quiet", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"bone-eval: error: {ground_truth_path(p)}: {message}")
        assert len(err.splitlines()) == 1 and len(err) < 300 and "pickle" not in err


def test_select_middle_by_position_and_index(sample_sweeps: list[Path]) -> None:
    seq = read_sequence(sample_sweeps[0])  # 6 frames, evenly spaced along y_tcp
    idx, how = select_middle(seq, 0.5)
    assert how == "position" and idx.tolist() == [2, 3]  # s = 0, .2, .4, .6, .8, 1
    idx, _ = select_middle(seq, 1.0)
    assert idx.tolist() == list(range(6))
    idx, _ = select_middle(seq, 0.01)
    assert idx.size == 1
    with pytest.raises(ValueError, match="middle"):
        select_middle(seq, 0.0)


def test_resolve_tilt_priorities(
    sample_sweeps: list[Path], tmp_path: Path, write_sim_sweep: Callable[..., Path]
) -> None:
    p = sample_sweeps[1]
    assert resolve_tilt(p) == (15.0, "file name")
    with pytest.warns(TiltMismatchWarning, match="15 deg from the file name"):
        assert resolve_tilt(p, explicit=10.0) == (10.0, "explicit")
    with pytest.raises(TiltStudyError, match="cannot tell the tilt"):
        resolve_tilt(tmp_path / "sweep_001.igs.mha")
    fielded = write_sim_sweep(tmp_path / "sweep_a.igs.mha", 5.0, 2, tilt_field=True)
    seq = read_sequence(fielded)
    assert resolve_tilt(fielded, seq) == pytest.approx((5.0, "field TiltSetpoint"))
    gt_path = ground_truth_path(fielded)
    data = dict(np.load(gt_path))
    np.savez(gt_path, **data, tilt_deg=np.array(5.0))
    gt = load_ground_truth(gt_path)
    assert gt.tilt_deg == 5.0
    assert resolve_tilt(fielded, None, gt) == (5.0, "sidecar tilt_deg")


# ----------------------------------------------------------------------------- the study


@pytest.fixture(scope="module")
def study(sample_sweeps: list[Path], tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("bone_report")
    return tilt_study(sample_sweeps, "classical", out_dir=out, middle=0.5, progress=False), out


def test_study_results(study) -> None:  # type: ignore[no-untyped-def]
    res, _ = study
    assert [s.tilt_deg for s in res.sweeps] == [0.0, 15.0]
    assert [s.tilt_source for s in res.sweeps] == ["file name", "file name"]
    assert [s.evaluated for s in res.sweeps] == [2, 2]
    assert len(res.frames) == 4 and res.detector == "classical" and res.ground_truth == "full"
    t0, t15 = res.tilt(0.0), res.tilt(15.0)
    assert t0.with_bone == 2 and t0.at_least_075 == 1.0 and t0.precision > 0.95
    assert t0.paper_at_least_075 == 0.70 and t15.paper_below_025 == 0.34
    assert math.isnan(t15.paper_at_least_075)
    assert t15.mean_lambda_c < t0.mean_lambda_c
    assert sum(t15.fractions) == pytest.approx(1.0)
    assert res.sweeps[1].axis_angle_deg == pytest.approx(15.0, abs=0.1)
    with pytest.raises(KeyError):
        res.tilt(5.0)


def test_study_report_files(study) -> None:  # type: ignore[no-untyped-def]
    res, out = study
    assert set(res.outputs) == {"report", "figure", "frames"}
    md = (out / "tilt_study.md").read_text()
    assert "| 0 | 1 | 2 / 0 |" in md and "70 %" in md and "34 %" in md
    assert "[0.75, 1]" in md and "forearm_tilt15" in md
    png = (out / "tilt_study.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    with open(out / "tilt_study_frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 4
    assert rows[0]["sweep"] == "forearm_tilt00" and rows[0]["detector"] == "classical"
    assert float(rows[0]["tilt_deg"]) == 0.0 and 0.9 < float(rows[0]["lambda_c"]) < 1.1


def test_study_visible_ground_truth_and_explicit_tilts(sample_sweeps: list[Path]) -> None:
    with pytest.warns(TiltMismatchWarning):
        res = tilt_study(
            sample_sweeps, tilts="0, 20", ground_truth="visible", middle=0.3, progress=False
        )
    assert [s.tilt_deg for s in res.sweeps] == [0.0, 20.0]
    assert res.outputs == {} and res.ground_truth == "visible"
    with pytest.raises(TiltStudyError, match="1 angle"):
        tilt_study(sample_sweeps, tilts=[0.0], progress=False)
    with pytest.raises(TiltStudyError, match="comma-separated"):
        tilt_study(sample_sweeps, tilts="0,x", progress=False)
    with pytest.raises(TiltStudyError, match="no sweeps"):
        tilt_study([], progress=False)


def test_study_rejects_foreign_ground_truth(sample_sweeps: list[Path], tmp_path: Path) -> None:
    p = copy_sweep(sample_sweeps[0], tmp_path / "forearm_tilt00.igs.mha", gt=False)
    data = dict(np.load(ground_truth_path(sample_sweeps[0])))
    data["timestamp"] = data["timestamp"] + 5.0
    np.savez(ground_truth_path(p), **data)
    with pytest.raises(GroundTruthError, match="belongs to another recording"):
        tilt_study([p], progress=False)


def _rot_x(a: float) -> np.ndarray:
    m = np.eye(4)
    m[1:3, 1:3] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return m


def test_measured_tilt_from_the_alignment_log(sample_sweeps: list[Path], tmp_path: Path) -> None:
    from usacq.io.alignment_log import (
        AlignmentLog,
        RotationCommand,
        RotationRecord,
        write_alignment_log,
    )
    from usacq.rig import ProbeGeometry
    from usacq.sim.bmode import bone_facing_point
    from usacq.sim.scenes import load_scene

    scene = load_scene("forearm")
    normal = scene.true_normal(bone_facing_point(scene))
    rec = RotationRecord(
        RotationCommand("out_of_plane", "x", -0.1, 0.1, 0.1, 5.0),
        np.array([0.0, 1.0]),
        np.stack([_rot_x(-0.1), _rot_x(0.1)]),  # a contact rotation must turn
        np.array([0.0, 1.0]),
        np.zeros((2, 6)),
    )
    log = AlignmentLog(
        ProbeGeometry.linear_l14_5(), np.eye(4), np.eye(4), (rec,), true_normal_base=normal
    )
    p15 = copy_sweep(sample_sweeps[1], tmp_path / "forearm_tilt15.igs.mha")
    write_alignment_log(alignment_log_path(p15), log)
    p00 = copy_sweep(sample_sweeps[0], tmp_path / "forearm_tilt00.igs.mha")
    alignment_log_path(p00).write_bytes(b"not hdf5")
    with pytest.warns(UserWarning, match="unreadable alignment log"):
        res = tilt_study([p00, p15], progress=False)
    assert math.isnan(res.sweeps[0].measured_tilt_deg)
    assert res.sweeps[1].measured_tilt_deg == pytest.approx(15.0, abs=0.05)


# ----------------------------------------------------------------------------- command line


def test_cli_success(sample_sweeps: list[Path], tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "out"
    code = main(["tilt-study", *map(str, sample_sweeps), "--out", str(out), "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    assert "tilt     0 deg" in text and "report:" in text
    assert (out / "tilt_study.md").is_file()


def test_cli_missing_sweep(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["tilt-study", str(tmp_path / "nope_tilt00.igs.mha"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("bone-eval: error: ") and "no such sweep file" in err


def test_cli_without_ground_truth_reports_what_needs_none(
    sample_sweeps: list[Path], tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    # A real recording has no .gt.npz: no lambda_c, but the detection's length, echo and
    # confidence, labelled as not lambda_c (it used to be an error).
    p = copy_sweep(sample_sweeps[0], tmp_path / "forearm_tilt00.igs.mha", gt=False)
    code = main(["tilt-study", str(p), "--quiet", "--out", str(tmp_path / "o")])
    assert code == 0
    out = capsys.readouterr().out
    assert "forearm_tilt00: no ground truth" in out and "lambda_c <" not in out
    assert "without annotation (not lambda_c): detection in 100.0 % of 6 frames" in out
    md = (tmp_path / "o" / "tilt_study.md").read_text()
    assert "## Without annotation (not lambda_c)" in md and "**No ground truth**" in md
    with open(tmp_path / "o" / "tilt_study_frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["annotated"] for r in rows} == {"False"}
    assert all(math.isnan(float(r["lambda_c"])) for r in rows)
    assert all(float(r["detected_length_mm"]) > 20 for r in rows)


def test_cli_unknown_tilt_detector_and_usage(
    sample_sweeps: list[Path], tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    p = copy_sweep(sample_sweeps[0], tmp_path / "sweep_001.igs.mha")
    assert main(["tilt-study", str(p), "--quiet"]) == 2
    assert "--tilts" in capsys.readouterr().err
    assert main(["tilt-study", str(sample_sweeps[0]), "--detector", "nope", "--quiet"]) == 2
    assert "unknown detector" in capsys.readouterr().err
    assert main(["tilt-study", str(sample_sweeps[0]), "--middle", "2", "--quiet"]) == 2
    assert "middle" in capsys.readouterr().err
    for tilts in ("1000", "-61"):
        assert main(["tilt-study", str(sample_sweeps[0]), "--tilts", tilts, "--quiet"]) == 2
        assert "within +-60 deg" in capsys.readouterr().err
    with pytest.raises(TiltStudyError, match="beyond"):
        resolve_tilt(tmp_path / "x_tilt75.igs.mha")
    assert main([]) == 2
    assert main(["--help"]) == 0


def test_frames_without_contact_are_counted_not_cropped(
    sample_sweeps: list[Path], tmp_path: Path
) -> None:
    from dataclasses import replace

    from bone_eval.tilt_study import count_no_contact

    seq = read_sequence(sample_sweeps[0], mmap=False)
    everything = np.arange(len(seq))
    assert count_no_contact(seq, everything) == 0
    images = seq.images.copy()
    images[-2:] = 0  # the probe lost contact for the last two frames: black
    black = replace(seq, images=images)
    assert count_no_contact(black, everything) == 2
    assert count_no_contact(black, everything[:-2]) == 0
    # the whole sweep is the default: nothing is left out of the evaluation
    res = tilt_study(sample_sweeps[:1], "classical", progress=False)
    assert res.middle == 1.0 and res.sweeps[0].evaluated == len(seq)


def test_what_needs_no_annotation_falls_with_the_tilt(study) -> None:  # type: ignore[no-untyped-def]
    # The bone echo fades out of plane: the echo along the detected surface and the
    # detector's confidence in it fall from 0 to 15 deg, without any annotation.
    res, out = study
    t0, t15 = res.tilt(0.0), res.tilt(15.0)
    assert t0.annotated == t0.evaluated == 2 and t0.detection_rate == 1.0
    assert t0.mean_echo > 1.5 * t15.mean_echo
    assert t0.mean_confidence > 1.5 * t15.mean_confidence
    assert 20 < t0.mean_detected_length_mm < 60  # the frame is 38 mm wide
    assert [s.ground_truth_source for s in res.sweeps] == ["sidecar .gt.npz"] * 2
    md = (out / "tilt_study.md").read_text()
    assert "not lambda_c" in md


def test_cli_checks_out_and_duplicates_before_computing(
    sample_sweeps: list[Path], tmp_path: Path, capsys, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    def never(*a, **k):  # type: ignore[no-untyped-def]
        raise AssertionError("the study ran")

    import importlib

    monkeypatch.setattr(importlib.import_module("bone_eval.tilt_study"), "tilt_study", never)
    taken = tmp_path / "report.txt"
    taken.write_text("x")
    for out in (taken, taken / "sub"):
        code = main(["tilt-study", str(sample_sweeps[0]), "--quiet", "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2 and "exists and is not a folder" in err and len(err.splitlines()) == 1
    again = tmp_path / ".." / tmp_path.name / "x.igs.mha"
    shutil.copy(sample_sweeps[0], tmp_path / "x.igs.mha")
    code = main(["tilt-study", str(tmp_path / "x.igs.mha"), str(again), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "given twice" in err and len(err.splitlines()) == 1
