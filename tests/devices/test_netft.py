"""ATI Net F/T client against the simulated peer, on loopback.

Every wait is bounded: ``NetFTSensor.wait`` blocks on a condition with a deadline,
and ``eventually`` polls a predicate until a deadline.  Timeouts of the client are
tested with an injected clock that the test advances, not by sleeping.
"""

from __future__ import annotations

import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from typing import Any

import numpy as np
import pytest

from usacq.devices.base import DeviceError, ForceSensor, WrenchBatch
from usacq.devices.netft import (
    NetFTCalibration,
    NetFTSensor,
    SequenceCounter,
    fetch_calibration,
    parse_netftapi2,
)
from usacq.devices.rdt import (
    CMD_START_REALTIME,
    FORCE_UNITS,
    RECORD,
    TORQUE_UNITS,
    canonical_force_unit,
    canonical_torque_unit,
)
from usacq.sim.netft_peer import NetFTPeer

HOST = "127.0.0.1"
W = np.array([1.5, -2.25, 3.0, 0.125, -0.0625, 0.25])  # N, N m


def eventually(predicate: Callable[[], bool], timeout: float = 5.0, what: str = "it") -> None:
    """Poll ``predicate`` until it holds; fail at the deadline."""
    deadline = time.monotonic() + timeout
    tick = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not reached within {timeout} s")
        tick.wait(0.002)


def _closed_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listened on a moment ago."""
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return int(probe.getsockname()[1])


class ShiftedClock:
    """``time.monotonic`` plus an offset the test advances."""

    def __init__(self) -> None:
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as s:
        yield s


@pytest.fixture
def make_peer(stack: ExitStack) -> Callable[..., NetFTPeer]:
    def make(source: Any = None, **kwargs: Any) -> NetFTPeer:
        kwargs.setdefault("rate", 2000.0)
        peer = NetFTPeer((lambda t: W) if source is None else source, **kwargs)
        return stack.enter_context(peer)

    return make


@pytest.fixture
def make_sensor(stack: ExitStack) -> Callable[..., NetFTSensor]:
    def make(peer: NetFTPeer, start: bool = True, **kwargs: Any) -> NetFTSensor:
        http = peer.http_port if peer.http_port is not None else 80
        sensor = NetFTSensor(HOST, peer.port, http, **kwargs)
        stack.callback(sensor.close)
        return sensor.start() if start else sensor

    return make


# --------------------------------------------------------------------------- units


def test_unit_tables_against_definitions() -> None:
    assert FORCE_UNITS["lbf"] == pytest.approx(0.45359237 * 9.80665, rel=1e-14)
    assert FORCE_UNITS["kgf"] == 9.80665
    assert FORCE_UNITS["gf"] == pytest.approx(9.80665e-3)
    assert TORQUE_UNITS["lbf-in"] == pytest.approx(0.1129848290276167, rel=1e-14)
    assert TORQUE_UNITS["lbf-ft"] == pytest.approx(1.3558179483314004, rel=1e-14)
    assert TORQUE_UNITS["N-mm"] == 1e-3
    assert TORQUE_UNITS["kgf-cm"] == pytest.approx(0.0980665)


@pytest.mark.parametrize(
    ("spelling", "canonical"),
    [("N", "N"), ("lbf", "lbf"), ("LB", "lbf"), ("Klbf", "klbf"), ("kN", "kN"),
     ("kg", "kgf"), ("gf", "gf"), (2, "N"), ("1", "lbf"), (6, "gf")],
)  # fmt: skip
def test_force_unit_spellings(spelling: str | int, canonical: str) -> None:
    assert canonical_force_unit(spelling) == canonical


@pytest.mark.parametrize(
    ("spelling", "canonical"),
    [("Nm", "N-m"), ("N-m", "N-m"), ("N·m", "N-m"), ("Nmm", "N-mm"), ("N-mm", "N-mm"),
     ("lbf-in", "lbf-in"), ("in-lb", "lbf-in"), ("lbf-ft", "lbf-ft"), ("kgf-cm", "kgf-cm"),
     ("kNm", "kN-m"), (3, "N-m"), (4, "N-mm"), ("1", "lbf-in")],
)  # fmt: skip
def test_torque_unit_spellings(spelling: str | int, canonical: str) -> None:
    assert canonical_torque_unit(spelling) == canonical


def test_unknown_units_are_named() -> None:
    with pytest.raises(ValueError, match="force unit: unknown 'furlong'"):
        canonical_force_unit("furlong")
    with pytest.raises(
        ValueError, match=r"torque unit code: expected one of \[1, 2, 3, 4, 5, 6\], got 9"
    ):
        canonical_torque_unit(9)
    with pytest.raises(ValueError, match="force unit: expected a name or a code"):
        canonical_force_unit(True)


def test_calibration_scales_known_counts() -> None:
    cal = NetFTCalibration(1000, 2000, "lbf", "lbf-in")
    si = cal.to_si([1000, -2000, 0, 2000, 0, -4000])
    np.testing.assert_allclose(
        si, [4.4482216152605, -8.896443230521, 0.0, 0.1129848290276167, 0.0, -0.2259696580552334],
        rtol=1e-14,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"counts: expected shape \(..., 6\), got \(5,\)"):
        cal.to_si([1, 2, 3, 4, 5])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"counts_per_force": 0}, "counts_per_force: expected > 0, got 0.0"),
     ({"counts_per_torque": float("nan")}, "counts_per_torque: expected > 0, got nan"),
     ({"counts_per_force": "x"}, "counts_per_force: expected a number, got 'x'"),
     ({"force_unit": "Nm"}, "force unit: unknown 'Nm'")],
)  # fmt: skip
def test_calibration_validation(kwargs: dict[str, Any], match: str) -> None:
    args = {"counts_per_force": 1e6, "counts_per_torque": 1e6, **kwargs}
    with pytest.raises(ValueError, match=match):
        NetFTCalibration(**args)


# A page laid out like a box's (more fields than the client reads).
BOX_XML = """<?xml version="1.0" encoding="utf-8"?>
<netft><setserial>FT12345</setserial><setfwver>1.0.20</setfwver><runstat>0x00000000</runstat>
<runft>0;0;0;0;0;0</runft><comrdte>Enabled</comrdte><comrdtrate>7000</comrdtrate>
<cfgcalsel>0</cfgcalsel><cfgnam>Gamma SI-32-2.5</cfgnam><cfgfu>{fu}</cfgfu><cfgtu>{tu}</cfgtu>
<cfgcpf>{cpf}</cfgcpf><cfgcpt>{cpt}</cfgcpt>{text}</netft>"""


def test_parse_netftapi2_reads_counts_and_unit_text() -> None:
    doc = BOX_XML.format(
        fu=1, tu=1, cpf=1000000, cpt=1000, text="<scfgfu>N</scfgfu><scfgtu>Nmm</scfgtu>"
    )
    # The text wins over the codes when both are present.
    assert parse_netftapi2(doc) == NetFTCalibration(1e6, 1000.0, "N", "N-mm")


def test_parse_netftapi2_falls_back_to_unit_codes() -> None:
    doc = BOX_XML.format(fu=1, tu=2, cpf=1000, cpt=1000, text="")
    assert parse_netftapi2(doc.encode()) == NetFTCalibration(1000, 1000, "lbf", "lbf-ft")


def _page(*fields: str) -> str:
    return "<netft>" + "".join(fields) + "</netft>"


CPF, CPT, FU, TU = (
    "<cfgcpf>1</cfgcpf>",
    "<cfgcpt>1</cfgcpt>",
    "<cfgfu>2</cfgfu>",
    "<cfgtu>3</cfgtu>",
)


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        (_page(CPT, FU, TU), "no <cfgcpf> element"),
        (_page(CPF, CPT, TU), "neither <scfgfu> nor <cfgfu>"),
        (_page("<cfgcpf>x</cfgcpf>", CPT, FU, TU), "not numbers: 'x'"),
        (_page("<cfgcpf>0</cfgcpf>", CPT, FU, TU), "counts_per_force: expected > 0"),
        (_page(CPF, CPT, "<scfgfu>stone</scfgfu>", TU), "force unit: unknown 'stone'"),
        ("<html>not closed", "not XML"),
    ],
)
def test_parse_netftapi2_rejects(doc: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_netftapi2(doc)


# --------------------------------------------------------------------------- scaling end to end


@pytest.mark.parametrize(
    ("force_unit", "torque_unit", "cpf", "cpt"),
    [("N", "N-m", 1_000_000, 1_000_000), ("lbf", "lbf-in", 1000, 1000),
     ("kgf", "N-mm", 10_000, 100), ("klbf", "lbf-ft", 1_000_000, 2000)],
)  # fmt: skip
def test_known_counts_become_newtons(
    make_peer, make_sensor, force_unit, torque_unit, cpf, cpt
) -> None:
    # Counts chosen first; the peer is given the wrench that is exactly those counts.
    counts = np.array([10_000, -20_000, 30_000, 2000, -4000, 6000])
    fu, tu = (
        FORCE_UNITS[canonical_force_unit(force_unit)],
        TORQUE_UNITS[canonical_torque_unit(torque_unit)],
    )
    expected = counts * np.array([fu / cpf] * 3 + [tu / cpt] * 3)
    peer = make_peer(lambda t: expected, force_unit=force_unit, torque_unit=torque_unit,
                     counts_per_force=cpf, counts_per_torque=cpt)  # fmt: skip
    sensor = make_sensor(peer)
    assert sensor.calibration == NetFTCalibration(cpf, cpt, force_unit, torque_unit)
    sensor.wait(5)
    batch = sensor.drain()
    assert batch.wrench.shape[1] == 6 and len(batch) >= 5
    np.testing.assert_allclose(batch.wrench, np.tile(expected, (len(batch), 1)), rtol=1e-12)
    assert f"<runft>{';'.join(str(c) for c in counts)}</runft>" in peer.netftapi2_xml()


def test_counts_override_for_a_box_without_web_server(make_peer, make_sensor) -> None:
    peer = make_peer(http_port=None)
    sensor = make_sensor(peer, counts_per_force=1e6, counts_per_torque=1e6)
    sensor.wait(3)
    np.testing.assert_allclose(sensor.drain().wrench[0], W, atol=1e-6)
    # Without the override the client needs the page, and says where it looked.
    closed = _closed_tcp_port()
    bare = NetFTSensor(HOST, peer.port, closed, http_timeout=0.5)
    with pytest.raises(DeviceError, match=rf"cannot fetch http://127\.0\.0\.1:{closed}/netftapi2"):
        bare.start()
    assert not bare.is_running


def test_override_in_other_units(make_peer, make_sensor) -> None:
    peer = make_peer(http_port=None, force_unit="lbf", torque_unit="lbf-in",
                     counts_per_force=1000, counts_per_torque=1000)  # fmt: skip
    sensor = make_sensor(peer, counts_per_force=1000, counts_per_torque=1000,
                         force_unit="lbf", torque_unit="in-lb")  # fmt: skip
    sensor.wait(1)
    np.testing.assert_allclose(sensor.drain().wrench[0], W, atol=FORCE_UNITS["lbf"] / 1000)


def test_fetch_calibration_and_http_errors(make_peer) -> None:
    peer = make_peer(
        force_unit="kN", torque_unit="kN-m", counts_per_force=5e5, counts_per_torque=4e5
    )
    assert fetch_calibration(HOST, peer.http_port) == NetFTCalibration(5e5, 4e5, "kN", "kN-m")
    with pytest.raises(urllib.error.HTTPError, match="404"):
        urllib.request.urlopen(f"http://{HOST}:{peer.http_port}/index.htm", timeout=2)
    closed = _closed_tcp_port()
    with pytest.raises(DeviceError, match=rf"127\.0\.0\.1:{closed}/netftapi2\.xml"):
        fetch_calibration(HOST, closed, timeout=1.0)


# --------------------------------------------------------------------------- sequence accounting


def test_sequence_counter_wraps_at_2_32() -> None:
    c = SequenceCounter()
    assert [c.update(s) for s in (2**32 - 2, 2**32 - 1, 0, 1)] == [True] * 4
    assert (c.lost, c.out_of_order) == (0, 0)
    assert c.update(4)  # 2 and 3 skipped
    assert not c.update(3) and not c.update(4)  # late, then duplicate
    assert (c.lost, c.out_of_order) == (2, 2)
    c2 = SequenceCounter()
    assert c2.update(2**32 - 1) and c2.update(1)  # 0 lost across the wrap
    assert (c2.lost, c2.out_of_order) == (1, 0)


def test_gaps_are_counted_as_lost(make_peer, make_sensor) -> None:
    peer = make_peer()
    peer.drop(5, 6, 10)
    sensor = make_sensor(peer, sample_count=20)
    eventually(lambda: sensor.stats.received + sensor.stats.lost == 20, what="20 sequence numbers")
    stats = sensor.stats
    assert (stats.received, stats.lost, stats.out_of_order) == (17, 3, 0)
    seqs = sensor.drain_records().rdt_sequence.tolist()
    assert seqs == [s for s in range(1, 21) if s not in (5, 6, 10)]
    assert peer.stats.dropped == 3


def test_late_and_duplicate_records_are_dropped_and_counted(make_peer, make_sensor) -> None:
    peer = make_peer()
    peer.reorder(5)  # 6 is sent before 5
    peer.duplicate(8)
    sensor = make_sensor(peer, sample_count=12)
    eventually(lambda: peer.stats.records_sent == 13, what="peer sent 12 + 1 duplicate")
    eventually(lambda: sensor.stats.received + sensor.stats.out_of_order == 13, what="all arrived")
    stats = sensor.stats
    assert (stats.received, stats.lost, stats.out_of_order) == (11, 1, 2)
    assert sensor.drain_records().rdt_sequence.tolist() == [1, 2, 3, 4, 6, 7, 8, 9, 10, 11, 12]


def test_sequence_wraps_around_on_the_wire(make_peer, make_sensor) -> None:
    peer = make_peer(first_sequence=2**32 - 3)
    sensor = make_sensor(peer, sample_count=8)
    eventually(lambda: sensor.stats.received == 8, what="8 records")
    assert (sensor.stats.lost, sensor.stats.out_of_order) == (0, 0)
    assert sensor.drain_records().rdt_sequence.tolist() == [
        2**32 - 3,
        2**32 - 2,
        2**32 - 1,
        0,
        1,
        2,
        3,
        4,
    ]


# --------------------------------------------------------------------------- requests


def test_sample_count_request_then_a_new_request(make_peer, make_sensor) -> None:
    clock = ShiftedClock()
    peer = make_peer()
    sensor = make_sensor(peer, sample_count=25, timeout=0.5, clock=clock)
    eventually(lambda: not peer.streaming and sensor.stats.received == 25, what="25 records")
    assert peer.stats.records_sent == 25
    assert len(sensor.drain()) == 25
    # A finished finite request is not a silent sensor.
    clock.offset += 60.0
    assert len(sensor.drain()) == 0
    # A new request restarts rdt_sequence at 1 without counting it out of order.
    sensor.request(CMD_START_REALTIME, 5)
    eventually(lambda: sensor.stats.received == 30, what="5 more")
    assert sensor.drain_records().rdt_sequence.tolist() == [1, 2, 3, 4, 5]
    assert (sensor.stats.lost, sensor.stats.out_of_order) == (0, 0)


def test_ft_sequence_keeps_counting_across_requests(make_peer, make_sensor) -> None:
    peer = make_peer()
    sensor = make_sensor(peer, sample_count=3)
    eventually(lambda: sensor.stats.received == 3, what="3 records")
    first = sensor.drain_records().ft_sequence
    sensor.request(CMD_START_REALTIME, 3)
    eventually(lambda: sensor.stats.received == 6, what="3 more")
    second = sensor.drain_records().ft_sequence
    assert np.all(np.diff(first.astype(np.int64)) == 1)
    assert int(second[0]) > int(first[-1])


def test_buffered_mode_packs_records(make_peer, make_sensor) -> None:
    peer = make_peer(buffer_size=10)
    sensor = make_sensor(peer, mode="buffered", sample_count=30)
    eventually(lambda: sensor.stats.received == 30, what="30 records")
    assert peer.stats.datagrams_sent == 3
    batch = sensor.drain_records()
    assert batch.rdt_sequence.tolist() == list(range(1, 31))
    # One receive stamp per datagram.
    assert [len(set(batch.times[i : i + 10].tolist())) for i in (0, 10, 20)] == [1, 1, 1]
    assert np.all(np.diff(batch.times) >= 0)


def test_bias_subtracts_the_current_reading(make_peer, make_sensor) -> None:
    peer = make_peer()
    sensor = make_sensor(peer)
    sensor.wait(5)
    sensor.bias()
    eventually(lambda: peer.stats.biases == 1, what="bias executed")
    batches: list[WrenchBatch] = []

    def zero_seen() -> bool:
        batches.append(sensor.drain())
        w = WrenchBatch.concatenate(batches).wrench
        return bool(len(w)) and bool(np.all(w[-1] == 0))

    eventually(zero_seen, what="a biased record")
    sensor.wait(5)
    batches.append(sensor.drain())
    w = WrenchBatch.concatenate(batches).wrench
    first_zero = int(np.flatnonzero(np.all(w == 0, axis=1))[0])
    np.testing.assert_allclose(w[:first_zero], np.tile(W, (first_zero, 1)), atol=1e-6)
    assert np.all(w[first_zero:] == 0), "every record after the bias is biased"
    assert len(w) - first_zero >= 5


# --------------------------------------------------------------------------- failures


def test_start_times_out_on_a_silent_sensor(make_peer, make_sensor) -> None:
    peer = make_peer()
    peer.muted = True
    sensor = make_sensor(peer, start=False, timeout=0.2)
    with pytest.raises(
        DeviceError, match=rf"Net F/T 127\.0\.0\.1:{peer.port}: 0 of 1 record\(s\) within 0\.2 s"
    ):
        sensor.start()
    assert not sensor.is_running
    assert peer.stats.requests >= 1  # it asked; the box did not answer


def test_start_on_a_closed_port_says_unreachable(make_sensor) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((HOST, 0))
        port = probe.getsockname()[1]
    sensor = NetFTSensor(HOST, port, counts_per_force=1, counts_per_torque=1, timeout=0.3)
    with pytest.raises(
        DeviceError, match=rf"127\.0\.0\.1:{port}: (0 of 1 record|port unreachable)"
    ):
        sensor.start()
    assert not sensor.is_running


def test_drain_raises_when_the_stream_goes_silent(make_peer, make_sensor) -> None:
    clock = ShiftedClock()
    peer = make_peer()
    sensor = make_sensor(peer, timeout=0.5, clock=clock)
    sensor.wait(3)
    assert len(sensor.drain()) >= 3  # streaming: no error
    peer.muted = True
    errors: list[DeviceError] = []

    def raises() -> bool:
        clock.offset += 10.0
        try:
            sensor.drain()
        except DeviceError as exc:
            errors.append(exc)
            return True
        return False

    eventually(raises, what="a timeout error")
    assert f"127.0.0.1:{peer.port}: no data since the last record" in str(errors[0])
    # It comes back when the box does.
    peer.muted = False
    sensor.wait(1)
    assert len(sensor.drain()) >= 1


def test_malformed_datagrams_are_counted_and_ignored(make_peer, make_sensor) -> None:
    peer = make_peer()
    sensor = make_sensor(peer)
    sensor.wait(1)
    for size in (0, 1, 35, 37, 40, 71):
        peer.send_raw(b"\x00" * size)
    eventually(lambda: sensor.stats.malformed == 6, what="6 malformed datagrams")
    before = sensor.stats.received
    eventually(lambda: sensor.stats.received > before + 3, what="the stream goes on")
    stats = sensor.stats
    assert (stats.lost, stats.out_of_order) == (0, 0)
    w = sensor.drain().wrench
    np.testing.assert_allclose(w, np.tile(W, (len(w), 1)), atol=1e-6)


def test_overflow_drops_the_oldest_and_counts_them(make_peer, make_sensor) -> None:
    peer = make_peer()
    sensor = make_sensor(peer, buffer_size=10, sample_count=50)
    eventually(lambda: sensor.stats.received == 50, what="50 records")
    batch = sensor.drain_records()
    assert batch.rdt_sequence.tolist() == list(range(41, 51))
    assert sensor.stats.dropped_overflow == 40
    assert len(sensor.drain()) == 0


def test_status_word_is_surfaced(make_peer, make_sensor) -> None:
    peer = make_peer()
    sensor = make_sensor(peer, raise_on_status=0x8000_0000)
    peer.status = 0x0000_0001  # not in the mask: counted, readable, no error
    eventually(lambda: sensor.last_status == 1, what="status 1")
    sensor.drain()
    assert sensor.stats.status_nonzero > 0
    peer.status = 0x8000_0001
    errors: list[DeviceError] = []

    def raises() -> bool:
        try:
            sensor.drain()
        except DeviceError as exc:
            errors.append(exc)
            return True
        return False

    eventually(raises, what="a status error")
    assert "status 0x80000001" in str(errors[0])
    # Raised once; the records are still there, with their status.
    batch = sensor.drain_records()
    assert len(batch) >= 1 and int(batch.status[-1]) == 0x8000_0001
    peer.status = 0
    eventually(lambda: sensor.last_status == 0, what="healthy again")
    assert sensor.stats.last_status == 0


# --------------------------------------------------------------------------- life cycle


def test_constructors_start_nothing() -> None:
    before = threading.active_count()
    peer = NetFTPeer(lambda t: W)
    sensor = NetFTSensor(HOST, 49152, counts_per_force=1, counts_per_torque=1)
    assert threading.active_count() == before
    assert not sensor.is_running and not peer.is_running
    assert sensor.stats.received == 0 and peer.port == 0
    assert isinstance(sensor, ForceSensor)
    with pytest.raises(DeviceError, match="not started"):
        sensor.bias()


def test_close_joins_the_threads() -> None:
    with NetFTPeer(lambda t: W, rate=2000.0) as peer:
        sensor = NetFTSensor(HOST, peer.port, peer.http_port or 80).start()
        assert sensor.is_running
        sensor.wait(5)
        sensor.close()
        assert not sensor.is_running
        assert not any(t.name.startswith("netft-rx") for t in threading.enumerate())
        sensor.close()  # idempotent
        assert len(sensor.drain()) >= 5  # what was buffered is still there
        with pytest.raises(DeviceError, match="not started"):
            sensor.bias()
        with pytest.raises(DeviceError, match="closed"):
            sensor.start()
        eventually(lambda: not peer.streaming, what="stop request served")
    assert not peer.is_running
    assert not any(t.name.startswith("netft-peer") for t in threading.enumerate())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"port": 0}, "port: expected an integer in 1..65535, got 0"),
     ({"http_port": 70000}, "http_port: expected an integer in 1..65535, got 70000"),
     ({"counts_per_force": 1.0}, "give both or neither"),
     ({"mode": "fast"}, "mode: expected 'realtime' or 'buffered', got 'fast'"),
     ({"sample_count": -1}, "sample_count: expected an integer in 0..2\\^32-1, got -1"),
     ({"buffer_size": 0}, "buffer_size: expected an integer >= 1, got 0"),
     ({"timeout": 0}, "timeout: expected > 0 s, got 0"),
     ({"raise_on_status": 1 << 32}, "raise_on_status: expected a 32-bit mask"),
     ({"host": ""}, "host: expected a non-empty string, got ''")],
)  # fmt: skip
def test_sensor_validation(kwargs: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {"host": HOST, **kwargs}
    with pytest.raises(ValueError, match=match):
        NetFTSensor(**args)


# --------------------------------------------------------------------------- the peer


class QueueSource:
    """A ForceSensor-like source: ``drain()`` returns what the test pushed."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rows: list[np.ndarray] = []

    def push(self, rows: np.ndarray) -> None:
        with self._lock:
            self._rows.extend(rows)

    def drain(self) -> WrenchBatch:
        with self._lock:
            rows, self._rows = self._rows, []
        if not rows:
            return WrenchBatch(np.zeros(0), np.zeros((0, 6)))
        return WrenchBatch(np.arange(len(rows), dtype=np.float64), np.array(rows))

    def bias(self) -> None:
        pass


def test_peer_streams_every_sample_of_a_drain_source(make_peer, make_sensor) -> None:
    source = QueueSource()
    peer = make_peer(source)
    source.push(np.zeros((1, 6)))
    sensor = make_sensor(peer, start=False)
    sensor.start(wait=False)
    eventually(lambda: peer.streaming, what="streaming")
    rng = np.random.default_rng(3)
    samples = rng.uniform(-5, 5, size=(40, 6))
    source.push(samples)
    eventually(lambda: sensor.stats.received >= 40, what="40 samples")
    got = sensor.drain().wrench
    # Exactly the samples, in order, quantised to 1e-6 N / N m; nothing repeated.
    np.testing.assert_allclose(got[-40:], samples, atol=5e-7)
    assert len(got) == 40


def test_peer_counts_bad_requests(make_peer) -> None:
    peer = make_peer()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"\x12\x34\x00\x02", (HOST, peer.port))  # short
        s.sendto(b"\x43\x21\x00\x02\x00\x00\x00\x00", (HOST, peer.port))  # bad header
        s.sendto(b"\x12\x34\x00\x99\x00\x00\x00\x00", (HOST, peer.port))  # unknown command
        s.sendto(b"\x12\x34\x00\x02\x00\x00\x00\x02", (HOST, peer.port))  # 2 records
        s.settimeout(2.0)
        records = [RECORD.unpack(s.recv(64)) for _ in range(2)]
    assert [r[0] for r in records] == [1, 2]
    eventually(lambda: peer.stats.bad_requests == 3 and peer.stats.requests == 1, what="counts")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"source": 3}, r"source: expected a callable .* with drain\(\), got int"),
     ({"host": "192.0.2.1"}, "not a loopback address"),
     ({"rate": 0}, "rate: expected > 0 Hz, got 0"),
     ({"counts_per_force": -1}, "counts_per_force: expected > 0, got -1"),
     ({"force_unit": "stone"}, "force unit: unknown 'stone'"),
     ({"buffer_size": 0}, "buffer_size: expected an integer in 1..1000, got 0"),
     ({"port": -1}, "port: expected an integer in 0..65535, got -1")],
)  # fmt: skip
def test_peer_validation(kwargs: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {"source": lambda t: W, **kwargs}
    with pytest.raises(ValueError, match=match):
        NetFTPeer(**args)
