"""The live volume: compounded frame by frame as the session sends them, out as a 3D IMAGE."""

from __future__ import annotations

from contextlib import ExitStack

import numpy as np
import pytest

from tests.compound import phantoms as ph
from usacq.acquisition.live import SlicerLink
from usacq.compound import compound
from usacq.compound.live import VOLUME_DEVICE, LiveVolume
from usacq.igtl import Client

HOST = "127.0.0.1"


def test_live_volume_equals_offline_compounding() -> None:
    c = ph.sweep_centre()
    seq = ph.sweep(ph.sphere(c, 1e-3), n=15)
    offline = compound(seq, spacing=3e-4, fan=None)
    live = LiveVolume(grid=offline.grid, every=5)
    flags = [
        live.add(f.image, ph.SPACING, f.transforms["ProbeToReference"] @ ph.IMAGE2PROBE)
        for f in seq.frames
    ]
    assert flags.count(True) == 3
    values, alpha = live.snapshot()
    np.testing.assert_array_equal(alpha, offline.alpha)
    np.testing.assert_allclose(values, offline.values, atol=1e-4)


def test_session_link_sends_the_volume_to_slicer() -> None:
    seq = ph.sweep(lambda p: 100.0 + 0 * p[..., 0], n=6)
    with ExitStack() as stack:
        link = stack.enter_context(SlicerLink(port=0, queue_size=32))  # never drops here
        client = stack.enter_context(Client(HOST, link.port))
        assert client.wait_connected(5.0) and link.wait_for_clients(1, 5.0)
        vol = LiveVolume(spacing=5e-4, extent=0.01, every=3)
        link.attach_volume(vol)
        for f in seq.frames:
            link.send_frame(f.image, ph.SPACING, f.transforms["ProbeToReference"] @ ph.IMAGE2PROBE)
        assert link.flush(10.0)
        assert link.stats().dropped == 0
        got = []
        while len(got) < 8:  # 6 frames + 2 volumes
            msg = client.receive(5.0)
            assert msg is not None
            got.append(msg)
        vols = [m for m in got if m.device_name == VOLUME_DEVICE]
        assert len(vols) == 2 and vols[0].type == "IMAGE"
        img = vols[-1].content
        assert img.size == (21, 21, 21)
        assert vol.grid is not None
        want = vol.grid.ijk2reference.copy()
        want[:3, :] *= 1000.0
        np.testing.assert_allclose(img.ijk2world, want, atol=1e-3)
        values, alpha = vol.snapshot()
        sent = np.asarray(img.pixels)[..., 0].transpose(2, 1, 0)
        np.testing.assert_array_equal(sent[alpha > 0], 100)
        assert (sent[alpha == 0] == 0).all()
    with pytest.raises(ValueError):
        LiveVolume(compounding="latest")
