"""Frame sets (frames.npz): one key list shared by the generator and the readers."""

from __future__ import annotations

import numpy as np
import pytest

from usacq.io.frame_set import FrameSet, FrameSetError, frame_set_arrays, read_frame_set


def test_round_trip_and_spacing(tmp_path):
    rng = np.random.default_rng(1)
    images = rng.integers(0, 255, (3, 8, 10), dtype=np.uint8)
    masks = rng.random((3, 8, 10)) > 0.7
    meta = np.zeros(3, dtype=[("scene", "U8"), ("dx_mm", "f4"), ("dy_mm", "f4")])
    meta["dx_mm"], meta["dy_mm"] = 0.2, 0.1
    np.savez(tmp_path / "frames.npz", **frame_set_arrays(FrameSet(images, masks, None, meta)))
    fs = read_frame_set(tmp_path)  # the folder holding it
    np.testing.assert_array_equal(fs.images, images)
    np.testing.assert_array_equal(fs.masks, masks)
    assert fs.full_masks is None and len(fs) == 3
    np.testing.assert_allclose(fs.spacing, [[2e-4, 1e-4]] * 3, rtol=1e-6)
    assert np.isnan(FrameSet(images, masks).spacing).all()


def test_malformed_sets_name_file_and_key(tmp_path):
    np.savez(tmp_path / "a.npz", images=np.zeros((2, 4, 4), np.uint8))
    with pytest.raises(FrameSetError, match=r"a.npz: missing key\(s\) \['masks'\]"):
        read_frame_set(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", images=np.zeros((2, 4, 4), np.uint8), masks=np.zeros((2, 4, 5)))
    with pytest.raises(FrameSetError, match=r"b.npz: masks: shape \(2, 4, 5\) differs"):
        read_frame_set(tmp_path / "b.npz")
    with pytest.raises(FileNotFoundError):
        read_frame_set(tmp_path / "none.npz")
