"""B-mode frames from an ultrasound machine or a PLUS server over OpenIGTLink.

:class:`IGTLImageSource` is an :class:`~usacq.devices.base.ImageSource`: it connects
to an OpenIGTLink server (a PLUS server, a scanner's research interface, or
:class:`usacq.sim.ultrasound_peer.UltrasoundPeer`) with :class:`usacq.igtl.Client`,
keeps every IMAGE message of the selected device(s) in arrival order in a bounded
buffer, and returns them as :class:`~usacq.devices.base.ImageFrame` on ``drain()``.
See ``docs/igtl.md``, "Images from an ultrasound machine / to Slicer".

Geometry
--------
The IMAGE matrix (:attr:`usacq.igtl.Image.ijk2world`, mm, column 3 = voxel
``(0, 0, 0)``; the wire's centre convention is handled by the codec) is split into

* ``spacing = (|column 0|, |column 1|) / 1000``: m per pixel along columns (i,
  lateral) and rows (j, depth);
* a rigid pose ``image2frame`` in m: rotation = the normalised columns (made
  exactly orthonormal, third axis ``i x j``), translation = the centre of pixel
  ``(0, 0)``.  Pixel ``(row r, column c)`` is the image-frame point
  ``(c dx, r dy, 0)``, the convention of ``ImageFrame.image2probe``.

Which frame the pose is in comes from the device name, ``Image_<Frame>`` (PLUS):
``Image_Probe`` gives ``ImageFrame.image2probe``; any other frame (``Image_Reference``
from a PLUS server that tracks the probe) leaves ``image2probe`` None and puts the
pose in ``extras["image2reference"]`` (``"image2" + frame.lower()``), with the
frame's name in ``extras["image_frame"]``.

Orientation: ``ImageFrame.image`` is ``MF`` (row 0 the near field, column 0 the
marked side).  PLUS sends ``MF``; a sender that uses another PLUS orientation code
(``MN``, ``UF``, ``UN``) is declared with ``orientation`` and its pixels are flipped,
the pose moved with them, so every pixel keeps its place in space.

Clock: ``ImageFrame.timestamp`` is the message header's timestamp (seconds since
1970 on the *sender's* clock; 0.0 if the sender leaves it unused), or with
``clock="receive"`` the host's ``time.time()`` when the message was read.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from usacq.devices.base import ImageFrame
from usacq.igtl import (
    DEFAULT_PORT,
    Client,
    ConnectionClosedError,
    Image,
    LinkStats,
    ReceivedMessage,
)
from usacq.igtl.image_geometry import ijk2world_to_pose

__all__ = [
    "ORIENTATIONS",
    "PROBE_FRAME",
    "IGTLImageSource",
    "IGTLImageStats",
    "frame_of_device",
]

logger = logging.getLogger(__name__)

#: PLUS ``UltrasoundImageOrientation`` codes a sender may use: first letter the side
#: at column 0 (M marked, U unmarked), second the rows at the bottom (F far, N near).
ORIENTATIONS = ("MF", "MN", "UF", "UN")

#: Frame name (``Image_<Frame>``) whose poses are image-to-probe.
PROBE_FRAME = "Probe"

Orientation = Literal["MF", "MN", "UF", "UN"]
ClockSource = Literal["sender", "receive"]


def frame_of_device(device_name: str) -> str:
    """The frame an IMAGE is in, from its device name (PLUS: ``Image_<Frame>``).

    ``"Image_Probe"`` -> ``"Probe"``, ``"Image_Reference"`` -> ``"Reference"``; any
    other name -> ``"Image"`` (the matrix only carries the spacing).
    """
    prefix = "Image_"
    if device_name.startswith(prefix) and len(device_name) > len(prefix):
        return device_name[len(prefix) :]
    return "Image"


@dataclass(frozen=True)
class IGTLImageStats:
    """A snapshot of an :class:`IGTLImageSource`'s counters since :meth:`~IGTLImageSource.start`.

    Attributes
    ----------
    received : int
        IMAGE messages of the selected device(s) taken from the transport and handled
        (always ``accepted + invalid``, in one snapshot); each got a frame number
        (1, 2, ...), so gaps in ``frame_number`` are the frames rejected.
    accepted : int
        Converted and put in the buffer (including those later dropped on overflow).
    invalid : int
        Rejected: not one slice, not one component, a scalar type other than uint8 /
        uint16, or a matrix that is not a pose (``last_error`` says which).
    dropped_overflow : int
        Oldest frames discarded because the buffer was full (``drain()`` too rarely).
    ignored : int
        Other messages on the connection: other types (TRANSFORM, STATUS...) or
        IMAGE of devices not selected.
    buffered : int
        Frames waiting for ``drain()``.
    connected : bool
    link : LinkStats
        The transport's counters (``link.rx_lost``: CRC / decode errors on the wire).
    last_error : str or None
        Why the latest frame was rejected or dropped.
    """

    received: int = 0
    accepted: int = 0
    invalid: int = 0
    dropped_overflow: int = 0
    ignored: int = 0
    buffered: int = 0
    connected: bool = False
    link: LinkStats = LinkStats()
    last_error: str | None = None

    @property
    def lost(self) -> int:
        """Frames that never reached ``drain()``: invalid, overflowed, lost on the wire."""
        return self.invalid + self.dropped_overflow + self.link.rx_lost


class _Rejected(ValueError):
    """Internal: this IMAGE cannot become an ImageFrame."""


class IGTLImageSource:
    """B-mode frames over OpenIGTLink; implements ``ImageSource``.

    Parameters
    ----------
    host : str
        The OpenIGTLink server (PLUS server, scanner, ``UltrasoundPeer``).
    port : int
        18944 by default.
    device : str, collection of str, or None
        Device name(s) of the IMAGE messages to keep (``"Image_Probe"``,
        ``"Image_Reference"``...); None keeps every IMAGE.  The rest is counted in
        ``ignored``.
    image_frame : str, optional
        Frame the embedded matrix is in, overriding the device name
        (:func:`frame_of_device`); ``"Probe"`` makes it ``image2probe``.
    orientation : {"MF", "MN", "UF", "UN"}
        The sender's PLUS image orientation; frames are flipped to ``MF``.  PLUS
        sends ``MF``.
    clock : {"sender", "receive"}
        ``ImageFrame.timestamp``: the header timestamp (seconds since 1970, the
        sender's clock; default), or the host's ``time.time()`` at receipt, for a
        sender that does not stamp its frames.
    uint16_bits : int, 8..16
        Significant bits of uint16 images: they are shifted right by
        ``uint16_bits - 8`` and clipped to 255 (so 16 maps 0..65535 to 0..255 and 12
        maps a 12-bit scanner's 0..4095).  uint8 images are kept as they are.
    buffer_size : int
        Frames kept until ``drain()``; when full the oldest is dropped and counted.
    reconnect : bool
        Reconnect with backoff after a lost connection (the transport's).
    receive_queue_size : int
        The transport's queue between its reader and ours (policy "block":
        back-pressure, no loss there).

    Notes
    -----
    ``ImageFrame.image`` is a read-only view of the received message when no flip
    is needed (no copy).  ``extras`` holds ``image_frame``, the pose in a frame
    other than the probe (``image2<frame>``), ``receive_time`` (host ``time.time()``),
    the transport's ``sequence`` and the ``peer``, and the message's ``metadata`` when
    it has some (header version 2).
    """

    def __init__(
        self,
        host: str,
        port: int = DEFAULT_PORT,
        device: str | Collection[str] | None = None,
        *,
        image_frame: str | None = None,
        orientation: Orientation = "MF",
        clock: ClockSource = "sender",
        uint16_bits: int = 16,
        buffer_size: int = 512,
        reconnect: bool = True,
        receive_queue_size: int = 64,
    ) -> None:
        if not isinstance(host, str) or not host:
            raise ValueError(f"host: expected a non-empty string, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ValueError(f"port: expected an integer in 1..65535, got {port!r}")
        if device is None:
            devices: frozenset[str] | None = None
        elif isinstance(device, str):
            devices = frozenset((device,))
        else:
            devices = frozenset(device)
            if not devices or not all(isinstance(d, str) for d in devices):
                raise ValueError(f"device: expected names (str), got {device!r}")
        if image_frame is not None and (not isinstance(image_frame, str) or not image_frame):
            raise ValueError(f"image_frame: expected a frame name, got {image_frame!r}")
        if orientation not in ORIENTATIONS:
            raise ValueError(f"orientation: expected one of {ORIENTATIONS}, got {orientation!r}")
        if clock not in ("sender", "receive"):
            raise ValueError(f"clock: expected 'sender' or 'receive', got {clock!r}")
        if isinstance(uint16_bits, bool) or uint16_bits not in range(8, 17):
            raise ValueError(f"uint16_bits: expected an integer in 8..16, got {uint16_bits!r}")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int) or buffer_size < 1:
            raise ValueError(f"buffer_size: expected an integer >= 1, got {buffer_size!r}")
        self.host = host
        self.port = port
        self.devices = devices
        self.image_frame = image_frame
        self.orientation: Orientation = orientation
        self.clock: ClockSource = clock
        self.uint16_bits = uint16_bits
        self.buffer_size = buffer_size
        self._client = Client(
            host,
            port,
            reconnect=reconnect,
            receive_queue_size=receive_queue_size,
            on_disconnect=self._connection_ended,
        )
        self._thread: threading.Thread | None = None
        self._closed = False
        self._ended = False  # the receiver stopped (no reconnection, or closed)
        self._disconnects = 0  # connections ended so far (wakes wait())
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        # Under _lock.
        self._frames: deque[ImageFrame] = deque()
        self._numbered = 0  # frame numbers handed out
        self._received = 0  # handled: accepted + invalid
        self._accepted = 0
        self._invalid = 0
        self._dropped = 0
        self._ignored = 0
        self._last_error: str | None = None
        self._latest_time: float | None = None
        self._buffering = True
        self._overflow_said = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> IGTLImageSource:
        """Start connecting and receiving in the background; returns at once.

        See :meth:`wait_connected`.  Raises RuntimeError when started twice or
        after :meth:`close`.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("IGTLImageSource: closed, create a new one")
            if self._thread is not None:
                raise RuntimeError("IGTLImageSource: already started")
            self._thread = threading.Thread(
                target=self._run, name=f"igtl-images-{self.host}:{self.port}", daemon=True
            )
        self._client.start()
        self._thread.start()
        return self

    def close(self, timeout: float = 2.0) -> None:
        """Disconnect and stop the receiver; idempotent.  Buffered frames stay drainable."""
        with self._lock:
            self._closed = True
        self._client.close(timeout)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> IGTLImageSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._client.connected

    def wait_connected(self, timeout: float | None = None) -> bool:
        """True once connected to the server (False if ``timeout`` s passed first)."""
        return self._client.wait_connected(timeout)

    # ------------------------------------------------------------------ frames
    def drain(self) -> list[ImageFrame]:
        """Every frame received since the previous call, oldest first."""
        with self._lock:
            frames = list(self._frames)
            self._frames.clear()
            self._overflow_said = False
        return frames

    @property
    def buffering(self) -> bool:
        """Whether received frames are kept for :meth:`drain` (default True).

        A session turns it off while nothing is recorded (the alignment): frames are
        then counted and their time kept (:meth:`latest_frame_time`, the watchdog), not
        buffered, so a long alignment neither fills the buffer nor floods the log.
        Turning it off also forgets the buffered frames.
        """
        return self._buffering

    @buffering.setter
    def buffering(self, keep: bool) -> None:
        with self._lock:
            self._buffering = bool(keep)
            if not keep:
                self._frames.clear()
                self._overflow_said = False

    def latest_frame_time(self) -> float | None:
        """``timestamp`` of the latest frame accepted (buffered or not), s; ``None``
        before the first."""
        with self._lock:
            return self._latest_time

    def wait(self, count: int = 1, timeout: float | None = None) -> int:
        """Wait until at least ``count`` frames are buffered; return how many are.

        Returns fewer than ``count`` when ``timeout`` s pass first, the source is
        closed, or the connection ends meanwhile (with ``reconnect`` the source goes
        on reconnecting; call again to wait on the next connection).
        """
        with self._arrived:
            seen = self._disconnects
            self._arrived.wait_for(
                lambda: (
                    len(self._frames) >= count
                    or self._closed
                    or self._ended
                    or self._disconnects != seen
                ),
                timeout,
            )
            return len(self._frames)

    def _connection_ended(self, reason: BaseException | None) -> None:
        with self._arrived:
            self._disconnects += 1
            self._arrived.notify_all()

    def stats(self) -> IGTLImageStats:
        with self._lock:
            return IGTLImageStats(
                received=self._received,
                accepted=self._accepted,
                invalid=self._invalid,
                dropped_overflow=self._dropped,
                ignored=self._ignored,
                buffered=len(self._frames),
                connected=self._client.connected,
                link=self._client.stats(),
                last_error=self._last_error,
            )

    # ------------------------------------------------------------------ receiving
    def _run(self) -> None:
        while True:
            try:
                record = self._client.receive()
            except ConnectionClosedError:
                break
            try:
                self._handle(record)
            except Exception:  # a bug must not end the stream silently
                logger.exception("IGTLImageSource: failed on a message from %s", record.peer)
                with self._lock:
                    self._received += 1
                    self._invalid += 1
                    self._last_error = "internal error (see log)"
        with self._arrived:
            self._ended = True
            self._arrived.notify_all()

    def _handle(self, record: ReceivedMessage) -> None:
        selected = record.type == "IMAGE" and (
            self.devices is None or record.device_name in self.devices
        )
        with self._lock:
            if not selected:
                self._ignored += 1
                return
            self._numbered += 1
            number = self._numbered
        try:
            frame = self._convert(record, number)
        except _Rejected as exc:
            text = f"IMAGE {number} from {record.device_name!r} rejected: {exc}"
            with self._lock:
                self._received += 1
                self._invalid += 1
                first = self._last_error != text
                self._last_error = text
            (logger.warning if first else logger.debug)("%s", text)
            return
        with self._arrived:
            self._received += 1
            self._accepted += 1
            self._latest_time = frame.timestamp
            if not self._buffering:
                return
            if len(self._frames) >= self.buffer_size:
                self._frames.popleft()
                self._dropped += 1
                self._last_error = (
                    f"buffer of {self.buffer_size} frames full: dropping the oldest until "
                    f"drained ({self._dropped} so far, counted in stats)"
                )
                if not self._overflow_said:  # once until the next drain, not per frame
                    self._overflow_said = True
                    logger.warning(
                        "IGTLImageSource %s:%d: %s", self.host, self.port, self._last_error
                    )
            self._frames.append(frame)
            self._arrived.notify_all()

    def _convert(self, record: ReceivedMessage, number: int) -> ImageFrame:
        image = record.content
        if not isinstance(image, Image):  # pragma: no cover - the codec guarantees it
            raise _Rejected(f"content is {type(image).__name__}, not Image")
        nk, nj, ni, ncomp = image.pixels.shape
        if nk != 1:
            raise _Rejected(f"{nk} slices, expected a 2-D image (1 slice)")
        if ncomp != 1:
            raise _Rejected(f"{ncomp} components, expected 1 (grey B-mode)")
        pixels = image.pixels[0, :, :, 0]
        kind = pixels.dtype.str[1:]
        if kind == "u1":
            grey: NDArray[np.uint8] = pixels
        elif kind == "u2":
            shifted = pixels.astype(np.uint16) >> (self.uint16_bits - 8)
            grey = np.minimum(shifted, 255).astype(np.uint8)
        else:
            raise _Rejected(f"scalar type {pixels.dtype} not supported (uint8 or uint16)")
        m = np.array(image.ijk2world)
        if self.orientation[0] == "U":  # unmarked side at column 0: mirror the columns
            grey = grey[:, ::-1]
            m[:3, 3] += (ni - 1) * m[:3, 0]
            m[:3, 0] = -m[:3, 0]
        if self.orientation[1] == "N":  # near field at the bottom: mirror the rows
            grey = grey[::-1, :]
            m[:3, 3] += (nj - 1) * m[:3, 1]
            m[:3, 1] = -m[:3, 1]
        if not grey.flags.c_contiguous:
            grey = np.ascontiguousarray(grey)
            grey.setflags(write=False)
        try:
            pose, spacing = ijk2world_to_pose(m)
        except ValueError as exc:
            raise _Rejected(str(exc)) from None
        frame_name = self.image_frame or frame_of_device(record.device_name)
        extras: dict[str, Any] = {
            "image_frame": frame_name,
            "receive_time": record.receive_time,
            "sequence": record.sequence,
            "peer": record.peer,
        }
        if record.metadata:
            extras["metadata"] = dict(record.metadata)
        image2probe: NDArray[np.float64] | None = None
        if frame_name == PROBE_FRAME:
            image2probe = pose
        else:
            extras[f"image2{frame_name.lower()}"] = pose
        timestamp = record.timestamp if self.clock == "sender" else record.receive_time
        return ImageFrame(
            image=grey,
            timestamp=float(timestamp),
            spacing=spacing,
            image2probe=image2probe,
            frame_number=number,
            device=record.device_name,
            extras=extras,
        )
