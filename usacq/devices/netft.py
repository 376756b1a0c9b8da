"""ATI Net F/T over RDT (UDP): :class:`NetFTSensor`, a :class:`~usacq.devices.base.ForceSensor`.

The protocol, as ATI's *Net F/T Installation and Operation Manual* (document
9620-05-NET FT) describes it and as implemented here (``docs/netft.md``):

* **Request**, 8 bytes ``!HHI`` sent to UDP port 49152: header ``0x1234``, command,
  sample count (``0`` = endless).  Commands: ``0x0000`` stop streaming, ``0x0002``
  start real-time streaming, ``0x0003`` start buffered streaming, ``0x0042`` set
  software bias.
* **Record**, 36 bytes ``!IIIiiiiii``: ``rdt_sequence`` (one per record the box sends),
  ``ft_sequence`` (the box's internal sample counter), ``status`` (0 = healthy),
  ``Fx Fy Fz Tx Ty Tz`` in counts.  Real-time streaming sends one record per
  datagram; buffered streaming packs several records into one datagram, so any
  datagram whose size is a positive multiple of 36 is accepted and anything else
  is *malformed* (counted, ignored).
* **Scaling**: the box's web server answers ``GET /netftapi2.xml`` (port 80) with the
  active configuration: ``cfgcpf`` counts per force unit, ``cfgcpt`` counts per
  torque unit, and the units as text (``scfgfu`` / ``scfgtu``, e.g. ``N``, ``lbf``,
  ``Nm``, ``lbf-in``) and as codes (``cfgfu`` / ``cfgtu``).  Values are divided by
  the counts and converted to N and N m, whatever the configured units.

Clock: the RDT record carries no timestamp.  Each record is stamped with the
*host receive time* on :func:`time.monotonic` (the same clock as every other
``time.monotonic()`` in the process; seconds, arbitrary origin, never jumps), taken
by the receive thread right after the datagram is read.  All records of one
buffered datagram share its stamp.  So ``WrenchBatch.times`` from this backend is
on the host's monotonic clock, not a clock of the sensor.

Loss accounting (:class:`NetFTStats`): every gap in ``rdt_sequence`` (modulo 2^32)
counts as lost; a late or duplicate record is counted in ``out_of_order`` and
dropped (a late record was already counted as lost when its gap opened:
``received + lost`` is the span of sequence numbers seen); a full buffer drops its
*oldest* record and counts it in ``dropped_overflow``.  Nothing is dropped silently.

Nothing starts in the constructor: :meth:`NetFTSensor.start` fetches the
calibration, opens the socket, starts the receive thread and sends the start
request; :meth:`NetFTSensor.close` stops the stream and joins the thread.
"""

from __future__ import annotations

import math
import socket
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.devices.base import DeviceError, WrenchBatch
from usacq.devices.rdt import (
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    FORCE_UNITS,
    RDT_HEADER,
    RDT_PORT,
    RECORD,
    RECORD_SIZE,
    REQUEST,
    TORQUE_UNITS,
    canonical_force_unit,
    canonical_torque_unit,
)

__all__ = [
    "NetFTCalibration",
    "NetFTSensor",
    "NetFTStats",
    "RDTBatch",
    "SequenceCounter",
    "fetch_calibration",
    "parse_netftapi2",
]

_SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31


@dataclass(frozen=True)
class NetFTCalibration:
    """Scaling of RDT counts: ``value [unit] = counts / counts_per_unit``.

    Attributes
    ----------
    counts_per_force : float, counts per ``force_unit``
    counts_per_torque : float, counts per ``torque_unit``
    force_unit : str
        Canonical name, a key of :data:`FORCE_UNITS` (normalised on construction).
    torque_unit : str
        Canonical name, a key of :data:`TORQUE_UNITS`.
    """

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "N-m"

    def __post_init__(self) -> None:
        for key in ("counts_per_force", "counts_per_torque"):
            try:
                v = float(getattr(self, key))
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"NetFTCalibration.{key}: expected a number, got {getattr(self, key)!r}"
                ) from exc
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"NetFTCalibration.{key}: expected > 0, got {v}")
            object.__setattr__(self, key, v)
        object.__setattr__(self, "force_unit", canonical_force_unit(self.force_unit))
        object.__setattr__(self, "torque_unit", canonical_torque_unit(self.torque_unit))

    @property
    def newtons_per_count(self) -> float:
        """N per force count."""
        return FORCE_UNITS[self.force_unit] / self.counts_per_force

    @property
    def newton_metres_per_count(self) -> float:
        """N m per torque count."""
        return TORQUE_UNITS[self.torque_unit] / self.counts_per_torque

    @property
    def scale(self) -> NDArray[np.float64]:
        """(6,) float: SI units per count, ``[N, N, N, N m, N m, N m]``."""
        return np.array([self.newtons_per_count] * 3 + [self.newton_metres_per_count] * 3)

    def to_si(self, counts: ArrayLike) -> NDArray[np.float64]:
        """Counts to ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N m.

        Parameters
        ----------
        counts : (..., 6) array_like of int
        """
        arr = np.asarray(counts, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] != 6:
            raise ValueError(f"counts: expected shape (..., 6), got {arr.shape}")
        return arr * self.scale


def _element_text(root: ET.Element, tag: str) -> str | None:
    for el in root.iter():
        # Tolerate namespaces: compare the local name only.
        if el.tag.rsplit("}", 1)[-1].lower() == tag and el.text is not None:
            text = el.text.strip()
            if text:
                return text
    return None


def parse_netftapi2(document: str | bytes) -> NetFTCalibration:
    """The calibration of the active configuration in a ``netftapi2.xml`` page.

    Reads ``cfgcpf`` / ``cfgcpt`` (counts per force / torque unit) and the units from
    ``scfgfu`` / ``scfgtu`` (text), falling back to the codes ``cfgfu`` / ``cfgtu``.

    Raises
    ------
    ValueError
        If the document is not XML or a field is missing or invalid (naming it).
    """
    try:
        root = ET.fromstring(document)
    except ET.ParseError as exc:
        raise ValueError(f"netftapi2.xml: not XML ({exc})") from exc
    values: dict[str, str] = {}
    for tag in ("cfgcpf", "cfgcpt"):
        text = _element_text(root, tag)
        if text is None:
            raise ValueError(f"netftapi2.xml: no <{tag}> element")
        values[tag] = text
    units: list[str] = []
    for text_tag, code_tag in (("scfgfu", "cfgfu"), ("scfgtu", "cfgtu")):
        text = _element_text(root, text_tag) or _element_text(root, code_tag)
        if text is None:
            raise ValueError(f"netftapi2.xml: neither <{text_tag}> nor <{code_tag}>")
        units.append(text)
    try:
        cpf, cpt = float(values["cfgcpf"]), float(values["cfgcpt"])
    except ValueError as exc:
        raise ValueError(
            f"netftapi2.xml: cfgcpf/cfgcpt not numbers: {values['cfgcpf']!r}, {values['cfgcpt']!r}"
        ) from exc
    return NetFTCalibration(cpf, cpt, units[0], units[1])


def fetch_calibration(host: str, http_port: int = 80, timeout: float = 2.0) -> NetFTCalibration:
    """``GET http://host:http_port/netftapi2.xml`` and parse it.

    Raises
    ------
    DeviceError
        If the page cannot be fetched or parsed (naming the address).
    """
    url = f"http://{_url_host(host)}:{int(http_port)}/netftapi2.xml"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            body = response.read(1 << 20)
    except (urllib.error.URLError, OSError, ValueError) as exc:
        raise DeviceError(f"Net F/T calibration: cannot fetch {url}: {exc}") from exc
    try:
        return parse_netftapi2(body)
    except ValueError as exc:
        raise DeviceError(f"Net F/T calibration from {url}: {exc}") from exc


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


@dataclass(frozen=True)
class NetFTStats:
    """A snapshot of a :class:`NetFTSensor`'s counters since :meth:`NetFTSensor.start`.

    Attributes
    ----------
    received : int
        Records accepted into the buffer, in order (including those later dropped
        on overflow).
    lost : int
        ``rdt_sequence`` numbers skipped: records the box sent that never arrived in
        order.  ``received + lost`` is the span of sequence numbers seen.
    dropped_overflow : int
        Oldest records discarded because the buffer was full.
    malformed : int
        Datagrams whose size is not a positive multiple of 36 bytes (ignored).
    out_of_order : int
        Records that arrived late or twice (dropped).
    status_nonzero : int
        Accepted records whose status word was not zero.
    last_status : int
        Status word of the latest accepted record (0 = healthy).
    """

    received: int = 0
    lost: int = 0
    dropped_overflow: int = 0
    malformed: int = 0
    out_of_order: int = 0
    status_nonzero: int = 0
    last_status: int = 0


@dataclass(frozen=True)
class RDTBatch:
    """RDT records in arrival order, with the protocol fields kept.

    Attributes
    ----------
    times : (m,) float, s, host receive time on ``time.monotonic``
    wrench : (m, 6) float, ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the sensor frame, N and N m
    rdt_sequence : (m,) uint32
    ft_sequence : (m,) uint32
    status : (m,) uint32
    """

    times: NDArray[np.float64]
    wrench: NDArray[np.float64]
    rdt_sequence: NDArray[np.uint32]
    ft_sequence: NDArray[np.uint32]
    status: NDArray[np.uint32]

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def as_wrench_batch(self) -> WrenchBatch:
        return WrenchBatch(self.times, self.wrench)


class SequenceCounter:
    """Accounting of a stream numbered modulo 2^32 (``rdt_sequence``).

    :meth:`update` accepts a number that is ahead of the last accepted one by less
    than 2^31 (counting the skipped numbers in :attr:`lost`) and rejects one that is
    equal or behind (counting it in :attr:`out_of_order`).
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0
        self.out_of_order = 0

    def reset(self) -> None:
        """Forget the last number (a new stream starts); the counts are kept."""
        self.last = None

    def update(self, sequence: int) -> bool:
        """Account for ``sequence``; True if the record should be kept."""
        if self.last is not None:
            step = (sequence - self.last) % _SEQ_MOD
            if step == 0 or step >= _SEQ_HALF:
                self.out_of_order += 1
                return False
            self.lost += step - 1
        self.last = sequence % _SEQ_MOD
        return True


StreamMode = Literal["realtime", "buffered"]


class NetFTSensor:
    """An ATI Net F/T streaming RDT over UDP; implements ``ForceSensor``.

    Parameters
    ----------
    host : str
        Address of the Net F/T box (its default is 192.168.1.1).
    port : int
        RDT port, 49152.
    http_port : int
        Port of its web server, for ``netftapi2.xml``.
    calibration : NetFTCalibration, optional
        Use this scaling instead of fetching ``netftapi2.xml``.
    counts_per_force, counts_per_torque : float, optional
        Shorthand for ``calibration`` (both or neither), in counts per
        ``force_unit`` / ``torque_unit``: for a box without its web server.
    force_unit, torque_unit : str
        Units of the two counts above (default N and N m).
    mode : {"realtime", "buffered"}
        Start command: ``0x0002`` (one record per datagram) or ``0x0003``.
    sample_count : int
        Records requested per start (0 = endless).  A finished finite request is no
        timeout.
    buffer_size : int
        Records kept until :meth:`drain`; when full the oldest is dropped and counted.
    timeout : float, s
        :meth:`start` waits this long for the first record, and :meth:`drain` raises
        when a stream that should be flowing has been silent this long.
    http_timeout : float, s
    raise_on_status : int
        Bit mask: a record whose status word has any of these bits set makes the next
        :meth:`drain` raise :class:`DeviceError` (once).  0 (default) never raises;
        ``0xFFFFFFFF`` raises on any non-zero status.
    clock : callable
        Receive-time clock, s; :func:`time.monotonic` (tests inject another).
    """

    def __init__(
        self,
        host: str,
        port: int = RDT_PORT,
        http_port: int = 80,
        *,
        calibration: NetFTCalibration | None = None,
        counts_per_force: float | None = None,
        counts_per_torque: float | None = None,
        force_unit: str = "N",
        torque_unit: str = "N-m",
        mode: StreamMode = "realtime",
        sample_count: int = 0,
        buffer_size: int = 65536,
        timeout: float = 1.0,
        http_timeout: float = 2.0,
        raise_on_status: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not isinstance(host, str) or not host:
            raise ValueError(f"host: expected a non-empty string, got {host!r}")
        for name, value in (("port", port), ("http_port", http_port)):
            if not isinstance(value, int) or isinstance(value, bool) or not 0 < value < 65536:
                raise ValueError(f"{name}: expected an integer in 1..65535, got {value!r}")
        if (counts_per_force is None) != (counts_per_torque is None):
            raise ValueError(
                "counts_per_force and counts_per_torque: give both or neither, got "
                f"{counts_per_force!r} and {counts_per_torque!r}"
            )
        if counts_per_force is not None and calibration is not None:
            raise ValueError("calibration: given together with counts_per_force/counts_per_torque")
        if counts_per_force is not None and counts_per_torque is not None:
            calibration = NetFTCalibration(
                counts_per_force, counts_per_torque, force_unit, torque_unit
            )
        if mode not in ("realtime", "buffered"):
            raise ValueError(f"mode: expected 'realtime' or 'buffered', got {mode!r}")
        if not isinstance(sample_count, int) or not 0 <= sample_count < _SEQ_MOD:
            raise ValueError(
                f"sample_count: expected an integer in 0..2^32-1, got {sample_count!r}"
            )
        if not isinstance(buffer_size, int) or buffer_size < 1:
            raise ValueError(f"buffer_size: expected an integer >= 1, got {buffer_size!r}")
        for name, t in (("timeout", timeout), ("http_timeout", http_timeout)):
            if not (isinstance(t, int | float) and math.isfinite(t) and t > 0):
                raise ValueError(f"{name}: expected > 0 s, got {t!r}")
        if not isinstance(raise_on_status, int) or not 0 <= raise_on_status < _SEQ_MOD:
            raise ValueError(f"raise_on_status: expected a 32-bit mask, got {raise_on_status!r}")
        self.host = host
        self.port = port
        self.http_port = http_port
        self.mode: StreamMode = mode
        self.sample_count = sample_count
        self.buffer_size = buffer_size
        self.timeout = float(timeout)
        self.http_timeout = float(http_timeout)
        self.raise_on_status = raise_on_status
        self._clock = clock
        self._calibration = calibration
        self._scale: NDArray[np.float64] | None = None

        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        # Ring buffer (under _lock).
        self._t = np.zeros(buffer_size)
        self._c = np.zeros((buffer_size, 6), dtype=np.int32)
        self._rdt = np.zeros(buffer_size, dtype=np.uint32)
        self._fts = np.zeros(buffer_size, dtype=np.uint32)
        self._st = np.zeros(buffer_size, dtype=np.uint32)
        self._head = 0
        self._size = 0
        # Counters (under _lock).
        self._seq = SequenceCounter()
        self._received = 0
        self._dropped = 0
        self._malformed = 0
        self._status_nonzero = 0
        self._last_status = 0
        self._refused = 0
        self._pending: DeviceError | None = None
        # Current request (under _lock).
        self._streaming = False
        self._request_time = 0.0
        self._last_arrival: float | None = None
        self._remaining: int | None = None

    # ------------------------------------------------------------------ life cycle
    @property
    def address(self) -> str:
        """``host:port`` of the RDT endpoint (for messages)."""
        return f"{self.host}:{self.port}"

    @property
    def calibration(self) -> NetFTCalibration | None:
        """Scaling in use (None before :meth:`start` when fetched from the box)."""
        return self._calibration

    @property
    def is_running(self) -> bool:
        """True while the receive thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, wait: bool = True) -> NetFTSensor:
        """Fetch the calibration (unless given), open the socket, start the receive
        thread and request streaming.

        Parameters
        ----------
        wait : bool
            Block until the first record arrives.

        Raises
        ------
        DeviceError
            If the calibration cannot be fetched, or with ``wait`` when no record
            arrives within ``timeout`` (naming the address); the sensor is closed.
        """
        if self._closed:
            raise DeviceError(f"Net F/T {self.address}: closed; create a new NetFTSensor")
        if self._thread is not None:
            raise DeviceError(f"Net F/T {self.address}: already started")
        if self._calibration is None:
            self._calibration = fetch_calibration(self.host, self.http_port, self.http_timeout)
        self._scale = self._calibration.scale
        try:
            sock = socket.socket(_family(self.host), socket.SOCK_DGRAM)
        except OSError as exc:
            raise DeviceError(f"Net F/T {self.address}: cannot open a UDP socket: {exc}") from exc
        try:
            # Room for bursts while this process is descheduled (7 kHz x 36 B ~ 250 kB/s).
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            # Connected: the kernel delivers datagrams from the box only.
            sock.connect((self.host, self.port))
            sock.settimeout(0.05)
        except OSError as exc:
            sock.close()
            raise DeviceError(f"Net F/T {self.address}: cannot connect: {exc}") from exc
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._receive_loop, name=f"netft-rx-{self.address}", daemon=True
        )
        self._thread.start()
        try:
            self.request(
                CMD_START_BUFFERED if self.mode == "buffered" else CMD_START_REALTIME,
                self.sample_count,
            )
            if wait:
                self.wait(1, self.timeout)
        except DeviceError:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Ask the box to stop, stop and join the receive thread, close the socket.

        Idempotent.  Records still buffered stay available to :meth:`drain`.
        """
        if self._closed:
            return
        self._closed = True
        sock = self._sock
        if sock is not None:
            try:
                sock.send(REQUEST.pack(RDT_HEADER, CMD_STOP, 0))
            except OSError:
                pass  # best effort: the box may already be gone
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if sock is not None:
            sock.close()
        with self._lock:
            self._streaming = False
            self._arrived.notify_all()

    def __enter__(self) -> NetFTSensor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands
    def request(self, command: int, sample_count: int = 0) -> None:
        """Send one RDT request (``!HHI`` = 0x1234, command, sample count).

        A start command (``0x0002`` / ``0x0003``) begins a new stream: the sequence
        tracking restarts (the counters are kept) and ``sample_count`` records are
        expected (0 = endless).  ``0x0000`` ends the expected stream.

        Raises
        ------
        DeviceError
            If the sensor is not started or the datagram cannot be sent.
        """
        if not 0 <= command <= 0xFFFF:
            raise ValueError(f"command: expected 0..0xFFFF, got {command!r}")
        if not 0 <= sample_count < _SEQ_MOD:
            raise ValueError(f"sample_count: expected 0..2^32-1, got {sample_count!r}")
        sock = self._sock
        if sock is None or self._closed:
            raise DeviceError(f"Net F/T {self.address}: not started")
        with self._lock:
            if command in (CMD_START_REALTIME, CMD_START_BUFFERED):
                self._seq.reset()
                self._streaming = True
                self._remaining = sample_count or None
                self._request_time = self._clock()
                self._last_arrival = None
            elif command == CMD_STOP:
                self._streaming = False
        data = REQUEST.pack(RDT_HEADER, command, sample_count)
        for attempt in range(2):
            try:
                sock.send(data)
                return
            except ConnectionRefusedError:
                # An ICMP port-unreachable from an earlier datagram; retry once.
                if attempt:
                    raise DeviceError(
                        f"Net F/T {self.address}: port unreachable (nothing listens there)"
                    ) from None
            except OSError as exc:
                raise DeviceError(f"Net F/T {self.address}: cannot send: {exc}") from exc

    def bias(self) -> None:
        """Software bias (``0x0042``): the box subtracts its current reading from all
        later ones.  Records already in flight are not biased."""
        self.request(CMD_SET_SOFTWARE_BIAS, 0)

    # ------------------------------------------------------------------ data
    def drain(self) -> WrenchBatch:
        """All records since the previous call, oldest first (N, N m; host monotonic time).

        Raises
        ------
        DeviceError
            Once after a record whose status matched ``raise_on_status`` (the records
            stay buffered for the next call); when nothing is buffered and a stream
            that should be flowing has been silent for ``timeout``; after a socket
            error in the receive thread.
        """
        return self.drain_records().as_wrench_batch()

    def drain_records(self) -> RDTBatch:
        """Like :meth:`drain`, with ``rdt_sequence``, ``ft_sequence`` and ``status``."""
        with self._lock:
            if self._pending is not None:
                err, self._pending = self._pending, None
                raise err
            if self._size == 0:
                self._check_silence()
            idx = (np.arange(self._size) + (self._head - self._size)) % self.buffer_size
            counts = self._c[idx]
            batch = RDTBatch(
                self._t[idx],
                counts * (self._scale if self._scale is not None else np.zeros(6)),
                self._rdt[idx],
                self._fts[idx],
                self._st[idx],
            )
            self._size = 0
        return batch

    def latest_wrench(self) -> tuple[float, NDArray[np.float64]] | None:
        """The latest record without draining it: (host monotonic receive time s, (6,)
        wrench N and N m), or ``None`` before the first."""
        with self._lock:
            if self._received == 0 or self._scale is None:
                return None
            i = (self._head - 1) % self.buffer_size
            return float(self._t[i]), self._c[i] * self._scale

    def wait(self, count: int = 1, timeout: float | None = None) -> int:
        """Block until at least ``count`` records are buffered; return how many are.

        Raises
        ------
        DeviceError
            If they do not arrive within ``timeout`` (default: the sensor's), naming
            the address and what did arrive.
        """
        limit = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + limit
        with self._lock:
            while self._size < count:
                if self._pending is not None:
                    err, self._pending = self._pending, None
                    raise err
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    raise DeviceError(
                        f"Net F/T {self.address}: {self._size} of {count} record(s) within "
                        f"{limit:.3g} s{self._refused_note()}"
                    )
                self._arrived.wait(left)
            return self._size

    @property
    def stats(self) -> NetFTStats:
        """Counters since :meth:`start` (a consistent snapshot)."""
        with self._lock:
            return NetFTStats(
                received=self._received,
                lost=self._seq.lost,
                dropped_overflow=self._dropped,
                malformed=self._malformed,
                out_of_order=self._seq.out_of_order,
                status_nonzero=self._status_nonzero,
                last_status=self._last_status,
            )

    @property
    def last_status(self) -> int:
        """Status word of the latest accepted record (0 = healthy)."""
        with self._lock:
            return self._last_status

    # ------------------------------------------------------------------ internals
    def _refused_note(self) -> str:
        return " (the host answered port unreachable)" if self._refused else ""

    def _check_silence(self) -> None:
        # Under _lock.
        if self._closed or not self._streaming:
            return
        if self._remaining is not None and self._remaining <= 0:
            return  # a finite request that has finished
        since = self._request_time if self._last_arrival is None else self._last_arrival
        silent = self._clock() - since
        if silent > self.timeout:
            what = "no data" if self._last_arrival is None else "no data since the last record"
            raise DeviceError(
                f"Net F/T {self.address}: {what} for {silent:.3g} s "
                f"(timeout {self.timeout:.3g} s){self._refused_note()}"
            )

    def _receive_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        buf = bytearray(65536)
        view = memoryview(buf)
        while not self._stop.is_set():
            try:
                n = sock.recv_into(buf)
            except TimeoutError:
                continue
            except ConnectionRefusedError:
                with self._lock:
                    self._refused += 1
                continue
            except OSError as exc:
                if self._stop.is_set():
                    break
                with self._lock:
                    self._pending = DeviceError(f"Net F/T {self.address}: receive failed: {exc}")
                    self._arrived.notify_all()
                break
            self._handle(view[:n], self._clock())

    def _handle(self, data: memoryview, now: float) -> None:
        n = len(data)
        with self._lock:
            if n == 0 or n % RECORD_SIZE:
                self._malformed += 1
                return
            cap = self.buffer_size
            mask = self.raise_on_status
            for off in range(0, n, RECORD_SIZE):
                rec = RECORD.unpack_from(data, off)
                rdt_seq = rec[0]
                lost_before = self._seq.lost
                if not self._seq.update(rdt_seq):
                    continue
                status = rec[2]
                i = self._head
                self._t[i] = now
                self._c[i] = rec[3:]
                self._rdt[i] = rdt_seq
                self._fts[i] = rec[1]
                self._st[i] = status
                self._head = (i + 1) % cap
                if self._size == cap:
                    self._dropped += 1
                else:
                    self._size += 1
                self._received += 1
                if self._remaining is not None:
                    # The request's records include those lost on the way.
                    self._remaining -= 1 + self._seq.lost - lost_before
                self._last_status = status
                if status:
                    self._status_nonzero += 1
                    if status & mask and self._pending is None:
                        self._pending = DeviceError(
                            f"Net F/T {self.address}: status 0x{status:08X} in record "
                            f"{rdt_seq} (raise_on_status 0x{mask:08X})"
                        )
            self._last_arrival = now
            self._arrived.notify_all()


def _family(host: str) -> socket.AddressFamily:
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)
    except OSError:
        return socket.AF_INET
    return infos[0][0] if infos else socket.AF_INET
