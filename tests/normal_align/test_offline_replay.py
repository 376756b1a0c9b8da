"""``align-offline`` on a log of our own closed loop reproduces the online estimate.

The online loop refreshes the sensor offset from static free-air readings before it
touches (fast and precise protocols, twice for precise) and identifies the load by
least squares; the log keeps both, and the offline estimate replays them.
"""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from normal_align.estimate import calibrate, estimate_normal, estimate_rotation, refresh_offset
from normal_align.procedure import AlignmentProtocol
from usacq.cli import main
from usacq.io.alignment_log import (
    RotationCommand,
    RotationRecord,
    read_alignment_log,
    write_alignment_log,
)
from usacq.sim.trials import TrialSpec, run_trial

from .test_log_validation import FIG5

DEG = math.pi / 180


def _static_reading(log, offset_change):
    """A static free-air reading 0.3 s long at the first free-air pose, the sensor
    offset changed by ``offset_change`` N since the calibration."""
    cal = calibrate(log, "lstsq")
    pose = log.rotations[0].tcp2base[0]
    pred = cal.load.predict_sensor(pose[None], log.sensor2tcp)[0]
    t = np.arange(25) / 83.0
    rng = np.random.default_rng(0)
    f = pred + offset_change + rng.normal(0.0, 0.02, (25, 3))
    wrench = np.concatenate([f, np.zeros_like(f)], axis=1)
    cmd = RotationCommand("static_free_air", "z", 0.0, 0.0, 0.0, 0.0)
    return RotationRecord(cmd, np.array([0.0, 0.3]), np.stack([pose, pose]), t, wrench)


def test_a_static_free_air_reading_refreshes_the_offset_for_the_rotations_after_it(tmp_path):
    log = read_alignment_log(FIG5)
    drift = np.array([0.0, 0.12, -0.05])
    static = _static_reading(log, drift)
    free = tuple(r for r in log.rotations if r.command.kind == "free_air")
    contact = tuple(r for r in log.rotations if r.command.kind != "free_air")
    # The sensor drifted after the calibration: the contact rotations carry it.
    shifted = []
    cal = calibrate(log, "lstsq")
    for r in contact:
        w = r.wrench.copy()
        w[:, :3] += drift
        shifted.append(replace(r, wrench=w))
    with_static = replace(log, rotations=(*free, static, *shifted))
    path = write_alignment_log(tmp_path / "drift.h5", with_static)
    back = read_alignment_log(path)
    assert [r.command.kind for r in back.rotations][2] == "static_free_air"
    # The fastest method (least squares calibration); the replay is the same for all.
    method = "reaction-force"
    est = estimate_normal(back, method)
    refreshed, message = refresh_offset(cal, static, log.sensor2tcp)
    assert "refreshed by 12" in message or "refreshed by 13" in message  # |drift| 130 mN
    by_hand = {
        r.command.kind: estimate_rotation(
            r, refreshed, log.sensor2tcp, log.sensor_clock_offset, method
        )
        for r in shifted
    }
    for r in est.rotations:
        np.testing.assert_allclose(r.tcp2base, by_hand[r.kind].tcp2base, atol=1e-12)
    # The refresh matters: without it the drift biases the estimate.
    stale = estimate_normal(replace(back, rotations=(*free, *shifted)), method)
    assert math.degrees(stale.error) > math.degrees(est.error) + 0.5


def test_a_reading_that_shows_contact_is_not_used(tmp_path):
    log = read_alignment_log(FIG5)
    cal = calibrate(log, "lstsq")
    static = _static_reading(log, np.array([0.0, 0.0, 2.0]))
    same, message = refresh_offset(cal, static, log.sensor2tcp)
    assert same is cal and "skipped" in message


@pytest.mark.slow
@pytest.mark.parametrize(
    ("protocol", "scene", "calibrated"),
    [
        ("paper", "phantom_5", False),
        ("fast", "forearm", False),
        ("precise", "forearm", False),
        # the log says the sensor was calibrated: the verdict counts what such a sensor
        # leaves, offline too
        ("thorough", "phantom_10", True),
    ],
)
def test_offline_estimate_of_our_own_log_equals_the_online_one(
    protocol, scene, calibrated, tmp_path, capsys
):
    proto = getattr(AlignmentProtocol, protocol)()
    spec = TrialSpec(
        scene,
        "linear",
        seed=1,
        tilt_in=4 * DEG,
        tilt_out=-3 * DEG,
        protocol=proto,
        sensor_calibration=calibrated,
    )
    result, outcome = run_trial(spec, keep_log=True)
    assert outcome is not None
    path = write_alignment_log(tmp_path / "log.h5", outcome.log)
    assert main(["align-offline", str(path), "--method", proto.method, "--json"]) == 0
    offline = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(offline["normal_base"], outcome.estimate.normal_base, atol=1e-12)
    assert offline["error_deg"] == pytest.approx(result.online["e_normal"], abs=1e-9)
    assert offline["verdict"] == result.online["verdict"]
    online = {r.kind: r for r in outcome.estimate.rotations}
    for r in offline["rotations"]:
        assert math.radians(r["angle_deg"]) == pytest.approx(online[r["kind"]].angle, abs=1e-12)
        std = math.degrees(online[r["kind"]].quality.zero_crossing_std)
        assert r["quality"]["zero_crossing_std_deg"] == pytest.approx(std, rel=1e-9)
