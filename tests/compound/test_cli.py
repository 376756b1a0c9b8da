"""usacq compound / usacq register: outputs, reports, one-line errors with exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.compound import phantoms as ph
from usacq.cli import main
from usacq.compound import read_volume
from usacq.io.sequence import TrackedFrame, write_sequence


@pytest.fixture()
def sweep_file(tmp_path: Path) -> Path:
    c = ph.sweep_centre()
    seq = ph.sweep(ph.sphere(c, 1e-3), n=12)
    frames = list(seq.frames)
    frames[5] = TrackedFrame(
        frames[5].image,
        frames[5].timestamp,
        5,
        transforms=frames[5].transforms,
        transform_status={"ProbeToReference": "INVALID"},
    )
    return write_sequence(tmp_path / "s.igs.mha", frames, seq.header)


def test_compound_writes_volume_and_alpha(sweep_file: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "v.nrrd"
    rc = main(
        [
            "compound",
            str(sweep_file),
            "-o",
            str(out),
            "--spacing",
            "0.25",
            "--json",
            "--no-progress",
            "--method",
            "linear",
            "--fill-holes",
        ]
    )
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["used"] == 11 and d["skipped"] == {"ProbeToReference INVALID": 1}
    vals, grid = read_volume(out)
    assert abs(grid.spacing - 2.5e-4) < 1e-12 and vals.shape == tuple(d["shape"])
    alpha, _ = read_volume(tmp_path / "v.alpha.nrrd")
    assert set(np.unique(alpha)) <= {0, 128, 255}
    # Never overwritten silently.
    assert main(["compound", str(sweep_file), "-o", str(out), "--no-progress"]) == 2
    assert "exists" in capsys.readouterr().err
    assert (
        main(
            [
                "compound",
                str(sweep_file),
                "-o",
                str(out),
                "--no-progress",
                "--overwrite",
                "--engine",
                "torch",
                "--device",
                "cpu",
            ]
        )
        == 0
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["missing.igs.mha", "-o", "v.nrrd"], "no such file"),
        (["{sweep}", "-o", "v.xyz"], "unknown volume format"),
        (["{sweep}", "-o", "v.nrrd", "--reference-frame", "Tracker"], "no chain"),
    ],
)
def test_compound_bad_input(
    argv, message, sweep_file: Path, tmp_path: Path, capsys, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("{sweep}", str(sweep_file)) for a in argv]
    assert main(["compound", *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--spacing", "0"], "> 0 mm"),
        (["--spacing", "1000"], "from 0.01 to 10 mm"),
        (["--spacing", "1e9"], "from 0.01 to 10 mm"),
        (["--spacing", "0.001"], "from 0.01 to 10 mm"),
        (["--threads", "-2"], "at least 1 thread"),
        (["--threads", "0"], "at least 1 thread"),
    ],
)
def test_compound_bad_option_exits_2(option, message, sweep_file: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(["compound", str(sweep_file), "-o", "v.nrrd", *option])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--extent", *["1e6"] * 6], "does not overlap the sweep's"),
        (["--image-to-probe", *["0"] * 16], "--image-to-probe: the bottom row"),
        (["--image-to-probe", *"0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 1".split()], "singular"),
    ],
)
def test_compound_useless_volume_is_refused(  # type: ignore[no-untyped-def]
    option, message, sweep_file: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "v.nrrd"
    assert main(["compound", str(sweep_file), "-o", str(out), "--no-progress", *option]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() and not (tmp_path / "v.alpha.nrrd").exists()


def _flat_bone(tmp_path: Path, mesh_scale: float = 1.0) -> tuple[Path, Path]:
    """A sweep over a flat bone 2 mm below the top of every frame, found exactly by the
    stub detector ``flat-test``, and the bone's mesh (a box, mm times ``mesh_scale``)."""
    from bone_eval.detectors import register_detector

    class Flat:
        name = "flat-test"

        def detect(self, image, spacing):  # type: ignore[no-untyped-def]
            return np.full(image.shape[1], 20.0)

    register_detector("flat-test", Flat)
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=10, step=3e-4)
    path = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    box = trimesh.creation.box(extents=(40.0, 40.0, 10.0))  # mm
    m = ph.image2reference(ph.probe_poses(1)[0])
    top = (m @ np.array([0.0032, 0.002, 0.0, 1.0]))[:3] * 1000.0
    box.apply_translation(top - np.array([0.0, 0.0, 5.0]))
    box.apply_scale(mesh_scale)
    mesh = tmp_path / "bone.stl"
    box.export(mesh)
    return path, mesh


def test_register_cli(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    path, mesh = _flat_bone(tmp_path)
    rc = main(
        [
            "register",
            str(path),
            "--mesh",
            str(mesh),
            "-o",
            str(tmp_path / "r.h5"),
            "--detector",
            "flat-test",
            "--points",
            str(tmp_path / "p.csv"),
            "--json",
        ]
    )
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["inlier_ratio"] > 0.95 and d["fitness_mm"] < 0.05
    # A flat top seen head-on: no incidence bias to find.
    assert d["incidence_bias_mm"] is not None and abs(d["incidence_bias_mm"]) < 0.01
    assert (tmp_path / "r.h5").exists() and (tmp_path / "p.csv").exists()
    rc = main(
        ["register", str(path), "--mesh", str(mesh), "-o", str(tmp_path / "r2.h5")]
        + ["--detector", "flat-test", "--exact-points", "--json"]
    )
    assert rc == 0 and json.loads(capsys.readouterr().out)["incidence_bias_mm"] is None
    assert main(["register", str(path), "--mesh", "none.stl", "-o", "r.h5"]) == 2


@pytest.mark.parametrize("link", ["same", "symlink", "hardlink", "dotted", "alpha"])
def test_compound_never_replaces_its_input(
    link: str, sweep_file: Path, tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    size = sweep_file.stat().st_size
    out = {
        "same": sweep_file,
        "symlink": tmp_path / "l.igs.mha",
        "hardlink": tmp_path / "h.igs.mha",
        "dotted": tmp_path / "." / ".." / tmp_path.name / sweep_file.name,
        "alpha": tmp_path / "s.mha",
    }[link]
    src = sweep_file
    if link == "symlink":
        out.symlink_to(sweep_file.name)
    elif link == "hardlink":
        out.hardlink_to(sweep_file)
    elif link == "alpha":
        src = sweep_file.rename(tmp_path / "s.alpha.mha")
    argv = ["compound", str(src), "-o", str(out), "--overwrite", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "is the input sweep" in err and len(err.splitlines()) == 1
    assert src.stat().st_size == size


@pytest.mark.parametrize("which", ["-o", "--points"])
def test_register_never_replaces_its_inputs(which: str, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=4)
    sweep = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    mesh = tmp_path / "bone.stl"
    trimesh.creation.box(extents=(40.0, 40.0, 10.0)).export(mesh)
    sizes = {p: p.stat().st_size for p in (sweep, mesh)}
    for target in (sweep, mesh):
        outs = {"-o": str(tmp_path / "r.h5"), "--points": str(tmp_path / "p.csv")}
        if which == "-o":
            link = tmp_path / "r.txt"
            link.unlink(missing_ok=True)
            link.symlink_to(target)
            outs["-o"] = str(link)
        else:
            outs["--points"] = str(target)
        argv = ["register", str(sweep), "--mesh", str(mesh), "--overwrite"]
        argv += ["-o", outs["-o"], "--points", outs["--points"]]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "is the input" in err and len(err.splitlines()) == 1
    assert {p: p.stat().st_size for p in (sweep, mesh)} == sizes
    assert (
        main(["register", str(sweep), "--mesh", str(mesh), "-o", "r.txt", "--points", "r.txt"]) == 2
    )
    assert "both -o and --points" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("device", "message"),
    [
        ("cuda:7", "CUDA is not available"),
        ("cuda", "CUDA is not available"),
        ("banana", "not a torch device"),
        ("meta", "runs on cpu or cuda"),
    ],
)
def test_compound_bad_device_is_one_line(  # type: ignore[no-untyped-def]
    device, message, sweep_file: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "v.nrrd"
    argv = ["compound", str(sweep_file), "-o", str(out), "--no-progress"]
    assert main([*argv, "--engine", "torch", "--device", device]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"usacq compound: --device {device!r}: ")
    assert message in err and len(err.splitlines()) == 1 and not out.exists()


def test_compound_errors_name_the_users_paths_once(  # type: ignore[no-untyped-def]
    sweep_file: Path, tmp_path: Path, capsys
) -> None:
    def err_of(*argv: str) -> str:
        assert main(["compound", *argv, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        return err

    missing = tmp_path / "no" / "such" / "t.nrrd"
    err = err_of(str(sweep_file), "-o", str(missing))
    assert str(missing) in err and "no such folder" in err and ".tmp" not in err
    assert err_of(str(tmp_path), "-o", "v.nrrd").endswith(": is a directory, not a file")
    bad = tmp_path / "x.igs.mha"
    bad.write_text("hello\n")
    err = err_of(str(bad), "-o", str(tmp_path / "v.nrrd"))
    assert err.count(str(bad)) == 1 and err.startswith(f"usacq compound: {bad}: ")
    err = err_of(str(sweep_file), "-o", str(tmp_path / "v.nrrd"), "--extent", *["1"] * 6)
    assert "compound: compound:" not in err and err.count(str(sweep_file)) == 1


def test_register_checks_its_paths_before_working(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=4)
    sweep = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    mesh = tmp_path / "bone.stl"
    trimesh.creation.box(extents=(40.0, 40.0, 10.0)).export(mesh)
    for argv, message in [
        ([str(tmp_path), "--mesh", str(mesh), "-o", "r.h5"], "is a directory"),
        ([str(sweep), "--mesh", str(tmp_path), "-o", "r.h5"], "is a directory"),
        ([str(sweep), "--mesh", str(mesh), "-o", str(tmp_path / "no" / "r.h5")], "no such folder"),
    ]:
        assert main(["register", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1


def test_write_errors_name_the_output_not_the_temporary_file(tmp_path: Path) -> None:
    from usacq.compound.files import write_atomically

    out = tmp_path / "v.nrrd"

    def fail(tmp: Path) -> None:
        tmp.write_text("partial")
        raise RuntimeError(f"cannot write {tmp}: disk full")

    with pytest.raises(OSError, match="v.nrrd: cannot write") as exc:
        write_atomically(out, fail)
    assert ".tmp" not in str(exc.value) and list(tmp_path.iterdir()) == []


def test_register_bad_initial_is_one_line_without_hdf5_diagnostics(  # type: ignore[no-untyped-def]
    tmp_path: Path, capfd
) -> None:
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=4)
    sweep = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    mesh = tmp_path / "bone.stl"
    trimesh.creation.box(extents=(40.0, 40.0, 10.0)).export(mesh)
    (tmp_path / "log.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # a broken HDF5
    out = tmp_path / "r.h5"
    for initial, message in [("nonexist.h5", "no such file"), ("log.h5", "not an ITK")]:
        argv = ["register", str(sweep), "--mesh", str(mesh), "-o", str(out)]
        assert main([*argv, "--initial", str(tmp_path / initial)]) == 2
        err = capfd.readouterr().err.strip()  # C-level stderr too: HDF5 prints there
        assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("scale", "units", "hint"),
    [(1e-3, "mm", "--mesh-units m"), (1.0, "m", "--mesh-units mm")],
)
def test_register_failure_writes_nothing_and_hints_at_units(  # type: ignore[no-untyped-def]
    scale, units, hint, tmp_path: Path, capsys
) -> None:
    path, mesh = _flat_bone(tmp_path, mesh_scale=scale)
    out = tmp_path / "r.h5"
    argv = ["register", str(path), "--mesh", str(mesh), "-o", str(out), "--mesh-units", units]
    assert main([*argv, "--detector", "flat-test", "--points", str(tmp_path / "p.csv")]) == 1
    err = capsys.readouterr().err.strip()
    assert "registration failed" in err and hint in err and len(err.splitlines()) == 1
    assert not out.exists() and not (tmp_path / "p.csv").exists()
