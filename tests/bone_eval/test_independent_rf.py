"""The blind B-mode source (benchmarks/independent_rf.py, the third physics): its physics
against hand-computed cases (speckle statistics, the bone's contrast and reflection law,
the shadow, the ground truth's rows)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from tests.benchmark_modules import load as load_benchmark

ir = load_benchmark("independent_rf")

#: A flat, smooth bone at normal incidence, no noise, a linear grey scale.
FLAT = ir.RFSettings(
    curvature_per_mm=0.0, roughness_mm=0.0, noise_db=-200.0, grey_map=0.0, skin=False,
    alpha=0.5, tgc_alpha=0.5, dynamic_range_db=60.0, density=25.0, seed=3,
)


def _db(grey: np.ndarray, s: ir.RFSettings) -> np.ndarray:
    return grey.astype(float) / 255.0 * s.dynamic_range_db


def test_render_is_a_pure_function_of_its_settings() -> None:
    a, b = ir.render(FLAT), ir.render(FLAT)
    np.testing.assert_array_equal(a.image, b.image)
    c = ir.render(replace(FLAT, seed=4))
    assert not np.array_equal(a.image, c.image)
    assert a.image.shape == (384, 320) and a.image.dtype == np.uint8
    assert a.spacing == (0.12e-3, 0.10e-3)


def test_tissue_speckle_is_fully_developed_when_dense_and_sparser_when_not() -> None:
    """Log of a Rayleigh envelope: 5.57 dB standard deviation (Burckhardt 1978), with the
    muscle's striations (+-30 %: about 1.8 dB) and less the averaging of the RF samples
    inside a 0.1 mm pixel and across scan lines; with about one scatterer per resolution
    cell (10 per mm^2 in this 2-D phantom) the speckle is not fully developed and its
    log-envelope spreads wider."""
    sds = []
    for density in (300.0, 10.0):
        s = replace(FLAT, bone_extent=(0.0, 0.0), density=density)  # no bone
        patch = _db(ir.render(s).image[150:230, 40:280], s)
        sds.append(float((patch - patch.mean(axis=1, keepdims=True)).std()))  # depth trend off
    assert 4.0 < sds[0] < 6.0, sds
    assert sds[1] > sds[0] + 1.0, sds


def test_the_bone_line_stands_at_its_contrast_over_the_tissue() -> None:
    """A flat bone at normal incidence reflects contrast_db over the tissue's rms envelope
    (the tissue's median sits 1.6 dB under its rms: Rayleigh)."""
    s = replace(FLAT, contrast_db=24.0)
    f = ir.render(s)
    r = int(round(float(np.nanmedian(f.rows))))
    cols = slice(80, 240)
    line = _db(f.image[r - 3 : r + 4, cols].max(axis=0), s)
    tissue = _db(f.image[r - 60 : r - 15, cols], s)
    rise = float(np.median(line) - np.median(tissue))
    assert abs(rise - (24.0 + 1.6)) < 4.0, rise
    # the brightest row of every column is on the annotated surface
    peak = np.argmax(f.image[r - 20 : r + 20, cols], axis=0) + r - 20
    assert np.max(np.abs(peak - f.rows[cols])) <= 2.0


def test_the_shadow_transmits_its_fraction() -> None:
    s = replace(FLAT, transmission=0.03)
    f = ir.render(s)
    r = int(round(float(np.nanmedian(f.rows))))
    below = _db(f.image[r + 15 : r + 60, 100:220], s)
    beside = _db(f.image[r + 15 : r + 60, 0:20], s)  # the bone spans 10-90 % of the width
    drop = float(np.median(beside) - np.median(below))
    assert abs(drop - 20.0 * math.log10(1.0 / 0.03)) < 3.0, drop


def test_echo_is_the_reflection_law_at_the_incidence() -> None:
    for tilt in (0.0, 10.0, 20.0):
        s = replace(FLAT, out_of_plane_deg=tilt)
        th = math.radians(tilt)
        law = (1 - s.diffuse) * math.exp(-((tilt / s.specular_deg) ** 2)) + s.diffuse * (
            math.cos(th) ** s.diffuse_power
        )
        assert math.isclose(ir.render(s).echo, law, rel_tol=1e-9)
    # and the image follows: the line fades out of plane
    lines = []
    for tilt in (0.0, 15.0):
        f = ir.render(replace(FLAT, out_of_plane_deg=tilt))
        r = int(round(float(np.nanmedian(f.rows))))
        lines.append(float(np.median(f.image[r - 3 : r + 4, 80:240].max(axis=0))))
    assert lines[1] < lines[0] - 20


def test_ground_truth_band_and_rows() -> None:
    f = ir.render(replace(FLAT, bone_depth_mm=15.0, bone_extent=(0.25, 0.75)))
    cols = np.flatnonzero(np.isfinite(f.rows))
    assert abs(cols[0] - 0.25 * 320) <= 1 and abs(cols[-1] - 0.75 * 320) <= 1
    assert np.allclose(f.rows[cols], 15.0 / 0.1 - 0.5)
    band = f.mask[:, cols].sum(axis=0)
    assert np.all(np.abs(band - 1.5 / 0.1) <= 1)  # 1.5 mm of 0.1 mm rows
    assert not f.mask[:, : cols[0]].any()
