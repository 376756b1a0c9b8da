"""The served simulator keeps real time: a strict RDT client under CPU load, netftapi2.xml.

The strict client is written here on raw sockets (nothing of ``usacq.devices``) and runs
in its own process, as a third-party client would: 0.1 s without a record is a dead
sensor, and it reconnects.  A CPU-bound process runs beside the server for the whole
measurement and stops by itself.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
import urllib.request
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from usacq.devices.base import WrenchBatch
from usacq.devices.netft import parse_netftapi2
from usacq.devices.rdt import RECORD
from usacq.sim.bmode import BModeConfig
from usacq.sim.image_source import SimImageSource
from usacq.sim.netft_peer import NetFTPeer, WrenchFeed
from usacq.sim.render_pool import RenderPool
from usacq.sim.serve import SimServer
from usacq.sim.world import SimWorld

SECONDS = 3.0  # measured
STRICT_TIMEOUT = 0.1  # s of silence the strict client tolerates
# Longest gap allowed here: below the strict timeout, with room for a CI machine
# loaded beyond the hog (25 ms is the benchmark's target on an otherwise idle host);
# rendering between two servo steps, as before, gave gaps of 0.1-0.35 s and 27
# reconnects in these 3 s.
GAP_BOUND = 0.09

HOG = (
    "import time, sys\n"
    "end = time.monotonic() + float(sys.argv[1])\n"
    "while time.monotonic() < end:\n"
    "    pass\n"
)

STRICT_CLIENT = r"""
import json, select, socket, struct, sys, time
host, port, robot_port = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
seconds, timeout = float(sys.argv[4]), float(sys.argv[5])
start_req = struct.pack("!HHI", 0x1234, 0x0002, 0)
stop_req = struct.pack("!HHI", 0x1234, 0x0000, 0)
def connect():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect((host, port))
    s.send(start_req)
    return s
udp = connect()
tcp = socket.create_connection((host, robot_port), timeout=5.0)
tcp.setblocking(False)
buf = bytearray()
ft, poses, reconnects = [], [], 0
last = time.monotonic()
end = time.monotonic() + 1.0 + seconds  # 1 s to settle, then measure
measure_from = end - seconds
while time.monotonic() < end:
    wait = max(0.0, last + timeout - time.monotonic())
    readable, _, _ = select.select([udp, tcp], [], [], wait)
    now = time.monotonic()
    if udp in readable:
        try:
            data = udp.recv(4096)
        except OSError:
            data = b""
        if data and len(data) % 36 == 0:
            last = now
            if now >= measure_from:
                ft.extend([now] * (len(data) // 36))
    if tcp in readable:
        chunk = tcp.recv(1 << 20)
        buf += chunk
        while len(buf) >= 58:
            size = struct.unpack_from(">Q", buf, 42)[0]
            if len(buf) < 58 + size:
                break
            kind = bytes(buf[2:14]).rstrip(b"\0")
            del buf[:58 + size]
            if kind == b"TRANSFORM" and now >= measure_from:
                poses.append(now)
    if now - last > timeout:  # a dead sensor: reconnect
        if now >= measure_from:
            reconnects += 1
        udp.send(stop_req)
        udp.close()
        udp = connect()
        last = now
udp.send(stop_req)
print(json.dumps({"ft": ft, "poses": poses, "reconnects": reconnects}))
"""


def _gaps(times: list[float]) -> np.ndarray:
    t = np.asarray(times)
    return np.diff(t) if t.size > 1 else np.array([np.inf])


@pytest.fixture(scope="module")
def served():
    server = SimServer("phantom_5")
    server.start()
    try:
        yield server
    finally:
        server.close()


def test_strict_rdt_client_never_reconnects_under_load(served: SimServer) -> None:
    p = served.ports
    hog = subprocess.Popen([sys.executable, "-c", HOG, str(SECONDS + 4.0)])
    try:
        out = subprocess.run(
            [sys.executable, "-c", STRICT_CLIENT, p.host, str(p.netft), str(p.robot)]
            + [str(SECONDS), str(STRICT_TIMEOUT)],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        )
    finally:
        hog.wait(30)
    result = json.loads(out.stdout)
    ft, poses = _gaps(result["ft"]), _gaps(result["poses"])
    assert result["reconnects"] == 0
    assert ft.max() <= GAP_BOUND, f"F/T silent for {1e3 * ft.max():.0f} ms"
    assert poses.max() <= GAP_BOUND, f"poses silent for {1e3 * poses.max():.0f} ms"
    assert len(result["ft"]) / SECONDS == pytest.approx(83.0, rel=0.1)
    assert len(result["poses"]) / SECONDS == pytest.approx(100.0, rel=0.1)
    url = f"http://{p.host}:{p.netft_http}/netftapi2.xml?index=0"
    with urllib.request.urlopen(url, timeout=5) as r:
        xml = {e.tag: e.text for e in ET.fromstring(r.read())}
    assert int(xml["comrdtrate"]) == 83  # the rate the stream runs at, not the poll rate


def test_netftapi2_serves_what_clients_read() -> None:
    feed = WrenchFeed(rate=83.0)
    with NetFTPeer(
        feed, force_unit="lbf", torque_unit="lbf-in", max_rating=(32, 32, 100, 2.5, 2.5, 2.5)
    ) as box:
        text = box.netftapi2_xml()
    root = ET.fromstring(text)
    assert root.tag == "netft"
    xml = {e.tag: e.text or "" for e in root}
    for key in (
        "setcfgsel", "cfgcalsel", "cfgnam", "cfgcalsn", "cfgcpf", "cfgcpt", "cfgfu", "cfgtu",
        "scfgfu", "scfgtu", "cfgmr", "cfgtfx", "comrdte", "comrdtrate", "comrdtbsiz", "runstat",
        "runft", "setbias", "netip", "setserial",
    ):  # fmt: skip
        assert xml.get(key), f"{key} missing"
    # As ATI's demo reads it: the active configuration, then integers and doubles.
    assert int(xml["setcfgsel"]) == 0 and int(xml["cfgcalsel"]) == 0
    assert int(xml["comrdtrate"]) == 83
    assert float(xml["cfgcpf"]) > 0 and float(xml["cfgcpt"]) > 0
    assert int(xml["runstat"], 16) == 0 and xml["comrdte"] == "Enabled"
    assert len(xml["runft"].split(";")) == 6 and len(xml["setbias"].split(";")) == 6
    rating = np.array([float(v) for v in xml["cfgmr"].split(";")])
    np.testing.assert_allclose(rating[:3], np.array([32, 32, 100]) / 4.4482216152605, rtol=1e-5)
    np.testing.assert_allclose(rating[3:], 2.5 / 0.112984829027617, rtol=1e-5)
    cal = parse_netftapi2(text)  # our client agrees
    assert cal.force_unit == "lbf" and cal.torque_unit == "lbf-in"


def test_netftapi2_rate_is_the_stream_rate_rounded() -> None:
    with NetFTPeer(lambda t: np.zeros(6), rate=83.4) as box:
        assert ET.fromstring(box.netftapi2_xml()).findtext("comrdtrate") == "83"
    with NetFTPeer(WrenchFeed(), rate=1000.0, stream_rate=125.0) as box:
        assert ET.fromstring(box.netftapi2_xml()).findtext("comrdtrate") == "125"
    with pytest.raises(ValueError, match="stream_rate"):
        NetFTPeer(WrenchFeed(), stream_rate=0.0)
    with pytest.raises(ValueError, match="max_rating"):
        NetFTPeer(WrenchFeed(), max_rating=(1, 2, 3))


def test_wrench_feed_records_go_out_at_their_due_time() -> None:
    import socket

    feed = WrenchFeed(rate=83.0)
    with NetFTPeer(feed) as box:
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.settimeout(2.0)
        client.connect(("127.0.0.1", box.port))
        client.send(struct.pack("!HHI", 0x1234, 0x0002, 0))
        deadline = time.monotonic() + 2.0
        while not box.streaming and time.monotonic() < deadline:
            time.sleep(0.005)
        due = time.monotonic() + np.array([0.15, 0.25])
        feed.push(WrenchBatch(np.array([1.0, 2.0]), np.ones((2, 6))), due)
        arrivals = []
        for _ in range(2):
            data = client.recv(4096)
            arrivals.append(time.monotonic())
            assert RECORD.unpack(data)[3] == 1_000_000  # 1 N at 1e6 counts per N
        client.close()
    assert arrivals[0] >= due[0] and arrivals[1] >= due[1]
    assert arrivals[1] - arrivals[0] == pytest.approx(0.1, abs=0.05)


def test_wrench_feed_keeps_capacity_and_counts_overflow() -> None:
    feed = WrenchFeed(capacity=3)
    feed.push(WrenchBatch(np.arange(5.0), np.zeros((5, 6))))
    assert feed.overflow == 2
    np.testing.assert_array_equal(feed.drain().times, [2.0, 3.0, 4.0])
    feed.close()
    with pytest.raises(ValueError, match="capacity"):
        WrenchFeed(capacity=0)


def test_pooled_frames_are_the_in_process_frames() -> None:
    world = SimWorld.create("phantom_5", "linear", seed=0)
    config = BModeConfig(height=64, width=96, lines=48)
    local = SimImageSource(world, frame_rate=20.0, config=config, seed=3)
    served = SimImageSource(world, frame_rate=20.0, config=config, seed=3, lazy=True)
    world.robot.wait(0.2)
    requests = served.due()
    assert [r.frame_number for r in requests] == [1, 2, 3, 4, 5]
    expected = local.drain()
    with RenderPool(served.spec(), max_waiting=len(requests)) as pool:
        pool.submit(requests)
        frames: list = []
        deadline = time.monotonic() + 60.0
        while len(frames) < len(requests) and time.monotonic() < deadline:
            frames += pool.collect()
            time.sleep(0.01)
        stats = pool.stats
    assert stats.rendered == len(requests) and stats.dropped == 0
    assert [f.frame_number for f in frames] == [f.frame_number for f in expected]
    for got, want in zip(frames, expected, strict=True):
        assert got.timestamp == want.timestamp  # the simulated acquisition time
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.extras["bone_mask"], want.extras["bone_mask"])


def test_render_pool_drops_the_oldest_waiting_requests() -> None:
    world = SimWorld.create("phantom_5", "linear", seed=0)
    source = SimImageSource(world, frame_rate=50.0, config=BModeConfig(64, 96), lazy=True)
    pool = RenderPool(source.spec(), max_waiting=1)  # not started: nothing is dispatched
    world.robot.wait(0.1)
    requests = source.due()
    assert len(requests) >= 5
    pool.submit(requests)
    stats = pool.stats
    assert stats.requested == len(requests) and stats.waiting == 1
    assert stats.dropped == len(requests) - 1
    pool.close()
    with pytest.raises(ValueError, match="workers"):
        RenderPool(source.spec(), workers=0)
    with pytest.raises(ValueError, match="start_method"):
        RenderPool(source.spec(), start_method="fork")


def test_served_simulator_asks_for_priority_and_runs_without_it(monkeypatch, caplog):
    # the peers stand in for real-time devices: the serving process asks for a higher
    # scheduling priority, and where the host refuses it runs on (and says so once)
    import os

    from usacq.sim import serve

    calls = []
    monkeypatch.setattr(os, "setpriority", lambda *a: calls.append(a))
    assert serve._set_niceness(-10) is True and calls == [(os.PRIO_PROCESS, 0, -10)]

    def refuse(*a):
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refuse)
    with caplog.at_level("WARNING"):
        assert serve._set_niceness(-10) is False
    assert "could not raise the scheduling priority" in caplog.text


_REALTIME_CHILD = r"""
import os, sys, threading, json
from usacq.sim import serve

ready, done = threading.Event(), threading.Event()
before = threading.Thread(target=lambda: (ready.set(), done.wait()), daemon=True)
before.start(); ready.wait()
applied = serve._set_realtime(10)
policies = {}
def probe():
    policies["after"] = os.sched_getscheduler(0)
after = threading.Thread(target=probe); after.start(); after.join()
policies["before"] = os.sched_getscheduler(before.native_id)
policies["main"] = os.sched_getscheduler(0)
done.set()
print(json.dumps({"applied": applied, "fifo": os.SCHED_FIFO, **policies}))
"""


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling only")
def test_realtime_policy_covers_every_thread_of_the_server() -> None:
    """Threads started before the switch (the render pool's handlers) are real-time too:
    a normal thread holding the interpreter lock would hold the real-time ones up."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _REALTIME_CHILD], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    if not r["applied"]:
        pytest.skip("this host refuses real-time scheduling (no CAP_SYS_NICE)")
    assert r["main"] == r["fifo"] and r["before"] == r["fifo"] and r["after"] == r["fifo"]


def test_realtime_refused_falls_back_with_a_warning(monkeypatch, caplog) -> None:
    import os

    from usacq.sim import serve

    def refuse(*a):
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(os, "SCHED_FIFO", 1, raising=False)
    with caplog.at_level("WARNING"):
        assert serve._set_realtime(10) is False
    assert "could not get real-time priority" in caplog.text
    with pytest.raises(ValueError, match="realtime_priority must be 1-99"):
        serve.SimServer(realtime_priority=0)


def test_served_objects_are_out_of_the_collectors_reach_while_served(served: SimServer) -> None:
    # A full collection scanned every object of the world (55 ms holding the interpreter
    # lock: every stream stalled); frozen at start, it scans only what the streams make.
    import gc

    assert gc.get_freeze_count() > 10_000


def test_closing_the_server_gives_the_objects_back_to_the_collector() -> None:
    import gc

    server = SimServer("phantom_5")
    server.start()
    assert gc.get_freeze_count() > 0
    server.close()
    assert gc.get_freeze_count() == 0


def test_the_served_ultrasound_streams_at_the_frame_rate_asked_for() -> None:
    # 'usacq sim serve --frame-rate': a machine's rate (and less CPU beside the page);
    # the B-mode timestamps are the simulated machine's, the rate counted from them
    from usacq.devices.igtl_images import IGTLImageSource

    with pytest.raises(ValueError, match=r"frame_rate must be 1-100 Hz, got 0"):
        SimServer("phantom_5", frame_rate=0)
    server = SimServer("phantom_5", frame_rate=8.0)
    server.start()
    try:
        with IGTLImageSource("127.0.0.1", server.ports.images) as images:
            time.sleep(3.0)
            frames = images.drain()
    finally:
        server.close()
    stamps = np.array([f.timestamp for f in frames])
    assert len(stamps) >= 10
    assert np.median(np.diff(stamps)) == pytest.approx(1.0 / 8.0, rel=0.05)
