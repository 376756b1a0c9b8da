"""The sustained-load benchmark, short (benchmarks/load.py, docs/results/load.md): the
session's recorder and live output at 40 frames/s, 100 Hz poses and 83 Hz force with four
Slicer-like viewers lose nothing; a long sweep's pose and force history stays bounded."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _load_benchmark():
    spec = importlib.util.spec_from_file_location(
        "usacq_load_benchmark", ROOT / "benchmarks/load.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_short_load_loses_no_frame_and_no_live_message(tmp_path):
    r = _load_benchmark().run(6.0, 3.0, sweep_seconds=3.0, workdir=tmp_path)
    assert r["sweeps"] == 2 and r["frames_produced"] >= 240
    assert r["frames_lost"] == 0 and r["frames_skipped_before_first_pose"] == 0
    assert r["live_lost_per_viewer"] == [0, 0, 0, 0] and r["live_dropped"] == 0
    assert max(r["rx_lost"]) == 0
    assert r["rss_peak_above_first_sweep_mb"] < 100
    assert not list(tmp_path.iterdir())  # each sweep reloaded, checked and removed


def test_the_recorder_keeps_only_the_history_frames_still_need(tmp_path):
    from dataclasses import replace

    from usacq.acquisition import Session, SweepConfig
    from usacq.acquisition.session import _Recorder
    from usacq.devices.base import PoseBatch, WrenchBatch
    from usacq.io import read_sequence
    from usacq.plugins import PluginHost, SweepContext

    with Session.simulated("phantom_0", seed=0) as s:
        s.robot.wait(0.1)
        image = replace(s.images.drain()[0], extras={})
        rig = s.rig
    rec = _Recorder(
        tmp_path / "long.igs.mha",
        rig,
        SweepConfig(length=0.02, speed=0.005, force=5.0),
        PluginHost(plugins=[]),
        SweepContext(robot=None, sensor=None),
    )
    sizes = []
    for k in range(200):  # 10 s of a sweep, fed every 50 ms
        tp = (np.arange(5) + 5 * k) / 100.0
        poses = np.tile(np.eye(4), (5, 1, 1))
        poses[:, 0, 3] = 0.005 * tp
        tf = (np.arange(4) + 4 * k) / 83.0
        frames = [replace(image, timestamp=(2 * k + i) / 40.0) for i in range(2)]
        rec.feed(PoseBatch(tp, poses), WrenchBatch(tf, np.zeros((4, 6))), frames)
        sizes.append((len(rec.poses[0]), len(rec.wrenches[0])))
    rec.feed(
        PoseBatch(np.zeros(0), np.zeros((0, 4, 4))),
        WrenchBatch(np.zeros(0), np.zeros((0, 6))),
        [],
        final=True,
    )
    count, _, _ = rec.close()
    assert max(p for p, _ in sizes[10:]) < 30 and max(w for _, w in sizes[10:]) < 30
    seq = read_sequence(tmp_path / "long.igs.mha")
    assert len(seq.frames) == count == 400 - rec.skipped and rec.skipped <= 1
    x = np.array([f.transforms["ProbeToReference"][0, 3] for f in seq.frames])
    t = np.asarray(seq.timestamps)
    assert np.allclose(x, 0.005 * t, atol=1e-9)  # each frame at its own pose
    assert "SensorWrench" in seq.frames[-1].fields
