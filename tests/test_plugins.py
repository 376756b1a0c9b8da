"""Plugin discovery through entry points, failure isolation, hook calls."""

import math
import re

import pytest

from usacq.plugins import PluginError, PluginHost, SweepContext


def test_in_tree_normal_align_is_registered_like_any_plugin():
    host = PluginHost()
    assert "normal_align" in host.names
    assert not [e for e in host.errors if e.name == "normal_align"]


def test_temporary_plugins_are_discovered_and_called(register_plugins):
    register_plugins(
        {
            "recorder": """
            class Plugin:
                name = "recorder"
                calls = []
                def before_sweep(self, ctx):
                    ctx.results["recorder"] = "before"
                def after_sweep(self, ctx):
                    ctx.results["recorder"] += "+after"
        """,
        }
    )
    host = PluginHost(enabled=["recorder"])
    assert host.names == ["recorder"]
    ctx = SweepContext(robot=None, sensor=None)
    host.call("before_sweep", ctx)
    host.call("on_frame", ctx, object())  # plugin has no on_frame: skipped
    host.call("after_sweep", ctx)
    assert ctx.results["recorder"] == "before+after"


def test_broken_plugins_are_reported_and_skipped(register_plugins):
    register_plugins(
        {
            "raises_on_import": "raise ImportError('missing dependency foo')\n",
            "no_name": "class Plugin:\n    pass\n",
            "good": "class Plugin:\n    name = 'good'\n",
        }
    )
    host = PluginHost()
    assert "good" in host.names
    errors = {e.name: e.error for e in host.errors}
    assert "missing dependency foo" in errors["raises_on_import"]
    assert "no string attribute 'name'" in errors["no_name"]


def test_hook_failure_names_plugin_and_hook(register_plugins):
    register_plugins(
        {
            "bad": """
            class Plugin:
                name = "bad"
                def before_sweep(self, ctx):
                    raise RuntimeError("robot not ready")
        """,
        }
    )
    host = PluginHost(enabled=["bad"])
    with pytest.raises(PluginError, match="plugin 'bad' failed in before_sweep: robot not ready"):
        host.call("before_sweep", SweepContext(robot=None, sensor=None))
    with pytest.raises(ValueError, match="hook: expected one of"):
        host.call("during_sweep")


def test_an_enabled_plugin_that_is_not_installed_is_an_error():
    # a typo in [plugins] enabled recorded an unaligned sweep with exit 0
    with pytest.raises(PluginError, match=r"'normal_allign' is enabled but not installed"):
        PluginHost(enabled=["normal_allign"])


def test_an_enabled_plugin_that_failed_to_load_is_an_error(register_plugins):
    register_plugins({"broken": "raise ImportError('missing dependency foo')\n"})
    with pytest.raises(PluginError, match=r"'broken' is enabled but failed to load.*foo"):
        PluginHost(enabled=["broken"])


def test_hooks_are_checked_against_the_specification(register_plugins):
    register_plugins(
        {
            "typo": """
            class Plugin:
                name = "typo"
                def before_sweeps(self, ctx):
                    pass
        """,
            "arity": """
            class Plugin:
                name = "arity"
                def on_frame(self, ctx):
                    pass
        """,
        }
    )
    host = PluginHost()
    errors = {e.name: e.error for e in host.errors}
    assert "before_sweeps is not a hook" in errors["typo"]
    assert "hook on_frame must accept (context, frame)" in errors["arity"]

    class Direct:
        name = "direct"

        def after_sweep(self):
            pass

    with pytest.raises(PluginError, match="hook after_sweep must accept"):
        PluginHost(plugins=[Direct()])


def test_plugin_settings_are_validated_at_load():
    from normal_align.plugin import NormalAlignPlugin
    from normal_align.procedure import AlignmentProtocol

    host = PluginHost(plugins=[NormalAlignPlugin()])
    host.validate_settings({"normal_align": {"protocol": "fast", "tilt_deg": 5}})
    for settings, match in [
        ({"tilt_deg": "ten"}, r"plugins.normal_align.tilt_deg: expected a number"),
        ({"protocl": "fast"}, r"unknown setting\(s\) \['protocl'\]"),
        ({"protocol": "quick"}, r"protocol: expected one of"),
        ({"tilt_axis": "z"}, r"tilt_axis: expected 'x' or 'y'"),
        ({"force": 5}, r"the contact force has one source"),
        ({"centre_on_pressure": "yes"}, r"centre_on_pressure: expected true or false"),
        ({"refine_range_deg": 0}, r"refine_range_deg: expected 0 < refine_range_deg <= 20 deg"),
        ({"refine_range_deg": float("nan")}, r"refine_range_deg: expected 0 <"),
        ({"refine_velocity": 6}, r"refine_velocity: .*<= 0.5 rad/s.*deg/s given as rad/s"),
        ({"refine_velocity": "fast"}, r"refine_velocity: expected a number"),
    ]:
        with pytest.raises(PluginError, match=match):
            host.validate_settings({"normal_align": settings}, "lab.toml")
    with pytest.raises(PluginError, match=r"lab.toml: plugins.normal_alig: settings for a plugin"):
        host.validate_settings({"normal_alig": {}}, "lab.toml")
    uncentred = NormalAlignPlugin.protocol_from_settings({"centre_on_pressure": False})
    assert uncentred == AlignmentProtocol.precise(centre_on_pressure=False)
    assert not uncentred.centre_on_pressure
    # precise centres by default (with a calibrated sensor: normal_align.procedure.align)
    assert NormalAlignPlugin.protocol_from_settings({}).centre_on_pressure
    on = NormalAlignPlugin.protocol_from_settings({"protocol": "fast", "centre_on_pressure": True})
    assert on == AlignmentProtocol.fast(centre_on_pressure=True)
    # the refinement's sweep, for a lab whose tissue wants a wider one (docs/normal_align.md)
    wide = NormalAlignPlugin.protocol_from_settings(
        {"refine_range_deg": 12.0, "refine_velocity": 0.2}
    )
    assert wide == AlignmentProtocol.precise(refine_range=math.radians(12.0), refine_velocity=0.2)
    off = {"protocol": "thorough", "centre_on_pressure": False}
    assert NormalAlignPlugin.protocol_from_settings(off) == AlignmentProtocol.thorough(
        centre_on_pressure=False
    )


def test_session_from_config_names_plugin_and_device_mistakes(tmp_path, capsys):
    from usacq.acquisition import ConfigError, Session
    from usacq.cli import main

    lab = tmp_path / "lab.toml"
    lab.write_text('[sim]\nscene = "phantom_0"\n[plugins]\nenabled = ["normal_allign"]\n')
    assert main(["sweep", "--config", str(lab), "--out", str(tmp_path / "rec")]) == 2
    # what went wrong is one line; the progress lines before it (``[  0.0 s] ...``) say
    # what the command was doing
    err = [
        line
        for line in capsys.readouterr().err.strip().splitlines()
        if not re.match(r"^\[\s*\d+\.\d s\] ", line)
    ]
    assert len(err) == 1 and "'normal_allign' is enabled but not installed" in err[0]
    lab.write_text('[session]\noutput_dir = "rec"\n')  # no device at all: not the simulator
    with pytest.raises(ConfigError, match=r"no \[robot\], \[force_sensor\], \[image_source\]"):
        Session.from_config(lab)
