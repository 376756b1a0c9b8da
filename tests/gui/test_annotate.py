"""The annotation view's logic: drawing, propagation along the sweep, correction, saving."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bone_eval.annotations import load_annotations
from usacq.gui.annotate import SweepAnnotation, annotation_path, overlay_svg, track_line
from usacq.io.sequence import SequenceHeader, TrackedFrame, read_sequence, write_sequence

N, H, W = 11, 128, 100
DX, DY = 2e-4, 1e-4  # m


def true_rows(k: int) -> np.ndarray:
    """The bone line of frame k: sloped, moving 0.6 rows deeper per frame."""
    return 60.0 + 0.6 * k + 0.05 * np.arange(W)


def frame_image(k: int, rng: np.random.Generator, blob: bool = False) -> np.ndarray:
    img = rng.rayleigh(25.0, (H, W))  # speckle
    rr = np.arange(H)[:, None]
    r = true_rows(k)[None, :]
    img += 170.0 * np.exp(-0.5 * ((rr - r) / 1.0) ** 2)  # the echo, ~0.2 mm thick
    img[rr > r + 3] *= 0.15  # its shadow
    if blob:  # a bright speckle spot 4 rows above the line, 3 columns wide
        img[np.floor(true_rows(k)[40:43] - 4).astype(int), np.arange(40, 43)] = 255.0
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    frames = [
        TrackedFrame(image=frame_image(k, rng, blob=k == 7), timestamp=0.1 * k, frame_number=k)
        for k in range(N)
    ]
    return write_sequence(
        tmp_path / "sweep_002.igs.mha", frames, SequenceHeader(element_spacing=(DX, DY))
    )


def test_propagation_follows_the_echo_to_the_neighbours(sweep: Path) -> None:
    ann = SweepAnnotation.open(sweep)
    assert ann.path == annotation_path(sweep) == sweep.with_name("sweep_002.bone.json")
    for c in (2, 50, 97):
        ann.add_point(5, c, true_rows(5)[c])
    assert ann.state == {5: "drawn"}
    written = ann.propagate(5, count=5)
    assert written == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10]
    for k in written:
        err = np.abs(ann.rows(k)[2:98] - true_rows(k)[2:98])
        assert ann.state[k] == "propagated" and np.nanmax(err) < 1.0, (k, np.nanmax(err))
    # the line moved 3 rows over 5 frames: copying it would be 3 rows off
    assert np.nanmax(np.abs(ann.rows(5)[2:98] - true_rows(10)[2:98])) > 2.5
    # the bright spot in frame 7 does not pull the line up
    assert np.all(np.abs(ann.rows(7)[40:43] - true_rows(7)[40:43]) < 1.0)


def test_propagation_never_overwrites_a_frame_drawn_by_hand(sweep: Path) -> None:
    ann = SweepAnnotation.open(sweep)
    ann.set_line(5, [[0, true_rows(5)[0]], [99, true_rows(5)[99]]])
    ann.set_line(8, [[10, 20.0], [30, 20.0]])  # a deliberate other line
    ann.mark_no_bone(2)
    assert ann.propagate(5, count=5) == [3, 4, 6, 7]
    assert np.allclose(ann.rows(8)[10:31], 20.0) and ann.state[2] == "no bone"
    with pytest.raises(ValueError, match="frame 0 has no line"):
        ann.propagate(0)


def test_correcting_a_propagated_frame(sweep: Path) -> None:
    ann = SweepAnnotation.open(sweep)
    ann.set_line(5, np.column_stack([[2, 50, 97], true_rows(5)[[2, 50, 97]]]))
    ann.propagate(5, count=2, direction="forward")
    before = ann.lines[7][0].copy()
    c, r = before[3]
    ann.add_point(7, c + 1, r + 4)  # near a control point: moves it
    assert ann.state[7] == "drawn" and len(ann.lines[7][0]) == len(before)
    assert np.allclose(ann.lines[7][0][3], [c + 1, r + 4])
    ann.add_point(7, 60.5, 10.0, new_line=True)  # a second bone, shallower
    ann.add_point(7, 70.5, 10.0)
    assert len(ann.lines[7]) == 2 and ann.rows(7)[65] == pytest.approx(10.0)
    assert 'stroke="#00e5ff"' in overlay_svg(ann, 7) and "#ffb300" in overlay_svg(ann, 6)
    with pytest.raises(ValueError, match="outside the 100 x 128 frame"):
        ann.add_point(7, 120, 5)
    ann.clear(6)
    assert 6 not in ann.lines and "1 propagated" not in ann.summary()


def test_saved_annotation_is_the_sweeps_ground_truth(sweep: Path) -> None:
    ann = SweepAnnotation.open(sweep)
    ann.set_line(5, np.column_stack([[2, 50, 97], true_rows(5)[[2, 50, 97]]]))
    ann.propagate(5, count=3)
    ann.mark_no_bone(0)
    out = ann.save()
    seq = read_sequence(sweep)
    gt = load_annotations(out, seq)
    assert gt.annotated.tolist() == [k == 0 or 2 <= k <= 8 for k in range(N)]
    assert np.allclose(gt.bone_rows[6], ann.rows(6), equal_nan=True)
    assert not gt.bone_mask[0].any()
    # reopened, it can be corrected further
    again = SweepAnnotation.open(sweep)
    assert again.state[0] == "no bone" and again.state[6] == "drawn"
    assert np.allclose(again.rows(6), ann.rows(6), equal_nan=True)


def test_track_line_checks_its_input() -> None:
    with pytest.raises(ValueError, match=r"rows: expected \(4,\)"):
        track_line(np.zeros((5, 4)), np.zeros(3), (DX, DY))
    assert np.isnan(track_line(np.zeros((5, 4)), np.full(4, np.nan), (DX, DY))).all()
