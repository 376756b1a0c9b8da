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
``on_safety_stop(context, stop)`` the safety monitor stopped the robot (``stop``: a
                            ``usacq.acquisition.safety.SafetyStop``), before ``after_sweep``
``validate_settings(settings)`` when the configuration is loaded, before any motion:
                            raise ``ValueError`` naming a bad ``[plugins.<name>]`` key
``recording_fields(context)`` when a recording starts: a dict of custom per-frame
                            fields (name -> text or numbers, SI units) that every frame of
                            the recording carries (normal_align: the requested tilt and the
                            alignment's normal and verdict, ``docs/formats.md``)

The hook specification (:data:`HOOK_SPECS`, :class:`Plugin`) is checked when a plugin is
registered: a hook that is not callable with its arguments, or a method that looks like a
hook but is none of them (``before_sweeps``), is a load error.  An enabled plugin that is
not installed, or that failed to load, is a :class:`PluginError` naming it; failures of
plugins that are not enabled are logged as warnings.
"""

from __future__ import annotations

import inspect
import logging
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Protocol, runtime_checkable

__all__ = [
    "ENTRY_POINT_GROUP",
    "HOOK_SPECS",
    "Plugin",
    "PluginError",
    "PluginHost",
    "SweepContext",
    "check_plugin",
]

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "usacq.plugins"
#: Hook name -> the positional arguments it is called with (after ``self``).
HOOK_SPECS: dict[str, tuple[str, ...]] = {
    "before_sweep": ("context",),
    "on_frame": ("context", "frame"),
    "after_sweep": ("context",),
    "on_safety_stop": ("context", "stop"),
    "validate_settings": ("settings",),
    "recording_fields": ("context",),
}
HOOKS = ("before_sweep", "on_frame", "after_sweep", "on_safety_stop")
_HOOK_LIKE = re.compile(r"^(before|after|on|validate)_")


@runtime_checkable
class Plugin(Protocol):
    """What the host needs of a plugin: a name; the hooks of :data:`HOOK_SPECS` are
    optional methods, checked by :func:`check_plugin` at registration."""

    name: str


def check_plugin(plugin: Any) -> None:
    """Check a plugin against the hook specification.

    Raises
    ------
    TypeError
        Naming the plugin and what is wrong: no string ``name``, a hook that is not
        callable or does not take its arguments, an unknown hook-like method.
    """
    name = getattr(plugin, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError("plugin has no string attribute 'name'")
    for attr in dir(plugin):
        if attr.startswith("_"):
            continue
        if attr in HOOK_SPECS:
            fn = getattr(plugin, attr)
            if not callable(fn):
                raise TypeError(f"plugin {name!r}: hook {attr} is not callable")
            args = HOOK_SPECS[attr]
            try:
                inspect.signature(fn).bind(*args)
            except TypeError:
                raise TypeError(
                    f"plugin {name!r}: hook {attr} must accept ({', '.join(args)})"
                ) from None
            except ValueError:  # no signature (a builtin): trust it
                pass
        elif _HOOK_LIKE.match(attr) and callable(getattr(plugin, attr, None)):
            raise TypeError(
                f"plugin {name!r}: {attr} is not a hook (hooks: {', '.join(HOOK_SPECS)})"
            )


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
        if plugins is not None:
            loaded = list(plugins)
            for p in loaded:
                try:
                    check_plugin(p)
                except TypeError as exc:
                    raise PluginError(str(exc)) from None
        else:
            loaded = self._discover()
        wanted = list(enabled) if enabled is not None else None
        keep = set(wanted) if wanted is not None else None
        self.plugins: list[Any] = [
            p for p in loaded if keep is None or getattr(p, "name", None) in keep
        ]
        if wanted is not None:
            have = {p.name for p in self.plugins}
            for want in wanted:
                if want in have:
                    continue
                failed = [e for e in self.errors if e.name == want]
                if failed:
                    raise PluginError(
                        f"plugin {want!r} is enabled but failed to load ({failed[0].value}): "
                        f"{failed[0].error}"
                    )
                known = sorted({getattr(p, "name", "?") for p in loaded})
                raise PluginError(
                    f"plugin {want!r} is enabled but not installed (installed: "
                    f"{', '.join(known) or 'none'}; entry-point group {ENTRY_POINT_GROUP!r})"
                )
        for e in self.errors:
            if keep is None or e.name not in keep:
                logger.warning("plugin %r (%s) not loaded: %s", e.name, e.value, e.error)

    def _discover(self) -> list[Any]:
        found: list[Any] = []
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                obj = ep.load()
                plugin = obj() if callable(obj) else obj
                check_plugin(plugin)
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop start-up
                self.errors.append(
                    PluginLoadError(ep.name, ep.value, f"{type(exc).__name__}: {exc}")
                )
                continue
            found.append(plugin)
        return found

    def validate_settings(self, settings: dict[str, dict[str, Any]], source: str = "") -> None:
        """Check each plugin's ``[plugins.<name>]`` table (hook ``validate_settings``).

        Raises
        ------
        PluginError
            Naming the source, the plugin and the setting; also for settings of a
            plugin that is not enabled (a typo in its name).
        """
        where = f"{source}: " if source else ""
        names = set(self.names)
        for key in settings:
            if key not in names:
                raise PluginError(
                    f"{where}plugins.{key}: settings for a plugin that is not enabled "
                    f"(enabled: {', '.join(sorted(names)) or 'none'})"
                )
        for p in self.plugins:
            fn = getattr(p, "validate_settings", None)
            if fn is None:
                continue
            try:
                fn(dict(settings.get(p.name, {})))
            except (ValueError, TypeError) as exc:
                raise PluginError(f"{where}{exc}") from None

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.plugins]

    def recording_fields(self, context: SweepContext) -> dict[str, Any]:
        """The custom per-frame fields the plugins add to a recording (hook
        ``recording_fields``), merged in discovery order.

        Raises
        ------
        PluginError
            A hook that raised, did not return a dict, or gave a field another plugin
            gives too (each field has one owner).
        """
        out: dict[str, Any] = {}
        owner: dict[str, str] = {}
        for p in self.plugins:
            fn = getattr(p, "recording_fields", None)
            if fn is None:
                continue
            try:
                got = fn(context)
            except Exception as exc:
                raise PluginError(
                    f"plugin {p.name!r} failed in recording_fields: {exc}"
                ) from exc
            if not isinstance(got, dict):
                raise PluginError(
                    f"plugin {p.name!r}: recording_fields returned {type(got).__name__}, "
                    "expected a dict of field name to text or numbers"
                )
            for name, value in got.items():
                if name in owner:
                    raise PluginError(
                        f"plugin {p.name!r}: recording field {name!r} is already given by "
                        f"plugin {owner[name]!r}"
                    )
                owner[name] = p.name
                out[name] = value
        return out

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
