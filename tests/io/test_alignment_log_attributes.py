"""Alignment-log attributes of the wrong type or shape: one AlignmentLogError naming the
field, never a traceback from a conversion."""

import re

import h5py
import numpy as np
import pytest

from usacq.io.alignment_log import AlignmentLogError, read_alignment_log


def _set(path, group, key, value):
    with h5py.File(path, "r+") as f:
        (f[group] if group else f).attrs[key] = value


R = "rotations/001"
#: (group, attribute, value, the message after "<group>.<attribute>: ").
BAD = [
    (R, "angular_velocity", "fast", "expected a number, got str 'fast'"),
    (R, "angular_velocity", np.array([0.25, 0.25]), r"expected a number, got an array of shape"),
    (R, "force_setpoint", "five", "expected a number"),
    (R, "force_setpoint", True, "expected a number, got bool"),
    (R, "start_angle", "a", "expected a number"),
    (R, "end_angle", "b", "expected a number"),
    (R, "kind", np.array([1, 2, 3]), "expected text, got an array"),
    (R, "axis", 1, "expected text"),
    (R, "back_and_forth", "yes", "expected a boolean"),
    (R, "back_and_forth", 2, "expected a boolean"),
    ("", "format_version", "three", "expected an integer, got str 'three'"),
    ("", "format_version", 2.7, r"expected an integer, got float 2\.7"),
    ("", "format", np.array([1, 2]), "not a usacq alignment log"),
    ("", "sensor_clock_offset", "zero", "expected a number"),
    ("probe", "length", "long", "expected a number"),
    ("probe", "face_radius", "flat", "expected a number"),
    ("probe", "kind", 3, "expected text"),
    ("attributes", "sensor_calibrated", "maybe", r"expected one of .*, got .maybe."),
]


@pytest.mark.parametrize(
    ("group", "key", "value", "match"), BAD, ids=[f"{g}.{k}={v!r}" for g, k, v, _ in BAD]
)
def test_an_attribute_of_the_wrong_type_names_the_field(path, group, key, value, match):
    _set(path, group, key, value)
    field = f"{group}.{key}" if group else key
    with pytest.raises(AlignmentLogError, match=rf"edited\.h5: {re.escape(field)}: {match}"):
        read_alignment_log(path)


@pytest.mark.parametrize("name", ["abc", "1", "0001", "01a"])
def test_a_rotation_group_not_named_nnn_is_refused(path, name):
    with h5py.File(path, "r+") as f:
        f.move("rotations/001", f"rotations/{name}")
    with pytest.raises(AlignmentLogError, match=rf"rotations/{name}: expected a group named NNN"):
        read_alignment_log(path)


def test_a_rotation_that_is_not_a_group_is_refused(path):
    with h5py.File(path, "r+") as f:
        f["rotations/099"] = np.zeros(3)
    with pytest.raises(AlignmentLogError, match=r"rotations/099: expected a group"):
        read_alignment_log(path)


def test_values_as_other_writers_store_them_still_read(path, original):
    """One-element arrays (MATLAB's scalars), an integral float version, 0/1 for a
    boolean, a NumPy bool and bytes for text read as their values."""
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 3.0
        f.attrs["sensor_clock_offset"] = np.array([float(f.attrs["sensor_clock_offset"])])
        g = f["rotations/001"]
        speed = float(g.attrs["angular_velocity"])
        g.attrs["angular_velocity"] = np.array([speed])
        g.attrs["back_and_forth"] = 0
        f["rotations/000"].attrs["back_and_forth"] = np.bool_(False)
        g.attrs["axis"] = np.bytes_(g.attrs["axis"].encode())
    back = read_alignment_log(path)
    ref = read_alignment_log(original)
    assert [r.command for r in back.rotations] == [r.command for r in ref.rotations]


def test_more_than_a_thousand_rotations_sort_by_number(path):
    """Groups sort by their number (1000 after 999), not as text."""
    with h5py.File(path, "r+") as f:
        n = len(f["rotations"])
        f.move(f"rotations/{n - 1:03d}", "rotations/1000")
        f.move("rotations/000", "rotations/999")
    back = read_alignment_log(path)
    assert [r.where for r in back.rotations][-2:] == ["rotations/999", "rotations/1000"]
