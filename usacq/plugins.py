"""Plugins: discovered through the ``usacq.plugins`` entry-point group.

A plugin is any object with a ``name`` and some of the hooks below; the in-tree
``normal_align`` plugin is registered in ``pyproject.toml`` exactly as a third-party
plugin would be::

    [project.entry-points."usacq.plugins"]
    normal_align = "normal_align.plugin:NormalAlignPlugin"

The entry point names a class (instantiated with no arguments) or a factory.
Discovery never crashes start-up: a plugin that fails to import or to construct is
reported in :attr:`PluginHost.errors` and skipped.

Hooks (all optional), called in discovery order:

``before_sweep(context)``   before the probe sweeps (normal_align aligns here)
``on_frame(context, frame)`` for every recorded frame
``after_sweep(context)``    when the sweep has ended, also after a failure
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Protocol, runtime_checkable

__all__ = ["ENTRY_POINT_GROUP", "Plugin", "PluginError", "PluginHost", "SweepContext"]

ENTRY_POINT_GROUP = "usacq.plugins"
HOOKS = ("before_sweep", "on_frame", "after_sweep")


@runtime_checkable
class Plugin(Protocol):
    """What the host needs of a plugin: a name. Hooks are looked up by name."""

    name: str


@dataclass
class SweepContext:
    """What hooks see and may add to.

    Attributes
    ----------
    robot : usacq.devices.Robot
    sensor : usacq.devices.ForceSensor
    settings : dict
        The plugin's own settings table from the configuration (``[plugins.<name>]``).
    results : dict
        Hooks put their results here under their plugin name.
    output_dir : str or None
        Where the session writes files (alignment logs go here too).
    extras : dict
        Anything else the session provides (probe geometry, calibration, ...).
    """

    robot: Any
    sensor: Any
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    results: dict[str, Any] = field(default_factory=dict)
    output_dir: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)


class PluginError(RuntimeError):
    """A plugin's hook raised; the message names the plugin and the hook."""


@dataclass(frozen=True)
class PluginLoadError:
    """A plugin that could not be loaded."""

    name: str
    value: str
    error: str


class PluginHost:
    """Discovers plugins and calls their hooks.

    Parameters
    ----------
    plugins : iterable of objects, optional
        Use these instead of discovering entry points (tests, scripts).
    enabled : iterable of str, optional
        Only keep plugins with these names.
    """

    def __init__(
        self, plugins: Iterable[Any] | None = None, enabled: Iterable[str] | None = None
    ) -> None:
        self.errors: list[PluginLoadError] = []
        loaded = list(plugins) if plugins is not None else self._discover()
        keep = set(enabled) if enabled is not None else None
        self.plugins: list[Any] = [
            p for p in loaded if keep is None or getattr(p, "name", None) in keep
        ]

    def _discover(self) -> list[Any]:
        found: list[Any] = []
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                obj = ep.load()
                plugin = obj() if callable(obj) else obj
                if not isinstance(getattr(plugin, "name", None), str):
                    raise TypeError("plugin has no string attribute 'name'")
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop start-up
                self.errors.append(
                    PluginLoadError(ep.name, ep.value, f"{type(exc).__name__}: {exc}")
                )
                continue
            found.append(plugin)
        return found

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.plugins]

    def call(self, hook: str, *args: Any) -> None:
        """Call ``hook`` on every plugin that has it; wrap failures in PluginError."""
        if hook not in HOOKS:
            raise ValueError(f"hook: expected one of {HOOKS}, got {hook!r}")
        for p in self.plugins:
            fn = getattr(p, hook, None)
            if fn is None:
                continue
            try:
                fn(*args)
            except Exception as exc:
                raise PluginError(f"plugin {p.name!r} failed in {hook}: {exc}") from exc
