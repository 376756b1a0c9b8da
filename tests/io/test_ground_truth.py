"""The ground-truth sidecar format: one writer, one reader, one key list."""

from __future__ import annotations

import numpy as np
import pytest

from usacq.io.ground_truth import (
    GROUND_TRUTH_KEYS,
    GroundTruthError,
    GroundTruthFrames,
    ground_truth_path,
    read_ground_truth,
    select_ground_truth,
    write_ground_truth,
)


def _truth(n: int = 4, h: int = 6, w: int = 11) -> GroundTruthFrames:
    rng = np.random.default_rng(0)
    rows = rng.uniform(0, h, (n, w))
    rows[0, :3] = np.nan
    return GroundTruthFrames(
        rng.random((n, h, w)) > 0.5,
        rng.random((n, h, w)) > 0.3,
        rows,
        np.array([-1, 2, 3, 0]),
        np.array([-1, 9, 10, 5]),
        np.linspace(1.0, 1.15, n),
        tilt_deg=10.0,
    )


def test_round_trip_and_subset(tmp_path):
    path = ground_truth_path(tmp_path / "sweep_001.igs.mha")
    assert path.name == "sweep_001.gt.npz"
    t = _truth()
    write_ground_truth(path, t)
    with np.load(path) as z:
        assert set(GROUND_TRUTH_KEYS) <= set(z.files)  # the readers' one key list
    back = read_ground_truth(path, expected_shape=(4, 6, 11))
    for key in ("bone_mask", "full_bone_mask", "g_left", "g_right", "timestamp"):
        np.testing.assert_array_equal(getattr(back, key), getattr(t, key))
    np.testing.assert_array_equal(np.isnan(back.bone_rows), np.isnan(t.bone_rows))
    assert back.tilt_deg == 10.0 and len(back) == 4
    part = select_ground_truth(back, [3, 1])
    assert len(part) == 2 and part.g_left.tolist() == [0, 2]
    with pytest.raises(GroundTruthError, match="belongs to another recording"):
        read_ground_truth(path, expected_shape=(5, 6, 11))


def test_inconsistent_records_are_refused():
    t = _truth()
    with pytest.raises(GroundTruthError, match=r"bone_rows: expected shape \(4, 11\)"):
        GroundTruthFrames(t.bone_mask, t.full_bone_mask, t.bone_rows[:, :5], t.g_left,
                          t.g_right, t.timestamp)
