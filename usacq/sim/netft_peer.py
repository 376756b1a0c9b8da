"""A simulated ATI Net F/T box on the network: RDT over UDP and ``netftapi2.xml`` over HTTP.

:class:`NetFTPeer` answers what :class:`usacq.devices.netft.NetFTSensor` (or any RDT
client: ATI's demo, pynetft, the ROS drivers) sends to a real box:

* RDT requests (8 bytes ``!HHI``: ``0x1234``, command, sample count) on UDP:
  ``0x0002`` real-time streaming (one 36-byte record per datagram), ``0x0003``
  buffered streaming (``buffer_size`` records per datagram), ``0x0000`` stop,
  ``0x0042`` software bias (the current reading is subtracted from all later ones,
  as the box does).  A start request restarts ``rdt_sequence`` at
  ``first_sequence`` and streams ``sample count`` records (0 = until stopped) to
  the address the request came from; ``ft_sequence`` counts every sample the peer
  produced and never restarts.  Other datagrams are counted and ignored.
* ``GET /netftapi2.xml`` on HTTP: the configuration page with ``cfgcpf`` /
  ``cfgcpt``, the units as text (``scfgfu`` / ``scfgtu``) and codes (``cfgfu`` /
  ``cfgtu``), the RDT rate the records really go out at (``comrdtrate``, an integer),
  the active configuration (``setcfgsel``, ``cfgcalsel``), the sensing range
  (``cfgmr``), the status and the latest reading (``docs/netft.md`` lists them all).

What it streams comes from ``source``:

* a callable ``source(t) -> (6,)`` wrench in N and N m, with ``t`` the peer's time in
  seconds since :meth:`NetFTPeer.start` (``time.monotonic``), sampled at ``rate``;
* or an object with ``drain() -> WrenchBatch`` (the simulator's F/T sensor), polled at
  ``rate``: every sample it returns becomes one record, so the stream runs at the
  source's own rate.  Samples drained while not streaming are discarded (a box
  streams the present);
* or a :class:`WrenchFeed`, filled by another thread with each sample's instant on
  the wire: not polled, it wakes the UDP thread, which sends every record at its
  instant (how ``usacq sim serve`` streams the simulated sensor at its 83 Hz).

Wrenches are converted to the configured units, scaled by the counts per unit,
rounded and clipped to int32.  For tests the peer can drop, reorder or duplicate
chosen records, inject raw datagrams, go silent (:attr:`NetFTPeer.muted`) and report
a status word (:attr:`NetFTPeer.status`).

Nothing starts in the constructor: :meth:`NetFTPeer.start` binds the sockets (ports
0 are chosen by the OS and exposed as :attr:`NetFTPeer.port` /
:attr:`NetFTPeer.http_port`) and starts one UDP thread and one HTTP thread;
:meth:`NetFTPeer.close` stops and joins both.  By default it listens on 127.0.0.1
only.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import select
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

import numpy as np
from numpy.typing import NDArray

from usacq.devices.base import WrenchBatch
from usacq.devices.rdt import (
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    FORCE_UNIT_CODES,
    FORCE_UNITS,
    RDT_HEADER,
    RECORD,
    REQUEST,
    TORQUE_UNIT_CODES,
    TORQUE_UNITS,
    canonical_force_unit,
    canonical_torque_unit,
)

__all__ = ["NetFTPeer", "NetFTPeerStats", "WrenchFeed"]

logger = logging.getLogger(__name__)

_INT32_MIN = -(1 << 31)
_INT32_MAX = (1 << 31) - 1
_SEQ_MOD = 1 << 32

# How the box spells its units in netftapi2.xml (scfgfu / scfgtu).
_FORCE_TEXT = {"lbf": "lbf", "N": "N", "klbf": "klbf", "kN": "kN", "kgf": "kgf", "gf": "gf"}
_TORQUE_TEXT = {
    "lbf-in": "lbf-in",
    "lbf-ft": "lbf-ft",
    "N-m": "Nm",
    "N-mm": "Nmm",
    "kgf-cm": "kgf-cm",
    "kN-m": "kNm",
}
_FORCE_CODE = {name: code for code, name in FORCE_UNIT_CODES.items()}
_TORQUE_CODE = {name: code for code, name in TORQUE_UNIT_CODES.items()}


@dataclass(frozen=True)
class NetFTPeerStats:
    """What the peer has done since :meth:`NetFTPeer.start`.

    Attributes
    ----------
    requests : int
        Valid RDT requests received.
    bad_requests : int
        Datagrams that were not a valid request (wrong size, header or command).
    records_sent : int
        Records put on the wire (a duplicate counts twice, a dropped one not at all).
    datagrams_sent : int
    dropped : int
        Records withheld on purpose (:meth:`NetFTPeer.drop`).
    biases : int
        Software-bias commands executed.
    http_requests : int
    http_timeouts : int
        HTTP connections closed because the request did not complete within
        ``http_timeout`` (a silent or trickling client cannot hold the page).
    streaming : bool
        True while a request is being served.
    """

    requests: int = 0
    bad_requests: int = 0
    records_sent: int = 0
    datagrams_sent: int = 0
    dropped: int = 0
    biases: int = 0
    http_requests: int = 0
    http_timeouts: int = 0
    streaming: bool = False


class WrenchFeed:
    """A drain source filled from another thread, each sample sent when it is due.

    :meth:`push` appends samples with the ``time.monotonic()`` instant each is due
    on the wire (from any thread, typically the simulation's, after every servo
    step) and wakes the peer's UDP thread through :meth:`fileno` (one end of a
    socket pair); the peer then sends every sample at its due time, the way a box
    streams at its own rate, whatever the moment the sample was made.  :meth:`drain`
    takes the samples due by an instant.  Nothing is dropped silently: beyond
    ``capacity`` samples the oldest are discarded and counted in :attr:`overflow`.

    Parameters
    ----------
    rate : float, Hz, optional
        The rate of the samples pushed (the sensor's); the peer serves it as
        ``comrdtrate``.
    capacity : int
        Samples kept until drained.
    """

    def __init__(self, rate: float | None = None, capacity: int = 65536) -> None:
        if rate is not None and not (
            isinstance(rate, int | float) and math.isfinite(rate) and rate > 0
        ):
            raise ValueError(f"rate: expected > 0 Hz or None, got {rate!r}")
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, got {capacity!r}")
        self.rate = None if rate is None else float(rate)
        self.capacity = capacity
        #: Samples discarded because the buffer was full.
        self.overflow = 0
        self._lock = threading.Lock()
        self._due = np.zeros(0)
        self._times = np.zeros(0)
        self._wrench = np.zeros((0, 6))
        self._signalled = False
        self._rx, self._tx = socket.socketpair()
        self._rx.setblocking(False)
        self._tx.setblocking(False)

    def fileno(self) -> int:
        """Readable after a push (for ``select``); :meth:`drain` clears it."""
        return self._rx.fileno()

    def push(self, batch: WrenchBatch, due: Any = None) -> None:
        """Append ``batch`` and wake the reader.

        Parameters
        ----------
        batch : WrenchBatch
            times (m,), wrench (m, 6), N and N m.
        due : (m,) float, s, optional
            ``time.monotonic()`` instant at which each sample goes out; default now.
        """
        m = len(batch)
        if m == 0:
            return
        d = np.full(m, time.monotonic()) if due is None else np.asarray(due, dtype=np.float64)
        if d.shape != (m,):
            raise ValueError(f"due: expected {m} instants, got shape {d.shape}")
        with self._lock:
            self._due = np.concatenate([self._due, d])
            self._times = np.concatenate([self._times, batch.times])
            self._wrench = np.concatenate([self._wrench, batch.wrench])
            extra = self._due.size - self.capacity
            if extra > 0:
                self._due, self._times = self._due[extra:], self._times[extra:]
                self._wrench = self._wrench[extra:]
                self.overflow += extra
            wake = not self._signalled
            self._signalled = True
        if wake:
            try:
                self._tx.send(b"\0")
            except OSError:
                pass  # closed, or the pipe is full: the reader is awake anyway

    def next_due(self) -> float | None:
        """When the oldest waiting sample is due (``time.monotonic()``, s); None if none."""
        with self._lock:
            return float(self._due[0]) if self._due.size else None

    def drain(self, until: float | None = None) -> WrenchBatch:
        """The samples due by ``until`` (``time.monotonic()``, s; None: all), oldest first."""
        with self._lock:
            self._signalled = False
            try:
                while self._rx.recv(4096):
                    pass
            except OSError:
                pass  # nothing more to read (BlockingIOError) or closed
            n = self._due.size if until is None else int(np.searchsorted(self._due, until, "right"))
            out = WrenchBatch(self._times[:n], self._wrench[:n])
            self._due, self._times, self._wrench = self._due[n:], self._times[n:], self._wrench[n:]
        return out

    def close(self) -> None:
        """Close the socket pair."""
        self._rx.close()
        self._tx.close()


class _QuietHTTPServer(HTTPServer):
    allow_reuse_address = True

    def server_bind(self) -> None:
        # HTTPServer.server_bind resolves the host name (getfqdn), which can stall
        # without DNS; the name is not needed.
        socketserver.TCPServer.server_bind(self)
        host, port = self.server_address[:2]
        self.server_name = str(host)
        self.server_port = int(port)


class NetFTPeer:
    """A simulated Net F/T box (RDT over UDP, ``netftapi2.xml`` over HTTP).

    Parameters
    ----------
    source : callable or object with ``drain()``
        ``source(t) -> (6,)`` wrench, N and N m, or a ``ForceSensor``-like object whose
        ``drain()`` returns a :class:`~usacq.devices.base.WrenchBatch`.
    host : str
        Address to listen on (loopback unless ``allow_remote``).
    port : int
        RDT UDP port (0 = chosen by the OS; a real box uses 49152).
    http_port : int or None
        HTTP port (0 = chosen by the OS; a real box uses 80); None serves no HTTP.
    rate : float, Hz
        Sampling rate of a callable source; polling rate of a drain source (one
        with ``fileno()``, such as :class:`WrenchFeed`, is not polled: it wakes the
        peer when it has samples).
    stream_rate : float, Hz, optional
        The rate the records really go out at, served as ``comrdtrate`` (rounded
        to an integer, as a box reports it): by default ``rate`` for a callable
        source, the source's own ``rate`` attribute for a drain source that has one
        (a :class:`WrenchFeed`), else ``rate``.  A real box streams up to 7000 Hz;
        the paper's robot side read 83 Hz.
    counts_per_force : float, counts per ``force_unit``
    counts_per_torque : float, counts per ``torque_unit``
    force_unit, torque_unit : str
        Configured units, any spelling :func:`~usacq.devices.netft.canonical_force_unit`
        accepts (``"N"``, ``"lbf"``, ``"kgf"`` ...; ``"Nm"``, ``"N-mm"``, ``"lbf-in"`` ...).
    buffer_size : int
        Records per datagram in buffered mode (``comrdtbsiz``).
    first_sequence : int
        ``rdt_sequence`` of the first record of each request (the box starts at 1).
    serial : str
        Reported as ``setserial`` and ``cfgcalsn`` (the calibration's serial).
    max_rating : (6,) float, N and N m
        Sensing range per axis, served as ``cfgmr`` in the configured units
        (default: the Gamma SI-32-2.5, 32, 32, 100 N and 2.5 N m).
    allow_remote : bool
        Permit a non-loopback ``host`` (a warning says the box is then reachable from
        other machines).
    http_timeout : float, s
        An HTTP request must arrive whole within this long, else the connection is cut
        (counted in ``http_timeouts``).
    """

    def __init__(
        self,
        source: Callable[[float], Any] | Any,
        host: str = "127.0.0.1",
        port: int = 0,
        http_port: int | None = 0,
        rate: float = 1000.0,
        *,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        force_unit: str = "N",
        torque_unit: str = "N-m",
        buffer_size: int = 40,
        first_sequence: int = 1,
        serial: str = "FT-SIM-0001",
        stream_rate: float | None = None,
        max_rating: Any = (32.0, 32.0, 100.0, 2.5, 2.5, 2.5),
        allow_remote: bool = False,
        http_timeout: float = 2.0,
    ) -> None:
        drain = getattr(source, "drain", None)
        if callable(drain):
            self._drain: Callable[[], WrenchBatch] | None = drain
            self._fn: Callable[[float], Any] | None = None
        elif callable(source):
            self._drain = None
            self._fn = source
        else:
            raise ValueError(
                "source: expected a callable source(t) or an object with drain(), "
                f"got {type(source).__name__}"
            )
        if not allow_remote and not _is_loopback(host):
            raise ValueError(
                f"host: {host!r} is not a loopback address (pass allow_remote=True to serve it)"
            )
        for name, value in (("port", port), ("http_port", http_port)):
            if value is None and name == "http_port":
                continue
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 65536:
                raise ValueError(f"{name}: expected an integer in 0..65535, got {value!r}")
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate: expected > 0 Hz, got {rate!r}")
        for name, cpu in (
            ("counts_per_force", counts_per_force),
            ("counts_per_torque", counts_per_torque),
        ):
            if not (isinstance(cpu, int | float) and math.isfinite(cpu) and cpu > 0):
                raise ValueError(f"{name}: expected > 0, got {cpu!r}")
        if stream_rate is None:
            own = getattr(source, "rate", None) if self._drain is not None else None
            stream_rate = own if isinstance(own, int | float) else rate
        if not (
            isinstance(stream_rate, int | float) and math.isfinite(stream_rate) and stream_rate > 0
        ):
            raise ValueError(f"stream_rate: expected > 0 Hz, got {stream_rate!r}")
        mr = np.asarray(max_rating, dtype=np.float64)
        if mr.shape != (6,) or not np.all(np.isfinite(mr)) or np.any(mr <= 0):
            raise ValueError(f"max_rating: expected six values > 0 (N, N m), got {max_rating!r}")
        if not isinstance(buffer_size, int) or not 1 <= buffer_size <= 1000:
            raise ValueError(f"buffer_size: expected an integer in 1..1000, got {buffer_size!r}")
        if not isinstance(first_sequence, int) or not 0 <= first_sequence < _SEQ_MOD:
            raise ValueError(f"first_sequence: expected 0..2^32-1, got {first_sequence!r}")
        self.host = host
        self.port = port
        self.http_port = http_port
        self.rate = float(rate)
        self.stream_rate = float(stream_rate)
        self.max_rating = mr
        if not (isinstance(http_timeout, int | float) and 0 < http_timeout < 3600):
            raise ValueError(f"http_timeout: expected seconds > 0, got {http_timeout!r}")
        self.http_timeout = float(http_timeout)
        self._feed = source if isinstance(source, WrenchFeed) else None
        self.counts_per_force = float(counts_per_force)
        self.counts_per_torque = float(counts_per_torque)
        self.force_unit = canonical_force_unit(force_unit)
        self.torque_unit = canonical_torque_unit(torque_unit)
        self.buffer_size = buffer_size
        self.first_sequence = first_sequence
        self.serial = serial
        #: Status word put in every record (0 = healthy); settable at any time.
        self.status = 0
        #: While True the peer sends nothing (a box that went silent).
        self.muted = False
        # counts = SI value * _to_counts
        self._to_counts = np.array(
            [self.counts_per_force / FORCE_UNITS[self.force_unit]] * 3
            + [self.counts_per_torque / TORQUE_UNITS[self.torque_unit]] * 3
        )
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._udp: socket.socket | None = None
        self._http: _QuietHTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False
        self._t0 = 0.0
        # Stream state (owned by the UDP thread, read under _lock).
        self._client: tuple[Any, ...] | None = None
        self._streaming = False
        self._buffered = False
        self._remaining: int | None = None
        self._rdt_seq = first_sequence
        self._ft_seq = 0
        self._next_tick = 0.0
        self._tare = np.zeros(6, dtype=np.int64)
        self._last_raw = np.zeros(6, dtype=np.int64)
        self._last_out = np.zeros(6, dtype=np.int64)
        self._batch: list[bytes] = []
        self._backlog: list[NDArray[np.int64]] = []
        self._batch_first = 0
        self._held: list[tuple[int, bytes]] = []
        self._drop: set[int] = set()
        self._reorder: set[int] = set()
        self._duplicate: set[int] = set()
        self._stats = {k: 0 for k in NetFTPeerStats.__dataclass_fields__ if k != "streaming"}

    # ------------------------------------------------------------------ life cycle
    def start(self) -> NetFTPeer:
        """Bind the sockets and start the UDP and HTTP threads."""
        if self._started:
            raise RuntimeError("NetFTPeer: already started")
        self._started = True
        udp = socket.socket(_family(self.host), socket.SOCK_DGRAM)
        try:
            udp.bind((self.host, self.port))
            udp.setblocking(False)
        except OSError:
            udp.close()
            raise
        self._udp = udp
        self.port = int(udp.getsockname()[1])
        if not _is_loopback(self.host):
            logger.warning(
                "simulated Net F/T on %s (RDT %d): reachable from other machines",
                self.host,
                self.port,
            )
        if self.http_port is not None:
            peer = self

            class Handler(BaseHTTPRequestHandler):
                # The whole connection is cut ``http_timeout`` after it opens (one
                # request per connection, HTTP/1.0); each read waits at most twice that.
                timeout = 2 * peer.http_timeout

                def setup(self) -> None:
                    super().setup()
                    self._deadline = threading.Timer(peer.http_timeout, self._expire)
                    self._deadline.daemon = True
                    self._deadline.start()

                def _expire(self) -> None:
                    peer._count("http_timeouts")
                    try:
                        self.connection.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass

                def finish(self) -> None:
                    self._deadline.cancel()
                    try:
                        super().finish()
                    except OSError:
                        pass

                def handle(self) -> None:
                    try:
                        super().handle()
                    except (TimeoutError, OSError):
                        pass  # cut by the deadline or the client: nothing to answer

                def do_GET(self) -> None:
                    peer._count("http_requests")
                    if self.path.split("?", 1)[0] != "/netftapi2.xml":
                        self.send_error(404)
                        return
                    body = peer.netftapi2_xml().encode("utf-8")
                    self.send_response(200)
                    self.send_header("Content-Type", "text/xml")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)

                def log_message(self, format: str, *args: Any) -> None:
                    pass

            server_cls = type(
                "_NetFTHTTPServer", (_QuietHTTPServer,), {"address_family": _family(self.host)}
            )
            try:
                self._http = server_cls((self.host, self.http_port), Handler)
            except OSError:
                udp.close()
                raise
            self.http_port = int(self._http.server_address[1])
            self._threads.append(
                threading.Thread(
                    target=self._http.serve_forever,
                    kwargs={"poll_interval": 0.05},
                    name=f"netft-peer-http-{self.http_port}",
                    daemon=True,
                )
            )
        self._t0 = time.monotonic()
        self._threads.append(
            threading.Thread(target=self._udp_loop, name=f"netft-peer-udp-{self.port}", daemon=True)
        )
        for th in self._threads:
            th.start()
        return self

    def close(self) -> None:
        """Stop both threads, join them and close the sockets.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
        for th in self._threads:
            th.join(timeout=5.0)
        if self._http is not None:
            self._http.server_close()
        if self._udp is not None:
            self._udp.close()

    def __enter__(self) -> NetFTPeer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_running(self) -> bool:
        """True while any of the peer's threads is alive."""
        return any(th.is_alive() for th in self._threads)

    # ------------------------------------------------------------------ test controls
    def drop(self, *sequences: int) -> None:
        """Never send the records with these ``rdt_sequence`` numbers (a lost packet).

        In buffered mode a datagram is matched by its first record."""
        with self._lock:
            self._drop.update(s % _SEQ_MOD for s in sequences)

    def reorder(self, *sequences: int) -> None:
        """Send each of these records after the one that follows it."""
        with self._lock:
            self._reorder.update(s % _SEQ_MOD for s in sequences)

    def duplicate(self, *sequences: int) -> None:
        """Send each of these records twice."""
        with self._lock:
            self._duplicate.update(s % _SEQ_MOD for s in sequences)

    def send_raw(self, data: bytes) -> None:
        """Send ``data`` as one datagram to the latest client (malformed-input tests)."""
        with self._lock:
            client = self._client
        if client is None or self._udp is None:
            raise RuntimeError("NetFTPeer.send_raw: no client has sent a request yet")
        self._udp.sendto(bytes(data), client)

    @property
    def stats(self) -> NetFTPeerStats:
        with self._lock:
            return NetFTPeerStats(streaming=self._streaming, **self._stats)

    @property
    def streaming(self) -> bool:
        with self._lock:
            return self._streaming

    def netftapi2_xml(self) -> str:
        """The configuration page, as a box serves it (``GET /netftapi2.xml``).

        The elements that Net F/T clients read: the active configuration
        (``setcfgsel``, ``cfgcalsel``, ``cfgnam``, ``cfgcalsn``), the scaling and units
        (``cfgcpf``, ``cfgcpt``, ``cfgfu``, ``cfgtu``, ``scfgfu``, ``scfgtu``), the sensing
        range (``cfgmr``), the tool transform (``cfgtfx``, ``scfgtdu``, ``scfgtau``), the
        RDT settings (``comrdte``, ``comrdtrate``: the rate the records really go out
        at, an integer as on a box; ``comrdtbsiz``; ``runrate``), the filter
        (``setuserfilter``), the status word (``runstat``), the latest reading and the
        bias in counts (``runft``, ``setbias``), the address (``netip``) and the box
        (``setserial``, ``setfwver``).
        """
        with self._lock:
            out = self._last_out.copy()
            tare = self._tare.copy()
            status = self.status
        cpf = _number(self.counts_per_force)
        cpt = _number(self.counts_per_torque)
        rate = str(max(1, round(self.stream_rate)))
        per_unit = np.repeat([FORCE_UNITS[self.force_unit], TORQUE_UNITS[self.torque_unit]], 3)
        rating = ";".join(format(v, ".6g") for v in self.max_rating / per_unit)
        fields = [
            ("setserial", self.serial),
            ("setfwver", "usacq-sim"),
            ("netip", self.host),
            ("runstat", f"0x{status & 0xFFFFFFFF:08X}"),
            ("runrate", rate),
            ("runft", ";".join(str(int(v)) for v in out)),
            ("setcfgsel", "0"),
            ("setuserfilter", "0"),
            ("setbias", ";".join(str(int(v)) for v in tare)),
            ("comrdte", "Enabled"),
            ("comrdtrate", rate),
            ("comrdtbsiz", str(self.buffer_size)),
            ("cfgnam", "usacq simulated sensor"),
            ("cfgcalsel", "0"),
            ("cfgcalsn", self.serial),
            ("cfgfu", str(_FORCE_CODE[self.force_unit])),
            ("cfgtu", str(_TORQUE_CODE[self.torque_unit])),
            ("scfgfu", _FORCE_TEXT[self.force_unit]),
            ("scfgtu", _TORQUE_TEXT[self.torque_unit]),
            ("cfgcpf", cpf),
            ("cfgcpt", cpt),
            ("cfgmr", rating),
            ("cfgtfx", "0;0;0;0;0;0"),
            ("scfgtdu", "mm"),
            ("scfgtau", "degrees"),
        ]
        body = "".join(f"<{k}>{_xml_escape(v)}</{k}>" for k, v in fields)
        return f'<?xml version="1.0" encoding="utf-8"?>\n<netft>{body}</netft>\n'

    # ------------------------------------------------------------------ internals
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._stats[key] += n

    def _udp_loop(self) -> None:
        udp = self._udp
        assert udp is not None
        feed = self._feed
        waitables: list[Any] = [udp] if feed is None else [udp, feed]
        while not self._stop.is_set():
            now = time.monotonic()
            wait = 0.05
            if self._streaming:
                due = self._next_tick if feed is None else feed.next_due()
                if due is not None:
                    wait = min(wait, max(0.0, due - now))
            readable, _, _ = select.select(waitables, [], [], wait)
            if udp in readable:
                self._read_requests(udp)
            if feed is not None:
                if self._streaming:
                    self._emit_due(udp)  # what is due now; clears the wake-up
                elif feed in readable:
                    self._discard()
            elif self._streaming and time.monotonic() >= self._next_tick:
                self._emit_due(udp)

    def _discard(self) -> None:
        """Drop what a drain source has (a box streams the present, not a backlog)."""
        assert self._drain is not None
        self._drain()  # a WrenchFeed: everything, due or not
        self._backlog = []

    def _read_requests(self, udp: socket.socket) -> None:
        while True:
            try:
                data, addr = udp.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP unreachable from an earlier send to a gone client
            if len(data) != REQUEST.size:
                self._count("bad_requests")
                continue
            header, command, count = REQUEST.unpack(data)
            if header != RDT_HEADER or command not in (
                CMD_STOP,
                CMD_START_REALTIME,
                CMD_START_BUFFERED,
                CMD_SET_SOFTWARE_BIAS,
            ):
                self._count("bad_requests")
                continue
            self._count("requests")
            if command in (CMD_START_REALTIME, CMD_START_BUFFERED):
                if self._drain is not None:
                    self._discard()  # the backlog is history, not the present
                with self._lock:
                    self._client = addr
                    self._streaming = True
                    self._buffered = command == CMD_START_BUFFERED
                    self._remaining = count or None
                    self._rdt_seq = self.first_sequence
                    self._batch = []
                    self._held = []
                self._next_tick = time.monotonic()
            elif command == CMD_STOP:
                self._flush(udp)
                with self._lock:
                    self._streaming = False
            else:  # software bias
                raw = self._current_raw()
                with self._lock:
                    self._tare = raw
                    self._stats["biases"] += 1

    def _current_raw(self) -> NDArray[np.int64]:
        if self._fn is not None:
            return self._counts(self._fn(time.monotonic() - self._t0))
        assert self._drain is not None
        batch = self._feed.drain(time.monotonic()) if self._feed is not None else self._drain()
        if len(batch):
            # Sent with the next records: reading the present must not lose samples.
            self._backlog.extend(self._counts(w) for w in batch.wrench)
            self._last_raw = self._backlog[-1]
        return self._last_raw.copy()

    def _counts(self, wrench: Any) -> NDArray[np.int64]:
        w = np.asarray(wrench, dtype=np.float64)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"NetFTPeer source: expected a finite (6,) wrench, got {w!r}")
        return np.rint(np.clip(w * self._to_counts, _INT32_MIN, _INT32_MAX)).astype(np.int64)

    def _samples(self, ticks: int) -> list[NDArray[np.int64]]:
        if self._fn is not None:
            base = self._next_tick - self._t0
            return [self._counts(self._fn(base + k / self.rate)) for k in range(ticks)]
        assert self._drain is not None
        batch = self._feed.drain(time.monotonic()) if self._feed is not None else self._drain()
        out, self._backlog = self._backlog + [self._counts(w) for w in batch.wrench], []
        if out:
            self._last_raw = out[-1]
        return out

    def _emit_due(self, udp: socket.socket) -> None:
        now = time.monotonic()
        ticks = int((now - self._next_tick) * self.rate) + 1
        if ticks > 200:  # far behind (descheduled): resynchronise rather than burst
            self._next_tick = now
            ticks = 1
        samples = self._samples(ticks)
        if self.muted:
            samples = []  # silent; a drain source's samples are discarded, not saved up
        self._next_tick += ticks / self.rate
        for raw in samples:
            with self._lock:
                if not self._streaming:
                    break
                out = np.clip(raw - self._tare, _INT32_MIN, _INT32_MAX)
                self._last_out = out
                seq = self._rdt_seq
                self._rdt_seq = (seq + 1) % _SEQ_MOD
                ft_seq = self._ft_seq
                self._ft_seq = (ft_seq + 1) % _SEQ_MOD
                status = self.status & 0xFFFFFFFF
                if self._remaining is not None:
                    self._remaining -= 1
                last = self._remaining == 0
            record = RECORD.pack(seq, ft_seq, status, *(int(v) for v in out))
            if self._buffered:
                if not self._batch:
                    self._batch_first = seq
                self._batch.append(record)
                if len(self._batch) >= self.buffer_size:
                    self._flush(udp)
            else:
                self._send(udp, seq, record)
            if last:
                self._flush(udp)
                with self._lock:
                    self._streaming = False
                break

    def _flush(self, udp: socket.socket) -> None:
        if self._batch:
            data, self._batch = b"".join(self._batch), []
            self._send(udp, self._batch_first, data)
        held, self._held = self._held, []
        for _, data in held:
            self._transmit(udp, data)

    def _send(self, udp: socket.socket, seq: int, data: bytes) -> None:
        with self._lock:
            drop = seq in self._drop
            reorder = seq in self._reorder
            dup = seq in self._duplicate
        if drop:
            self._count("dropped", len(data) // RECORD.size)
            return
        if reorder:
            self._held.append((seq, data))
            return
        self._transmit(udp, data)
        if dup:
            self._transmit(udp, data)
        held, self._held = self._held, []
        for _, late in held:
            self._transmit(udp, late)

    def _transmit(self, udp: socket.socket, data: bytes) -> None:
        client = self._client
        if client is None:
            return
        try:
            udp.sendto(data, client)
        except OSError:
            return  # the client went away; a box keeps streaming into the void
        with self._lock:
            self._stats["records_sent"] += len(data) // RECORD.size
            self._stats["datagrams_sent"] += 1


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _xml_escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
