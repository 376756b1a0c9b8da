"""lambda_c (eq. 1) on hand-made masks, and the surface scores on known curves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bone_eval.metrics import (
    LAMBDA_BIN_LABELS,
    as_spacing,
    column_extent,
    detection_mask,
    lambda_c,
    lambda_histogram,
    mean_surface_distance,
    surface_distances,
    surface_from_mask,
    surface_scores,
)

H, W = 20, 30


def band(rows: dict[int, tuple[int, int]]) -> np.ndarray:
    """GT mask: column -> (first row, last row) inclusive."""
    m = np.zeros((H, W), dtype=bool)
    for c, (a, b) in rows.items():
        m[a : b + 1, c] = True
    return m


def line(cols: range | list[int], row: float) -> np.ndarray:
    r = np.full(W, np.nan)
    r[list(cols)] = row
    return r


# ----------------------------------------------------------------------------- lambda_c


def test_lambda_c_counts_intersection_over_column_difference() -> None:
    gt = band({c: (8, 12) for c in range(5, 25)})  # G_l = 5, G_r = 24
    det = line(range(5, 15), 10.0)  # 10 columns inside the band
    assert lambda_c(det, gt) == pytest.approx(10 / 19)


def test_lambda_c_perfect_line_is_n_over_n_minus_1_as_printed() -> None:
    gt = band({c: (8, 12) for c in range(5, 25)})
    det = line(range(W), 10.0)  # covers all 20 GT columns (and more, outside GT)
    assert lambda_c(det, gt) == pytest.approx(20 / 19)


def test_lambda_c_no_gt_is_nan() -> None:
    gt = np.zeros((H, W), dtype=bool)
    assert math.isnan(lambda_c(line(range(W), 10.0), gt))
    assert math.isnan(lambda_c(np.full(W, np.nan), gt))


def test_lambda_c_single_gt_column_uses_denominator_one() -> None:
    gt = band({7: (9, 11)})
    assert lambda_c(line([7], 10.0), gt) == 1.0
    assert lambda_c(line([8], 10.0), gt) == 0.0
    assert lambda_c(line([7], 3.0), gt) == 0.0


def test_lambda_c_empty_detection_is_zero() -> None:
    gt = band({c: (8, 12) for c in range(5, 25)})
    assert lambda_c(np.full(W, np.nan), gt) == 0.0
    assert lambda_c(mask=np.zeros((H, W), dtype=bool), gt_mask=gt) == 0.0


def test_lambda_c_pixels_outside_gt_do_not_count() -> None:
    gt = band({c: (8, 12) for c in range(10, 20)})  # denominator 9
    det = line(range(W), 10.0)
    det[12:15] = 2.0  # three columns detected above the band
    assert lambda_c(det, gt) == pytest.approx(7 / 9)
    # rows out of the image are dropped, not wrapped
    det2 = line(range(10, 20), 10.0)
    det2[10] = -3.0
    det2[11] = H + 5.0
    assert lambda_c(det2, gt) == pytest.approx(8 / 9)


def test_lambda_c_gap_in_gt_stays_in_denominator() -> None:
    gt = band({**{c: (8, 12) for c in range(0, 5)}, **{c: (8, 12) for c in range(25, 30)}})
    assert column_extent(gt) == (0, 29)
    assert lambda_c(line(range(W), 10.0), gt) == pytest.approx(10 / 29)


def test_lambda_c_mask_detection_counts_columns() -> None:
    gt = band({c: (8, 12) for c in range(5, 25)})
    det = np.zeros((H, W), dtype=bool)
    det[9:12, 10] = True  # three pixels in one column: one column detected
    det[0, 11] = True  # outside GT
    assert lambda_c(mask=det, gt_mask=gt) == pytest.approx(1 / 19)
    # a (H, W) 0/1 integer mask is accepted as well
    assert lambda_c(mask=det.astype(np.uint8), gt_mask=gt.astype(np.uint8)) == pytest.approx(1 / 19)


def test_lambda_c_of_a_band_mask_against_itself_is_one_not_its_thickness() -> None:
    """The annotated band as the detection scored 12.8 (its pixel count); now n / (n - 1)."""
    gt = band({c: (8, 12) for c in range(5, 25)})
    assert lambda_c(mask=gt, gt_mask=gt) == pytest.approx(20 / 19)
    # the same detection as rows scores the same
    assert lambda_c(surface_from_mask(gt), gt) == pytest.approx(20 / 19)


def test_lambda_c_refuses_an_ambiguous_call() -> None:
    gt = band({c: (8, 12) for c in range(5, 25)})
    with pytest.raises(ValueError, match=r"rows: got an array of shape \(20, 30\).*mask="):
        lambda_c(gt, gt)  # a mask where rows are expected
    with pytest.raises(ValueError, match="exactly once"):
        lambda_c(surface_from_mask(gt), gt, mask=gt)
    with pytest.raises(ValueError, match="exactly once"):
        lambda_c(gt_mask=gt)
    with pytest.raises(ValueError, match="gt_mask .* is required"):
        lambda_c(surface_from_mask(gt))


def test_lambda_c_rounding_to_pixel_rows() -> None:
    gt = band({c: (10, 10) for c in range(0, 11)})  # one-row band, denominator 10
    det = np.full(W, np.nan)
    det[0] = 9.5  # floor(10.0) = row 10: in
    det[1] = 10.49  # row 10: in
    det[2] = 9.49  # row 9: out
    det[3] = 10.5  # row 11: out
    assert lambda_c(det, gt) == pytest.approx(2 / 10)
    m = detection_mask(det, (H, W))
    assert m[10, 0] and m[10, 1] and m[9, 2] and m[11, 3] and m.sum() == 4


@pytest.mark.parametrize(
    ("detection", "gt", "match"),
    [
        (np.zeros(W + 1), np.zeros((H, W), bool), "rows: 31 columns, expected 30"),
        (np.zeros(W), np.zeros(W, bool), r"gt_mask: expected an \(H, W\) mask"),
        (np.zeros(W), np.full((H, W), 0.5), "gt_mask: expected a boolean"),
        (np.full(W, np.inf), np.zeros((H, W), bool), "rows: infinite row"),
    ],
)
def test_lambda_c_validation_names_the_argument(detection, gt, match) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        lambda_c(detection, gt)
    with pytest.raises(ValueError, match=r"mask: shape \(20, 31\)"):
        lambda_c(mask=np.zeros((H, W + 1), bool), gt_mask=np.zeros((H, W), bool))


# ----------------------------------------------------------------------------- histogram


def test_histogram_bins_and_no_bone() -> None:
    vals = [0.0, 0.24999, 0.25, 0.49, 0.5, 0.74, 0.75, 1.0, 1.05, math.nan]
    frac, n, none = lambda_histogram(vals)
    assert (n, none) == (9, 1)
    assert frac.tolist() == pytest.approx([2 / 9, 2 / 9, 2 / 9, 3 / 9])
    assert len(LAMBDA_BIN_LABELS) == 4


def test_histogram_all_nan_and_negative() -> None:
    frac, n, none = lambda_histogram([math.nan, math.nan])
    assert np.isnan(frac).all() and (n, none) == (0, 2)
    with pytest.raises(ValueError, match="lambda_c is >= 0"):
        lambda_histogram([-0.1])


# ----------------------------------------------------------------------------- conversions


def test_surface_from_mask_recovers_band_centre() -> None:
    gt = band({3: (8, 12), 4: (7, 10), 9: (0, 2)})
    s = surface_from_mask(gt)
    assert s[3] == 10.0 and s[4] == 8.5 and s[9] == 1.0
    assert np.isnan(np.delete(s, [3, 4, 9])).all()
    # first run only when a column holds two bands
    two = band({5: (2, 4)})
    two[10:13, 5] = True
    assert surface_from_mask(two)[5] == 3.0


def test_as_spacing_checks_units() -> None:
    assert as_spacing((1e-4, 2e-4)) == (1e-4, 2e-4)
    with pytest.raises(ValueError, match="metres, not mm"):
        as_spacing((0.1, 0.2))
    with pytest.raises(ValueError, match="finite positive"):
        as_spacing((0.0, 1e-4))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        as_spacing((1e-4,))


# ----------------------------------------------------------------------------- scores

SP = (1e-4, 1e-4)  # 0.1 mm pixels


def test_scores_identical_curves() -> None:
    r = line(range(5, 25), 10.0)
    sc = surface_scores(r, r, SP)
    assert (sc.precision, sc.recall, sc.f1, sc.mean_distance_mm) == (1.0, 1.0, 1.0, 0.0)
    assert (sc.detected, sc.truth, sc.tolerance_mm) == (20, 20, 1.0)


def test_scores_parallel_offset_and_tolerance() -> None:
    truth = line(range(W), 10.0)
    det = line(range(W), 15.0)  # 0.5 mm deeper
    sc = surface_scores(det, truth, SP, tolerance_mm=1.0)
    assert sc.precision == sc.recall == 1.0
    assert sc.mean_distance_mm == pytest.approx(0.5)
    sc = surface_scores(det, truth, SP, tolerance_mm=0.4)
    assert sc.precision == sc.recall == sc.f1 == 0.0
    assert mean_surface_distance(det, truth, SP) == pytest.approx(0.5)


def test_scores_partial_detection_and_false_positives() -> None:
    truth = line(range(0, 20), 10.0)
    det = line(range(0, 10), 10.0)
    det[25:30] = 2.0  # 5 columns of false positives, 1 mm and more from the truth
    sc = surface_scores(det, truth, SP, tolerance_mm=0.45)
    assert sc.precision == pytest.approx(10 / 15)
    # truth columns within 0.45 mm (4 columns) of the last detected column also count
    assert sc.recall == pytest.approx(14 / 20)
    assert sc.f1 == pytest.approx(2 * (10 / 15) * (14 / 20) / (10 / 15 + 14 / 20))


def test_scores_anisotropic_spacing() -> None:
    truth = line(range(W), 10.0)
    det = line(range(W), 14.0)  # 4 rows at 0.2 mm = 0.8 mm
    sp = (0.5e-4, 2e-4)
    assert mean_surface_distance(det, truth, sp) == pytest.approx(0.8)
    assert surface_scores(det, truth, sp, tolerance_mm=0.79).precision == 0.0
    # a slanted truth: distance to the nearest point, not along the column
    d = surface_distances(line([15], 0.0), np.arange(W, dtype=float), (1e-4, 1e-4))
    assert d[0] == pytest.approx(15 * 0.1 / math.sqrt(2), rel=0.05)


def test_scores_empty_sides() -> None:
    truth = line(range(W), 10.0)
    empty = np.full(W, np.nan)
    sc = surface_scores(empty, truth, SP)
    assert math.isnan(sc.precision) and sc.recall == 0.0 and sc.f1 == 0.0
    assert math.isnan(sc.mean_distance_mm)
    sc = surface_scores(truth, empty, SP)
    assert sc.precision == 0.0 and math.isnan(sc.recall) and sc.f1 == 0.0
    sc = surface_scores(empty, empty, SP)
    assert all(math.isnan(v) for v in (sc.precision, sc.recall, sc.f1, sc.mean_distance_mm))
    assert math.isnan(mean_surface_distance(empty, truth, SP))
    assert surface_distances(empty, truth, SP).size == 0
    assert np.isnan(surface_distances(truth, empty, SP)).all()


def test_scores_validation() -> None:
    r = line(range(W), 10.0)
    with pytest.raises(ValueError, match="tolerance_mm"):
        surface_scores(r, r, SP, tolerance_mm=-1)
    with pytest.raises(ValueError, match="truth_rows: 29 columns, expected 30"):
        surface_scores(r, r[:-1], SP)
    with pytest.raises(ValueError, match=r"detected_rows: expected \(W,\) rows"):
        surface_scores(np.zeros((2, W)), r, SP)


def test_shadow_detections_counts_columns_below_the_bone() -> None:
    from bone_eval.metrics import shadow_detections

    sp = (1e-4, 1e-4)  # 0.1 mm rows
    truth = np.full(10, 50.0)
    truth[:2] = np.nan  # no bone there: anything found is not in a shadow
    det = np.array([90.0, 90.0, 50.0, 55.0, 61.0, 150.0, np.nan, 40.0, 59.9, 70.0])
    # 6.1 mm, 10 mm, 2 mm below count; 0.5 mm, 0.99 mm below and above do not
    assert shadow_detections(det, truth, sp) == 3
    assert shadow_detections(det, truth, sp, tolerance_mm=0.0) == 5
    with pytest.raises(ValueError, match="tolerance_mm"):
        shadow_detections(det, truth, sp, tolerance_mm=-1)
