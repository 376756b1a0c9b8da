"""The classical detector on synthetic and simulated frames; the dynamic programme; the registry."""

from __future__ import annotations

import math
import sys
import types
from typing import Any

import numpy as np
import pytest

from bone_eval.detectors import (
    ClassicalDetector,
    Detector,
    DetectorUnavailableError,
    MissingWeightsError,
    available_detectors,
    detect_frames,
    extract_surface,
    get_detector,
    phase_symmetry,
    register_detector,
)
from bone_eval.metrics import lambda_c, surface_from_mask, surface_scores

SP = (1e-4, 1e-4)  # 0.1 mm pixels
SIM_SP = (7.5e-5, 1.5625e-4)  # the simulator's linear probe at 256 x 512


def speckle(shape: tuple[int, int], rng: np.random.Generator, level: float = 90.0) -> np.ndarray:
    """Log-compressed-looking speckle: Rayleigh amplitude, laterally correlated."""
    from scipy import ndimage as ndi

    z = rng.normal(size=shape) + 1j * rng.normal(size=shape)
    z = ndi.gaussian_filter(z.real, (0.7, 2.0)) + 1j * ndi.gaussian_filter(z.imag, (0.7, 2.0))
    a = np.abs(z)
    a /= a.mean()
    return level * (0.6 + 0.4 * a)


def synthetic_frame(
    bone_rows: np.ndarray,
    height: int = 200,
    seed: int = 0,
    septum_row: int | None = None,
) -> np.ndarray:
    """Speckle with a bright bone line at ``bone_rows`` (nan: none) and a shadow below it."""
    rng = np.random.default_rng(seed)
    w = bone_rows.shape[0]
    img = speckle((height, w), rng)
    r = np.arange(height)[:, None]
    if septum_row is not None:  # a bright tissue line without a shadow
        img += 110.0 * np.exp(-0.5 * ((r - septum_row) / 1.2) ** 2)
    y = bone_rows[None, :]
    has = np.isfinite(y)
    yy = np.where(has, y, 1e9)
    line = 150.0 * np.exp(-0.5 * ((r - yy - 1.0) / 1.5) ** 2) * (0.85 + 0.3 * rng.random((1, w)))
    below = (r > yy + 3) & has
    img = np.where(below, 4.0 + 3.0 * rng.random(img.shape), img) + line
    return np.clip(img, 0, 255).astype(np.uint8)


def within(detected: np.ndarray, truth: np.ndarray, rows: float) -> float:
    """Fraction of truth columns detected within ``rows``."""
    ok = np.isfinite(truth)
    return float(np.mean(np.abs(detected[ok] - truth[ok]) <= rows))


# ----------------------------------------------------------------------------- synthetic frames


def test_straight_line_is_found() -> None:
    truth = np.full(240, 110.0)
    rows = ClassicalDetector().detect(synthetic_frame(truth), SP)
    assert within(rows, truth, 2.5) > 0.97
    sc = surface_scores(rows, truth, SP, tolerance_mm=0.5)
    assert sc.precision > 0.97 and sc.recall > 0.97


def test_slanted_partial_line_and_no_bone_columns() -> None:
    truth = np.full(240, np.nan)
    truth[40:200] = 60.0 + 0.3 * np.arange(160)
    rows = ClassicalDetector().detect(synthetic_frame(truth, seed=1), SP)
    assert within(rows, truth, 2.5) > 0.95
    outside = np.r_[0:30, 210:240]
    assert np.isnan(rows[outside]).mean() > 0.95


def test_gap_between_two_bones_is_left_empty() -> None:
    truth = np.full(240, np.nan)
    truth[10:100] = 90.0
    truth[150:230] = 120.0
    rows = ClassicalDetector().detect(synthetic_frame(truth, seed=2), SP)
    assert within(rows, truth, 2.5) > 0.95
    assert np.isnan(rows[110:140]).all()


def test_speckle_alone_gives_no_bone() -> None:
    rows = ClassicalDetector().detect(synthetic_frame(np.full(240, np.nan), seed=3), SP)
    assert np.isnan(rows).mean() > 0.95


def test_bright_tissue_line_without_shadow_is_not_bone() -> None:
    truth = np.full(240, 130.0)
    img = synthetic_frame(truth, seed=4, septum_row=50)
    rows = ClassicalDetector().detect(img, SP)
    assert within(rows, truth, 2.5) > 0.95
    assert not np.any(np.abs(rows - 50) < 5)


def test_anisotropic_pixels() -> None:
    truth = np.full(400, 80.0) + np.linspace(0, 6, 400)
    rows = ClassicalDetector().detect(synthetic_frame(truth, height=256, seed=5), SIM_SP)
    assert within(rows, truth, 2.5) > 0.95


def test_features_are_bounded_and_peak_on_the_line() -> None:
    truth = np.full(120, 70.0)
    img = synthetic_frame(truth, height=160, seed=6)
    f = ClassicalDetector().features(img, SP)
    for m in (f.intensity, f.shadow, f.symmetry, f.probability):
        assert m.shape == img.shape and m.min() >= 0 and m.max() <= 1
    peak = np.argmax(f.probability, axis=0)
    assert np.median(np.abs(peak - 71)) <= 2
    sym = phase_symmetry(f.intensity, SP)
    assert np.median(np.abs(np.argmax(sym[40:100], axis=0) + 40 - 71)) <= 2


# ----------------------------------------------------------------------------- simulated frame


def test_simulated_frame_at_normal_incidence(sim_frame: Any) -> None:
    fr = sim_frame
    assert np.isfinite(fr.bone_rows).mean() > 0.9, "the fixture should face the bone"
    rows = ClassicalDetector().detect(fr.image, fr.pixel_spacing)
    assert lambda_c(rows, fr.full_bone_mask) > 0.9
    assert lambda_c(rows, fr.bone_mask) > 0.9
    sc = surface_scores(rows, surface_from_mask(fr.full_bone_mask), fr.pixel_spacing)
    assert sc.precision > 0.95 and sc.recall > 0.9
    assert sc.mean_distance_mm < 0.5


# ----------------------------------------------------------------------------- dynamic programme


def test_dp_follows_a_line_and_refines_subpixel() -> None:
    p = np.zeros((60, 50))
    p[30, :] = 1.0
    p[31, :] = 1.0  # plateau between rows 30 and 31 -> 30.5
    rows = extract_surface(p, SP)
    assert np.allclose(rows, 30.5)


def test_dp_switching_cost_ignores_an_isolated_spike() -> None:
    p = np.zeros((60, 50))
    p[40, :] = 0.2
    p[10, 25] = 1.0  # much stronger, one column, 30 rows away
    rows = extract_surface(p, SP, min_length_mm=0)
    assert np.allclose(rows, 40.0)
    # without a switching cost the path leaves the line for the spike
    rows0 = extract_surface(p, SP, gap_cost=0.0, min_length_mm=0)
    assert rows0[25] == pytest.approx(10.0)


def test_dp_penalises_curvature_not_slope() -> None:
    """A weak straight line tilted 15 deg in the image plane is followed end to end.

    The programme used to charge 0.5 per mm of row jump, i.e. 0.13 per mm of a 15 deg
    line, more than its evidence (0.07 per mm): the line was dropped.
    """
    w = 200
    cols = np.arange(w)
    line = 20.0 + math.tan(math.radians(15.0)) * cols
    p = np.zeros((90, w))
    for d in (-1, 0, 1):  # a line three rows thick, as an echo is
        p[np.rint(line).astype(int) + d, cols] = 0.15
    rows = extract_surface(p, SP)
    assert np.isfinite(rows).all()
    assert np.max(np.abs(rows - line)) <= 1.0
    # a zig-zag of the maxima costs curvature: the path stays straight through it
    sp = (1e-4, 0.5e-4)
    p = np.zeros((40, 60))
    hi = np.where(np.arange(60) % 2 == 0, 20, 22)
    lo = np.where(np.arange(60) % 2 == 0, 22, 20)
    p[hi, np.arange(60)] = 0.6
    p[lo, np.arange(60)] = 0.55
    assert np.ptp(extract_surface(p, sp, bend_cost=10.0)) == 0  # one row throughout
    # a kink (a slope change of 1) costs bend_cost per unit of slope change
    p = np.zeros((80, 100))
    kinked = np.where(cols[:100] < 50, 20.0, 20.0 + (cols[:100] - 50))
    p[kinked.astype(int), cols[:100]] = 0.2
    soft = extract_surface(p, SP, bend_cost=0.01, max_slope=1.0, gap_cost=0.0, min_length_mm=0)
    assert np.isfinite(soft).all()
    # too stiff to bend: it breaks at the kink instead (through "off")
    stiff = extract_surface(p, SP, bend_cost=10.0, max_slope=1.0, gap_cost=0.0, min_length_mm=0)
    assert np.isnan(stiff[45:56]).any()


def test_dp_slope_limit_and_threshold() -> None:
    p = np.zeros((80, 60))
    p[20, :30] = 0.8
    p[50, 30:] = 0.8  # a 30-row step: too steep, crossed through "off"
    rows = extract_surface(p, SP, min_length_mm=0)
    fin = np.isfinite(rows)
    assert np.allclose(rows[:29][fin[:29]], 20.0) and np.allclose(rows[31:][fin[31:]], 50.0)
    k = 1  # max_slope 1.5 at square pixels -> one row per column
    d = np.abs(np.diff(rows))
    assert np.all(d[np.isfinite(d)] <= k + 1)
    # evidence below the threshold everywhere: no bone
    assert np.isnan(extract_surface(np.full((30, 40), 0.05), SP, threshold=0.08)).all()
    # a weak surface is kept when it is long enough to pay for its two ends
    assert np.isnan(extract_surface(np.full((30, 40), 0.2), SP, threshold=0.08)).all()
    assert np.isfinite(extract_surface(np.full((30, 200), 0.2), SP, threshold=0.08)).all()


def test_dp_drops_short_segments() -> None:
    p = np.zeros((30, 60))
    p[10, 20:25] = 1.0  # 0.5 mm long
    assert np.isnan(extract_surface(p, SP, gap_cost=0.0, min_length_mm=1.0)).all()
    kept = extract_surface(p, SP, gap_cost=0.0, min_length_mm=0.4)
    assert np.isfinite(kept[20:25]).all() and np.isnan(np.delete(kept, range(20, 25))).all()


def test_dp_validation() -> None:
    with pytest.raises(ValueError, match="probability"):
        extract_surface(np.zeros(5), SP)
    with pytest.raises(ValueError, match="probability: expected finite"):
        extract_surface(np.full((5, 5), np.nan), SP)
    with pytest.raises(ValueError, match="bend_cost"):
        extract_surface(np.zeros((5, 5)), SP, bend_cost=-1)
    with pytest.raises(ValueError, match="metres, not mm"):
        extract_surface(np.zeros((5, 5)), (0.1, 0.1))


def test_detector_settings_validation() -> None:
    with pytest.raises(ValueError, match="threshold"):
        ClassicalDetector(threshold=-0.1)
    with pytest.raises(ValueError, match="scales"):
        ClassicalDetector(scales=0)
    with pytest.raises(ValueError, match=r"image: expected an \(H, W\)"):
        ClassicalDetector().detect(np.zeros((4, 4, 3), np.uint8), SP)
    with pytest.raises(ValueError, match="dtype"):
        ClassicalDetector().detect(np.zeros((20, 20), np.int32), SP)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- registry


class _Stub:
    name = "stub"

    def __init__(self, rows: float = 5.0) -> None:
        self.rows = rows
        self.calls = 0

    def detect(self, image: np.ndarray, spacing: tuple[float, float]) -> np.ndarray:
        self.calls += 1
        return np.full(image.shape[1], self.rows)


def test_registry_classical_and_instances() -> None:
    det = get_detector("classical", threshold=0.2)
    assert isinstance(det, ClassicalDetector) and det.threshold == 0.2
    assert isinstance(det, Detector)
    stub = _Stub()
    assert get_detector(stub) is stub
    assert {"classical", "cnn"} <= set(available_detectors())
    with pytest.raises(DetectorUnavailableError, match="unknown detector 'nope'.*classical"):
        get_detector("nope")


def test_register_detector() -> None:
    register_detector("stub_for_test", _Stub)
    try:
        assert isinstance(get_detector("stub_for_test", rows=3.0), _Stub)
    finally:
        from bone_eval import detectors

        detectors._REGISTRY.pop("stub_for_test")
    with pytest.raises(ValueError, match="name"):
        register_detector("", _Stub)


def test_cnn_missing_module(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "bone_eval.cnn", None)
    with pytest.raises(DetectorUnavailableError, match="no module bone_eval.cnn"):
        get_detector("cnn")


def test_cnn_missing_weights_and_success(monkeypatch: pytest.MonkeyPatch) -> None:
    mod = types.ModuleType("bone_eval.cnn")

    def missing(**kw: Any) -> Any:
        raise FileNotFoundError("bone_eval/weights/unet.pt")

    mod.create_detector = missing  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "bone_eval.cnn", mod)
    with pytest.raises(MissingWeightsError, match="weights are missing: bone_eval/weights/unet.pt"):
        get_detector("cnn")
    mod.create_detector = lambda **kw: _Stub(**kw)  # type: ignore[attr-defined]
    assert get_detector("cnn", rows=2.0).rows == 2.0  # type: ignore[attr-defined]
    del mod.create_detector  # type: ignore[attr-defined]
    with pytest.raises(DetectorUnavailableError, match="neither create_detector"):
        get_detector("cnn")


def test_detect_frames_uses_batch_when_available() -> None:
    imgs = np.zeros((3, 20, 10), np.uint8)
    stub = _Stub()
    done: list[int] = []
    out = detect_frames(stub, imgs, SP, progress=done.append)
    assert out.shape == (3, 10) and stub.calls == 3 and done == [1, 1, 1]

    class Batch(_Stub):
        def detect_batch(self, images: np.ndarray, spacing: tuple[float, float]) -> np.ndarray:
            return np.full((images.shape[0], images.shape[2]), 7.0)

    b = Batch()
    assert np.all(detect_frames(b, imgs, SP) == 7.0) and b.calls == 0

    class Wrong(_Stub):
        def detect_batch(self, images: np.ndarray, spacing: tuple[float, float]) -> np.ndarray:
            return np.zeros((1, 1))

    with pytest.raises(ValueError, match="returned shape"):
        detect_frames(Wrong(), imgs, SP)


def test_detect_frames_checks_the_spacing_once_and_finds_what_detect_finds(monkeypatch) -> None:
    import bone_eval.image_input as image_input

    rows = np.full(160, 120.0)
    rows[:30] = np.nan
    imgs = np.stack([synthetic_frame(rows + k, seed=k).astype(np.uint8) for k in range(4)])
    sp = SIM_SP  # anisotropic: check_spacing reads the speckle of the frame it is given
    det = ClassicalDetector()
    one_by_one = np.stack([det.detect(f, sp) for f in imgs])
    calls: list[int] = []
    real = image_input.speckle_size
    monkeypatch.setattr(image_input, "speckle_size", lambda img: calls.append(1) or real(img))
    out = detect_frames(det, imgs, sp)
    np.testing.assert_array_equal(out, one_by_one)
    assert np.isfinite(out).sum() > 300
    assert len(calls) == 1  # once for the sweep, not once more per frame


def _standoff_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 5 mm anechoic gel pad, 1.6 mm of tissue, the bone at 6.6 mm, a grey shadow."""
    rng = np.random.default_rng(seed)
    h, w = 200, 200
    img = speckle((h, w), rng)
    img[:50] = rng.random((50, w)) * 3  # the gel: no echo
    r = np.arange(h)[:, None]
    img = np.where(r > 68, 15.0 * (0.5 + rng.random((h, w))), img)  # shadow with noise
    img = img + 150.0 * np.exp(-0.5 * ((r - 66.0) / 1.5) ** 2)
    gt = (np.abs(r - 65.5) <= 7) & np.ones((1, w), bool)
    return np.clip(img, 0, 255).astype(np.uint8), gt


def test_shadow_holds_under_an_anechoic_standoff() -> None:
    """The window above the bone is mostly gel: the shadow used to be judged against it."""
    img, gt = _standoff_frame()
    assert lambda_c(ClassicalDetector().detect(img, SP), gt) > 0.9
    # judged against the 1-5 mm above only (the earlier shadow term), the bone is lost
    assert lambda_c(ClassicalDetector(shadow_reference=0.0).detect(img, SP), gt) < 0.1


def test_intensity_normalisation_makes_a_dim_frame_look_the_same() -> None:
    img = synthetic_frame(np.full(240, 80.0), seed=4).astype(np.float64)
    a = np.rint(img * 0.3).astype(np.uint8)
    b = np.rint(img * 0.45).astype(np.uint8)
    det = ClassicalDetector()
    pa, pb = det.features(a, SP).probability, det.features(b, SP).probability
    assert np.max(np.abs(pa - pb)) < 0.05 * pb.max()
    raw = ClassicalDetector(bright_level=0.0)
    qa, qb = raw.features(a, SP).probability, raw.features(b, SP).probability
    assert np.max(np.abs(qa - qb)) > 0.2 * qb.max()
