"""Plugin discovery through entry points, failure isolation, hook calls."""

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
