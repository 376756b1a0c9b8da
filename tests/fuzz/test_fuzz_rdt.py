"""Fuzzing the Net F/T client's decoders (docs/safety.md): any UDP datagram is decoded
into records or counted as malformed, never raises, and the buffer stays bounded; any
netftapi2.xml page parses or raises one ValueError naming what is wrong."""

from __future__ import annotations

import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usacq.devices.netft import NetFTSensor, parse_netftapi2
from usacq.devices.rdt import RECORD, RECORD_SIZE

FUZZ = settings(
    max_examples=300, deadline=2000, database=None, suppress_health_check=[HealthCheck.too_slow]
)

_record = st.tuples(
    st.integers(0, (1 << 32) - 1),  # rdt_sequence
    st.integers(0, (1 << 32) - 1),  # ft_sequence
    st.integers(0, (1 << 32) - 1),  # status
    *[st.integers(-(1 << 31), (1 << 31) - 1) for _ in range(6)],
).map(lambda r: RECORD.pack(*r))


@FUZZ
@given(
    st.lists(
        st.one_of(st.binary(max_size=200), _record, st.lists(_record, max_size=4).map(b"".join)),
        max_size=20,
    )
)
def test_any_datagram_is_records_or_malformed(datagrams: list[bytes]) -> None:
    sensor = NetFTSensor("127.0.0.1", counts_per_force=1e6, counts_per_torque=1e6, buffer_size=8)
    well_formed = 0
    for i, data in enumerate(datagrams):
        sensor._handle(memoryview(data), float(i))  # what the receive thread does
        well_formed += bool(data) and len(data) % RECORD_SIZE == 0
    stats = sensor.stats
    assert stats.malformed == len(datagrams) - well_formed
    batch = sensor.drain()
    assert len(batch) <= 8  # the buffer is bounded whatever arrives
    assert batch.wrench.shape == (len(batch), 6)


_TAGS = ["cfgcpf", "cfgcpt", "scfgfu", "scfgtu", "cfgfu", "cfgtu", "netft", "x"]


@FUZZ
@given(
    st.lists(
        st.tuples(st.sampled_from(_TAGS), st.text(max_size=12)),
        max_size=8,
    ),
    st.binary(max_size=64),
)
def test_any_calibration_page_parses_or_names_the_field(
    fields: list[tuple[str, str]], junk: bytes
) -> None:
    from xml.sax.saxutils import escape

    body = "".join(f"<{t}>{escape(v)}</{t}>" for t, v in fields)
    for document in (f"<netft>{body}</netft>".encode(), junk, f"<netft>{body}".encode()):
        try:
            cal = parse_netftapi2(document)
        except ValueError as exc:
            assert "netftapi2.xml" in str(exc) or "unit" in str(exc)
        else:
            assert cal.counts_per_force > 0 and cal.counts_per_torque > 0


def test_the_record_layout_is_what_the_box_sends() -> None:
    assert RECORD_SIZE == 36 == struct.calcsize("!3I6i")
