"""Lossless OpenIGTLink transport over TCP: :class:`Client` and :class:`Server`.

Why not pyigtl's ``OpenIGTLinkClient`` / ``OpenIGTLinkServer``: they keep only the
latest message per device (a dictionary), their outgoing ``deque(maxlen=100)``
silently drops the oldest message, they never check the CRC, the server installs
SIGINT/SIGTERM handlers and starts threads in its constructor, and both poll with
``sleep``.  This module keeps every message instead.

Guarantees
----------
* Every message read from a connection is delivered to ``receive()`` in the order
  it was sent, or its loss is counted in :class:`LinkStats` (and logged): a CRC
  mismatch (``rx_crc_errors``), content that does not decode
  (``rx_decode_errors``), or a full receive queue under a dropping policy
  (``rx_dropped``).  ``ReceivedMessage.sequence`` numbers every message read on a
  connection, so a gap shows where one was lost.
* With the default receive policy ``"block"`` nothing is dropped: when the queue is
  full the connection stops reading, TCP's window fills, and the peer's sender
  blocks (back-pressure).
* ``send()`` blocks while the connection's bounded send queue is full and raises
  :class:`SendTimeoutError` after its timeout.  Messages still queued when a
  connection closes are counted in ``tx_dropped`` (never resent: a stale robot
  command or image is worse than none).  TCP gives no acknowledgement: bytes
  written but not yet read by the peer when a connection breaks are lost
  unnoticed; OpenIGTLink has no message-level acknowledgement to detect that.
* The CRC64 of every body is checked.  A header that is malformed, announces a
  body above ``max_body_size`` or a stream that ends mid-message closes that one
  connection with a :class:`~usacq.igtl.framing.ProtocolError`; a server keeps
  serving its other clients and accepting new ones.

Hostile peers (``docs/safety.md``, "Threat model / network")
-------------------------------------------------------------
* **Memory follows the bytes received, never the header's word.**  A body is read
  into a buffer that starts at 64 KiB and doubles only as the bytes arrive, so a
  58-byte header announcing 64 MiB costs 64 KiB.  Each connection has a receive
  budget (``receive_budget`` bytes of its messages waiting in the receive queue):
  beyond it, it stops reading (TCP back-pressure) until ``receive()`` takes them.
  A server's memory is bounded by ``max_clients * (receive_budget + 2 *
  max_body_size)`` whatever the peers send, and returned when a client leaves (the
  stored errors carry no traceback, so no frame keeps a buffer alive).
* **Timeouts at message boundaries.**  A message must arrive whole within
  ``stall_timeout`` of its first byte (one byte every few seconds does not keep a
  connection); with ``idle_timeout`` a connection that completes no message for
  that long is closed (counted in ``idle_timeouts``).  A message that cannot be
  written whole within ``write_timeout`` (the peer stopped reading) closes the
  connection (``write_timeouts``).
* **Refusals are visible.**  A client beyond ``max_clients`` (or from an address
  outside ``allowed_hosts``) is sent a STATUS message (code 6, BUSY / 5, ACCESS
  DENIED) saying why, then closed; the server counts it in ``refused`` and logs it;
  a :class:`Client` counts the refusal in its own ``refused`` and ``last_error``.
* A server listening on anything but a loopback address says so in a warning.
* Nothing starts on construction: threads start in ``start()`` (or ``with``) and
  stop in ``close()``; no signal handlers are installed.

Threads: each connection has one reader and one writer thread on a blocking
socket; a client has one supervisor thread that connects and reconnects with
exponential backoff; a server has one accept thread.
"""

from __future__ import annotations

import ipaddress
import logging
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, fields
from typing import Generic, Literal, TypeVar

from usacq.igtl.codec import Content, Message, RawContent, decode_body, encode_message
from usacq.igtl.framing import (
    DEFAULT_PORT,
    HEADER_SIZE,
    CrcMismatchError,
    DecodeError,
    Header,
    ProtocolError,
    TruncatedMessageError,
    unpack_header,
)

__all__ = [
    "DEFAULT_MAX_BODY_SIZE",
    "Client",
    "ConnectionClosedError",
    "IdleTimeoutError",
    "RefusedError",
    "LinkStats",
    "NotConnectedError",
    "ReceivePolicy",
    "ReceivedMessage",
    "SendTimeoutError",
    "Server",
    "is_loopback",
]

logger = logging.getLogger(__name__)

#: Default largest body accepted: 64 MiB (a 512 x 512 x 128 int16 volume).
DEFAULT_MAX_BODY_SIZE = 64 * 1024 * 1024

#: First size of a body's receive buffer; it doubles as the bytes arrive (never the
#: header's word: a header announcing 64 MiB costs this much until the bytes come).
FIRST_BODY_CHUNK = 64 * 1024

#: STATUS codes of the OpenIGTLink specification sent with a refusal.
STATUS_ACCESS_DENIED = 5
STATUS_BUSY = 6
#: STATUS ``error_name`` of a refusal (what a :class:`Client` recognises).
REFUSAL_NAME = "ConnectionRefused"
_STATUS_HEAD = struct.Struct(">Hq20s")

#: What a full receive queue does with the next message: ``"block"`` stops reading
#: (lossless, back-pressure to the sender), ``"drop_oldest"`` / ``"drop_newest"``
#: discard one and count it in ``rx_dropped``.
ReceivePolicy = Literal["block", "drop_oldest", "drop_newest"]
_POLICIES = ("block", "drop_oldest", "drop_newest")

Peer = tuple[str, int]
T = TypeVar("T")

#: Refused connections answered at once (STATUS, then up to 1 s for the client to read
#: it); a flood beyond that is answered without the wait.
_REFUSALS_ANSWERED = 64


class ConnectionClosedError(ConnectionError):
    """The connection (or the client/server) is closed and nothing is left to receive.

    Attributes
    ----------
    reason : BaseException or None
        What closed it (a :class:`~usacq.igtl.framing.ProtocolError`, an ``OSError``),
        or None for an orderly close.
    """

    def __init__(self, text: str, reason: BaseException | None = None) -> None:
        super().__init__(text if reason is None else f"{text}: {reason}")
        self.reason = reason


class IdleTimeoutError(ConnectionError):
    """A connection completed no message within ``idle_timeout`` (closed, counted)."""


class RefusedError(ConnectionError):
    """The server refused the connection (client limit, address not allowed)."""


class WriteTimeoutError(TimeoutError):
    """A message could not be written whole within ``write_timeout`` (peer not reading)."""


class NotConnectedError(ConnectionError):
    """A client had no connection within the send timeout."""


class SendTimeoutError(TimeoutError):
    """The send queue stayed full for the whole timeout (the peer is not reading)."""


@dataclass(frozen=True)
class ReceivedMessage:
    """One message as received.

    Attributes
    ----------
    type : str
        Message type (``"IMAGE"``, ``"TRANSFORM"``, ...).
    device_name : str
    timestamp : float
        Seconds since 1970 on the sender's clock (0.0 = the sender left it unused).
    content : Image | Transform | String | Points | Sensor | RawContent
        Decoded content; image pixels are read-only views of the receive buffer.
    metadata : mapping of str to str
        Header version 2 metadata (empty for version 1).
    header_version : int
    message_id : int
    body_size : int
        Bytes of body on the wire.
    crc : int
        CRC64 from the header (it matched the body).
    receive_time : float
        ``time.time()`` when the last byte of the message was read.
    sequence : int
        0-based index of this message among all messages read on its connection
        (lost ones included, so gaps reveal losses).
    peer : (str, int)
        Address of the sender.
    """

    type: str
    device_name: str
    timestamp: float
    content: Content
    metadata: Mapping[str, str]
    header_version: int
    message_id: int
    body_size: int
    crc: int
    receive_time: float
    sequence: int
    peer: Peer

    @property
    def message(self) -> Message:
        """The same message, ready to be sent on (e.g. forwarded to Slicer)."""
        return Message(
            self.device_name,
            self.content,
            self.timestamp,
            self.metadata,
            self.header_version,
            self.message_id,
        )


@dataclass(frozen=True)
class LinkStats:
    """Counters of a connection, client or server (a snapshot).

    Attributes
    ----------
    rx_messages, rx_bytes : int
        Messages read whole with a correct CRC and decoded, and their bytes (header
        included).  ``rx_messages - rx_dropped`` of them reached the receive queue.
    rx_dropped : int
        Of those, discarded by a dropping receive policy (or read while closing).
    rx_crc_errors, rx_decode_errors : int
        Discarded because the CRC did not match / the content did not decode.
    tx_messages, tx_bytes : int
        Messages written to the socket, and their bytes.
    tx_dropped : int
        Queued for sending but not written when the connection closed, or written on
        a connection the server refused (it reads nothing of a refused one).
    connects, disconnects : int
    protocol_errors : int
        Connections closed because the stream was malformed, oversize, truncated or
        stalled mid-message.
    idle_timeouts : int
        Connections closed because no message completed within ``idle_timeout``.
    write_timeouts : int
        Connections closed because a message could not be written in time.
    refused : int
        Server: connections refused (client limit, address not allowed).  Client:
        refusals received from the server.
    last_error : str or None
        Text of the most recent error of any kind.
    """

    rx_messages: int = 0
    rx_bytes: int = 0
    rx_dropped: int = 0
    rx_crc_errors: int = 0
    rx_decode_errors: int = 0
    tx_messages: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0
    connects: int = 0
    disconnects: int = 0
    protocol_errors: int = 0
    idle_timeouts: int = 0
    write_timeouts: int = 0
    refused: int = 0
    last_error: str | None = None

    @property
    def rx_lost(self) -> int:
        """Messages read from the wire but not delivered."""
        return self.rx_dropped + self.rx_crc_errors + self.rx_decode_errors


_COUNTER_NAMES = tuple(f.name for f in fields(LinkStats) if f.name != "last_error")


class _Counters:
    """Thread-safe mutable counters; each update also goes to the parent's."""

    def __init__(self, parent: _Counters | None = None) -> None:
        self._lock = threading.Lock()
        self._values = dict.fromkeys(_COUNTER_NAMES, 0)
        self._last_error: str | None = None
        self._parent = parent

    def add(self, name: str, amount: int = 1) -> None:
        with self._lock:
            self._values[name] += amount
        if self._parent is not None:
            self._parent.add(name, amount)

    def error(self, text: str, name: str | None = None) -> None:
        with self._lock:
            self._last_error = text
            if name is not None:
                self._values[name] += 1
        if self._parent is not None:
            self._parent.error(text, name)

    def snapshot(self) -> LinkStats:
        with self._lock:
            return LinkStats(**self._values, last_error=self._last_error)


class _Closed(Exception):
    """Internal: the queue was closed."""


class _BoundedQueue(Generic[T]):
    """A deque with a bound, a full-queue policy, ``join`` and ``close``."""

    def __init__(
        self, maxsize: int, policy: str, on_remove: Callable[[T], None] | None = None
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size: expected >= 1, got {maxsize!r}")
        if policy not in _POLICIES:
            raise ValueError(f"queue policy: expected one of {_POLICIES}, got {policy!r}")
        self._on_remove = on_remove  # called for every item that leaves (or is refused)
        self._maxsize = maxsize
        self._policy = policy
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._unfinished = 0

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(
        self,
        item: T,
        timeout: float | None = None,
        cancelled: Callable[[], bool] | None = None,
    ) -> int:
        """Append; return how many items the policy dropped (0 or 1).

        Raises ``TimeoutError`` (policy "block", still full after ``timeout``) or
        ``_Closed`` (closed, or ``cancelled()`` turned true while waiting; see
        :meth:`wake`).
        """
        with self._cond:
            if self._closed:
                raise _Closed
            if len(self._items) >= self._maxsize:
                if self._policy == "drop_newest":
                    self._removed(item)
                    return 1
                if self._policy == "drop_oldest":
                    self._removed(self._items.popleft())
                    self._items.append(item)
                    self._cond.notify_all()
                    return 1

                def done() -> bool:
                    stop = self._closed or (cancelled is not None and cancelled())
                    return stop or len(self._items) < self._maxsize

                if not self._cond.wait_for(done, timeout):
                    raise TimeoutError
                if self._closed or (cancelled is not None and cancelled()):
                    raise _Closed
            self._items.append(item)
            self._unfinished += 1
            self._cond.notify_all()
            return 0

    def get(self, timeout: float | None = None) -> T:
        """Pop the oldest; ``TimeoutError`` if none in time, ``_Closed`` if closed and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                raise TimeoutError
            if not self._items:
                raise _Closed
            item = self._items.popleft()
            self._removed(item)
            self._cond.notify_all()
            return item

    def drain(self) -> list[T]:
        """Pop everything queued now."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            self._unfinished -= len(items)
            for item in items:
                self._removed(item)
            self._cond.notify_all()
            return items

    def _removed(self, item: T) -> None:
        if self._on_remove is not None:
            self._on_remove(item)

    def task_done(self) -> None:
        with self._cond:
            self._unfinished -= 1
            self._cond.notify_all()

    def join(self, timeout: float | None) -> bool:
        """Wait until every put item was taken and marked done (or the queue closed)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._unfinished <= 0 or self._closed, timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def wake(self) -> None:
        """Make waiting ``put`` calls re-check their ``cancelled`` predicate."""
        with self._cond:
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._closed


#: recv flag for a read that does not block (0 where the platform has none).
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)


def _wait_readable(sock: socket.socket, timeout: float | None) -> bool:
    """True when ``sock`` has data (or EOF) within ``timeout`` s (None: no limit)."""
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        return bool(poller.poll(None if timeout is None else max(0.0, timeout) * 1000.0))
    ready, _, _ = select.select([sock], [], [], timeout)
    return bool(ready)


def _configure(sock: socket.socket, write_timeout: float | None) -> None:
    # A blocking socket (a Python-level timeout would poll before every recv and send);
    # the kernel's SO_SNDTIMEO bounds each send instead: a peer that reads nothing for
    # that long makes send fail with EAGAIN (reads always wait in poll first).
    sock.settimeout(None)
    if write_timeout is not None and hasattr(socket, "SO_SNDTIMEO"):
        sec = int(write_timeout)
        usec = int(round((write_timeout - sec) * 1e6))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", sec, usec))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", 5), ("TCP_KEEPINTVL", 2), ("TCP_KEEPCNT", 3)):
        if hasattr(socket, name):
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _positive_or_none(name: str, value: float | None) -> None:
    if value is not None and not (isinstance(value, int | float) and value > 0):
        raise ValueError(f"{name}: expected seconds > 0 or None, got {value!r}")


@dataclass(frozen=True)
class _Options:
    """What every connection of one endpoint shares (checked once)."""

    max_body_size: int
    send_queue_size: int
    stall_timeout: float | None
    idle_timeout: float | None
    write_timeout: float | None
    receive_budget: int

    def __post_init__(self) -> None:
        if self.max_body_size < 0:
            raise ValueError(f"max_body_size: expected >= 0 bytes, got {self.max_body_size!r}")
        if self.receive_budget < 1:
            raise ValueError(f"receive_budget: expected >= 1 byte, got {self.receive_budget!r}")
        _positive_or_none("stall_timeout", self.stall_timeout)
        _positive_or_none("idle_timeout", self.idle_timeout)
        _positive_or_none("write_timeout", self.write_timeout)


def _check_options(receive_queue_size: int, receive_policy: str, send_queue_size: int) -> None:
    if receive_queue_size < 1 or send_queue_size < 1:
        raise ValueError(
            f"queue sizes: expected >= 1, got receive {receive_queue_size!r}, "
            f"send {send_queue_size!r}"
        )
    if receive_policy not in _POLICIES:
        raise ValueError(f"receive_policy: expected one of {_POLICIES}, got {receive_policy!r}")


def _options(
    max_body_size: int,
    send_queue_size: int,
    stall_timeout: float | None,
    idle_timeout: float | None,
    write_timeout: float | None,
    receive_budget: int | None,
) -> _Options:
    budget = max(max_body_size, 1 << 20) if receive_budget is None else receive_budget
    return _Options(
        max_body_size, send_queue_size, stall_timeout, idle_timeout, write_timeout, budget
    )


def _normal_host(host: str) -> str:
    """An address in one spelling (``::ffff:127.0.0.1`` -> ``127.0.0.1``)."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return str(address.ipv4_mapped)
    return str(address)


def _without_traceback(error: BaseException) -> BaseException:
    """``error`` with the tracebacks of its whole chain cleared.

    A stored exception's traceback holds the frames that raised it, and with them
    every buffer they referenced (a half-read body): kept as a connection's error it
    would keep that memory alive until the cycle collector runs."""
    seen: set[int] = set()
    e: BaseException | None = error
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        e.__traceback__ = None
        e = e.__cause__ or e.__context__
    return error


@dataclass(frozen=True)
class _Held:
    """A received message in the receive queue, charged to its connection's budget."""

    record: ReceivedMessage
    conn: _Connection | None
    size: int


def _release(item: _Held) -> None:
    if item.conn is not None:
        item.conn.release(item.size)


def _refusal_frame(code: int, text: str) -> bytearray:
    """A STATUS message saying why a connection is refused."""
    body = _STATUS_HEAD.pack(code, 0, REFUSAL_NAME.encode("ascii")) + text.encode("ascii") + b"\0"
    return encode_message(Message("Server", RawContent("STATUS", body)))


def _refusal_text(content: Content) -> str | None:
    """The text of a refusal STATUS (see :func:`_refusal_frame`), else None."""
    if not isinstance(content, RawContent) or content.type != "STATUS":
        return None
    data = content.data
    if len(data) < _STATUS_HEAD.size:
        return None
    code, _, name = _STATUS_HEAD.unpack_from(data)
    if name.split(b"\0", 1)[0] != REFUSAL_NAME.encode("ascii"):
        return None
    text = data[_STATUS_HEAD.size :].split(b"\0", 1)[0].decode("ascii", "replace")
    return f"refused by the server (STATUS {code}): {text}"


class _Connection:
    """One connected socket: a reader thread, a writer thread, a bounded send queue."""

    def __init__(
        self,
        sock: socket.socket,
        peer: Peer,
        receive_queue: _BoundedQueue[_Held],
        counters: _Counters,
        options: _Options,
        *,
        on_closed: Callable[[_Connection], None] | None = None,
        is_client: bool = False,
    ) -> None:
        self.sock = sock
        self.peer = peer
        self.counters = counters
        self.error: BaseException | None = None
        self.closed = threading.Event()
        self._rx = receive_queue
        self._tx: _BoundedQueue[bytes | bytearray] = _BoundedQueue(options.send_queue_size, "block")
        self._options = options
        self._on_closed = on_closed
        self._is_client = is_client
        self._lock = threading.Lock()
        self._finishing = False
        self._refused = False  # a client's connection the server refused
        self._threads_left = 2
        self._held = 0  # bytes of this connection's messages in the receive queue
        self._held_cond = threading.Condition()
        self._threads = [
            threading.Thread(target=self._read_loop, name=f"igtl-read-{peer}", daemon=True),
            threading.Thread(target=self._write_loop, name=f"igtl-write-{peer}", daemon=True),
        ]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    # ------------------------------------------------------------------ sending
    def send_frame(self, frame: bytes | bytearray, timeout: float | None) -> None:
        try:
            self._tx.put(frame, timeout)
        except TimeoutError:
            raise SendTimeoutError(
                f"send queue to {self.peer} still full after {timeout:.3g} s (peer not reading)"
            ) from None
        except _Closed:
            raise ConnectionClosedError(
                f"connection to {self.peer} is closed", self.error
            ) from None

    def flush(self, timeout: float | None) -> bool:
        return self._tx.join(timeout)

    def _write_loop(self) -> None:
        try:
            while True:
                try:
                    frame = self._tx.get()
                except _Closed:
                    break
                size = len(frame)
                try:
                    self.sock.sendall(frame)
                except (TimeoutError, BlockingIOError):  # SO_SNDTIMEO expired
                    self.counters.add("tx_dropped")
                    self._finish(
                        None
                        if self._finishing
                        else WriteTimeoutError(
                            f"{self.peer} did not read a {size}-byte message within "
                            f"{self._options.write_timeout} s (write_timeout)"
                        )
                    )
                    break
                except OSError as exc:
                    self.counters.add("tx_dropped")
                    self._finish(None if self._finishing else exc)
                    break
                finally:
                    del frame
                    self._tx.task_done()
                with self._lock:  # against a refusal read meanwhile (below)
                    self.counters.add("tx_messages")
                    if self._refused:  # it went out after the server had refused us
                        self.counters.add("tx_dropped")
                self.counters.add("tx_bytes", size)
        finally:
            self._thread_exited()

    # ---------------------------------------------------------------- receiving
    def release(self, size: int) -> None:
        """A message of ``size`` bytes left the receive queue (taken or dropped)."""
        with self._held_cond:
            self._held -= size
            self._held_cond.notify_all()

    def _wait_for_budget(self) -> None:
        """Before a message: stop reading while this connection's queued bytes exceed
        its budget (TCP back-pressure), until ``receive()`` takes them or it closes."""
        with self._held_cond:
            while self._held >= self._options.receive_budget and not self._finishing:
                self._held_cond.wait(0.5)

    def _recv_some(self, view: memoryview, deadline: float | None, what: str, idle: bool) -> int:
        """Read what is there; else wait until readable (or ``deadline``,
        ``time.monotonic()``) and read."""
        if _DONTWAIT and not self._finishing:
            try:
                return self.sock.recv_into(view, 0, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                pass  # nothing yet: wait below
        wait = None if deadline is None else deadline - time.monotonic()
        if wait is not None and wait <= 0 or not _wait_readable(self.sock, wait):
            if idle:
                raise IdleTimeoutError(
                    f"{self.peer} completed no message for {self._options.idle_timeout} s "
                    "(idle_timeout)"
                )
            raise TruncatedMessageError(
                f"{what} from {self.peer} not complete within {self._options.stall_timeout} s "
                "of its first byte (stall_timeout)"
            )
        if self._finishing:
            raise ConnectionAbortedError("closing")
        return self.sock.recv_into(view)

    def _read_message(self, last: float) -> tuple[Header, bytearray] | None:
        """One header and its body; None at a clean end of stream between messages.

        ``last`` is when the previous message completed (``time.monotonic()``): the
        idle deadline counts from there, the stall deadline from the first byte."""
        opts = self._options
        head = bytearray(HEADER_SIZE)
        idle_deadline = None if opts.idle_timeout is None else last + opts.idle_timeout
        with memoryview(head) as view:
            n = self._recv_some(view, idle_deadline, "a header", idle=True)
            if n == 0:
                return None
            stall_deadline = (
                None if opts.stall_timeout is None else time.monotonic() + opts.stall_timeout
            )
            got = n
            while got < HEADER_SIZE:
                n = self._recv_some(view[got:], stall_deadline, "a header", idle=False)
                if n == 0:
                    raise TruncatedMessageError(
                        f"{self.peer} closed the connection after {got} of {HEADER_SIZE} "
                        "bytes of a header"
                    )
                got += n
        header = unpack_header(head, opts.max_body_size)
        size = header.body_size
        what = f"the {header.type} body from device {header.device_name!r}"
        # Allocated as the bytes arrive, never on the header's word: chunks that double
        # the bytes held (64 KiB, 64 KiB, 128 KiB, ...), each filled in place, joined
        # once at the end (one copy) when there is more than one.
        chunks: list[bytearray] = []
        got = 0
        while got < size:
            chunk = bytearray(min(size - got, max(FIRST_BODY_CHUNK, got)))
            filled = 0
            with memoryview(chunk) as view:
                while filled < len(chunk):
                    with view[filled:] as part:
                        n = self._recv_some(part, stall_deadline, what, idle=False)
                    if n == 0:
                        raise TruncatedMessageError(
                            f"{self.peer} closed the connection after {got + filled} of "
                            f"{size} bytes of {what}"
                        )
                    filled += n
            chunks.append(chunk)
            got += filled
        if len(chunks) == 1:
            return header, chunks[0]
        body = bytearray().join(chunks)
        chunks.clear()
        return header, body

    def _read_loop(self) -> None:
        error: BaseException | None = None
        sequence = 0
        try:
            last = time.monotonic()
            while True:
                waited = time.monotonic()
                self._wait_for_budget()
                if self._finishing:
                    break
                last += time.monotonic() - waited  # waiting on our consumer is not idling
                got = self._read_message(last)
                if got is None:
                    break
                header, body = got
                del got
                receive_time = time.time()
                last = time.monotonic()
                index, sequence = sequence, sequence + 1
                try:
                    message = decode_body(header, body)
                except CrcMismatchError as exc:
                    logger.warning("dropped message #%d from %s: %s", index, self.peer, exc)
                    self.counters.error(str(exc), "rx_crc_errors")
                    continue
                except DecodeError as exc:
                    logger.warning("dropped message #%d from %s: %s", index, self.peer, exc)
                    self.counters.error(str(exc), "rx_decode_errors")
                    continue
                finally:
                    del body
                if self._is_client:
                    refusal = _refusal_text(message.content)
                    if refusal is not None:
                        self._count_received(header.body_size)
                        self.counters.error(f"{self.peer}: {refusal}", "refused")
                        # what it wrote on this connection was never read by the server,
                        # and what the writer still puts out after this point neither
                        with self._lock:
                            self._refused = True
                            sent = self.counters.snapshot().tx_messages
                            self.counters.add("tx_dropped", sent)
                        error = RefusedError(f"{self.peer}: {refusal}")
                        break
                record = ReceivedMessage(
                    type=header.type,
                    device_name=header.device_name,
                    timestamp=header.timestamp,
                    content=message.content,
                    metadata=message.metadata,
                    header_version=header.version,
                    message_id=message.message_id,
                    body_size=header.body_size,
                    crc=header.crc,
                    receive_time=receive_time,
                    sequence=index,
                    peer=self.peer,
                )
                del message
                size = HEADER_SIZE + header.body_size
                with self._held_cond:
                    self._held += size
                # Counted once its fate is known (queued or dropped), rx_messages last:
                # whoever sees rx_messages == n also sees the n-th message in the queue
                # and every drop before it.
                try:
                    dropped = self._rx.put(
                        _Held(record, self, size), cancelled=lambda: self._finishing
                    )
                except _Closed:
                    self.release(size)
                    self.counters.add("rx_dropped")
                    self._count_received(header.body_size)
                    break
                del record
                last = time.monotonic()  # a blocked put (our consumer) is not idling
                if dropped:
                    self.counters.error(
                        f"receive queue full, policy dropped a message from {self.peer}",
                        "rx_dropped",
                    )
                self._count_received(header.body_size)
        except (ProtocolError, OSError) as exc:
            error = exc
        except Exception as exc:  # a bug here must close the connection loudly, not silently
            logger.exception("reader of %s failed", self.peer)
            error = exc
        finally:
            self._finish(None if self._finishing else error)
            error = None
            self._thread_exited()

    def _count_received(self, body_size: int) -> None:
        self.counters.add("rx_bytes", HEADER_SIZE + body_size)
        self.counters.add("rx_messages")

    # ------------------------------------------------------------------ closing
    def _finish(self, error: BaseException | None) -> None:
        """First call wins: record why, wake both threads."""
        with self._lock:
            if self._finishing:
                return
            self._finishing = True
            self.error = None if error is None else _without_traceback(error)
        if error is not None:
            if isinstance(error, IdleTimeoutError):
                name: str | None = "idle_timeouts"
            elif isinstance(error, WriteTimeoutError):
                name = "write_timeouts"
            elif isinstance(error, ProtocolError):
                name = "protocol_errors"
            else:
                name = None
            if not isinstance(error, RefusedError):  # counted where it was read
                self.counters.error(f"connection {self.peer}: {error}", name)
            logger.warning("closing connection %s: %s", self.peer, error)
        with self._held_cond:
            self._held_cond.notify_all()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._tx.close()
        self._rx.wake()
        pending = self._tx.drain()
        if pending:
            self.counters.add("tx_dropped", len(pending))

    def _thread_exited(self) -> None:
        with self._lock:
            self._threads_left -= 1
            last = self._threads_left == 0
        if not last:
            return
        self.sock.close()
        self.counters.add("disconnects")
        if self._on_closed is not None:
            self._on_closed(self)
        self.closed.set()

    def close(self, timeout: float | None = 2.0) -> None:
        """Flush what is queued (up to ``timeout``), then close."""
        if not self._finishing:
            self.flush(timeout)
        self._finish(None)
        if threading.current_thread() not in self._threads:
            self.closed.wait(timeout)


def _deadline_left(deadline: float | None) -> float | None:
    return None if deadline is None else max(0.0, deadline - time.monotonic())


class _Endpoint:
    """What Client and Server share: the receive queue and the counters."""

    def __init__(self, receive_queue_size: int, receive_policy: str) -> None:
        self._rx: _BoundedQueue[_Held] = _BoundedQueue(
            receive_queue_size, receive_policy, on_remove=_release
        )
        self._counters = _Counters()
        self._end_reason: BaseException | None = None
        self._end_text = "closed"

    def receive(self, timeout: float | None = None) -> ReceivedMessage:
        """The next message, oldest first.

        Parameters
        ----------
        timeout : float, s, optional
            Wait at most this long; None waits until a message arrives or the
            endpoint closes.

        Raises
        ------
        TimeoutError
            Nothing arrived within ``timeout``.
        ConnectionClosedError
            Closed and everything received before has been returned; ``reason``
            says why (e.g. a truncated message).
        """
        try:
            return self._rx.get(timeout).record
        except TimeoutError:
            raise TimeoutError(f"no message within {timeout} s") from None
        except _Closed:
            raise ConnectionClosedError(self._end_text, self._end_reason) from None

    def drain(self) -> list[ReceivedMessage]:
        """Every message received so far and not yet returned, oldest first (no waiting)."""
        return [item.record for item in self._rx.drain()]

    def pending(self) -> int:
        """Number of received messages waiting in the queue."""
        return len(self._rx)

    def stats(self) -> LinkStats:
        """Counters summed over all connections so far."""
        return self._counters.snapshot()


class Client(_Endpoint):
    """OpenIGTLink client with reconnection and exponential backoff.

    Parameters
    ----------
    host : str
    port : int
        18944 by default (Slicer, PLUS).
    reconnect : bool
        Reconnect after a failed connect or a lost connection, waiting
        ``backoff_initial`` s, then twice as long each failure up to
        ``backoff_max`` s.  When False, the first disconnect ends the client:
        ``receive()`` returns what arrived, then raises ConnectionClosedError.
    connect_timeout : float, s
    backoff_initial, backoff_max : float, s
    max_body_size : int, bytes
        Larger bodies close the connection with BodyTooLargeError, unallocated.
    receive_queue_size : int
        Messages held for ``receive()``; kept across reconnections.
    receive_policy : {"block", "drop_oldest", "drop_newest"}
    send_queue_size : int
        Frames queued per connection before ``send()`` blocks.
    stall_timeout : float or None, s
        A message must arrive whole within this long of its first byte, else the
        connection closes (a trickle of bytes does not keep it).
    idle_timeout : float or None, s
        A connection that completes no message for this long is closed (counted in
        ``idle_timeouts``); None (default for a client): never.
    write_timeout : float or None, s
        A message not written whole within this long (the peer stopped reading)
        closes the connection (``write_timeouts``).
    receive_budget : int, bytes, optional
        Bytes of received messages waiting in the receive queue beyond which the
        connection stops reading until ``receive()`` takes them (back-pressure);
        default ``max(max_body_size, 1 MiB)``.

    Examples
    --------
    >>> with Client("127.0.0.1", 18944) as client:  # doctest: +SKIP
    ...     client.wait_connected(5.0)
    ...     frame = client.receive(timeout=1.0)
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        reconnect: bool = True,
        connect_timeout: float = 2.0,
        backoff_initial: float = 0.05,
        backoff_max: float = 2.0,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        receive_queue_size: int = 128,
        receive_policy: ReceivePolicy = "block",
        send_queue_size: int = 32,
        stall_timeout: float | None = 10.0,
        idle_timeout: float | None = None,
        write_timeout: float | None = 10.0,
        receive_budget: int | None = None,
        on_disconnect: Callable[[BaseException | None], None] | None = None,
    ) -> None:
        _check_options(receive_queue_size, receive_policy, send_queue_size)
        self._options = _options(
            max_body_size,
            send_queue_size,
            stall_timeout,
            idle_timeout,
            write_timeout,
            receive_budget,
        )
        self._on_disconnect = on_disconnect
        if not 0 < backoff_initial <= backoff_max:
            raise ValueError(
                f"backoff: expected 0 < initial <= max, got {backoff_initial!r}, {backoff_max!r}"
            )
        super().__init__(receive_queue_size, receive_policy)
        self.host = host
        self.port = int(port)
        self._reconnect = reconnect
        self._connect_timeout = connect_timeout
        self._backoff = (backoff_initial, backoff_max)
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._conn: _Connection | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._end_text = f"client of {host}:{port} closed"

    def __enter__(self) -> Client:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> Client:
        """Start connecting in the background (returns at once; see :meth:`wait_connected`)."""
        with self._lock:
            if self._thread is not None:
                raise RuntimeError("client already started")
            self._thread = threading.Thread(
                target=self._run, name=f"igtl-client-{self.host}:{self.port}", daemon=True
            )
        self._thread.start()
        return self

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float | None = None) -> bool:
        """True once connected (False if ``timeout`` s passed first)."""
        return self._connected.wait(timeout)

    def _run(self) -> None:
        delay = self._backoff[0]
        reason: BaseException | None = None
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), self._connect_timeout)
            except OSError as exc:
                reason = exc
                self._counters.error(f"connect to {self.host}:{self.port} failed: {exc}")
                if not self._reconnect or self._stop.wait(delay):
                    break
                delay = min(2 * delay, self._backoff[1])
                continue
            _configure(sock, self._options.write_timeout)
            conn = _Connection(
                sock,
                (self.host, self.port),
                self._rx,
                _Counters(self._counters),
                self._options,
                on_closed=self._lost,
                is_client=True,
            )
            with self._lock:
                if self._stop.is_set():
                    sock.close()
                    break
                self._conn = conn
                conn.counters.add("connects")
                conn.start()
            self._connected.set()
            delay = self._backoff[0]
            conn.closed.wait()
            reason = conn.error
            if not self._reconnect:
                break
        self._end_reason = reason
        if not self._stop.is_set():
            self._end_text = f"connection to {self.host}:{self.port} closed"
        self._rx.close()

    def _lost(self, conn: _Connection) -> None:
        self._connected.clear()
        with self._lock:
            if self._conn is conn:
                self._conn = None
        logger.info("disconnected from %s:%d (%s)", self.host, self.port, conn.error or "orderly")
        if self._on_disconnect is not None:
            try:
                self._on_disconnect(conn.error)
            except Exception:
                logger.exception("on_disconnect callback of %s:%d failed", self.host, self.port)

    def send(self, message: Message, timeout: float | None = None) -> None:
        """Queue a message for sending, blocking while the send queue is full.

        Parameters
        ----------
        message : Message
        timeout : float, s, optional
            Longest wait, for a connection and then for room in the queue.

        Raises
        ------
        NotConnectedError
            No connection within ``timeout``.
        SendTimeoutError
            The queue stayed full.
        ConnectionClosedError
            The connection closed while waiting, or the client is closed.
        """
        frame = encode_message(message)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._stop.is_set() or self._rx.closed:
                raise ConnectionClosedError(self._end_text, self._end_reason)
            if not self._connected.wait(_deadline_left(deadline)):
                raise NotConnectedError(
                    f"not connected to {self.host}:{self.port} within {timeout} s "
                    f"(last error: {self._counters.snapshot().last_error})"
                )
            with self._lock:
                conn = self._conn
            if conn is None:
                continue
            try:
                conn.send_frame(frame, _deadline_left(deadline))
                return
            except ConnectionClosedError:
                if not self._reconnect:
                    raise
                conn.closed.wait(_deadline_left(deadline))  # then wait for the next one

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued message has been written to the socket."""
        with self._lock:
            conn = self._conn
        return True if conn is None else conn.flush(timeout)

    def close(self, timeout: float | None = 2.0) -> None:
        """Flush (up to ``timeout`` s), disconnect and stop; idempotent."""
        self._stop.set()
        with self._lock:
            conn = self._conn
        if conn is not None:
            conn.close(timeout)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._rx.close()


class Server(_Endpoint):
    """OpenIGTLink server for several clients at once.

    ``broadcast()`` sends to every connected client (encoded once), ``send_to()``
    to one; ``receive()`` returns messages from all clients, each tagged with its
    ``peer``, in order per client.  A client that sends garbage is disconnected
    and counted; the others are not affected.

    Parameters
    ----------
    host : str
        Interface to listen on; 127.0.0.1 by default (use "0.0.0.0" for all: a
        warning says the server is then reachable from other machines).
    port : int
        0 picks a free port (read it back from :attr:`port`).
    max_clients : int
        Further connections are refused visibly: sent a STATUS (BUSY) saying so,
        closed, counted in ``refused`` and logged.
    allowed_hosts : collection of str, optional
        Only clients from these addresses are served; others are refused the same
        way (STATUS ACCESS DENIED).  None: any address that can reach ``host``.
    idle_timeout : float or None, s
        A client that completes no message for this long is closed (counted in
        ``idle_timeouts``), so silent connections cannot hold every slot; None for a
        server whose clients only listen (a viewer sends nothing).
    max_body_size, receive_queue_size, receive_policy, send_queue_size, stall_timeout, \
write_timeout, receive_budget
        As for :class:`Client`; the receive queue is shared by all clients, the
        budget is per client.  Memory held for received data is bounded by
        ``max_clients * (receive_budget + 2 * max_body_size)``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        max_clients: int = 16,
        allowed_hosts: Collection[str] | None = None,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        receive_queue_size: int = 128,
        receive_policy: ReceivePolicy = "block",
        send_queue_size: int = 32,
        stall_timeout: float | None = 10.0,
        idle_timeout: float | None = 60.0,
        write_timeout: float | None = 10.0,
        receive_budget: int | None = None,
    ) -> None:
        _check_options(receive_queue_size, receive_policy, send_queue_size)
        if max_clients < 1:
            raise ValueError(f"max_clients: expected >= 1, got {max_clients!r}")
        if isinstance(allowed_hosts, str):
            raise ValueError(
                f"allowed_hosts: expected a collection of addresses, got {allowed_hosts!r}"
            )
        self._options = _options(
            max_body_size,
            send_queue_size,
            stall_timeout,
            idle_timeout,
            write_timeout,
            receive_budget,
        )
        super().__init__(receive_queue_size, receive_policy)
        self.host = host
        self._requested_port = int(port)
        self._max_clients = max_clients
        self._allowed = (
            None if allowed_hosts is None else frozenset(map(_normal_host, allowed_hosts))
        )
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._conns: dict[Peer, _Connection] = {}
        self._cond = threading.Condition()
        self._closing = False
        self._end_text = "server closed"
        # refusals being answered at once (each a thread for up to 1 s): dozens of clients
        # at once are each told why; beyond that, a flood, the answer is best effort
        self._refusing = threading.BoundedSemaphore(_REFUSALS_ANSWERED)

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The port listened on (the real one when constructed with port 0)."""
        if self._listener is None:
            return self._requested_port
        return int(self._listener.getsockname()[1])

    def start(self) -> Server:
        """Bind, listen and start accepting clients."""
        if self._listener is not None:
            raise RuntimeError("server already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, self._requested_port))
            listener.listen(self._max_clients)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        if not is_loopback(self.host):
            logger.warning(
                "OpenIGTLink server listening on %s:%d: reachable from other machines%s",
                self.host,
                self.port,
                "" if self._allowed is None else f" (served: {', '.join(sorted(self._allowed))})",
            )
        self._thread = threading.Thread(
            target=self._accept_loop, name=f"igtl-server-{self.port}", daemon=True
        )
        self._thread.start()
        return self

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, address = self._listener.accept()
            except OSError:
                break  # closed
            peer: Peer = (str(address[0]), int(address[1]))
            with self._cond:
                if self._closing:
                    sock.close()
                    continue
                if self._allowed is not None and _normal_host(peer[0]) not in self._allowed:
                    self._refuse(sock, peer, STATUS_ACCESS_DENIED, "address not allowed")
                    continue
                if len(self._conns) >= self._max_clients:
                    self._refuse(
                        sock, peer, STATUS_BUSY, f"{self._max_clients} clients already connected"
                    )
                    continue
                _configure(sock, self._options.write_timeout)
                conn = _Connection(
                    sock,
                    peer,
                    self._rx,
                    _Counters(self._counters),
                    self._options,
                    on_closed=self._forget,
                )
                self._conns[peer] = conn
                conn.counters.add("connects")
                conn.start()
                self._cond.notify_all()
            logger.info("client %s connected", peer)

    def _refuse(self, sock: socket.socket, peer: Peer, code: int, why: str) -> None:
        """Tell a refused client why (STATUS), count and log it, close (accept thread)."""
        text = f"refused {peer[0]}:{peer[1]}: {why}"
        self._counters.error(text, "refused")
        refused = self._counters.snapshot().refused
        if refused == 1 or refused % 100 == 0:
            logger.warning(
                "OpenIGTLink server on port %d %s (%d refused so far)", self.port, text, refused
            )
        frame = _refusal_frame(code, why)
        if not self._refusing.acquire(blocking=False):
            # a flood: the answer without waiting for the client to read it (what it sent
            # unread, the close may reset the connection before the client reads why)
            try:
                sock.setblocking(False)
                sock.send(frame)
            except OSError:
                pass
            sock.close()
            return

        def answer() -> None:
            try:
                sock.settimeout(1.0)
                sock.sendall(frame)
                sock.shutdown(socket.SHUT_WR)
                # Read what it sent until it closes (1 s at most), so that the close
                # does not reset the connection before the client has read why.
                deadline = time.monotonic() + 1.0
                while time.monotonic() < deadline and sock.recv(65536):
                    pass
            except OSError:
                pass
            finally:
                sock.close()
                self._refusing.release()

        threading.Thread(target=answer, name=f"igtl-refuse-{peer}", daemon=True).start()

    def _forget(self, conn: _Connection) -> None:
        with self._cond:
            self._conns.pop(conn.peer, None)
            self._cond.notify_all()
        logger.info("client %s disconnected (%s)", conn.peer, conn.error or "orderly")

    @property
    def clients(self) -> list[Peer]:
        """Addresses of the connected clients."""
        with self._cond:
            return list(self._conns)

    def wait_for_clients(self, count: int = 1, timeout: float | None = None) -> bool:
        """True once at least ``count`` clients are connected."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self._conns) >= count, timeout)

    def client_stats(self, peer: Peer) -> LinkStats:
        """Counters of one connected client."""
        with self._cond:
            conn = self._conns.get(peer)
        if conn is None:
            raise KeyError(f"no client {peer} connected")
        return conn.counters.snapshot()

    def broadcast(self, message: Message, timeout: float | None = None) -> int:
        """Send to every connected client; return how many it was queued for.

        The message is encoded (and its CRC computed) once.  Blocks while a client's
        send queue is full; clients that disconnect meanwhile are skipped.

        Raises
        ------
        SendTimeoutError
            A client's queue stayed full until ``timeout`` (clients before it in
            the list have the message queued).
        """
        frame = encode_message(message)
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            conns = list(self._conns.values())
        sent = 0
        for conn in conns:
            try:
                conn.send_frame(frame, _deadline_left(deadline))
            except ConnectionClosedError:
                continue
            sent += 1
        return sent

    def send_to(self, peer: Peer, message: Message, timeout: float | None = None) -> None:
        """Send to one client (e.g. a reply to a command it sent)."""
        with self._cond:
            conn = self._conns.get(peer)
        if conn is None:
            raise ConnectionClosedError(f"no client {peer} connected")
        conn.send_frame(encode_message(message), timeout)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued message has been written to every client."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            conns = list(self._conns.values())
        return all(conn.flush(_deadline_left(deadline)) for conn in conns)

    def disconnect(self, peer: Peer, timeout: float | None = 2.0) -> None:
        """Close one client's connection (after flushing it)."""
        with self._cond:
            conn = self._conns.get(peer)
        if conn is not None:
            conn.close(timeout)

    def close(self, timeout: float | None = 2.0) -> None:
        """Stop accepting, flush and close every client (up to ``timeout`` s); idempotent."""
        with self._cond:
            self._closing = True
            conns = list(self._conns.values())
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._listener.close()
        deadline = None if timeout is None else time.monotonic() + timeout
        for conn in conns:
            conn.close(_deadline_left(deadline))
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(_deadline_left(deadline))
        self._rx.close()
