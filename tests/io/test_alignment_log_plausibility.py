"""Alignment logs that read but cannot be what was recorded: streams that do not
overlap, rotations that do not rotate or not about their axis, values in the wrong
unit.  Each is one AlignmentLogError naming the rotation or field as the file names it."""

import h5py
import numpy as np
import pytest

from usacq.cli import main
from usacq.io.alignment_log import AlignmentLogError, read_alignment_log, write_alignment_log
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log


def _edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


def _shift_clock(path, delta):
    """Move the sensor clock by ``delta`` s against the robot's."""
    with h5py.File(path, "r+") as f:
        f.attrs["sensor_clock_offset"] = float(f.attrs["sensor_clock_offset"]) + delta


def _one_line_exit_2(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and "records[" not in err
    return err.splitlines()[-1]


@pytest.mark.parametrize("offset", [1000.0, -1000.0])
def test_a_clock_offset_that_puts_the_forces_outside_the_poses_names_the_rotation(
    path, capsys, offset
):
    _shift_clock(path, offset)
    with pytest.raises(AlignmentLogError, match=r"rotations/000/wrench_time: the force samples "
                       r"cover 0% of the pose time span"):
        read_alignment_log(path)
    line = _one_line_exit_2(["align-offline", str(path)], capsys)
    assert "rotations/000/wrench_time" in line and "sensor_clock_offset" in line


def test_streams_that_overlap_on_less_than_half_the_rotation_are_refused(path):
    with h5py.File(path, "r") as f:
        t = f["rotations/000/pose_time"][()]
    shift = 0.6 * (t[-1] - t[0])
    _shift_clock(path, shift)
    with pytest.raises(AlignmentLogError, match=r"rotations/000/wrench_time: .*cover 4\d%"):
        read_alignment_log(path)


def test_a_small_clock_offset_still_reads(path):
    before = read_alignment_log(path).sensor_clock_offset
    _shift_clock(path, 0.05)
    assert read_alignment_log(path).sensor_clock_offset == pytest.approx(before + 0.05)


def test_a_refused_rotation_is_named_by_its_group_when_the_numbers_have_a_gap(tmp_path):
    """A log with rotations/001 deleted: the contact rotation is rotations/002 in the
    file, though it is the second rotation read."""
    from dataclasses import replace

    log = synthesize_log(SyntheticLogConfig(), seed=3)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # z_tcp out of the tissue
    s2t = flip @ log.sensor2tcp
    s2t[:3, 3] = 0.0
    recs = tuple(replace(r, tcp2base=r.tcp2base @ flip) for r in log.rotations)
    p = write_alignment_log(tmp_path / "gap.h5", replace(log, sensor2tcp=s2t, rotations=recs))
    _edit(p, lambda f: f.__delitem__("rotations/001"))
    with pytest.raises(AlignmentLogError, match=r"gap\.h5: rotations/002: the axial reaction"):
        read_alignment_log(p)


def _hold_still(f, key):
    g = f[f"{key}/tcp2base"]
    g[...] = np.repeat(g[:1], g.shape[0], axis=0)


@pytest.mark.parametrize("key", ["rotations/002", "rotations/003"])
def test_a_contact_rotation_with_static_poses_is_refused_naming_it(path, capfd, key):
    """Static poses gave LAPACK's own DLASCL line and 'SVD did not converge' naming no
    field; the log is refused at read time."""
    _edit(path, lambda f: _hold_still(f, key))
    with pytest.raises(AlignmentLogError, match=rf"{key}: the \w+ rotation sweeps 0 deg"):
        read_alignment_log(path)
    assert main(["align-offline", str(path)]) == 2
    out, err = capfd.readouterr()
    assert "DLASCL" not in out + err and "SVD" not in out + err and "Traceback" not in err
    assert f"{key}: " in err.strip().splitlines()[-1]


def test_a_contact_rotation_that_hardly_turns_is_refused_in_memory_too(original):
    """estimate_normal checks the same on a log built in memory, naming the record."""
    from dataclasses import replace

    from normal_align.estimate import estimate_normal

    log = read_alignment_log(original)
    rec = log.rotation("in_plane")
    still = replace(rec, tcp2base=np.repeat(rec.tcp2base[:1], rec.tcp2base.shape[0], axis=0))
    rots = tuple(still if r is rec else r for r in log.rotations)
    with pytest.raises(ValueError, match=r"rotations/003: the in_plane rotation sweeps 0 deg"):
        estimate_normal(replace(log, rotations=rots), "reaction-force")


def _scale(f, key, factor, rows=slice(None), cols=slice(None)):
    d = f[key]
    d[rows, cols] = d[rows, cols] * factor


def _all_rotations(f, fn):
    for g in f["rotations"].values():
        fn(g)


UNITS = [
    (
        "forces in mN",
        lambda f: _all_rotations(f, lambda g: _scale(g.file, g.name + "/wrench", 1000.0)),
        r"rotations/000/wrench: median force .* N in free air .*at most 200 N; mN given as N\?",
    ),
    (
        "contact forces in mN",
        lambda f: _scale(f, "rotations/002/wrench", 1000.0, cols=slice(0, 3)),
        r"rotations/002/wrench: median force .* N in contact .*at most 1000 N; mN given as N\?",
    ),
    (
        "torques in N mm",
        lambda f: _scale(f, "rotations/002/wrench", 1000.0, cols=slice(3, 6)),
        r"rotations/002/wrench: median torque .* N m .*N mm given as N m\?",
    ),
    (
        "sensor2tcp in mm",
        lambda f: _scale(f, "sensor2tcp", 1000.0, rows=slice(0, 3), cols=3),
        r"sensor2tcp: translation 200 m long; translations are in metres",
    ),
    (
        "tcp2flange in mm",
        lambda f: _scale(f, "tcp2flange", 1000.0, rows=slice(0, 3), cols=3),
        r"tcp2flange: translation .* m long; translations are in metres",
    ),
    (
        "poses in mm",
        lambda f: _all_rotations(f, lambda g: _scale_poses(g.file, g.name + "/tcp2base", 1000.0)),
        r"rotations/000/tcp2base: the TCP lies up to .* m from the base origin; translations "
        r"are in metres",
    ),
    (
        "setpoint in mN",
        lambda f: f["rotations/002"].attrs.__setitem__("force_setpoint", 5000.0),
        r"rotations/002\.force_setpoint: 5000 N, but a contact rotation \(out_of_plane\) holds "
        r"a force > 0 and at most 100 N \(mN given as N\?\)",
    ),
    (
        "no setpoint in contact",
        lambda f: f["rotations/003"].attrs.__setitem__("force_setpoint", 0.0),
        r"rotations/003\.force_setpoint: 0 N, but a contact rotation \(in_plane\) holds",
    ),
    (
        "a setpoint in free air",
        lambda f: f["rotations/000"].attrs.__setitem__("force_setpoint", 5.0),
        r"rotations/000\.force_setpoint: expected 0 N for a free_air rotation",
    ),
]


def _scale_poses(f, key, factor):
    d = f[key][()]
    d[:, :3, 3] *= factor
    f[key][...] = d


@pytest.mark.parametrize(("edit", "match"), [u[1:] for u in UNITS], ids=[u[0] for u in UNITS])
def test_a_value_in_the_wrong_unit_is_refused(path, capsys, edit, match):
    _edit(path, edit)
    with pytest.raises(AlignmentLogError, match=match):
        read_alignment_log(path)
    assert match.split(":")[0].replace("\\", "") in _one_line_exit_2(
        ["align-offline", str(path)], capsys
    )


@pytest.mark.parametrize(
    ("key", "axis", "main"),
    [("rotations/002", "y", "x"), ("rotations/003", "x", "y"), ("rotations/000", "z", "x")],
)
def test_an_axis_the_poses_do_not_rotate_about_is_refused(path, capsys, key, axis, main):
    """A contact rotation about x_tcp declared about y_tcp was read, and estimated with
    R^2 -0.007 (exit 0)."""
    _edit(path, lambda f: f[key].attrs.__setitem__("axis", axis))
    with pytest.raises(
        AlignmentLogError,
        match=rf"{key}\.axis: the poses rotate mainly about {main}_tcp, not the declared "
        rf"{axis}_tcp",
    ):
        read_alignment_log(path)
    assert f"{key}.axis" in _one_line_exit_2(["align-offline", str(path)], capsys)


def test_a_rotation_with_some_wobble_about_another_axis_still_reads(path):
    """30 % of the angle about y_tcp on top of the rotation about x_tcp (far more than a
    robot's error) is still a rotation about x_tcp."""
    from scipy.spatial.transform import Rotation

    def wobble(f):
        d = f["rotations/002/tcp2base"]
        poses = d[()]
        r0 = poses[0, :3, :3]
        rel = Rotation.from_matrix(np.einsum("ji,njk->nik", r0, poses[:, :3, :3]))
        phi = rel.as_rotvec()[:, 0]
        extra = Rotation.from_rotvec(np.outer(0.3 * phi, [0.0, 1.0, 0.0]))
        poses[:, :3, :3] = np.einsum("ij,njk->nik", r0, (rel * extra).as_matrix())
        d[...] = poses

    _edit(path, wobble)
    assert read_alignment_log(path).rotations[2].command.axis == "x"


def test_a_wrong_axis_is_refused_in_memory_too(original):
    from dataclasses import replace

    from normal_align.estimate import estimate_normal

    log = read_alignment_log(original)
    rec = log.rotation("out_of_plane")
    wrong = replace(rec, command=replace(rec.command, axis="y"))
    rots = tuple(wrong if r is rec else r for r in log.rotations)
    with pytest.raises(ValueError, match=r"rotations/002\.axis: the poses rotate mainly about x"):
        estimate_normal(replace(log, rotations=rots), "reaction-force")
