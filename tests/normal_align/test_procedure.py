"""The closed loop on the simulator, through the device interfaces only."""

import json
import math
import re

import numpy as np
import pytest

from normal_align.plugin import NormalAlignPlugin
from normal_align.procedure import (
    AlignmentProtocol,
    align,
    calibrate_in_free_air,
    repeat_differently,
)
from usacq.cli import main
from usacq.plugins import PluginHost, SweepContext
from usacq.rig import Rig
from usacq.sim.effects import SimEffects
from usacq.sim.trials import TrialSpec, run_trial
from usacq.sim.world import SimWorld

DEG = math.pi / 180
# The closed-loop accuracy tests use the default simulator without the sensor
# mounting error and cross-talk, which no force-only method can fully remove (see
# test_mounting_error_is_estimated_in_free_air and docs/results/alignment.md).
TRUE_MOUNT = SimEffects(ft_mount_error=0.0, ft_crosstalk=0.0)


def test_precise_protocol_aligns_on_a_flat_phantom():
    spec = TrialSpec(
        "phantom_0",
        "linear",
        seed=3,
        tilt_in=5 * DEG,
        tilt_out=-4 * DEG,
        protocol=AlignmentProtocol.precise(),
        effects=TRUE_MOUNT,
    )
    result, outcome = run_trial(spec, keep_log=True)
    assert result.online["e_normal"] < 1.0
    assert outcome is not None
    # "ok", or "repeat" only for the systematic terms a repeat cannot shrink (M8: the
    # sensor is read through its nominal mounting, so the verdict counts a holder good
    # to a degree and does not vouch for 1 deg).
    for rot in outcome.estimate.rotations:
        assert rot.quality.verdict == "ok" or not rot.details["repeat_helps"], rot.quality
    kinds = [r.command.kind for r in outcome.log.rotations]
    assert kinds.count("free_air") == 2 and "out_of_plane" in kinds and "in_plane" in kinds
    assert outcome.log.true_normal_base is not None


@pytest.mark.slow
def test_thorough_protocol_refines_twice_from_free_air_and_shrinks_the_error():
    """Each refinement starts in free air (the offset reading after the 10 mm lift holds
    no contact force) and leaves a fraction of the error of the pass before it; the
    default simulator, sensor errors included, calibrated once (docs/results/
    alignment_calibrated.md: 0.2 deg on average over the phantoms)."""
    from normal_align.estimate import calibrate, partial_normal_error

    spec = TrialSpec("phantom_10", "convex", seed=7, tilt_in=-6 * DEG, tilt_out=5 * DEG,
                     protocol=AlignmentProtocol.thorough(), sensor_calibration=True)
    result, outcome = run_trial(spec, keep_log=True)
    assert outcome is not None
    log = outcome.log
    static = [r for r in log.rotations if r.command.kind == "static_free_air"]
    assert len(static) == 3
    cal = calibrate(log, "improved")
    for rec in static:
        pose = rec.tcp2base[rec.tcp2base.shape[0] // 2]
        pred = cal.load.predict_sensor(pose[None], cal.sensor2tcp)[0]
        # what is left is noise and drift (tens of mN), no contact (0.1-0.2 N at 3 mm)
        assert np.linalg.norm(rec.wrench[:, :3].mean(axis=0) - pred) < 0.05
        assert rec.wrench_time[-1] - rec.wrench_time[0] > 1.3  # the 1.5 s reading
    # the first pass and the two refinements, repeats aside
    per_pass = {}
    for rec in log.rotations:
        if rec.command.kind == "out_of_plane":
            per_pass.setdefault(round(math.degrees(abs(rec.command.start_angle))), []).append(rec)
    assert set(per_pass) == {3, 6} and len(per_pass[3]) >= 2
    errors = [math.degrees(partial_normal_error(e, log.true_normal_base))
              for e in outcome.estimate.rotations]
    assert max(errors) < 0.5 and result.online["e_normal"] < 0.5
    assert result.online["duration"] < 42.0  # under the paper protocol's time
    # The last refinement touched within 0.4 deg of its crossings, and the sensor is
    # calibrated: the verdict vouches for 1 deg (M8; before it, no alignment was "ok").
    assert result.online["verdict"] == "ok", [r.quality.reasons for r in outcome.estimate.rotations]


def test_fast_protocol_meets_its_time_target_near_its_claimed_accuracy():
    # docs/results/alignment.md: 11.6 s on average (target 12 s), normal error 1.14 deg
    # on average; this start needs no repeat
    spec = TrialSpec(
        "phantom_0",
        "linear",
        seed=3,
        tilt_in=5 * DEG,
        tilt_out=-4 * DEG,
        protocol=AlignmentProtocol.fast(),
        effects=TRUE_MOUNT,
    )
    result, _ = run_trial(spec)
    assert result.online["duration"] < 12.0
    assert result.online["e_normal"] < 2.0


@pytest.mark.parametrize(
    "velocity, repeat",
    [
        # the clipped sweep's estimate lands within reach: the repeat sweeps 1.5 x the
        # +-3 deg repeat range about it, the other way
        (0.15, (4.5, -4.5)),
        # faster, it is extrapolated beyond reach (-11.4 deg): back to the start, and the
        # whole +-6 deg range again, 1.5 x wider, the other way
        (None, (9.0, -9.0)),
    ],
)
def test_a_clipped_sweep_is_repeated_wider_and_the_other_way(velocity, repeat):
    # 7.5 deg in plane is beyond the +-6 deg sweep: its zero crossing is extrapolated
    # (a clipped sweep, not the model's shape) and the verdict asks for a repeat
    spec = TrialSpec(
        "phantom_0",
        "linear",
        seed=3,
        tilt_in=7.5 * DEG,
        tilt_out=0.0,
        protocol=AlignmentProtocol.fast(
            **({"angular_velocity": velocity} if velocity is not None else {})
        ),
        effects=TRUE_MOUNT,
    )
    result, outcome = run_trial(spec, keep_log=True)
    assert outcome is not None and result.online["repeats"] == 1
    in_plane = [r.command for r in outcome.log.rotations if r.command.kind == "in_plane"]
    assert len(in_plane) == 2
    assert (in_plane[0].start_angle, in_plane[0].end_angle) == pytest.approx((-6 * DEG, 6 * DEG))
    assert (in_plane[1].start_angle, in_plane[1].end_angle) == pytest.approx(
        (repeat[0] * DEG, repeat[1] * DEG)
    )
    assert result.online["e_normal"] < 1.5


def test_repeat_differently_widens_and_reverses():
    assert repeat_differently((-6 * DEG, 6 * DEG)) == pytest.approx((9 * DEG, -9 * DEG))
    assert repeat_differently((-15 * DEG, 10 * DEG)) == pytest.approx((15 * DEG, -20 * DEG))
    assert repeat_differently((2 * DEG, -4 * DEG), widen=2.0) == pytest.approx((-8 * DEG, 4 * DEG))


def test_paper_protocol_lands_in_the_papers_error_band():
    # Benign scene; the paper reports 2.5 +- 1.3 deg (out) and 1.0 +- 0.7 deg (in).
    spec = TrialSpec(
        "phantom_0",
        "linear",
        seed=1,
        tilt_in=-5 * DEG,
        tilt_out=3 * DEG,
        protocol=AlignmentProtocol.paper(angular_velocity=0.05),
    )
    result, _ = run_trial(spec)
    assert result.online["e_out"] < 2.5 + 2 * 1.3
    assert result.online["e_in"] < 1.0 + 2 * 0.7


def test_same_seed_same_result():
    spec = TrialSpec(
        "phantom_5",
        "convex",
        seed=11,
        tilt_in=3 * DEG,
        protocol=AlignmentProtocol.fast(rotations=("out_of_plane",)),
    )
    a, _ = run_trial(spec)
    b, _ = run_trial(spec)
    assert a.online == b.online


def test_requested_tilt_is_reached():
    world = SimWorld.create(
        "phantom_5", "linear", seed=2, tilt_in=4 * DEG, clearance=0.03, effects=TRUE_MOUNT
    )
    cal, free = calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange
    )
    out = align(
        world.robot,
        world.sensor,
        cal,
        world.probe,
        world.sensor2tcp,
        world.tcp2flange,
        AlignmentProtocol.fast(tilt=10 * DEG, tilt_axis="x"),
        free_air_records=free,
    )
    z = world.robot.true_pose()[:3, 2]
    tilt = math.degrees(math.acos(np.clip(-z @ world.true_normal_base(), -1, 1)))
    assert tilt == pytest.approx(10.0, abs=1.5)
    assert out.duration > 0


def test_protocol_validation():
    with pytest.raises(ValueError, match="rotations beyond"):
        AlignmentProtocol(out_of_plane_range=(-40 * DEG, 10 * DEG))
    with pytest.raises(ValueError, match="angular_velocity"):
        AlignmentProtocol(angular_velocity=0.0)
    with pytest.raises(ValueError, match="rotations: expected"):
        AlignmentProtocol(rotations=("sideways",))
    with pytest.raises(ValueError, match="repeat_range"):
        AlignmentProtocol(repeat_range=0.0)
    with pytest.raises(ValueError, match="refine_passes: expected an int 1..5"):
        AlignmentProtocol(refine=True, refine_passes=0)
    with pytest.raises(ValueError, match="refresh_time: expected"):
        AlignmentProtocol(refresh_time=0.0)
    with pytest.raises(ValueError, match="lift: expected 0 < lift <= 0.1 m"):
        AlignmentProtocol(lift=-0.01)
    # what the GUI draws: two rotations per pass, repeats aside
    assert [p.contact_rotations for p in (AlignmentProtocol.fast(), AlignmentProtocol.precise(),
            AlignmentProtocol.thorough(), AlignmentProtocol.paper(rotations=("in_plane",)))] \
        == [2, 4, 6, 1]


def test_plugin_aligns_before_the_sweep(tmp_path):
    world = SimWorld.create(
        "phantom_0", "linear", seed=4, tilt_out=3 * DEG, clearance=0.002, effects=TRUE_MOUNT
    )
    host = PluginHost(plugins=[NormalAlignPlugin()])
    ctx = SweepContext(
        robot=world.robot,
        sensor=world.sensor,
        settings={"normal_align": {"protocol": "fast", "lift": 0.03}},
        output_dir=str(tmp_path),
        extras={
            "rig": Rig(world.probe, world.sensor2tcp, world.tcp2flange),
            "force_setpoint": 4.0,
            "true_normal_base": world.true_normal_base(),
        },
    )
    host.call("before_sweep", ctx)
    res = ctx.results["normal_align"]
    assert res["outcome"].estimate.error < 2 * DEG
    assert (tmp_path / "alignment_001.h5").is_file()
    # a session names the log after its sweep: the plugin writes it there, not over
    # alignment_001.h5 again (a second sweep into the folder overwrote the first's log)
    first = (tmp_path / "alignment_001.h5").read_bytes()
    ctx.extras["alignment_log"] = str(tmp_path / "alignment_007.h5")
    host.call("before_sweep", ctx)
    assert ctx.results["normal_align"]["log_path"] == str(tmp_path / "alignment_007.h5")
    assert (tmp_path / "alignment_007.h5").is_file()
    assert (tmp_path / "alignment_001.h5").read_bytes() == first
    # the sweep's setpoint is the alignment's: one source
    contact = [
        r for r in res["outcome"].log.rotations if r.command.kind in ("out_of_plane", "in_plane")
    ]
    assert contact and all(r.command.force_setpoint == 4.0 for r in contact)
    with pytest.raises(ValueError, match=r"force: the contact force has one source.*force_n"):
        NormalAlignPlugin.protocol_from_settings({"force": 5.0})
    with pytest.raises(ValueError, match="unknown setting"):
        NormalAlignPlugin.protocol_from_settings({"speed": 1})
    assert NormalAlignPlugin.protocol_from_settings({"protocol": "precise"}).refine
    assert NormalAlignPlugin.protocol_from_settings({}).refine  # precise by default
    assert NormalAlignPlugin.protocol_from_settings({"protocol": "thorough"}).refine_passes == 2


def test_cli_align_sim_json(tmp_path, capsys):
    log = tmp_path / "a.h5"
    assert main(["align", "--sim", "phantom_0", "--json", "--out", str(log)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["protocol"] == "precise"
    # Default effects, mounting error included: within the paper's error band.
    assert d["e_normal"] < 2.5 + 2 * 1.3 and log.is_file()
    assert main(["align-offline", str(log), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["verdict"] == d["verdict"]  # as online
    assert main(["align", "--sim", "mars"]) == 2
    assert "unknown scene 'mars'" in capsys.readouterr().err


def test_mounting_error_is_estimated_in_free_air():
    from scipy.spatial.transform import Rotation

    effects = SimEffects.ideal()
    effects = SimEffects(**{**effects.as_dict(), "ft_mount_error": 1.5 * DEG})
    world = SimWorld.create("phantom_5", "linear", seed=2, clearance=0.03, effects=effects)
    cal, _ = calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange
    )
    true = Rotation.from_matrix(world.sensor2tcp[:3, :3].T @ world.sensor._r_s2t).as_rotvec()
    est = Rotation.from_matrix(world.sensor2tcp[:3, :3].T @ cal.sensor2tcp[:3, :3]).as_rotvec()
    assert np.linalg.norm(true) > 1.0 * DEG
    np.testing.assert_allclose(est, true, atol=0.1 * DEG)
    # ... and the alignment then removes the leak of the axial force.
    spec = TrialSpec(
        "phantom_5",
        "linear",
        seed=2,
        tilt_in=-4 * DEG,
        tilt_out=3 * DEG,
        protocol=AlignmentProtocol.fast(),
        effects=effects,
    )
    improved, _ = run_trial(spec)
    paper, _ = run_trial(TrialSpec(**{**spec.__dict__, "protocol": AlignmentProtocol.paper()}))
    assert improved.online["e_normal"] < 0.3
    assert paper.online["e_normal"] > 2 * improved.online["e_normal"]


def test_a_normal_far_from_where_the_probe_touched_is_refused_before_it_moves(monkeypatch):
    import normal_align.procedure as procedure

    # Two rotations that disagree compose to a normal 40 deg off (on the simulator a
    # benchmark trial once turned the probe 32 deg on such a normal, pressing on the limb,
    # before the arm's joint limits stopped it)
    off = np.array([math.sin(40 * DEG), 0.0, math.cos(40 * DEG)])
    monkeypatch.setattr(procedure, "_rotation_pass", lambda *_a, **_k: ({}, 0))
    monkeypatch.setattr(procedure, "compose_normal", lambda *_a: off)
    world = SimWorld.create("phantom_0", "linear", seed=1)
    cal, free = calibrate_in_free_air(
        world.robot, world.sensor, world.probe, world.sensor2tcp, world.tcp2flange
    )
    with pytest.raises(procedure.AlignmentError, match=r"40\.0 deg from the probe axis"):
        align(
            world.robot,
            world.sensor,
            cal,
            world.probe,
            world.sensor2tcp,
            world.tcp2flange,
            AlignmentProtocol.fast(),
            0.0,
            free,
        )
    axis = -world.robot.true_pose()[:3, 2]
    assert math.degrees(math.acos(min(1.0, axis @ np.array([0.0, 0.0, 1.0])))) < 1.0


def test_cli_align_says_in_one_line_why_it_stopped(monkeypatch, capsys):
    import normal_align.procedure as procedure

    off = np.array([math.sin(40 * DEG), 0.0, math.cos(40 * DEG)])
    monkeypatch.setattr(procedure, "_rotation_pass", lambda *_a, **_k: ({}, 0))
    monkeypatch.setattr(procedure, "compose_normal", lambda *_a: off)
    assert main(["align", "--sim", "phantom_0", "--protocol", "fast"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    # 40 deg from vertical; the command's default start is tilted a few degrees
    said = r"usacq align: the estimated normal is 3\d\.\d deg from the probe axis"
    assert re.match(said, err[-1])
    assert not any("Traceback" in line for line in err)
