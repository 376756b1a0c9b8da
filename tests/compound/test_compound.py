"""Compounding: known phantoms, both engines, file geometry, bad frames, PLUS files."""

from __future__ import annotations

import zlib
from pathlib import Path

import nrrd
import numpy as np
import pytest
import SimpleITK as sitk

from tests.compound import phantoms as ph
from usacq.compound import (
    ALPHA_FILLED,
    ChainError,
    ClipRect,
    Fan,
    HoleFilling,
    VolumeGrid,
    compound,
    fan_from_images,
    read_volume,
    resolve_chain,
    write_volume,
)
from usacq.io.sequence import TrackedFrame, TrackedSequence, write_sequence

DATA = Path(__file__).resolve().parents[1] / "io" / "data"
S = 3e-4


def _centroid(vol, mask):  # type: ignore[no-untyped-def]
    ijk = np.argwhere(mask).astype(np.float64)
    w = vol.values[mask].astype(np.float64)
    return vol.grid.to_reference((ijk * w[:, None]).sum(axis=0) / w.sum())


def test_sphere_centre_within_half_voxel() -> None:
    c = ph.sweep_centre()
    seq = ph.sweep(ph.sphere(c, 1.2e-3))
    vol = compound(seq, spacing=S)
    inside = (vol.values > 135) & (vol.alpha > 0)
    centre = vol.grid.to_reference(np.argwhere(inside).mean(axis=0))
    assert np.linalg.norm(centre - c) < 0.5 * S
    # Radius from the volume of the bright voxels.
    r = (inside.sum() * S**3 * 3 / (4 * np.pi)) ** (1 / 3)
    assert abs(r - 1.2e-3) < 0.5 * S


@pytest.mark.parametrize("method", ["pnn", "linear"])
def test_point_grid_within_half_voxel(method: str) -> None:
    c = ph.sweep_centre()
    offsets = np.array([[-1, -1, -1], [1, 1, 0.5], [1, -1, 0], [-1, 1, 1]]) * 1e-3
    pts = c + offsets
    vol = compound(ph.sweep(ph.point_grid(pts)), spacing=S, method=method)
    for p in pts:
        ijk = np.round(vol.grid.to_index(p)).astype(int)
        sl = tuple(slice(max(k - 3, 0), k + 4) for k in ijk)
        sub = np.zeros(vol.values.shape, dtype=bool)
        sub[sl] = True
        found = _centroid(vol, sub & (vol.values > 0))
        assert np.linalg.norm(found - p) < 0.5 * S, (p, found)


def test_plane_surface_within_one_voxel() -> None:
    c = ph.sweep_centre()
    n = np.array([0.2, 0.1, 1.0])
    vol = compound(ph.sweep(ph.plane(c, n)), spacing=S, method="linear")
    known = vol.alpha > 0
    ijk = np.argwhere(known)
    pts = vol.grid.to_reference(ijk)
    signed = (pts - c) @ (n / np.linalg.norm(n))
    bright = vol.values[known] > 120
    wrong = bright != (signed < 0)
    assert wrong.any()  # the voxels that straddle the plane
    assert np.abs(signed[wrong]).max() < S
    # The surface (voxels on the wrong side) lies on the true plane on average.
    assert abs(np.mean(signed[wrong])) < 0.5 * S


@pytest.mark.parametrize("method", ["pnn", "linear"])
@pytest.mark.parametrize("mode", ["mean", "max", "latest"])
def test_numpy_and_torch_engines_agree(method: str, mode: str) -> None:
    pytest.importorskip("torch")
    c = ph.sweep_centre()
    rng = np.random.default_rng(3)

    def speckle(p):  # type: ignore[no-untyped-def]
        base = ph.sphere(c, 1.0e-3)(p)
        return base * rng.uniform(0.5, 1.0, size=base.shape)

    seq = ph.sweep(speckle, n=20)
    a = compound(seq, spacing=2e-4, method=method, compounding=mode, engine="numpy")
    b = compound(
        seq,
        spacing=2e-4,
        method=method,
        compounding=mode,
        engine="torch",
        device="cpu",
        batch_frames=3,
    )
    assert a.grid == b.grid
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_allclose(a.values, b.values, rtol=1e-5, atol=1e-4)
    assert a.report.covered > 1000


def test_linear_runs_equal_pixel_by_pixel_splatting() -> None:
    """The run-gathering trilinear MEAN kernel adds what the per-pixel one adds, masked
    pixels and a frame that leaves the grid included."""
    from usacq.compound import engine_numpy as en

    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, size=(48, 64), dtype=np.uint8)
    mask = rng.random((48, 64)) > 0.2
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    # the frame (15 x 15 voxels) centred in a 14 x 16 x 15 grid: a corner leaves it
    centre = np.array([7.0, 8.0, 7.5]) - rot[:, 0] * 0.23 * 32 - rot[:, 1] * 0.31 * 24
    p = np.column_stack([rot[:, 0] * 0.23, rot[:, 1] * 0.31, np.zeros(3), centre])
    rc = np.stack(np.mgrid[0:48, 0:64], -1).reshape(-1, 2)
    f = p[:, 3] + rc[:, :1] * p[:, 1] + rc[:, 1:] * p[:, 0]
    outside = np.any((f <= -1) | (f >= [14, 16, 15]), axis=1)
    assert 0.005 < outside.mean() < 0.7  # the frame leaves the grid
    for use, side_by_side in ((None, True), (mask, True), (None, False), (mask, False)):
        # the engine's own accumulators (value and weight side by side), or two arrays
        if side_by_side:
            a = list(en.new_accumulators((14, 16, 15), "linear", 0)[:2])
            assert en._interleaved(a[0], a[1]) is not None
        else:
            a = [np.zeros((14, 16, 15)) for _ in range(2)]
            assert en._interleaved(a[0], a[1]) is None
        b = [np.zeros((14, 16, 15)) for _ in range(2)]
        en.splat_frame(img, use, p, "linear", 0, 0, a[0], a[1], None)
        m = np.ones((1, 1), dtype=bool) if use is None else use
        en._linear(img, m, use is not None, p, 0, 0, b[0], b[1], np.zeros((1, 1, 1), np.int64))
        assert (b[1] > 0).sum() > 200
        np.testing.assert_array_equal(a[1] > 0, b[1] > 0)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-12, atol=1e-12)


def test_compounding_modes_differ_as_defined() -> None:
    c = ph.sweep_centre()
    rng = np.random.default_rng(0)
    seq = ph.sweep(lambda p: rng.uniform(0, 255, size=p.shape[:-1]), n=12)
    mean = compound(seq, spacing=S, compounding="mean")
    mx = compound(seq, spacing=S, compounding="max")
    last = compound(seq, spacing=S, compounding="latest")
    k = mean.alpha > 0
    assert np.all(mx.values[k] >= mean.values[k] - 1e-4)
    assert np.all(last.values[k] <= mx.values[k] + 1e-4)
    assert (mx.values[k] > mean.values[k] + 1).mean() > 0.5
    assert c.shape == (3,)


def test_volume_files_reload_with_geometry(tmp_path: Path) -> None:
    c = ph.sweep_centre()
    pts = c + np.array([[0.6e-3, -0.9e-3, 0.3e-3]])
    vol = compound(ph.sweep(ph.point_grid(pts)), spacing=S)
    p = pts[0]
    lps_mm = np.array([-p[0], -p[1], p[2]]) * 1000.0
    want = np.round(vol.grid.to_index(p)).astype(int)
    for name in ("v.nrrd", "v.mha"):
        path = write_volume(tmp_path / name, vol.values, vol.grid)
        img = sitk.ReadImage(str(path))
        assert np.allclose(img.GetSpacing(), [0.3, 0.3, 0.3])
        assert np.allclose(np.array(img.GetDirection()).reshape(3, 3), np.diag([-1, -1, 1]))
        idx = img.TransformPhysicalPointToIndex(tuple(lps_mm))
        assert tuple(idx) == tuple(want)
        arr = sitk.GetArrayFromImage(img)  # (z, y, x)
        assert arr[idx[2], idx[1], idx[0]] > 0
        back, grid = read_volume(path)
        assert grid.shape == vol.grid.shape
        np.testing.assert_allclose(grid.origin, vol.grid.origin, atol=1e-9)
        np.testing.assert_array_equal(back, vol.values)
        with pytest.raises(FileExistsError):
            write_volume(path, vol.values, vol.grid)
    header = nrrd.read_header(str(tmp_path / "v.nrrd"))
    assert header["space"] == "left-posterior-superior"


def test_a_detached_header_names_its_data_file_by_the_output_s_name(tmp_path: Path) -> None:
    """A .mhd output's data file kept the temporary header's name (.v.mhd.<pid>.tmp.zraw)."""
    vol = compound(ph.sweep(ph.point_grid(ph.sweep_centre()[None])), spacing=S)
    path = write_volume(tmp_path / "v.mhd", vol.values, vol.grid)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["v.mhd", "v.zraw"]
    assert "ElementDataFile = v.zraw" in path.read_text()
    back, _ = read_volume(path)
    np.testing.assert_array_equal(back, vol.values)


def _with_status(seq: TrackedSequence, bad: set[int], image_bad: set[int]) -> list[TrackedFrame]:
    out = []
    for i, f in enumerate(seq.frames):
        st = {"ProbeToReference": "INVALID"} if i in bad else {}
        out.append(
            TrackedFrame(
                f.image,
                f.timestamp,
                f.frame_number,
                transforms=f.transforms,
                transform_status=st,
                image_status="INVALID" if i in image_bad else "OK",
            )
        )
    return out


def test_invalid_frames_are_skipped_and_counted(tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    c = ph.sweep_centre()
    seq = ph.sweep(ph.sphere(c, 1e-3), n=20)
    frames = _with_status(seq, {3, 4, 11}, {15})
    path = write_sequence(tmp_path / "s.igs.mha", frames, seq.header)
    with caplog.at_level("WARNING"):
        vol = compound(path, spacing=S)
    r = vol.report
    assert (r.frames, r.used) == (20, 16)
    assert r.skipped == {"ProbeToReference INVALID": 3, "image INVALID": 1}
    assert r.skipped_frames == (3, 4, 11, 15)
    assert "4 of 20 frames skipped" in caplog.text
    good = [f for i, f in enumerate(seq.frames) if i not in {3, 4, 11, 15}]
    ref = compound(good, spacing=S, grid=vol.grid, element_spacing=ph.SPACING)
    np.testing.assert_array_equal(ref.values, vol.values)


def test_mid_sweep_pixel_size_change_is_placed_frame_by_frame(tmp_path: Path) -> None:
    """PLUS keeps the mm/pixel scale in ImageToProbe: a depth change rescales it mid-sweep."""
    c = ph.sweep_centre()
    pts = c + np.array([[0.0, -1.2e-3, 0.0], [0.0, 1.2e-3, 0.0]])
    f = ph.point_grid(pts, r=2e-4)
    seq = ph.sweep(f, n=40)
    poses = ph.probe_poses(40)
    frames = []
    scale = np.diag([1.25, 1.25, 1.0, 1.0])  # 0.125 mm pixels from frame 20 on
    for i, fr in enumerate(seq.frames):
        i2p = ph.IMAGE2PROBE @ scale if i >= 20 else ph.IMAGE2PROBE
        img = f(ph.pixel_points(poses[i] @ i2p, fr.shape)).astype(np.uint8)
        frames.append(
            TrackedFrame(
                img, fr.timestamp, i, transforms={"ProbeToReference": poses[i], "ImageToProbe": i2p}
            )
        )
    path = write_sequence(tmp_path / "z.igs.mha", frames, seq.header)
    vol = compound(path, spacing=S)
    ch = vol.report.pixel_size_changes
    assert [k for k, _ in ch] == [0, 20]
    assert np.allclose(ch[1][1], (1.25e-4, 1.25e-4))
    for p in pts:
        ijk = np.round(vol.grid.to_index(p)).astype(int)
        sub = np.zeros(vol.values.shape, dtype=bool)
        sub[tuple(slice(k - 3, k + 4) for k in ijk)] = True
        assert np.linalg.norm(_centroid(vol, sub & (vol.values > 0)) - p) < 0.5 * S


def test_plus_written_file_compounds(tmp_path: Path) -> None:
    """PLUS's own header layout: tracker transforms, compressed data, padded values."""
    text = (DATA / "plus_real_header_excerpt.txt").read_text()
    w, h, n = 820, 616, 2
    images = np.zeros((n, h, w), dtype=np.uint8)
    images[:, 308, 410] = 255
    data = zlib.compress(images.tobytes())
    lines = []
    for line in text.splitlines():
        if line.startswith("CompressedDataSize"):
            line = f"CompressedDataSize = {len(data)}              "
        elif line.startswith("DimSize"):
            line = f"DimSize = {w} {h}                     {n}"
        lines.append(line)
    path = tmp_path / "plus.igs.mha"
    path.write_bytes(("\n".join(lines) + "\n").encode() + data)
    i2p = np.diag([0.2, 0.2, 0.2, 1.0])  # 0.2 mm/pixel calibration, as PLUS configures it
    i2p[:3, 3] = [-82.0, 0.0, 0.0]
    cal = i2p.copy()
    cal[:3, 3] /= 1000.0
    vol = compound(
        path, spacing=2e-3, calibration={"ImageToProbe": cal}, fan=None, compounding="max"
    )
    assert vol.report.chain == "inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe"
    assert vol.report.used == 2
    # Where frame 0's bright pixel must land, from the header's numbers.
    fields = dict(
        (k.strip(), v.strip()) for k, v in (ln.split("=", 1) for ln in lines if "=" in ln)
    )
    p2t = np.array(fields["Seq_Frame0000_ProbeToTrackerTransform"].split(), float).reshape(4, 4)
    r2t = np.array(fields["Seq_Frame0000_ReferenceToTrackerTransform"].split(), float).reshape(4, 4)
    want_mm = (np.linalg.inv(r2t) @ p2t @ i2p @ np.array([410.0, 308.0, 0.0, 1.0]))[:3]
    idx = tuple(np.round(vol.grid.to_index(want_mm / 1000.0)).astype(int))
    assert vol.values[idx] == 255
    assert (vol.values == 255).sum() == 2  # one voxel per frame


def test_chain_resolution_and_errors() -> None:
    ch = resolve_chain(["ProbeToReference", "ImageToProbe"])
    assert str(ch) == "ProbeToReference @ ImageToProbe"
    with pytest.raises(ChainError, match="no chain"):
        resolve_chain(["ProbeToTracker"])
    ch = resolve_chain(
        ["ProbeToTracker", "ReferenceToTracker", "ImageToProbe"],
        explicit=["ImageToProbe", "ProbeToTracker", "inv(ReferenceToTracker)"],
    )
    assert [s.inverted for s in ch.steps] == [False, False, True]
    with pytest.raises(ChainError, match="starts in"):
        resolve_chain(["ProbeToTracker", "ImageToProbe"], explicit=["ProbeToTracker"])


def test_fan_mask_from_convex_images() -> None:
    fan = Fan((32.0, -20.0), 22.0, 62.0, -0.45, 0.45)
    shape = (48, 64)
    inside = fan.mask(shape, margin=0.0)
    rng = np.random.default_rng(1)
    imgs = [np.where(inside, rng.integers(1, 255, shape), 0).astype(np.uint8) for _ in range(4)]
    imgs[0][30:, 20:40] = 0  # an acoustic shadow inside the fan
    found = fan_from_images(imgs)
    assert found is not None
    assert abs(found.theta_max - 0.45) < 0.03 and abs(found.theta_min + 0.45) < 0.03
    assert np.hypot(found.apex[0] - 32, found.apex[1] + 20) < 2.0
    # A linear probe's frames (echo everywhere but a shadow) have no fan.
    full = [rng.integers(1, 255, shape).astype(np.uint8) for _ in range(3)]
    full[0][20:, :] = 0
    full[1][20:, :] = 0
    full[2][20:40, :] = 0
    assert fan_from_images(full) is None


def test_fan_and_clip_exclude_pixels() -> None:
    c = ph.sweep_centre()
    fan = Fan((32.0, -20.0), 22.0, 62.0, -0.45, 0.45)
    inside = fan.mask((48, 64), margin=0.0)
    seq = ph.sweep(lambda p: 100.0 + 0 * p[..., 0], n=10)
    frames = [
        TrackedFrame(
            np.where(inside, f.image, 0).astype(np.uint8), f.timestamp, i, transforms=f.transforms
        )
        for i, f in enumerate(seq.frames)
    ]
    masked = TrackedSequence(seq.header, np.stack([f.image for f in frames]), tuple(frames))
    auto = compound(masked, spacing=S)
    assert auto.report.fan is not None
    k = auto.alpha > 0
    assert np.all(auto.values[k] > 99.0)  # nothing outside the fan came in as 0
    plain = compound(masked, spacing=S, fan=None, grid=auto.grid)
    assert (plain.values[plain.alpha > 0] < 50).any()
    clip = compound(seq, spacing=S, fan=None, clip=ClipRect(0, 0, 32, 48), grid=auto.grid)
    assert clip.report.covered < 0.7 * plain.report.covered
    assert c.shape == (3,)


def test_hole_filling_closes_gaps_between_frames() -> None:
    c = ph.sweep_centre()
    seq = ph.sweep(lambda p: 100.0 + 0 * p[..., 0], n=8, step=8e-4)  # frames 0.8 mm apart
    raw = compound(seq, spacing=S)
    filled = compound(seq, spacing=S, fill=HoleFilling(((3, 0.3), (5, 0.2))), grid=raw.grid)
    assert filled.report.filled > 0.3 * raw.report.covered
    f = filled.alpha == ALPHA_FILLED
    np.testing.assert_allclose(filled.values[f], 100.0, atol=1e-3)
    assert c.shape == (3,)


def test_bad_options() -> None:
    seq = ph.sweep(lambda p: 0 * p[..., 0], n=2)
    with pytest.raises(ValueError, match="method"):
        compound(seq, method="cubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="spacing"):
        compound(seq, spacing=-1.0)
    with pytest.raises(ValueError, match="too large"):
        compound(seq, spacing=1e-7)
    with pytest.raises(ValueError, match="threads"):
        compound(seq, threads=-2)
    with pytest.raises(ValueError, match="device 'banana'"):
        compound(seq, engine="torch", device="banana")


def test_a_volume_with_nothing_measured_is_refused() -> None:
    seq = ph.sweep(lambda p: 0 * p[..., 0] + 50, n=3)
    with pytest.raises(ValueError, match="does not overlap the sweep"):
        compound(seq, bounds=((1e3, 1e3, 1e3), (1e3, 1e3, 1e3)))
    far = VolumeGrid((10.0, 10.0, 10.0), S, (4, 4, 4))
    with pytest.raises(ValueError, match="no pixel .* falls inside the grid"):
        compound(seq, grid=far)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.zeros((4, 4)), "bottom row"),
        (np.diag([1.0, 1.0, 1.0, 0.0]), "bottom row"),
        (np.diag([0.0, 0.0, 0.0, 1.0]), "singular"),
        (np.full((3, 3), np.nan), "finite"),
    ],
)
def test_calibration_must_be_an_invertible_homogeneous_transform(matrix, message) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ChainError, match=message):
        resolve_chain(["ProbeToReference"], constants={"ImageToProbe": matrix})
    # A scaling calibration (PLUS keeps mm/pixel there) is a transform all the same.
    scaled = np.diag([1e-4, 1e-4, 1e-4, 1.0])
    assert resolve_chain(["ProbeToReference"], constants={"ImageToProbe": scaled}).steps


def test_numpy_path_does_not_import_torch(tmp_path: Path) -> None:
    """torch is an optional extra to be: only the torch engine may import it."""
    import subprocess
    import sys

    seq = ph.sweep(lambda p: 0 * p[..., 0] + 50, n=3)
    path = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    code = (
        "import sys; import usacq.compound as c, usacq.registration, usacq.cli; "
        f"c.compound({str(path)!r}); usacq.cli._build_parser(); "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("mode", ["mean", "max"])
def test_two_threads_give_the_same_volume(mode: str) -> None:
    rng = np.random.default_rng(4)
    seq = ph.sweep(lambda p: rng.uniform(0, 255, size=p.shape[:-1]), n=9)
    one = compound(seq, spacing=S, compounding=mode, method="linear", threads=1)
    two = compound(seq, spacing=S, compounding=mode, method="linear", threads=2)
    np.testing.assert_array_equal(one.alpha, two.alpha)
    np.testing.assert_allclose(one.values, two.values, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("method", ["pnn", "linear"])
def test_engines_agree_with_a_clip_and_a_fan(method: str) -> None:
    pytest.importorskip("torch")
    fan = Fan((32.0, -20.0), 22.0, 62.0, -0.45, 0.45)
    seq = ph.sweep(lambda p: 90.0 + 1e4 * p[..., 2] % 50, n=8)
    kw = dict(spacing=2e-4, method=method, fan=fan, clip=ClipRect(4, 0, 56, 44))
    a = compound(seq, engine="numpy", **kw)  # type: ignore[arg-type]
    b = compound(seq, engine="torch", device="cpu", batch_frames=3, **kw)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_allclose(a.values, b.values, rtol=1e-5, atol=1e-4)
    full = compound(seq, engine="numpy", spacing=2e-4, method=method, fan=None, grid=a.grid)
    assert a.report.covered < full.report.covered
