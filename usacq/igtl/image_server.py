"""The base of every OpenIGTLink server that sends B-mode frames: the live output to 3D
Slicer (:class:`usacq.acquisition.live.SlicerLink`) and the simulated ultrasound machine
(:class:`usacq.sim.ultrasound_peer.UltrasoundPeer`).

:class:`ImageServer` owns the :class:`~usacq.igtl.Server` and its life cycle (nothing
starts in the constructor; ``start`` binds, port 0 lets the OS choose; ``close`` flushes
and disconnects; a context manager), the client queries, and :meth:`ImageServer.image_message`,
one frame as an IMAGE message with its geometry (:mod:`usacq.igtl.image_geometry`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from usacq.igtl.codec import Image, Message
from usacq.igtl.image_geometry import pose_to_ijk2world
from usacq.igtl.transport import LinkStats, Server

__all__ = ["ImageServer"]


class ImageServer:
    """An OpenIGTLink server that sends frames to its clients (see the module docstring).

    Parameters
    ----------
    host, port
        Where to listen (127.0.0.1 by default; 0: the OS picks, read :attr:`port`).
    slice_thickness : float, m
        The k column's length of a frame's IMAGE matrix (how thick Slicer draws it).
    server_options
        Passed to :class:`~usacq.igtl.Server` (queue sizes, client limit, timeouts...;
        by default no idle timeout, 64 KiB bodies, a 256 KiB receive budget per client).
    """

    #: Name in error messages.
    kind = "ImageServer"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        slice_thickness: float = 1e-3,
        **server_options: Any,
    ) -> None:
        self.slice_thickness = float(slice_thickness)
        # Its clients are viewers: they send little (STATUS, a command) and nothing for
        # long stretches, so no idle timeout; what they send is read and dropped, so a
        # body above 64 KiB is refused and each client may hold 256 KiB unread.  A viewer
        # that stops reading is closed by the write timeout.
        options: dict[str, Any] = {
            "max_body_size": 64 * 1024,
            "receive_budget": 256 * 1024,
            "idle_timeout": None,
        }
        options.update(server_options)
        self._server = Server(
            host, port, receive_queue_size=16, receive_policy="drop_oldest", **options
        )
        self._started = False

    # ------------------------------------------------------------------ life cycle
    @property
    def port(self) -> int:
        """The port listened on (the real one once started with port 0)."""
        return self._server.port

    @property
    def host(self) -> str:
        return self._server.host

    def start(self) -> Any:
        """Bind and accept clients; returns ``self`` at once."""
        if self._started:
            raise RuntimeError(f"{self.kind}: already started")
        self._server.start()
        self._started = True
        return self

    def close(self, timeout: float = 1.0) -> None:
        """Flush (up to ``timeout`` s) and disconnect every client; idempotent."""
        self._server.close(timeout)

    def __enter__(self) -> Any:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ clients
    @property
    def clients(self) -> list[tuple[str, int]]:
        return self._server.clients

    def wait_for_clients(self, count: int = 1, timeout: float | None = None) -> bool:
        """True once at least ``count`` clients are connected."""
        return self._server.wait_for_clients(count, timeout)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything queued has been written to every client."""
        return self._server.flush(timeout)

    def link_stats(self) -> LinkStats:
        """The server's counters."""
        return self._server.stats()

    # ------------------------------------------------------------------ messages
    def image_message(
        self,
        device: str,
        image: ArrayLike,
        spacing: ArrayLike,
        image2frame: ArrayLike,
        timestamp: float | None = None,
    ) -> Message:
        """One frame as IMAGE ``device``: uint8 pixels, the matrix from its rigid pose
        and spacing (m, converted to the wire's mm)."""
        ijk2world = pose_to_ijk2world(image2frame, spacing, self.slice_thickness)
        pixels = np.asarray(image)
        return Message(device, Image(pixels, ijk2world), timestamp)
