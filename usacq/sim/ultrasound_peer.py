"""A simulated ultrasound machine on the network: any ImageSource served as OpenIGTLink IMAGE.

:class:`UltrasoundPeer` is an OpenIGTLink server (:class:`usacq.igtl.Server`) that
sends the frames of an :class:`~usacq.devices.base.ImageSource` (typically
:class:`usacq.sim.image_source.SimImageSource`) to every connected client, as
:class:`usacq.devices.igtl_images.IGTLImageSource` (or 3D Slicer, or any
OpenIGTLink client) expects from a scanner or a PLUS server:

* one IMAGE message per frame, device ``device`` (``"Image_Probe"``), uint8, one
  slice, the pixels in ``MF`` order as the source gives them;
* the embedded matrix is the frame's ``image2probe`` with the spacing, in mm
  (:func:`usacq.igtl.image_geometry.pose_to_ijk2world`; the codec puts the image
  centre on the wire, as the reference implementation does); a frame without
  ``image2probe`` goes out as ``Image_Image`` with the spacing only, counted in
  ``unposed``, so that no receiver mistakes an identity for a calibration;
* the header timestamp is ``ImageFrame.timestamp`` (the source's clock: simulated
  time for ``SimImageSource``; 0.0 reads as "unused" on the wire but is sent as is).

Pacing is the caller's: :meth:`UltrasoundPeer.pump` drains the source once and
broadcasts what it returned (a session server calls it from its own loop, in the
thread that advances the simulation).  :meth:`UltrasoundPeer.start_thread` pumps
every ``period`` s from a thread of its own; the source is then read from that
thread, so it must be thread-safe -- ``SimImageSource`` is not while its world is
being stepped elsewhere.

Nothing starts in the constructor: :meth:`UltrasoundPeer.start` binds (port 0: the
OS picks, read :attr:`UltrasoundPeer.port`) and accepts clients,
:meth:`UltrasoundPeer.close` stops.  It listens on 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from usacq.devices.base import ImageFrame, ImageSource
from usacq.igtl import LinkStats, Message, SendTimeoutError
from usacq.igtl.image_server import ImageServer

__all__ = ["UNPOSED_DEVICE", "UltrasoundPeer", "UltrasoundPeerStats"]

logger = logging.getLogger(__name__)

#: Device name of frames whose source gives no ``image2probe`` (the matrix then
#: carries the spacing only: the image in its own frame).
UNPOSED_DEVICE = "Image_Image"


@dataclass(frozen=True)
class UltrasoundPeerStats:
    """Counters of an :class:`UltrasoundPeer` since :meth:`~UltrasoundPeer.start`.

    Attributes
    ----------
    drained : int
        Frames the source returned.
    sent : int
        Frames queued for at least one client.
    no_client : int
        Frames discarded because no client was connected (a scanner streams the
        present).
    skipped_rate : int
        Frames left out to keep to ``rate``.
    send_timeouts : int
        Frames that a client did not take within ``send_timeout`` (that client
        missed them; clients before it in the list got them).
    unposed : int
        Frames without ``image2probe``, sent as :data:`UNPOSED_DEVICE`.
    clients : int
        Connected now.
    link : LinkStats
        The server's counters.
    """

    drained: int = 0
    sent: int = 0
    no_client: int = 0
    skipped_rate: int = 0
    send_timeouts: int = 0
    unposed: int = 0
    clients: int = 0
    link: LinkStats = LinkStats()


class UltrasoundPeer(ImageServer):
    """OpenIGTLink server streaming an ImageSource's frames as IMAGE messages.

    Parameters
    ----------
    source : ImageSource
        Drained by :meth:`pump`.
    host : str
        Interface to listen on; loopback by default.
    port : int
        0 picks a free port (see :attr:`port`); a real scanner or PLUS uses 18944.
    device : str
        Device name of the IMAGE messages; the embedded pose is ``image2probe``, so
        the default ``"Image_Probe"`` says so.
    rate : float or None, Hz
        Send at most this many frames per second of *frame time* (timestamps),
        leaving the others out (counted); None sends every frame.
    send_timeout : float, s
        Longest wait for room in a client's send queue (a client that stops reading
        holds :meth:`pump` up to this long per frame, then misses the frame).
    send_queue_size : int
        Frames queued per client.
    slice_thickness : float, m
        Length of the matrix's k column (1 mm, as PLUS).
    """

    kind = "UltrasoundPeer"

    def __init__(
        self,
        source: ImageSource,
        host: str = "127.0.0.1",
        port: int = 0,
        device: str = "Image_Probe",
        rate: float | None = None,
        *,
        send_timeout: float = 5.0,
        send_queue_size: int = 32,
        slice_thickness: float = 1e-3,
    ) -> None:
        if not callable(getattr(source, "drain", None)):
            raise ValueError(f"source: expected an ImageSource (drain()), got {source!r}")
        if rate is not None and not (isinstance(rate, int | float) and 0 < rate < math.inf):
            raise ValueError(f"rate: expected a frame rate > 0 Hz or None, got {rate!r}")
        if not (math.isfinite(send_timeout) and send_timeout >= 0):
            raise ValueError(f"send_timeout: expected >= 0 s, got {send_timeout!r}")
        if not isinstance(device, str) or not device.isascii() or not 0 < len(device) <= 20:
            raise ValueError(f"device: expected an ASCII name of 1..20 bytes, got {device!r}")
        self.source = source
        self.device = device
        self.rate = None if rate is None else float(rate)
        self.send_timeout = float(send_timeout)
        super().__init__(
            host, port, slice_thickness=slice_thickness, send_queue_size=send_queue_size
        )
        self._pump_lock = threading.Lock()
        self._next_due: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        """What stopped :meth:`start_thread`'s thread, if anything did."""
        self._counts = dict.fromkeys(
            ("drained", "sent", "no_client", "skipped_rate", "send_timeouts", "unposed"), 0
        )

    # ------------------------------------------------------------------ lifecycle
    def close(self, timeout: float = 2.0) -> None:
        """Stop the pump thread (if any), flush and close every client; idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        super().close(timeout)

    def stats(self) -> UltrasoundPeerStats:
        with self._pump_lock:
            counts = dict(self._counts)
        return UltrasoundPeerStats(
            **counts, clients=len(self._server.clients), link=self._server.stats()
        )

    # ------------------------------------------------------------------ sending
    def message(self, frame: ImageFrame) -> Message:
        """The IMAGE message of one frame (what :meth:`pump` sends)."""
        if frame.image2probe is None:
            pose, device = np.eye(4), UNPOSED_DEVICE
        else:
            pose, device = frame.image2probe, self.device
        return self.image_message(device, frame.image, frame.spacing, pose, float(frame.timestamp))

    def _due(self, t: float) -> bool:
        if self.rate is None:
            return True
        period = 1.0 / self.rate
        tolerance = 1e-6 * period
        due = self._next_due
        if due is not None and t < due - tolerance:
            return False
        # Keep the grid when on time; restart it after a gap longer than a period.
        self._next_due = t + period if due is None or t - due >= period else due + period
        return True

    def pump(self) -> int:
        """Drain the source once and send its frames to every connected client.

        Returns
        -------
        int
            Frames queued for at least one client.

        Raises
        ------
        ValueError
            A frame cannot be an IMAGE message (not uint8 (H, W), a pose that is not
            rigid, a timestamp outside [0, 2**32) s); the frames after it in the same
            batch are not sent.
        """
        if not self._started:
            raise RuntimeError("UltrasoundPeer: start() it first")
        with self._pump_lock:
            self._server.drain()  # clients' own messages (e.g. Slicer's) are not used
            frames = self.source.drain()
            self._counts["drained"] += len(frames)
            sent = 0
            for frame in frames:
                if not self._due(float(frame.timestamp)):
                    self._counts["skipped_rate"] += 1
                    continue
                if frame.image2probe is None:
                    self._counts["unposed"] += 1
                message = self.message(frame)  # validated even when nobody listens
                if not self._server.clients:
                    self._counts["no_client"] += 1
                    continue
                try:
                    reached = self._server.broadcast(message, self.send_timeout)
                except SendTimeoutError as exc:
                    self._counts["send_timeouts"] += 1
                    logger.warning("UltrasoundPeer: frame %d: %s", frame.frame_number, exc)
                    continue
                if reached:
                    sent += 1
                    self._counts["sent"] += 1
                else:
                    self._counts["no_client"] += 1
            return sent

    def start_thread(self, period: float) -> None:
        """Pump every ``period`` s from a background thread until :meth:`close`.

        The source is then drained from that thread: it must be thread-safe.  An
        exception stops the thread and is kept in :attr:`error` (and logged).
        """
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period: expected > 0 s, got {period!r}")
        if not self._started:
            raise RuntimeError("UltrasoundPeer: start() it first")
        if self._thread is not None:
            raise RuntimeError("UltrasoundPeer: pump thread already running")

        def run() -> None:
            while not self._stop.is_set():
                try:
                    self.pump()
                except Exception as exc:
                    logger.exception("UltrasoundPeer: pump thread stopped")
                    self.error = exc
                    return
                self._stop.wait(period)

        self._thread = threading.Thread(target=run, name="ultrasound-peer-pump", daemon=True)
        self._thread.start()
