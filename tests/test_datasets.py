"""Dataset registry and generators (usacq.datasets): cards, files, manifests, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from usacq import datasets
from usacq.io import read_sequence


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text(encoding="utf-8"))


def _check_manifest(folder: Path, name: str | None = None) -> dict:
    m = _manifest(folder)
    assert m["manifest_version"] == datasets.MANIFEST_VERSION
    assert m["name"] == (name or folder.name)
    assert m["software"]["usacq"]
    listed = {e["path"] for e in m["files"]}
    on_disk = {
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.name != "manifest.json"
    }
    assert listed == on_disk
    for e in m["files"]:
        data = (folder / e["path"]).read_bytes()
        assert len(data) == e["bytes"]
        assert hashlib.sha256(data).hexdigest() == e["sha256"]
    assert datasets.verify_manifest(folder) == []
    return m


def _shas(folder: Path) -> dict[str, str]:
    return {e["path"]: e["sha256"] for e in _manifest(folder)["files"]}


# --------------------------------------------------------------------------- registry


def test_registry_lists_every_dataset_with_a_card() -> None:
    infos = datasets.list_datasets()
    names = [d.name for d in infos]
    assert len(names) == len(set(names))
    for expected in (
        "tilt_study_forearm_linear",
        "tilt_study_forearm_convex",
        "tilt_study_upper_arm",
        "tilt_study_leg",
        "tilt_study_forearm_radius",
        "tilt_study_forearm_radius_transverse",
        "bone_training",
        "bone_heldout",
    ):
        assert expected in names
    for d in infos:
        assert d.card == f"datasets/{d.name}/README.md"
        assert d.card_path.is_file(), d.card_path
        text = d.card_path.read_text(encoding="utf-8")
        assert f"usacq datasets make {d.name}" in text
        assert "CC0" in text
        assert d.summary and d.size and d.time
        assert isinstance(d.seed, int)
        # every quick override is a parameter of the data set
        assert set(d.quick) <= set(d.parameters)
        json.dumps(dict(d.parameters))  # JSON-friendly
    # card folders hold the card only (data is generated, not committed)
    for d in infos:
        assert [p.name for p in d.card_path.parent.iterdir()] == ["README.md"]


def test_paper_protocol_parameters() -> None:
    p = datasets.get_dataset("tilt_study_forearm_linear").parameters
    assert p["region"] == "forearm" and p["probe"] == "linear"
    assert p["tilts_deg"] == [0.0, 5.0, 10.0, 15.0, 20.0]
    assert p["frames"] == 195 and p["sweep_length_m"] == 0.05 and p["force_n"] == 5.0
    assert p["tilt_axis"] == "x" and p["protocol"] == "precise"
    assert datasets.get_dataset("tilt_study_forearm_convex").parameters["probe"] == "convex"


def test_registration_study_views_share_their_middle() -> None:
    """The two views of the registration study differ by the view and tilt axis only, so
    both sweeps run through the same bone-facing middle point."""
    a = dict(datasets.get_dataset("tilt_study_forearm_radius").parameters)
    b = dict(datasets.get_dataset("tilt_study_forearm_radius_transverse").parameters)
    assert a["region"] == b["region"] == "forearm_radius" and a["bone"] == "radius"
    assert (a["tilt_axis"], b["tilt_axis"], b["view"]) == ("x", "y", "transverse")
    for k in ("view", "tilt_axis"):
        a.pop(k), b.pop(k)
    assert a == b


def test_unknown_name_lists_the_names(tmp_path: Path) -> None:
    with pytest.raises(ValueError) as err:
        datasets.make("no_such_set", tmp_path)
    for d in datasets.list_datasets():
        assert d.name in str(err.value)
    with pytest.raises(ValueError, match="unknown data set"):
        datasets.get_dataset("tilt_study")
    assert not any(tmp_path.iterdir())


def test_unknown_parameter_and_foreign_folder(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown parameter"):
        datasets.make("bone_training", tmp_path, quick=True, progress=False, colour="red")
    (tmp_path / "bone_training").mkdir()
    (tmp_path / "bone_training" / "README.md").write_text("not generated")
    with pytest.raises(FileExistsError, match="manifest.json"):
        datasets.make("bone_training", tmp_path, quick=True, progress=False)
    assert (tmp_path / "bone_training" / "README.md").read_text() == "not generated"


def test_tilt_axis_must_be_the_sweep_axis(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="loses contact"):
        datasets.make(
            "tilt_study_forearm_linear",
            tmp_path,
            quick=True,
            progress=False,
            tilt_axis="y",
            view="longitudinal",
        )
    assert not any(tmp_path.iterdir())  # nothing left behind


def test_cli_list_and_make(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from usacq.cli import main

    assert main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    for d in datasets.list_datasets():
        assert d.name in out
    assert main(["datasets", "list", "--json"]) == 0  # documented, once rejected
    listed = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in listed] == [d.name for d in datasets.list_datasets()]
    assert main(["datasets", "make", "nope", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "tilt_study_forearm_linear" in capsys.readouterr().err


# --------------------------------------------------------------------------- frames


def test_bone_training_quick(tmp_path: Path) -> None:
    a = datasets.make("bone_training", tmp_path / "a", quick=True, progress=False)
    assert a == tmp_path / "a" / "bone_training"
    m = _check_manifest(a)
    assert m["quick"] is True and m["seed"] == datasets.get_dataset("bone_training").seed
    images, masks, meta = datasets.load_training_set(a / "frames.npz")
    n = m["parameters"]["n_frames"]
    h, w = m["parameters"]["size"]
    assert images.shape == (n, h, w) and images.dtype == np.uint8
    assert masks.shape == images.shape and masks.dtype == np.bool_
    with np.load(a / "frames.npz", allow_pickle=False) as d:
        full = d["full_masks"]
    assert full.shape == images.shape and full.dtype == np.bool_
    assert meta.dtype == datasets.META_DTYPE and len(meta) == n
    assert set(meta["scene"]) <= set(m["parameters"]["scenes"])
    assert set(meta["probe"]) <= {"linear"}
    assert np.all((meta["tilt_deg"] >= 0) & (meta["tilt_deg"] <= 20))
    assert np.all((meta["gain_db"] >= -6) & (meta["gain_db"] <= 6))
    assert images.std() > 5  # speckle, not blank frames
    # the visible bone lies on the bone: the visible band is (up to a few pixels where the
    # two bands are interpolated differently at a visibility edge) inside the full band
    assert np.count_nonzero(masks & ~full) <= 0.01 * np.count_nonzero(masks)
    # deterministic under the seed, another seed differs
    b = datasets.make("bone_training", tmp_path / "b", quick=True, progress=False)
    assert _shas(a) == _shas(b)
    c = datasets.make("bone_training", tmp_path / "c", seed=99, quick=True, progress=False)
    assert _shas(a) != _shas(c)


def test_heldout_differs_and_make_training_set(tmp_path: Path) -> None:
    (tmp_path / "held").mkdir()
    (tmp_path / "held" / "notes.txt").write_text("the caller's own file")
    npz = datasets.make_training_set(
        tmp_path / "held",
        n_frames=2,
        seed=3,
        name="bone_heldout",
        frames_per_config=2,
        scenes=["lower_back"],
        size=[128, 96],
        progress=False,
    )
    assert npz == tmp_path / "held" / "frames.npz"
    images, masks, meta = datasets.load_training_set(npz)
    assert images.shape == masks.shape == (2, 128, 96)
    assert set(meta["probe"]) == {"convex"}
    assert np.all(np.abs(meta["gain_db"]) >= 6)
    assert np.all(meta["speckle_seed"] >= 1_000_000)
    train = datasets.get_dataset("bone_training").parameters
    held = datasets.get_dataset("bone_heldout").parameters
    assert held["probes"] != train["probes"]
    assert held["speckle_seeds"][0] >= train["speckle_seeds"][1]
    m = _manifest(tmp_path / "held")
    assert m["name"] == "bone_heldout" and m["seed"] == 3
    assert [e["path"] for e in m["files"]] == ["frames.npz"]  # not the caller's files
    assert datasets.verify_manifest(tmp_path / "held") == []
    assert (tmp_path / "held" / "notes.txt").is_file()


# --------------------------------------------------------------------------- tilt study


def test_tilt_study_quick(tmp_path: Path) -> None:
    name = "tilt_study_forearm_linear"
    a = datasets.make(name, tmp_path / "a", quick=True, progress=False)
    m = _check_manifest(a)
    quick = datasets.get_dataset(name).quick
    assert [s["tilt_deg"] for s in m["details"]["sweeps"]] == quick["tilts_deg"]
    names = sorted(e["path"] for e in m["files"])
    for t in quick["tilts_deg"]:
        stem = f"forearm_tilt{int(t):02d}"
        assert {f"{stem}.igs.mha", f"{stem}.gt.npz", f"{stem}.alignment.h5"} <= set(names)
    for sweep in m["details"]["sweeps"]:
        seq = read_sequence(a / sweep["files"]["sequence"])
        assert len(seq) == quick["frames"] == sweep["frames"]
        assert seq.images.shape[1:] == (256, 512)
        with np.load(a / sweep["files"]["ground_truth"]) as gt:
            shape = tuple(gt["shape"])
            mask = np.unpackbits(gt["bone_mask"], axis=-1)[..., : shape[2]].astype(bool)
            assert shape == seq.images.shape
            assert mask.shape == seq.images.shape
            np.testing.assert_allclose(gt["timestamp"], seq.timestamps)
            # the sweep passes over the bone: bone visible in the middle frames at 0 deg
            if sweep["tilt_deg"] == 0:
                i0, i1 = sweep["evaluate"]
                assert np.all(gt["g_left"][i0:i1] >= 0)
        # the probe is tilted by the requested angle (within the alignment error)
        got = sweep["true_offsets_at_start_deg"]["total"]
        assert abs(got - sweep["tilt_deg"]) < 4.0
        # the frames cover (n - 1) frame periods at the sweep speed
        expected = m["parameters"]["sweep_length_m"]
        assert abs(sweep["span_m"] - expected) < 0.2 * expected
    # deterministic: one tilt again, in a fresh run, gives the same files
    b = datasets.make(name, tmp_path / "b", quick=True, progress=False, tilts_deg=[10.0])
    sha_a, sha_b = _shas(a), _shas(b)
    assert sha_b and all(sha_a[k] == v for k, v in sha_b.items())


# --------------------------------------------------------------------------- replacing


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_regenerating_keeps_what_the_manifest_does_not_list(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from usacq.cli import main

    dest = datasets.make("bone_heldout", tmp_path, quick=True, progress=False)
    first = _tree(dest)
    assert datasets.make("bone_heldout", tmp_path, quick=True, progress=False) == dest
    assert _tree(dest) == first  # an earlier generation alone is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bone_heldout"]  # nothing left over
    (dest / "frames.bone.csv").write_text("frame,column,row\n")
    (dest / "notes.txt").write_text("notes\n")
    (dest / "mine").mkdir()
    with pytest.raises(FileExistsError, match=r"frames\.bone\.csv, mine/, notes\.txt"):
        datasets.make("bone_heldout", tmp_path, quick=True, progress=False)
    argv = ["datasets", "make", "bone_heldout", "--quick", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("usacq datasets make: ") and err.count("\n") == 1
    assert "notes.txt" in err
    assert (dest / "notes.txt").read_text() == "notes\n"
    assert (dest / "frames.bone.csv").read_text() == "frame,column,row\n"
    assert (dest / "mine").is_dir()
    assert {k: v for k, v in _tree(dest).items() if k in first} == first


@pytest.mark.parametrize(
    "manifest",
    [
        '{"some": "other tool"}',
        '{"manifest_version": 1, "name": "bone_training", "files": []}',
        "{not json",
    ],
)
def test_a_manifest_not_ours_is_refused(tmp_path: Path, manifest: str) -> None:
    dest = tmp_path / "bone_heldout"
    dest.mkdir()
    (dest / "manifest.json").write_text(manifest)
    (dest / "recording.igs.mha").write_text("precious")
    with pytest.raises(FileExistsError, match="manifest.json is not one of ours"):
        datasets.make("bone_heldout", tmp_path, quick=True, progress=False)
    assert _tree(dest) == {"manifest.json": manifest.encode(), "recording.igs.mha": b"precious"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bone_heldout"]


def test_out_that_cannot_be_a_folder(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from usacq.cli import main

    (tmp_path / "a_file").write_text("x")
    with pytest.raises(ValueError, match="a_file is not a folder"):
        datasets.make("bone_heldout", tmp_path / "a_file" / "x", progress=False)
    outs = [str(tmp_path / "a_file" / "x")]
    if Path("/proc/self").is_dir():
        outs.append("/proc/x")  # exists as a folder, but nothing can be created in it
    for out in outs:
        assert main(["datasets", "make", "bone_heldout", "--out", out, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"usacq datasets make: output folder {out}: ")
        assert err.count("\n") == 1
    assert (tmp_path / "a_file").read_text() == "x"
