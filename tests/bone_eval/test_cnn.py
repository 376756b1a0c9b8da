"""The CNN bone detector: model, shipped weights, post-processing, training script."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

# as bone_eval.cnn does: threads that sleep while waiting (a loaded 2-core machine)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
torch = pytest.importorskip("torch")

from bone_eval import cnn  # noqa: E402
from bone_eval.cnn import (  # noqa: E402
    CNNDetector,
    UNet,
    UNetConfig,
    WeightsNotFoundError,
    count_parameters,
    load_model,
    load_weights,
    normalise,
    save_weights,
    surface_from_probability,
)
from bone_eval.detectors import MissingWeightsError  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def detector() -> CNNDetector:
    return CNNDetector(device="cpu")


# --------------------------------------------------------------------------- model


def test_forward_shapes_and_size() -> None:
    model = UNet().eval()
    with torch.inference_mode():
        assert model(torch.zeros(2, 1, 256, 256)).shape == (2, 1, 256, 256)
        assert model(torch.zeros(1, 1, 64, 96)).shape == (1, 1, 64, 96)
    assert 0.3e6 < count_parameters(model) < 2e6
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.zeros(1, 1, 250, 256))
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        model(torch.zeros(1, 3, 256, 256))


def test_config_validation_and_round_trip() -> None:
    cfg = UNetConfig(channels=(8, 16), bottleneck=32, stem_stride=1, norm="group")
    assert UNetConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.multiple == 4
    for bad in (
        {"stem_stride": 3},
        {"channels": ()},
        {"channels": (8, 0)},
        {"bottleneck": 0},
        {"norm": "layer"},
        {"norm": "group", "channels": (6, 12)},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            UNetConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown key"):
        UNetConfig.from_dict({"depth": 3})


def test_fused_batch_norm_matches() -> None:
    torch.manual_seed(0)
    model = UNet()
    for m in model.modules():  # non-trivial running statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    model.eval()
    x = torch.randn(2, 1, 64, 64)
    fused = model.fused()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.inference_mode():
        torch.testing.assert_close(fused(x), model(x), atol=1e-4, rtol=1e-4)


def test_normalise() -> None:
    x = normalise(np.array([[0, 255]], dtype=np.uint8))
    assert x.shape == (1, 1, 1, 2) and x.dtype == torch.float32
    assert x.flatten().tolist() == [-1.0, 1.0]
    with pytest.raises(ValueError, match="expected"):
        normalise(np.zeros((1, 1, 2, 2), dtype=np.uint8))


# --------------------------------------------------------------------------- weights


def test_shipped_weights_load_and_are_deterministic(detector: CNNDetector) -> None:
    payload = load_weights()
    assert payload["format"] == cnn.WEIGHTS_FORMAT
    assert payload["input_size"] == [256, 256]
    model = load_model(fuse=False)
    assert count_parameters(model) == payload["summary"]["parameters"]
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (3, 256, 256), dtype=np.uint8)
    p1 = detector.predict_proba(img, (1.5e-4, 1.5625e-4))
    p2 = CNNDetector(device="cpu").predict_proba(img, (1.5e-4, 1.5625e-4))
    assert p1.shape == (3, 256, 256) and p1.dtype == np.float32
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(detector.predict_proba(img, (1.5e-4, 1.5625e-4)), p1)


def test_registry_resolves_cnn() -> None:
    from bone_eval.detectors import get_detector

    det = get_detector("cnn", device="cpu")
    assert isinstance(det, CNNDetector) and det.name == "cnn"


def test_missing_weights_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(WeightsNotFoundError, match="nope.pt") as info:
        CNNDetector(weights=missing)
    assert isinstance(info.value, MissingWeightsError)
    assert isinstance(info.value, FileNotFoundError)
    assert "usacq.train_cnn" in str(info.value)
    # the packaged resource gone: the message names it and how to rebuild
    monkeypatch.setattr(cnn, "_resource_path", lambda: missing)
    with pytest.raises(WeightsNotFoundError, match="unet_bone.pt"):
        CNNDetector()


def test_bad_weights_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable"):
        load_weights(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": "something else"}, other)
    with pytest.raises(ValueError, match="not a bone U-Net"):
        load_weights(other)


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = UNet(UNetConfig(channels=(4, 8), bottleneck=8))
    out = save_weights(tmp_path / "w.pt", model, threshold=0.4, summary={"note": "x"})
    det = CNNDetector(weights=out, device="cpu")
    assert det.threshold == 0.4 and det.summary == {"note": "x"}
    x = normalise(np.full((1, 256, 256), 90, dtype=np.uint8))
    with torch.inference_mode():
        torch.testing.assert_close(det.model(x), model.eval()(x), atol=1e-4, rtol=1e-4)


def test_filter_map_inputs_round_trip_and_run(tmp_path: Path) -> None:
    from bone_eval.detectors import ClassicalDetector

    inputs = ("image", "symmetry", "shadow")
    torch.manual_seed(2)
    model = UNet(UNetConfig(channels=(4, 8), bottleneck=8, in_channels=3))
    out = save_weights(tmp_path / "w3.pt", model, inputs=inputs)
    det = CNNDetector(weights=out, device="cpu")
    assert det.inputs == inputs
    frame = np.full((256, 256), 60, dtype=np.uint8)
    frame[120:124, 30:220] = 250  # a bright line over a shadow
    frame[124:] = 5
    x = cnn.network_input(frame[None], "percentile", inputs)
    assert x.shape == (1, 3, 256, 256) and float(x.min()) >= -1.0 - 1e-6
    feat = ClassicalDetector().features(frame, cnn.GRID_SPACING)
    np.testing.assert_allclose(x[0, 1].numpy(), 2 * feat.symmetry - 1, atol=1e-5)
    np.testing.assert_allclose(x[0, 2].numpy(), 2 * feat.shadow - 1, atol=1e-5)
    # the detector builds the same input: its probability is the model's on it
    with torch.inference_mode():
        want = torch.sigmoid(model.eval()(x))[0, 0].numpy()
    got = det.predict_proba(frame, cnn.GRID_SPACING)
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert det.detect(frame, cnn.GRID_SPACING).shape == (256,)


def test_inputs_are_checked() -> None:
    model = UNet(UNetConfig(channels=(4, 8), bottleneck=8, in_channels=2))
    with pytest.raises(ValueError, match="'image' first"):
        cnn.check_inputs(("symmetry", "image"))
    with pytest.raises(ValueError, match="distinct names"):
        cnn.check_inputs(("image", "phase"))
    with pytest.raises(ValueError, match="channels"):
        save_weights("/nonexistent/w.pt", model, inputs=("image",))
    with pytest.raises(ValueError, match=r"expected \(B, 2, H, W\)"):
        model(torch.zeros(1, 1, 64, 64))


def test_weights_without_inputs_are_image_only(tmp_path: Path) -> None:
    model = UNet(UNetConfig(channels=(4, 8), bottleneck=8))
    out = save_weights(tmp_path / "w.pt", model)
    payload = torch.load(out, weights_only=True)
    del payload["inputs"]  # written before the entry existed
    torch.save(payload, out)
    assert CNNDetector(weights=out, device="cpu").inputs == ("image",)


# --------------------------------------------------------------------------- post-processing


def _band(h: int = 128, w: int = 96, top: int = 40, bottom: int = 50) -> np.ndarray:
    p = np.full((h, w), 0.05)
    p[top : bottom + 1, 10:80] = 0.9
    return p


def test_surface_of_a_band_is_its_centre() -> None:
    rows = surface_from_probability(_band())
    assert rows.shape == (96,)
    np.testing.assert_allclose(rows[10:80], 45.0)
    assert np.all(np.isnan(rows[:10])) and np.all(np.isnan(rows[80:]))


def test_surface_is_nan_without_bone() -> None:
    assert np.all(np.isnan(surface_from_probability(np.full((64, 32), 0.49))))
    assert np.all(np.isnan(surface_from_probability(np.zeros((64, 32)))))


def test_surface_weighted_toward_the_probable_rows() -> None:
    p = _band()
    p[40:45, 10:80] = 0.99
    p[45:51, 10:80] = 0.55
    rows = surface_from_probability(p)
    assert np.all(rows[10:80] < 45.0) and np.all(rows[10:80] > 40.0)


def test_surface_takes_the_shallowest_run_and_keeps_a_second_bone() -> None:
    p = _band()
    p[90:101, 30:60] = 0.9  # a deeper structure under the first band
    p[16:31, 82:96] = 0.8  # a second, shallower bone beside it
    rows = surface_from_probability(p)
    np.testing.assert_allclose(rows[30:60], 45.0)
    np.testing.assert_allclose(rows[82:96], 23.0)


def test_small_blobs_are_dropped() -> None:
    p = _band()
    p[5:8, 85:88] = 0.95  # 9-pixel speckle blob
    rows = surface_from_probability(p, min_area=30)
    assert np.all(np.isnan(rows[85:88]))
    rows = surface_from_probability(p, min_area=5, rel_area=0.0)
    np.testing.assert_allclose(rows[85:88], 6.0)


def test_threshold_and_smoothing() -> None:
    p = _band()
    p[:, 50] = 0.05  # column 50: the band is missing ...
    p[61:80, 50] = 0.9  # ... and a deeper outlier (a region of 37 pixels) stands in
    p[61:70, 49:52] = 0.9
    rows = surface_from_probability(p, rel_area=0.0)
    assert rows[50] > 60
    smooth = surface_from_probability(p, rel_area=0.0, smooth_columns=5)
    assert smooth[50] == pytest.approx(45.0)
    assert np.all(np.isnan(surface_from_probability(p, threshold=0.95)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": 0.0}, "threshold"),
        ({"threshold": 1.0}, "threshold"),
        ({"min_area": 0}, "min_area"),
        ({"rel_area": 1.5}, "rel_area"),
        ({"smooth_columns": -1}, "smooth_columns"),
    ],
)
def test_surface_validation(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        surface_from_probability(_band(), **kwargs)


def test_surface_rejects_bad_maps() -> None:
    with pytest.raises(ValueError, match="probability"):
        surface_from_probability(np.zeros(5))
    with pytest.raises(ValueError, match="probability"):
        surface_from_probability(np.full((4, 4), 1.5))


def test_rows_map_back_to_the_frame_size() -> None:
    rows = np.full(256, np.nan)
    rows[100:200] = 127.5
    out = cnn._resample_rows(rows, 512, 2.0)
    assert out.shape == (512,)
    np.testing.assert_allclose(out[202:398], 255.5)
    assert np.all(np.isnan(out[:199])) and np.all(np.isnan(out[401:]))


# --------------------------------------------------------------------------- detector


def test_detector_finds_the_bone_line(detector: CNNDetector, sim_frame: Any) -> None:
    """Shipped weights on a 256 x 512 forearm frame over the radius at normal incidence."""
    truth = sim_frame.bone_rows
    rows = detector.detect(sim_frame.image, sim_frame.pixel_spacing)
    assert rows.shape == truth.shape
    both = np.isfinite(rows) & np.isfinite(truth)
    assert both.sum() >= 0.8 * np.isfinite(truth).sum()
    err = np.abs(rows[both] - truth[both])
    assert np.median(err) < 2.0 and np.percentile(err, 95) < 4.0
    # no detection where the simulator sees no bone
    assert np.isfinite(rows[~np.isfinite(truth)]).sum() <= 0.05 * rows.size
    batch = detector.detect_batch(np.stack([sim_frame.image] * 2), sim_frame.pixel_spacing)
    np.testing.assert_allclose(batch[0], rows)
    np.testing.assert_allclose(batch[1], rows)


def test_detector_on_a_blank_frame(detector: CNNDetector) -> None:
    rows = detector.detect(np.zeros((256, 256), dtype=np.uint8), (1.5e-4, 1.5e-4))
    assert np.all(np.isnan(rows))


def test_detector_input_validation(detector: CNNDetector) -> None:
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        detector.detect(np.zeros((2, 256, 256), dtype=np.uint8), (1e-4, 1e-4))
    with pytest.raises(ValueError, match="dtype"):
        detector.detect_batch(np.zeros((1, 64, 64), dtype=np.int32), (1e-4, 1e-4))
    with pytest.raises(ValueError, match="spacing"):
        detector.detect(np.zeros((64, 64), dtype=np.uint8), (1.0, -1.0))
    with pytest.raises(ValueError, match="batch_size"):
        CNNDetector(batch_size=0)
    float_rows = detector.detect(np.zeros((64, 64)), (1e-4, 1e-4))
    assert float_rows.shape == (64,)
    # the network needs the spacing to resample to its grid: none is an error, not a guess
    with pytest.raises(ValueError, match="spacing: .* is required"):
        detector.detect(np.zeros((64, 64), dtype=np.uint8), None)


# --------------------------------------------------------------------------- training


def _synthetic_frames(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    images = rng.integers(20, 90, (n, 256, 256)).astype(np.uint8)
    masks = np.zeros((n, 256, 256), dtype=bool)
    for i in range(n):
        r = int(rng.integers(60, 200))
        images[i, r - 3 : r + 4] = 230
        images[i, r + 4 :] //= 4
        masks[i, r - 5 : r + 6] = True
    meta = np.zeros(n, dtype=[("dx_mm", "f4"), ("dy_mm", "f4")])
    meta["dx_mm"], meta["dy_mm"] = 0.15, 0.156
    return images, masks, meta


def test_training_script_end_to_end(tmp_path: Path) -> None:
    """``python -m usacq.train_cnn`` on 16 synthetic frames, one epoch of two steps."""
    from usacq import train_cnn

    for name, seed in (("train.npz", 0), ("val.npz", 1)):
        images, masks, meta = _synthetic_frames(16 if name == "train.npz" else 4, seed)
        np.savez(tmp_path / name, images=images, masks=masks, meta=meta)
    out = tmp_path / "w" / "unet.pt"
    rc = train_cnn.main(
        [
            "--out", str(out), "--data", str(tmp_path / "train.npz"),
            "--val-data", str(tmp_path / "val.npz"), "--epochs", "1", "--batch", "8",
            "--no-classical", "--quiet", "--cache", str(tmp_path / "cache"),
        ]
    )  # fmt: skip
    assert rc == 0 and out.is_file()
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["training"]["steps"] == 2
    assert len(report["loss_curve"]["loss"]) >= 1
    assert all(math.isfinite(v) for v in report["loss_curve"]["loss"])
    assert report["data"]["train"]["frames"] == 16
    assert "Training card" in out.with_suffix(".md").read_text()
    assert set(report["results"]["heldout"]) >= {"cnn", "cnn_detector"}
    assert 0.0 <= report["results"]["heldout"]["cnn"]["dice"] <= 1.0
    det = CNNDetector(weights=out, device="cpu")
    assert det.detect(np.zeros((256, 256), dtype=np.uint8), (1.5e-4, 1.5625e-4)).shape == (256,)


def test_training_script_refuses_unknown_scenes(tmp_path: Path, capsys: Any) -> None:
    from usacq import train_cnn

    with pytest.raises(SystemExit) as exc:
        train_cnn.main(["--out", str(tmp_path / "w.pt"), "--scenes", "forearm,tibia"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--scenes: unknown scene 'tibia'" in err and "shin" in err
    assert not (tmp_path / "w.pt").exists()


def test_training_is_reproducible() -> None:
    from usacq import train_cnn

    images, masks, _ = _synthetic_frames(8, 3)
    data = train_cnn.SimulatedSet(images, masks, np.full((8, 256), np.nan), np.full((8, 2), 1e-4))
    cfg = train_cnn.TrainConfig(epochs=1, batch=4, seed=5)
    small = UNetConfig(channels=(4, 8), bottleneck=8)
    m1, h1 = train_cnn.train(data, cfg, small, progress=False)
    m2, h2 = train_cnn.train(data, cfg, small, progress=False)
    assert h1["loss"] == h2["loss"]
    for (k, a), (_, b) in zip(m1.state_dict().items(), m2.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=k)


def test_augment_is_seeded_and_keeps_shapes() -> None:
    from usacq.train_cnn import augment, dice_bce_loss

    images, masks, _ = _synthetic_frames(4, 2)
    ti, tm = torch.from_numpy(images), torch.from_numpy(masks)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    x1, y1 = augment(ti, tm, g1, normalisation="grey / 127.5 - 1")
    x2, y2 = augment(ti, tm, g2, normalisation="grey / 127.5 - 1")
    assert x1.shape == (4, 1, 256, 256) and y1.shape == (4, 1, 256, 256)
    torch.testing.assert_close(x1, x2)
    torch.testing.assert_close(y1, y2)
    assert float(x1.min()) >= -1.0 and float(x1.max()) <= 1.0
    assert set(torch.unique(y1).tolist()) <= {0.0, 1.0}
    xc, yc = augment(ti, tm, torch.Generator().manual_seed(1), crop=160)
    assert xc.shape == (4, 1, 160, 160) and yc.shape == (4, 1, 160, 160)
    perfect = dice_bce_loss(torch.where(y1 > 0, 20.0, -20.0), y1)
    assert float(perfect) < 1e-3


def test_simulated_set_is_deterministic(tmp_path: Path) -> None:
    from usacq.train_cnn import DataSpec, SimulatedSet, simulate_set

    spec = DataSpec("tiny", scenes=("phantom_0",), frames_per_sweep=2, depth_linear=(0.055, 0.06),
                    probes=("linear",), render_shape=(256, 256))  # fmt: skip
    a = simulate_set(spec, 2, seed=4, progress=False, cache=tmp_path)
    b = simulate_set(spec, 2, seed=4, progress=False)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.masks, b.masks)
    assert a.images.shape == (2, 256, 256) and a.rows.shape == (2, 256)
    assert a.meta[0]["scene"] == "phantom_0" and a.spacing.shape == (2, 2)
    cached = SimulatedSet.load(next(tmp_path.glob("tiny_*.npz")))
    np.testing.assert_array_equal(cached.images, a.images)
    np.testing.assert_array_equal(cached.rows, a.rows)


def test_without_torch_the_cnn_detector_says_how_to_install_it(monkeypatch):
    # torch is the 'cnn' extra: the base install (classical detector) works without it
    import sys

    from bone_eval.detectors import DetectorUnavailableError, get_detector

    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ModuleNotFoundError
    monkeypatch.delitem(sys.modules, "bone_eval.cnn", raising=False)
    with pytest.raises(DetectorUnavailableError, match=r"needs 'torch'.*usacq\[cnn\]"):
        get_detector("cnn")
    assert get_detector("classical") is not None


def test_detector_runs_on_the_physical_grid_not_a_squeeze(
    detector: CNNDetector, sim_frame: Any
) -> None:
    """Padding to 60 mm depth or cropping to 19.2 mm width used to give no bone at all."""
    from bone_eval.metrics import lambda_c

    img, gt, sp = sim_frame.image, sim_frame.full_bone_mask, sim_frame.pixel_spacing
    h, w = img.shape
    ref = lambda_c(detector.detect(img, sp), gt)
    assert ref > 0.75
    extra = int(round(0.02 / sp[1]))  # 20 mm more depth, no echo
    deep = np.concatenate([img, np.zeros((extra, w), np.uint8)])
    deep_gt = np.concatenate([gt, np.zeros((extra, w), bool)])
    assert lambda_c(detector.detect(deep, sp), deep_gt) > ref - 0.1
    a, b = w // 4, w // 4 + int(round(0.0192 / sp[0]))  # a 19.2 mm wide window
    narrow = lambda_c(detector.detect(np.ascontiguousarray(img[:, a:b]), sp), gt[:, a:b])
    assert narrow > 0.75
    assert cnn.grid_shape((256, 512), sp, cnn.GRID_SPACING) == (256, 256)


def test_augmented_masks_stay_on_the_bone_line() -> None:
    """Flip, rotation, zoom, depth shift, standoff and crops move image and mask together."""
    from usacq.train_cnn import augment

    rng = np.random.default_rng(0)
    n = 32
    images = (40 + 30 * rng.random((n, 256, 256))).astype(np.uint8)
    masks = np.zeros((n, 256, 256), dtype=bool)
    for i in range(n):
        r = int(rng.integers(60, 200))
        images[i, r - 2 : r + 3, 30:220] = 250
        images[i, r + 3 :, 30:220] = 5  # the shadow
        masks[i, r - 5 : r + 6, 30:220] = True
    x, y = augment(torch.from_numpy(images), torch.from_numpy(masks),
                   torch.Generator().manual_seed(3), crop=192)  # fmt: skip
    shown = 0
    for i in range(n):
        on = y[i, 0] > 0
        if int(on.sum()) < 200:
            continue  # cropped away
        shown += 1
        assert float(x[i, 0][on].mean()) > float(x[i, 0][~on].mean()) + 0.3, i
    assert shown >= n // 2
    # a standoff was pushed in somewhere: the bone moved down with faint rows above
    assert float(x.std()) > 0


def test_frames_go_onto_the_physical_grid_cut_around_the_bone() -> None:
    from usacq.train_cnn import _on_grid

    img = np.full((600, 384), 60, dtype=np.uint8)  # 60 mm x 38.4 mm at 0.1 mm rows
    mask = np.zeros_like(img, dtype=bool)
    mask[450:465] = True  # the bone at 45 mm
    out, m, top = _on_grid(img, mask, (1.0e-4, 1.0e-4), np.random.default_rng(0))[:3]
    assert out.shape == (256, 256) and m.shape == (256, 256)
    assert top > 0 and m.any()  # a window holding the bone, not the top 40 mm
    rows = np.flatnonzero(m.any(axis=1)) + top
    assert abs(rows.mean() * cnn.GRID_SPACING[1] - 0.0457) < 5e-4  # same depth in m
    small = np.full((100, 100), 60, dtype=np.uint8)  # 15.6 mm deep: padded, not stretched
    out, m, top = _on_grid(small, np.zeros_like(small, bool), cnn.GRID_SPACING,
                           np.random.default_rng(0))[:3]  # fmt: skip
    assert top == 0 and out[:100, :100].min() == 60 and out[100:].max() == 0


def test_tilt_series_echo_falls_out_of_plane() -> None:
    from usacq.train_cnn import DataSpec, tilt_series

    spec = DataSpec("t", probes=("linear",), scenes=("forearm",), depth_linear=(0.03, 0.03),
                    grid=True)  # fmt: skip
    fr = tilt_series(spec, (0.0, 12.0), poses=1, seed=0)
    assert [f["meta"]["tilt_deg"] for f in fr] == [0.0, 12.0, 0.0, 12.0]
    assert fr[0]["image"].shape == (256, 256)
    assert (fr[0]["full_mask"] >= fr[0]["mask"]).all()
    out0, out12 = fr[2], fr[3]
    assert out12["meta"]["axis"] == "out_of_plane"
    assert out12["echo_db"] < out0["echo_db"] - 3.0


def test_push_is_capped_over_a_subcutaneous_bone() -> None:
    from usacq.sim.scenes import load_scene
    from usacq.train_cnn import MAX_PUSH_FRACTION, DataSpec, _push, simulate_set

    shin, fore = load_scene("shin"), load_scene("forearm")
    p, q = shin.contact_point_base, fore.contact_point_base
    assert _push(shin, 0.004, p) == pytest.approx(MAX_PUSH_FRACTION * 0.004, rel=0.02)
    assert _push(fore, 0.004, q) == 0.004  # 20 mm of tissue: the drawn push stands
    # a drawn 4 mm push over the 4 mm above the tibia would put the face on the bone
    spec = DataSpec("t", probes=("linear",), scenes=("shin",), indentation=(0.004, 0.004),
                    transverse=0.0, frames_per_sweep=3, grid=True)  # fmt: skip
    s = simulate_set(spec, 3, 0, workers=1, progress=False)
    depths = [m["bone_depth_mm"] for m in s.meta if m["bone_depth_mm"] is not None]
    assert depths and min(depths) > 4.0 * (1 - MAX_PUSH_FRACTION) - 0.5


def test_varied_physics_specs_validate() -> None:
    from usacq.train_cnn import BEYOND_SPEC, TRAIN_SPEC, DataSpec

    assert TRAIN_SPEC.grid and BEYOND_SPEC.frequency_scale[0] >= TRAIN_SPEC.frequency_scale[1]
    assert BEYOND_SPEC.dynamic_range_db[0] > TRAIN_SPEC.dynamic_range_db[1]
    with pytest.raises(ValueError, match="bone_tail"):
        DataSpec("x", bone_tail=(1e-3, 1e-4))


def test_shipped_weights_hold_under_a_dim_gain_and_an_anechoic_standoff(
    detector: CNNDetector, sim_frame: Any
) -> None:
    """The first weights read the grey level as it came: a frame at 0.15 of its grey lost the
    bone (lambda_c 0.32); the percentile normalisation and the varied training keep it."""
    from bone_eval.metrics import lambda_c

    img, gt, sp = sim_frame.image, sim_frame.full_bone_mask, sim_frame.pixel_spacing
    assert detector.normalisation == "percentile"
    dim = np.rint(img * 0.15).astype(np.uint8)
    assert lambda_c(detector.detect(dim, sp), gt) > 0.75
    k = int(round(0.005 / sp[1]))  # a 5 mm gel pad: no echo, the frame moves down
    rng = np.random.default_rng(0)
    pad = (rng.random((k, img.shape[1])) * 6).astype(np.uint8)
    padded = np.concatenate([pad, img])
    padded_gt = np.concatenate([np.zeros((k, img.shape[1]), bool), gt])
    assert lambda_c(detector.detect(padded, sp), padded_gt) > 0.75


def test_percentiles_from_histograms_equal_the_sorted_quantiles() -> None:
    """The detector's fast path (whole grey levels) gives what training computed by sorting."""
    from bone_eval.cnn import _grey_quantiles, _normalisation

    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (4, 37, 53)).astype(np.uint8)
    frames[1] = 0  # blank
    frames[2, :30] = 0  # mostly no echo
    frames[3] = np.rint((rng.random((37, 53)) ** 6) * 255).astype(np.uint8)  # skewed
    x = torch.from_numpy(frames).to(torch.float32)
    ref = torch.quantile(x.reshape(4, -1), torch.tensor([0.01, 0.995]), dim=1)
    got = torch.stack(_grey_quantiles(x.reshape(4, -1), (0.01, 0.995)))
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-4)
    for a, b in zip(_normalisation(x, "percentile", True), _normalisation(x, "percentile"),
                    strict=True):  # fmt: skip
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    torch.testing.assert_close(normalise(frames, "percentile"), normalise(x, "percentile"))



def test_training_varies_the_bone_contrast() -> None:
    """The first varied training kept the bone 35 dB over the tissue, and the network lost
    bones of lower contrast in bright frames, where the classical detector still found
    them by their shadow. The contrast is drawn per sweep now and reaches the simulator,
    as the surface's specularity does when a spec varies it (the training does not: a
    specular bone loses the flanks' echo, and with it the points a transverse
    registration needs, docs/bone_eval.md)."""
    from usacq.train_cnn import TRAIN_SPEC, DataSpec, _bmode_config, _physics

    lo, hi = TRAIN_SPEC.tissue_backscatter_db
    assert hi - lo >= 15.0 and lo <= -40.0
    spec = dataclasses.replace(TRAIN_SPEC, bone_facet_slope=(math.radians(2.0), math.radians(9.0)))
    rng = np.random.default_rng(0)
    drawn = [_physics(spec, rng) for _ in range(40)]
    levels = [d[0]["tissue_backscatter_db"] for d in drawn]
    assert min(levels) < lo + 4.0 and max(levels) > hi - 4.0
    slopes = [d[0]["bone_facet_slope"] for d in drawn]
    assert min(slopes) < math.radians(3.0) and max(slopes) > math.radians(8.0)
    settings, layers = drawn[0]
    settings = {**settings, "depth": 0.04, "frequency": 7.5e6, "gain_db": 0.0,
                "dynamic_range_db": 60.0}  # fmt: skip
    cfg = _bmode_config(settings, (256, 256), layers)
    assert cfg.tissue_backscatter_db == settings["tissue_backscatter_db"]
    assert cfg.bone_facet_slope == settings["bone_facet_slope"]
    with pytest.raises(ValueError, match="tissue_backscatter_db"):
        DataSpec("x", tissue_backscatter_db=(-20.0, -30.0))


def test_low_pass_is_a_gaussian_in_mm_and_keeps_grey_levels() -> None:
    from bone_eval.cnn import low_pass

    flat = torch.full((2, 40, 50), 117.0)
    torch.testing.assert_close(low_pass(flat, 0.0), flat)  # 0 mm: unchanged
    torch.testing.assert_close(low_pass(flat, 0.3), flat)  # a flat frame stays flat
    step = torch.zeros(1, 80, 80)
    step[:, :, 40:] = 200.0
    got = low_pass(step, 0.3, (1.5e-4, 1.5625e-4))
    assert torch.equal(got, torch.round(got)) and float(got.min()) >= 0.0
    # across a vertical edge (between columns 39 and 40) the profile is the Gaussian's
    # integral: sigma 0.3 mm = 2 columns of 0.15 mm, so column 38 (1.5 px before the edge)
    # holds Phi(-0.75) of the step and column 41 Phi(0.75)
    row = got[0, 40]
    phi = 0.5 * (1 + math.erf(0.75 / math.sqrt(2)))
    assert abs(float(row[38]) - 200 * (1 - phi)) <= 1.0
    assert abs(float(row[41]) - 200 * phi) <= 1.0
    # along the depth the same sigma in mm is 1.92 rows of 0.15625 mm
    down = low_pass(step.transpose(1, 2), 0.3, (1.5e-4, 1.5625e-4))[0, :, 40]
    phi_r = 0.5 * (1 + math.erf(1.5 / (0.3 / 0.15625) / math.sqrt(2)))
    assert abs(float(down[38]) - 200 * (1 - phi_r)) <= 1.0


def test_weights_carry_their_input_filter_and_the_detector_applies_it(tmp_path: Path) -> None:
    from bone_eval.cnn import low_pass

    torch.manual_seed(2)
    model = UNet(UNetConfig(channels=(4, 8), bottleneck=8))
    plain = CNNDetector(weights=save_weights(tmp_path / "a.pt", model), device="cpu")
    blurred = CNNDetector(
        weights=save_weights(tmp_path / "b.pt", model, input_blur_mm=0.25), device="cpu"
    )
    assert plain.input_blur_mm == 0.0 and blurred.input_blur_mm == 0.25
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (256, 256)).astype(np.uint8)
    pre = low_pass(torch.from_numpy(frame)[None], 0.25).to(torch.uint8).numpy()[0]
    sp = cnn.GRID_SPACING
    np.testing.assert_allclose(blurred.predict_proba(frame, sp), plain.predict_proba(pre, sp),
                               atol=1e-6)
    assert not np.allclose(plain.predict_proba(frame, sp), plain.predict_proba(pre, sp))
    with pytest.raises(ValueError, match="input_blur_mm"):
        save_weights(tmp_path / "c.pt", model, input_blur_mm=-0.1)
    payload = torch.load(tmp_path / "b.pt", weights_only=False)
    payload["input_blur_mm"] = float("nan")
    torch.save(payload, tmp_path / "d.pt")
    with pytest.raises(ValueError, match="weights: input_blur_mm nan"):
        CNNDetector(weights=tmp_path / "d.pt", device="cpu")


def test_speckle_grain_and_input_filter_in_augment() -> None:
    """The grain roughens a smooth frame at the pixel scale; at probability 0 it draws
    nothing, so the recipe before it is unchanged bit for bit; the input filter smooths
    what the network sees."""
    from usacq.train_cnn import augment

    smooth = torch.full((6, 256, 256), 140, dtype=torch.uint8)
    masks = torch.zeros(6, 256, 256, dtype=torch.bool)

    def pixel_roughness(x: torch.Tensor) -> float:
        return float((x[..., 1:, :] - x[..., :-1, :]).abs().mean())

    kw = {"normalisation": "grey / 127.5 - 1"}
    g0, g1 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    x0, _ = augment(smooth, masks, g0, speckle_grain=0.0, **kw)
    x1, _ = augment(smooth, masks, g1, speckle_grain=1.0, **kw)
    assert pixel_roughness(x1) > 2.0 * pixel_roughness(x0)
    xb, _ = augment(smooth, masks, torch.Generator().manual_seed(3), speckle_grain=1.0,
                    input_blur_mm=0.3, **kw)
    assert pixel_roughness(xb) < 0.5 * pixel_roughness(x1)
    with pytest.raises(ValueError, match="speckle_grain"):
        from usacq.train_cnn import TrainConfig

        TrainConfig(speckle_grain=1.5)


@pytest.mark.parametrize(("flag", "value"), [("--input-blur-mm", "5"), ("--speckle-grain", "-1")])
def test_training_script_refuses_an_input_filter_or_grain_out_of_range(
    tmp_path: Path, capsys: Any, flag: str, value: str
) -> None:
    from usacq import train_cnn

    with pytest.raises(SystemExit) as exc:
        train_cnn.main(["--out", str(tmp_path / "w.pt"), flag, value])
    assert exc.value.code == 2
    assert f"{flag}: expected" in capsys.readouterr().err
    assert not (tmp_path / "w.pt").exists()
