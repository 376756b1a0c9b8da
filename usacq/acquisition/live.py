"""Live view of an acquisition in 3D Slicer over OpenIGTLink.

:class:`SlicerLink` is an OpenIGTLink server; 3D Slicer connects to it as a client
(OpenIGTLinkIF: a connector of type *Client*, host of this machine, port 18944).
The acquisition loop calls :meth:`SlicerLink.send_frame` and
:meth:`SlicerLink.send_transform`; they never block it:

* with no Slicer connected, each message is dropped and counted (the recording is
  the source of truth; this is only a view);
* each client has a bounded send queue (``queue_size``, 32 messages: 16 frames, 0.4 s
  at 40 frames/s, about 4 MB of 256 x 512 frames); when Slicer falls behind, the *new*
  message is dropped for that client and counted, so the view lags by at most
  ``queue_size`` messages and the loop does not wait.  (With 4, the recording loop's
  bursts, every frame of a 50 ms feed sent at once, were dropped now and then for
  viewers that keep up on average: 841 of 576,008 messages over a 30-minute load,
  ``docs/results/load.md``.)

A compounded volume can ride along: :meth:`SlicerLink.attach_volume` takes a
:class:`usacq.compound.live.LiveVolume`; each frame sent is then compounded into it too,
and every ``every`` frames the volume goes out as a 3D IMAGE ``Volume_Reference``
(:meth:`SlicerLink.send_volume`).

Frames and coordinates
----------------------
Images go out as IMAGE ``Image_Reference`` with the image-to-Reference pose
embedded, transforms as TRANSFORM (``ProbeToReference``), mm on the wire, as PLUS
names them.  Slicer reads the matrix as RAS, so the robot base, used here as
Reference, *is* Slicer's RAS: the scene appears in robot-base coordinates
(x, y, z of the base = R, A, S, in mm).  To see it in patient or CT coordinates,
add a linear transform ``ReferenceToRAS`` in Slicer (a registration, e.g. from
fiducials with Fiducial Registration Wizard) and place ``Image_Reference`` and
``ProbeToReference`` under it in the Data module's transform hierarchy.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from usacq.geometry import transform_to_mm
from usacq.igtl import (
    DEFAULT_PORT,
    ConnectionClosedError,
    Image,
    LinkStats,
    Message,
    SendTimeoutError,
    Transform,
)
from usacq.igtl.image_server import ImageServer

__all__ = ["IMAGE_DEVICE", "SlicerLink", "SlicerLinkStats"]

if TYPE_CHECKING:
    from usacq.compound.live import LiveVolume

logger = logging.getLogger(__name__)

#: Device name of the live B-mode frames (PLUS: an image in frame Reference).
IMAGE_DEVICE = "Image_Reference"


@dataclass(frozen=True)
class SlicerLinkStats:
    """Counters of a :class:`SlicerLink` since :meth:`~SlicerLink.start`.

    Attributes
    ----------
    sent : int
        Messages queued for a client (one per message and client).
    dropped_no_client : int
        Messages dropped because no client was connected.
    dropped_full : int
        Messages dropped for a client whose send queue was full (or that
        disconnected meanwhile).
    clients : int
        Connected now.
    link : LinkStats
        The server's counters (``tx_dropped``: queued, not written when a client left).
    """

    sent: int = 0
    dropped_no_client: int = 0
    dropped_full: int = 0
    clients: int = 0
    link: LinkStats = LinkStats()

    @property
    def dropped(self) -> int:
        return self.dropped_no_client + self.dropped_full


class SlicerLink(ImageServer):
    """OpenIGTLink server for 3D Slicer's live view (see the module docstring).

    Parameters
    ----------
    port : int
        18944, Slicer's default; 0 picks a free port (see :attr:`port`).
    host : str
        Interface to listen on; loopback by default ("0.0.0.0": Slicer on another
        machine).
    queue_size : int
        Messages queued per client before new ones are dropped for it.
    max_clients : int
    slice_thickness : float, m
        Length of the image matrix's k column (how thick Slicer draws the slice).
    """

    kind = "SlicerLink"

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "127.0.0.1",
        *,
        queue_size: int = 32,
        max_clients: int = 4,
        slice_thickness: float = 1e-3,
    ) -> None:
        super().__init__(
            host,
            port,
            slice_thickness=slice_thickness,
            max_clients=max_clients,
            send_queue_size=queue_size,
        )
        self._lock = threading.Lock()
        self._sent = 0
        self._no_client = 0
        self._full = 0
        self._volume: LiveVolume | None = None

    def stats(self) -> SlicerLinkStats:
        with self._lock:
            return SlicerLinkStats(
                sent=self._sent,
                dropped_no_client=self._no_client,
                dropped_full=self._full,
                clients=len(self._server.clients),
                link=self._server.stats(),
            )

    # ------------------------------------------------------------------ sending
    def send_frame(
        self,
        image: ArrayLike,
        spacing: tuple[float, float],
        image2reference: ArrayLike,
        timestamp: float | None = None,
    ) -> int:
        """Send one B-mode frame as IMAGE ``Image_Reference``, without blocking.

        Parameters
        ----------
        image : (H, W) uint8
            ``MF``: row 0 the near field, column 0 the marked side.
        spacing : (dx, dy) float, m
            Pixel size along columns and rows.
        image2reference : (4, 4) float, m
            Rigid pose of the image in Reference (the robot base): origin at the
            centre of pixel ``(0, 0)``, x along the columns, y along the rows
            (``tcp2base @ image2probe`` of a session's frame).
        timestamp : float, s, optional
            Header timestamp (seconds since 1970 for Slicer's display; any clock
            works); None stamps ``time.time()``.

        Returns
        -------
        int
            Clients it was queued for (0: dropped, counted).

        Raises
        ------
        ValueError
            The image is not (H, W) uint8, the pose is not rigid, a spacing is not
            positive, the timestamp is outside [0, 2**32) s: programming errors,
            raised whether or not a client is connected (the network never raises).
        """
        pixels = np.asarray(image)
        if pixels.ndim != 2 or pixels.dtype != np.uint8:
            raise ValueError(
                f"image: expected (H, W) uint8, got shape {pixels.shape} {pixels.dtype}"
            )
        reached = self._send(
            self.image_message(IMAGE_DEVICE, pixels, spacing, image2reference, timestamp)
        )
        vol = self._volume
        if vol is not None and vol.add(pixels, spacing, image2reference):
            self.send_live_volume(timestamp)
        return reached

    # ------------------------------------------------------------------ volumes
    def attach_volume(self, volume: LiveVolume | None) -> None:
        """Compound every frame sent into ``volume`` and send it every ``volume.every``
        frames (None detaches)."""
        self._volume = volume

    def send_live_volume(self, timestamp: float | None = None) -> int:
        """Send the attached live volume now (e.g. once more when the sweep ends)."""
        vol = self._volume
        if vol is None or vol.grid is None:
            return 0
        values, _ = vol.snapshot()
        return self.send_volume(values, vol.grid.ijk2reference, timestamp=timestamp)

    def send_volume(
        self,
        values: ArrayLike,
        ijk2reference: ArrayLike,
        name: str = "Volume_Reference",
        timestamp: float | None = None,
    ) -> int:
        """Send a volume as a 3D IMAGE, without blocking.

        Parameters
        ----------
        values : (nx, ny, nz) array
            Voxel ``(i, j, k)``; sent as uint8 (clipped to 0..255) unless already an
            OpenIGTLink scalar type other than float64.
        ijk2reference : (4, 4) float, m
            Voxel index to Reference (the robot base), e.g. ``VolumeGrid.ijk2reference``.
        name : str
            Device name (``Volume_Reference``: a volume in frame Reference).
        timestamp : float, s, optional

        Returns
        -------
        int
            Clients it was queued for.
        """
        v = np.asarray(values)
        if v.ndim != 3:
            raise ValueError(f"values: expected (nx, ny, nz), got shape {v.shape}")
        if v.dtype == np.float64 or v.dtype.kind == "f":
            v = np.clip(np.rint(v), 0, 255).astype(np.uint8)
        m = np.array(ijk2reference, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"ijk2reference: expected shape (4, 4), got {m.shape}")
        m[:3, :] *= 1000.0  # mm; Slicer reads the matrix as RAS = robot base
        pixels = np.ascontiguousarray(v.transpose(2, 1, 0))  # (nk, nj, ni)
        return self._send(Message(name, Image(pixels, m), timestamp))

    def send_transform(
        self, name: str, transform: ArrayLike, timestamp: float | None = None
    ) -> int:
        """Send a pose as TRANSFORM ``name`` (e.g. ``"ProbeToReference"``), without blocking.

        Parameters
        ----------
        name : str
            Device name, ``<From>To<To>`` as PLUS (at most 20 ASCII characters).
        transform : (4, 4) float, translation in m
            Sent in mm.
        timestamp : float, s, optional

        Returns
        -------
        int
            Clients it was queued for.
        """
        matrix = transform_to_mm(transform)
        if matrix.shape != (4, 4):
            raise ValueError(f"transform: expected shape (4, 4), got {matrix.shape}")
        return self._send(Message(name, Transform(matrix), timestamp))

    def _send(self, message: Message) -> int:
        # The message is built (and validated) whether or not anyone listens, so a bad
        # argument fails at once, not when Slicer happens to connect.
        if not self._started:
            raise RuntimeError("SlicerLink: start() it first")
        self._server.drain()  # Slicer's own messages (STATUS, commands) are not used
        peers = self._server.clients
        if not peers:
            with self._lock:
                self._no_client += 1
            return 0
        reached = 0
        full = 0
        for peer in peers:
            try:
                self._server.send_to(peer, message, timeout=0.0)
            except (SendTimeoutError, ConnectionClosedError):
                full += 1
                continue
            reached += 1
        with self._lock:
            self._sent += reached
            self._full += full
            if full and (self._full == full or self._full % 100 < full):
                logger.info("SlicerLink: %d message(s) dropped for slow clients", self._full)
        return reached
