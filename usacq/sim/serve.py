"""``usacq sim serve``: the simulator as network peers on 127.0.0.1.

One simulated world, paced to the wall clock, served the way the lab's hardware
is reached, so that the acquisition path exercised with the simulator is the
real network path:

* the robot over the OpenIGTLink bridge (``docs/protocol.md``,
  :class:`~usacq.sim.robot_peer.RobotPeer`);
* the F/T sensor as an ATI Net F/T (RDT over UDP + ``netftapi2.xml`` over HTTP,
  :class:`~usacq.sim.netft_peer.NetFTPeer`);
* the ultrasound machine as an OpenIGTLink IMAGE server
  (:class:`~usacq.sim.ultrasound_peer.UltrasoundPeer`).

The robot peer owns the simulation thread; the sensor and the image source read
the same world only inside :meth:`RobotPeer.hold`, between two servo steps.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from usacq.sim.image_source import SimImageSource
from usacq.sim.netft_peer import NetFTPeer
from usacq.sim.robot_peer import RobotPeer
from usacq.sim.ultrasound_peer import UltrasoundPeer
from usacq.sim.world import SimWorld

__all__ = ["SimServer", "SimServerPorts"]


@dataclass(frozen=True)
class SimServerPorts:
    """Where the peers listen (all on ``host``)."""

    host: str
    robot: int
    netft: int
    netft_http: int
    images: int

    def as_config(self) -> dict[str, Any]:
        """The ``lab.toml`` tables that point a session at these peers."""
        return {
            "robot": {"backend": "igtl", "host": self.host, "port": self.robot},
            "force_sensor": {
                "backend": "netft",
                "host": self.host,
                "port": self.netft,
                "http_port": self.netft_http,
            },
            "image_source": {
                "backend": "igtl",
                "host": self.host,
                "port": self.images,
                "device": "Image_Probe",
            },
        }


class _Held:
    """Drain a world device only between two servo steps of the robot peer."""

    def __init__(self, peer: RobotPeer, device: Any) -> None:
        self._peer = peer
        self._device = device

    def drain(self) -> Any:
        with self._peer.hold():
            return self._device.drain()


class SimServer:
    """A simulated world served as network peers.

    Parameters
    ----------
    scene, probe, seed
        As for :meth:`SimWorld.create`.
    host : str
        Loopback by default.
    ports : (robot, netft, netft_http, images), optional
        0 lets the OS choose (see :attr:`ports` after :meth:`start`).
    speed : float
        Simulated seconds per wall second (1 = real time, like hardware).
    frame_rate : float, Hz
    """

    def __init__(
        self,
        scene: str = "forearm",
        probe: str = "linear",
        seed: int = 0,
        host: str = "127.0.0.1",
        ports: tuple[int, int, int, int] = (0, 0, 0, 0),
        speed: float = 1.0,
        frame_rate: float = 20.0,
        clearance: float = 0.03,
    ) -> None:
        self.world = SimWorld.create(scene, probe, seed=seed, clearance=clearance)
        self.robot_peer = RobotPeer(self.world.robot, host, ports[0], realtime=True, speed=speed)
        self.images = SimImageSource(self.world, frame_rate=frame_rate, seed=seed)
        self.netft_peer = NetFTPeer(
            _Held(self.robot_peer, self.world.sensor), host, ports[1], ports[2], rate=1000.0
        )
        self.image_peer = UltrasoundPeer(_Held(self.robot_peer, self.images), host, ports[3])
        self.host = host
        self._frame_period = 1.0 / frame_rate
        self._stopped = threading.Event()

    @property
    def ports(self) -> SimServerPorts:
        return SimServerPorts(
            self.host,
            self.robot_peer.port,
            self.netft_peer.port,
            int(self.netft_peer.http_port or 0),
            self.image_peer.port,
        )

    def start(self) -> SimServer:
        self.robot_peer.start()
        self.netft_peer.start()
        self.image_peer.start()
        self.image_peer.start_thread(self._frame_period)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`close` (or ``timeout``); True when closed."""
        return self._stopped.wait(timeout)

    def close(self) -> None:
        self._stopped.set()
        for peer in (self.image_peer, self.netft_peer, self.robot_peer):
            peer.close()

    def __enter__(self) -> SimServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
