"""Input a detector can trust: implausible or swapped spacings refused, orientations honoured."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bone_eval.detectors import ClassicalDetector, detect_frames
from bone_eval.image_input import (
    check_spacing,
    orientation_flips,
    rows_from_canonical,
    speckle_size,
    to_canonical,
)
from bone_eval.metrics import lambda_c

from .conftest import bone_pose, simulator


def _detectors() -> list[Any]:
    dets: list[Any] = [ClassicalDetector()]
    try:
        from bone_eval.cnn import CNNDetector
    except ImportError:  # pragma: no cover - torch is in the test extra
        return dets
    dets.append(CNNDetector(device="cpu", num_threads=1))
    return dets


@pytest.fixture(scope="module")
def detectors() -> list[Any]:
    return _detectors()


@pytest.mark.parametrize("factor", [0.1, 7.0])
def test_both_detectors_refuse_an_implausible_spacing(
    detectors: list[Any], sim_frame: Any, factor: float
) -> None:
    """A spacing 10x too small or 7x too large used to pass and return no bone."""
    dx, dy = sim_frame.pixel_spacing
    bad = (dx * factor, dy * factor)
    for det in detectors:
        with pytest.raises(ValueError, match=r"spacing: d[xy] = .* mm per pixel is implausible"):
            det.detect(sim_frame.image, bad)
    with pytest.raises(ValueError, match="implausible"):
        detect_frames(detectors[0], sim_frame.image[None], bad)


def test_the_simulator_frames_pass_at_their_own_spacing(sim_frame: Any) -> None:
    assert check_spacing(sim_frame.pixel_spacing, sim_frame.image) == sim_frame.pixel_spacing


@pytest.fixture(scope="module")
def tall_frame() -> Any:
    """A 256-column, 512-row linear frame: 0.15 x 0.078 mm pixels (anisotropic by 1.9)."""
    return simulator(width=256, height=512).frame(bone_pose(0.0), 0.0)


def test_swapped_spacing_is_refused_where_the_speckle_tells(
    detectors: list[Any], tall_frame: Any
) -> None:
    dx, dy = tall_frame.pixel_spacing
    assert dx / dy > 1.5
    ax, lat = speckle_size(tall_frame.image)
    assert lat * dx > ax * dy  # lateral speckle longer than axial, in mm
    check_spacing((dx, dy), tall_frame.image)
    for det in detectors:
        with pytest.raises(ValueError, match=r"spacing: .* looks swapped"):
            det.detect(tall_frame.image, (dy, dx))


def test_speckle_size_of_a_blank_frame_is_undefined() -> None:
    ax, lat = speckle_size(np.zeros((64, 64)))
    assert math.isnan(ax) and math.isnan(lat)
    # no texture: the swap test cannot tell, and does not refuse
    assert check_spacing((1e-4, 3e-4), np.zeros((64, 64))) == (1e-4, 3e-4)


def test_orientation_flips_and_mapping_back() -> None:
    assert orientation_flips("MF") == (False, False)
    assert orientation_flips("MN") == (True, False)
    assert orientation_flips("uf") == (False, True)
    assert orientation_flips("UNA") == (True, True)
    assert orientation_flips("??") == (False, False)
    with pytest.raises(ValueError, match="orientation: expected a PLUS"):
        orientation_flips("XY")
    img = np.arange(12).reshape(3, 4)
    assert np.array_equal(to_canonical(img, "UN"), img[::-1, ::-1])
    rows = np.array([0.0, 1.0, np.nan, 2.0])
    back = rows_from_canonical(rows, 3, "UN")
    np.testing.assert_array_equal(back, [0.0, np.nan, 1.0, 2.0])


@pytest.mark.parametrize("orientation", ["MN", "UN", "UF"])
def test_a_flipped_frame_is_detected_in_its_stored_orientation(
    sim_frame: Any, orientation: str
) -> None:
    """A vertically flipped frame silently scored 0; with its orientation it scores as MF."""
    flip_rows, flip_cols = orientation_flips(orientation)

    def stored(a: np.ndarray) -> np.ndarray:
        a = a[::-1] if flip_rows else a
        return np.ascontiguousarray(a[:, ::-1] if flip_cols else a)

    det = ClassicalDetector()
    img, gt = stored(sim_frame.image), stored(sim_frame.full_bone_mask)
    sp = sim_frame.pixel_spacing
    ref = lambda_c(det.detect(sim_frame.image, sp), sim_frame.full_bone_mask)
    rows = det.detect(img, sp, orientation=orientation)
    assert lambda_c(rows, gt) == pytest.approx(ref, abs=0.02) and ref > 0.9
    framed = detect_frames(det, img[None], sp, orientation=orientation)[0]
    np.testing.assert_allclose(framed, rows)
    if flip_rows:  # read as MF, the flipped frame has its bone upside down
        assert lambda_c(det.detect(img, sp), gt) < 0.5


def test_tilt_study_honours_the_sweep_orientation(tmp_path: Path, write_sim_sweep: Any) -> None:
    from bone_eval.tilt_study import tilt_study
    from usacq.io.sequence import read_sequence

    mf = write_sim_sweep(tmp_path / "mf_tilt00.igs.mha", 0, 2)
    mn = write_sim_sweep(tmp_path / "mn_tilt00.igs.mha", 0, 2, orientation="MN")
    assert read_sequence(mn).header.image_orientation == "MN"
    a = tilt_study([mf], progress=False)
    b = tilt_study([mn], progress=False)
    la = [f.lambda_c for f in a.frames]
    lb = [f.lambda_c for f in b.frames]
    assert min(la) > 0.9
    np.testing.assert_allclose(lb, la, atol=0.02)
