"""The network backends: the robot bridge and B-mode over OpenIGTLink, the ATI Net F/T.

Registered in the ``usacq.backends`` entry-point group (:mod:`usacq.backends`) as
``igtl`` (roles ``robot`` and ``image_source``) and ``netft`` (role ``force_sensor``).
``open(config, role)`` builds the device from the session configuration's section for
that role; the session starts it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from usacq.backends import BackendError

__all__ = ["IGTLBackend", "NetFTBackend"]


class IGTLBackend:
    """The robot over the OpenIGTLink bridge (``docs/protocol.md``) and B-mode images from
    an OpenIGTLink IMAGE server (a PLUS server, an ultrasound machine, ``docs/igtl.md``)."""

    name = "igtl"
    roles = ("robot", "image_source")

    def open(self, config: Any, role: str) -> Any:
        """The device for ``role`` from ``config.robot`` / ``config.image_source``."""
        if role == "robot":
            from usacq.devices.igtl_robot import IGTLRobot

            r = config.robot
            return IGTLRobot(r.host, r.port, token=r.token, heartbeat=r.heartbeat)
        if role == "image_source":
            from usacq.devices.igtl_images import IGTLImageSource

            src = config.image_source
            return IGTLImageSource(src.host, src.port, device=src.device)
        raise BackendError(f"backend 'igtl' does not serve {role}")


class NetFTBackend:
    """The ATI Net F/T over RDT/UDP, its calibration from the sensor's ``netftapi2.xml``
    or from ``[force_sensor] calibration_file`` (``docs/netft.md``)."""

    name = "netft"
    roles = ("force_sensor",)

    def open(self, config: Any, role: str) -> Any:
        """The sensor from ``config.force_sensor``."""
        from usacq.devices.netft import NetFTSensor, parse_netftapi2

        if role != "force_sensor":
            raise BackendError(f"backend 'netft' does not serve {role}")
        fs = config.force_sensor
        calibration = None
        if fs.calibration_file:
            path = Path(fs.calibration_file)
            where = f"{config.source}: force_sensor.calibration_file"
            try:
                calibration = parse_netftapi2(path.read_bytes())
            except OSError as exc:
                raise BackendError(
                    f"{where}: cannot read {path} ({exc.strerror or exc})"
                ) from None
            except ValueError as exc:
                raise BackendError(f"{where} {path}: {exc}") from None
        return NetFTSensor(fs.host, fs.port, http_port=fs.http_port, calibration=calibration)
