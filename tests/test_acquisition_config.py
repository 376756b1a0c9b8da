"""Session configuration: defaults, units at the edge, every validation rule."""

import math

import pytest

from usacq.acquisition.config import ConfigError, load_config, parse_config


def test_defaults_and_unit_conversion():
    cfg = parse_config({"sweep": {"length_mm": 40, "speed_mm_s": 4}, "sim": {"tilt_in_deg": 3}})
    assert cfg.sweep.length == pytest.approx(0.040)
    assert cfg.sweep.speed == pytest.approx(0.004)
    assert cfg.sim.tilt_in == pytest.approx(math.radians(3))
    assert cfg.robot.backend == "sim" and cfg.image_source.port == 18944


def test_sweep_force_control_defaults_to_tracking():
    cfg = parse_config({})
    assert cfg.sweep.force_control == "tracking" and not cfg.sweep.normal_tracking
    assert cfg.sweep.start == "centered"
    cfg = parse_config({"sweep": {"force_control": "spring", "start": "contact"}})
    assert cfg.sweep.force_control == "spring" and cfg.sweep.start == "contact"
    cfg = parse_config({"sweep": {"normal_tracking": True}})
    assert cfg.sweep.normal_tracking


def test_live_and_mounting_sections():
    # [live] was documented and rejected as an unknown section
    cfg = parse_config(
        {
            "live": {"slicer_port": 18944},
            "mounting": {"sensor2tcp_mm": [0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, -150, 0, 0, 0, 1]},
            "probe": {"model": "convex"},
        }
    )
    assert cfg.live_port == 18944
    rig = cfg.rig()
    assert rig.probe.kind == "convex"
    assert rig.sensor2tcp[2, 3] == pytest.approx(-0.150)
    # without [mounting], the nominal set-up of the probe
    assert parse_config({}).rig().transform("sensor", "tcp")[2, 3] == pytest.approx(-0.200)
    with pytest.raises(ConfigError, match=r"mounting.tcp2flange_mm: expected 16 numbers"):
        parse_config({"mounting": {"tcp2flange_mm": [1, 2, 3]}})
    with pytest.raises(ConfigError, match=r"mounting.sensor2tcp_mm"):
        parse_config({"mounting": {"sensor2tcp_mm": [2, 0, 0, 0] * 3 + [0, 0, 0, 1]}})


def test_plugins_section():
    cfg = parse_config(
        {
            "plugins": {
                "enabled": ["normal_align"],
                "normal_align": {"protocol": "paper", "tilt_deg": 5},
            }
        }
    )
    assert cfg.plugins_enabled == ("normal_align",)
    assert cfg.plugin_settings["normal_align"]["protocol"] == "paper"


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"robt": {}}, r"unknown section\(s\) \['robt'\]"),
        ({"sweep": {"length": 50}}, r"sweep: unknown key\(s\) \['length'\]"),
        ({"sweep": {"length_mm": "fifty"}}, r"sweep.length_mm: expected a number, got 'fifty'"),
        ({"sweep": {"speed_mm_s": 0}}, r"sweep.speed_mm_s: expected >= 0.1, got 0"),
        # m/s typed where mm/s are asked: a 10,000 s sweep was accepted
        ({"sweep": {"speed_mm_s": 0.005}}, r"sweep.speed_mm_s: expected >= 0.1, got 0.005"),
        ({"sweep": {"length_mm": 0.05}}, r"sweep.length_mm: expected >= 1.0, got 0.05"),
        ({"sweep": {"force_n": 50}}, r"sweep.force_n: expected <= 20.0, got 50"),
        ({"sweep": {"direction": "z"}}, r"sweep.direction: expected one of \['x', 'y'\]"),
        ({"robot": {"backend": "ros"}}, r"robot.backend: expected one of"),
        ({"robot": {"port": 70000}}, r"robot.port: expected an integer in"),
        ({"probe": {"model": "phased"}}, r"probe.model: expected one of"),
        ({"plugins": {"enabled": "normal_align"}}, r"plugins.enabled: expected a list"),
        ({"plugins": {"normal_align": 3}}, r"plugins.normal_align: expected a table"),
        ({"sweep": 5}, r"sweep: expected a table"),
        ({"sweep": {"force_control": "pid"}}, r"sweep.force_control: expected one of"),
        ({"sweep": {"normal_tracking": "yes"}}, r"sweep.normal_tracking: expected true or false"),
        ({"sweep": {"start": "end"}}, r"sweep.start: expected one of \['centered', 'contact'\]"),
        (
            {"sweep": {"force_control": "spring", "normal_tracking": True}},
            r"sweep: SweepConfig.normal_tracking needs force_control = 'tracking'",
        ),
    ],
)
def test_validation_names_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(data, "lab.toml")


def test_file_errors(tmp_path):
    bad = tmp_path / "lab.toml"
    bad.write_text("[sweep\nlength_mm = 3\n")
    with pytest.raises(ConfigError, match=r"lab.toml: not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    good = tmp_path / "ok.toml"
    good.write_text('[sweep]\nlength_mm = 30\n[sim]\nscene = "leg"\n')
    assert load_config(good).sim.scene == "leg"


def test_image_calibration_in_mm():
    row = [1, 0, 0, -19, 0, 1, 0, 2, 0, 0, 1, 0, 0, 0, 0, 1]
    cfg = parse_config({"image_calibration": {"image2probe_mm": row}})
    assert cfg.image_calibration is not None
    assert cfg.image_calibration[0, 3] == pytest.approx(-0.019)
    with pytest.raises(ConfigError, match="image2probe_mm: expected 16 numbers"):
        parse_config({"image_calibration": {"image2probe_mm": [1, 2, 3]}})
    with pytest.raises(ConfigError, match="not orthonormal"):
        parse_config({"image_calibration": {"image2probe_mm": [2] + row[1:]}})


def test_mounting_force_coupling_is_read_checked_and_read_through():
    from usacq.acquisition import Session
    from usacq.devices.force_coupling import CoupledForceSensor

    p = [1, 0.002, -0.001, 0.002, 1, 0.003, -0.001, 0.003, 1]
    import numpy as np
    from scipy.spatial.transform import Rotation

    from usacq.rig import Rig

    m = Rig.nominal("linear").sensor2tcp.copy()
    m[:3, :3] = m[:3, :3] @ Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix()
    m[:3, 3] *= 1e3
    s2t = [float(v) for v in np.ravel(m)]
    cfg = parse_config({"mounting": {"force_coupling": p, "sensor2tcp_mm": s2t},
                        "sim": {"scene": "phantom_0"}})
    assert cfg.rig().force_coupling[0, 1] == pytest.approx(0.002)
    with Session.simulated(config=cfg) as session:
        # the simulator takes an identified [mounting] (usacq calibrate-sensor --sim)
        assert isinstance(session.sensor, CoupledForceSensor)
        assert session.rig.force_coupling[1, 2] == pytest.approx(0.003)
        assert session.rig.sensor2tcp[0, 2] == pytest.approx(cfg.sensor2tcp[0, 2])
        assert abs(session.rig.sensor2tcp[0, 2]) > 0.015  # not the nominal 0
    with Session.simulated(config=parse_config({})) as session:
        assert not isinstance(session.sensor, CoupledForceSensor)
    with pytest.raises(ConfigError, match=r"mounting.force_coupling: expected 9 numbers"):
        parse_config({"mounting": {"force_coupling": [1, 0, 0]}})
    with pytest.raises(ConfigError, match=r"mounting.force_coupling: expected a symmetric"):
        parse_config({"mounting": {"force_coupling": [1, 0.01, 0, 0, 1, 0, 0, 0, 1]}})
    with pytest.raises(ConfigError, match=r"mounting.force_coupling: an entry is 0.200 off"):
        parse_config({"mounting": {"force_coupling": [1.2, 0, 0, 0, 1, 0, 0, 0, 1]}})
