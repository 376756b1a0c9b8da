"""Device backends, registered through the ``usacq.backends`` entry-point group.

A session's ``[robot]``, ``[force_sensor]`` and ``[image_source]`` each name a backend;
:meth:`usacq.acquisition.Session.from_config` finds it here by name, so nothing in the
acquisition imports a particular backend.  The built-in ones are registered in
``pyproject.toml`` exactly as a third-party backend would be::

    [project.entry-points."usacq.backends"]
    sim = "usacq.sim.backend:SimBackend"          # the simulator: all three roles at once
    igtl = "usacq.devices.network:IGTLBackend"    # robot bridge, OpenIGTLink images
    netft = "usacq.devices.network:NetFTBackend"  # ATI Net F/T over RDT

The entry point names a class (instantiated with no arguments) or an object with

``roles``                      the roles it serves (``"robot"``, ``"force_sensor"``,
                               ``"image_source"``);
``open(config, role)``         a device for one role, not started (network backends);
``open_all(config, **kw)``     a :class:`usacq.devices.base.DeviceSet` for every role at
                               once (a backend that owns all three, like the simulator).
"""

from __future__ import annotations

from importlib import metadata
from typing import Any

__all__ = ["ENTRY_POINT_GROUP", "ROLES", "BackendError", "available_backends", "load_backend"]

ENTRY_POINT_GROUP = "usacq.backends"

#: The device roles of a session, as the configuration's sections name them.
ROLES = ("robot", "force_sensor", "image_source")


class BackendError(ValueError):
    """A backend that is not installed, fails to load, or does not serve a role."""


def available_backends() -> tuple[str, ...]:
    """Names of the installed backends (read from the entry points, nothing imported)."""
    return tuple(sorted({ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}))


def load_backend(name: str, role: str | None = None) -> Any:
    """The backend registered as ``name``, checked to serve ``role`` if given.

    Raises
    ------
    BackendError
        Naming the backend (and the installed ones) when it is missing or broken.
    """
    eps = [ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    if not eps:
        raise BackendError(
            f"backend {name!r} is not installed (installed: "
            f"{', '.join(available_backends()) or 'none'}; entry-point group "
            f"{ENTRY_POINT_GROUP!r})"
        )
    try:
        obj = eps[0].load()
        backend = obj() if isinstance(obj, type) else obj
    except Exception as exc:  # noqa: BLE001 - reported with the backend's name
        raise BackendError(
            f"backend {name!r} ({eps[0].value}) failed to load: {type(exc).__name__}: {exc}"
        ) from exc
    roles = tuple(getattr(backend, "roles", ()))
    if role is not None and role not in roles:
        raise BackendError(
            f"backend {name!r} does not serve {role} (it serves {', '.join(roles) or 'nothing'})"
        )
    return backend
