"""Bone registration: ICP recovers a known rigid transform; outputs Slicer loads; metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import trimesh

from tests.compound import phantoms as ph
from usacq.compound import compound
from usacq.io.sequence import SequenceHeader, TrackedFrame, TrackedSequence
from usacq.registration import (
    MeshModel,
    bone_points_from_sweep,
    bone_points_from_volume,
    random_rigid,
    read_transform,
    register,
    surface_distance,
    target_registration_error,
    write_points,
    write_transform,
)


def _bone() -> trimesh.Trimesh:
    """An irregular bone-like solid (no continuous symmetry), model frame, m."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.01)
    m.apply_scale((2.2, 1.0, 0.7))
    bump = trimesh.creation.icosphere(subdivisions=3, radius=0.004)
    bump.apply_translation((0.012, 0.004, 0.005))
    return trimesh.util.concatenate([m, bump])


def _partial_points(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    pts, face = trimesh.sample.sample_surface(mesh, 6000, seed=1)
    up = mesh.face_normals[face][:, 2] > 0.3  # what a probe from above sees
    return np.asarray(pts[up]) + rng.normal(scale=1e-4, size=(int(up.sum()), 3))


def test_icp_recovers_a_known_transform_from_a_bad_start() -> None:
    rng = np.random.default_rng(7)
    bone = _bone()
    pts_model = _partial_points(bone, rng)
    truth = random_rigid(rng, 15.0, 8e-3, pts_model.mean(axis=0))
    pts = pts_model @ truth[:3, :3].T + truth[:3, 3]
    # 10 % outliers: speckle mistaken for bone, up to 6 mm off the surface.
    k = pts.shape[0] // 10
    pts[:k] += rng.normal(scale=3e-3, size=(k, 3))
    reg = register(pts, bone)  # starts from the identity: 15 deg and 8 mm off
    lm = np.asarray(trimesh.sample.sample_surface(bone, 20, seed=2)[0])
    start = target_registration_error(np.eye(4), truth, lm)
    tre = target_registration_error(reg.model2reference, truth, lm)
    assert start.mean() > 5e-3
    assert tre.max() < 3e-4
    assert 0.8 < reg.inlier_ratio < 0.95
    assert reg.fitness < 2.5e-4
    assert reg.observable_dof() == 6
    assert reg.seconds < 5.0


def test_several_starts_beat_a_single_one() -> None:
    rng = np.random.default_rng(11)
    bone = _bone()
    pts_model = _partial_points(bone, rng)
    truth = random_rigid(rng, 35.0, 3e-3, pts_model.mean(axis=0))
    pts = pts_model @ truth[:3, :3].T + truth[:3, 3]
    lm = np.asarray(trimesh.sample.sample_surface(bone, 20, seed=2)[0])
    model = MeshModel(bone)
    multi = register(pts, model, start_angles_deg=(15.0, 30.0))
    assert target_registration_error(multi.model2reference, truth, lm).max() < 3e-4
    assert multi.starts == 13


def test_cylinder_leaves_two_motions_free() -> None:
    """A straight bone (cylinder) cannot fix sliding along it nor rolling about it."""
    cyl = trimesh.creation.cylinder(radius=0.0075, height=0.25, sections=128)
    pts, face = trimesh.sample.sample_surface(cyl, 5000, seed=0)
    side = (np.abs(cyl.face_normals[face][:, 2]) < 0.1) & (np.abs(pts[:, 2]) < 0.03)
    top = pts[side & (pts[:, 1] > 0.003)]
    reg = register(top, cyl, start_angles_deg=())
    assert reg.observable_dof() == 4
    assert reg.fitness < 1e-4


def _shaft() -> trimesh.Trimesh:
    """A bone shaft: oval, widening 15 % over its 100 mm (axis along x, m)."""
    m = trimesh.creation.cylinder(radius=0.0075, height=0.1, sections=96)
    v = m.vertices.copy()
    v[:, :2] *= 1.0 + 1.5 * v[:, 2:3]
    v[:, 0] *= 1.6
    m = trimesh.Trimesh(v[:, [2, 0, 1]], m.faces)
    return trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 1.5e-3))


def test_incidence_bias_is_estimated_and_no_longer_drags_a_shaft() -> None:
    """Points seen too near the probe where the beam meets the bone obliquely.

    The error (``w tan(theta)`` along the beam, the beam's half width ``w``) is what a
    detector reading the echo's onset makes; on a shaft the motions the points hardly
    see (sliding along its gentle taper) absorb it and move the fit by millimetres from
    the very truth it started at. Given the beams, it is estimated (``beta`` = ``w``)
    and the fit stays; exact points give ``beta`` = 0.
    """
    rng = np.random.default_rng(3)
    bone = _shaft()
    pts, face = trimesh.sample.sample_surface(bone, 40000, seed=4)
    beam = np.array([0.0, 0.0, -1.0])  # the probe above, looking down
    cos = -(bone.face_normals[face] @ beam)
    seen = (cos > np.cos(np.radians(45.0))) & (np.abs(pts[:, 0]) < 0.025)
    pts, cos = np.asarray(pts[seen]), cos[seen]
    w = 0.8e-3
    noise = rng.normal(scale=3e-5, size=pts.shape)
    biased = pts + (w * np.sqrt(1.0 - cos**2) / cos)[:, None] * -beam + noise
    beams = np.broadcast_to(beam, pts.shape)
    lm = pts[rng.choice(pts.shape[0], 16, replace=False)]

    def tre(points: np.ndarray, b: np.ndarray | None) -> tuple[float, float]:
        reg = register(points, bone, beams=b, start_angles_deg=(), prior=1e-4)
        return (
            float(target_registration_error(reg.model2reference, np.eye(4), lm).mean()),
            reg.incidence_bias,
        )

    plain, beta_plain = tre(biased, None)
    fixed, beta = tre(biased, beams)
    exact, beta_exact = tre(pts + noise, beams)
    assert np.isnan(beta_plain)
    assert plain > 2e-3  # dragged by the bias
    assert fixed < 2e-4 and abs(beta - w) < 0.1 * w
    assert exact < 1e-4 and beta_exact < 2e-5
    # beta is bounded by a beam's half width (a fit that wants more explains outliers)
    capped = register(biased, bone, beams=beams, start_angles_deg=(), max_incidence_bias=3e-4)
    assert capped.incidence_bias == pytest.approx(3e-4)
    with pytest.raises(ValueError, match="max_incidence_bias"):
        register(biased, bone, beams=beams, max_incidence_bias=-1.0)


def test_beams_must_be_one_direction_per_point() -> None:
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.01
    with pytest.raises(ValueError, match="one direction per point"):
        register(pts, _bone(), beams=np.zeros((49, 3)))
    with pytest.raises(ValueError, match="non-zero"):
        register(pts, _bone(), beams=np.zeros((50, 3)))


def test_transform_file_round_trip_and_slicer_convention(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = random_rigid(rng, 20.0, 0.01, np.array([0.4, 0.0, 0.1]))
    for name in ("reg.h5", "reg.tfm", "reg.txt"):
        p = write_transform(tmp_path / name, t)
        np.testing.assert_allclose(read_transform(p), t, atol=1e-9)
        # ITK resampling convention, LPS mm: the file maps a reference point to the model.
        tf = sitk.ReadTransform(str(p))
        x_model = np.array([0.41, -0.02, 0.13])
        x_ref = t[:3, :3] @ x_model + t[:3, 3]
        lps = lambda v: np.array([-v[0], -v[1], v[2]]) * 1000.0  # noqa: E731
        np.testing.assert_allclose(tf.TransformPoint(tuple(lps(x_ref))), lps(x_model), atol=1e-6)
        with pytest.raises(FileExistsError):
            write_transform(p, t)
    csv = write_points(tmp_path / "p.csv", np.array([[0.001, 0.002, 0.003]]))
    assert csv.read_text().splitlines()[1] == "1.0000,2.0000,3.0000"
    fcsv = write_points(tmp_path / "p.fcsv", np.array([[0.001, 0.002, 0.003]]))
    assert "CoordinateSystem = RAS" in fcsv.read_text()


def test_reading_what_is_no_transform_file_says_so_in_one_line(tmp_path: Path) -> None:
    import h5py

    with h5py.File(tmp_path / "log.h5", "w") as f:  # an HDF5 file, but no ITK transform
        f["forces"] = np.zeros((3, 6))
    (tmp_path / "empty.h5").write_bytes(b"")
    (tmp_path / "junk.tfm").write_text("hello\n")
    cases = [
        ("missing.h5", FileNotFoundError, "missing.h5: no such file"),
        ("log.h5", ValueError, "without ITK's TransformGroup"),
        ("empty.h5", ValueError, "not a readable HDF5 file"),
        ("junk.tfm", ValueError, "not an ITK transform file"),
    ]
    for name, kind, message in cases:
        with pytest.raises(kind, match=message) as exc:
            read_transform(tmp_path / name)
        assert len(str(exc.value).splitlines()) == 1 and len(str(exc.value)) < 300
    # A rigid (Euler) transform file reads as its matrix, as an affine one does.
    e = sitk.Euler3DTransform((1.0, 2.0, 3.0), 0.1, 0.2, 0.3, (4.0, 5.0, 6.0))
    sitk.WriteTransform(e, str(tmp_path / "e.h5"))
    a = sitk.AffineTransform(3)
    a.SetMatrix(e.GetMatrix())
    a.SetTranslation(e.GetTranslation())
    a.SetCenter(e.GetCenter())
    sitk.WriteTransform(a, str(tmp_path / "a.h5"))
    np.testing.assert_allclose(
        read_transform(tmp_path / "e.h5"), read_transform(tmp_path / "a.h5"), atol=1e-12
    )


class _FixedRows:
    """A detector that finds the bone at a known row in every column."""

    name = "fixed"

    def __init__(self, row: float) -> None:
        self.row = row

    def detect(self, image, spacing):  # type: ignore[no-untyped-def]
        out = np.full(image.shape[1], self.row)
        out[:5] = np.nan
        return out


def test_bone_points_are_mapped_through_each_frame_pose() -> None:
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=6)
    frames = list(seq.frames)
    bad = TrackedFrame(
        frames[2].image,
        frames[2].timestamp,
        2,
        transforms=frames[2].transforms,
        transform_status={"ProbeToReference": "INVALID"},
    )
    frames[2] = bad
    seq = TrackedSequence(seq.header, seq.images, tuple(frames))
    bp = bone_points_from_sweep(seq, _FixedRows(20.0), column_step=1)
    assert bp.used == 5 and bp.skipped == {"ProbeToReference INVALID": 1}
    assert bp.points.shape == (5 * (64 - 5), 3)
    m = ph.image2reference(ph.probe_poses(6)[0])
    want = (m @ np.array([7 * 1e-4, 20 * 1e-4, 0.0, 1.0]))[:3]
    np.testing.assert_allclose(bp.points[2], want, atol=1e-12)
    # Each point carries its frame's beam (the image's depth axis, unit length).
    assert bp.beams is not None and bp.beams.shape == bp.points.shape
    np.testing.assert_allclose(bp.beams[2], m[:3, 1] / np.linalg.norm(m[:3, 1]), atol=1e-12)


def test_bone_surface_from_a_compounded_plane() -> None:
    c = ph.sweep_centre()
    n = np.array([0.0, 0.0, 1.0])

    def layer(p):  # type: ignore[no-untyped-def]
        d = (p - c) @ n
        return np.where(np.abs(d) < 1.5e-4, 250.0, 30.0)

    vol = compound(ph.sweep(layer), spacing=3e-4)
    beam = ph.image2reference(ph.probe_poses(1)[0])[:3, 1]
    bp = bone_points_from_volume(vol, beam, threshold=150.0)
    assert bp.points.shape[0] > 50
    plane = trimesh.creation.box(extents=(1.0, 1.0, 1e-6))
    plane.apply_translation(c)
    assert surface_distance(bp.points, plane)["mean"] < 3e-4
    assert isinstance(SequenceHeader(), SequenceHeader)
