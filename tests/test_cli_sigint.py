"""Ctrl-C during the recording of a simulated sweep (docs/safety.md, "E-stop"): the sweep
stops, what was recorded is kept (the sweep and its ground truth), exit 130."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from usacq.io import read_sequence


def test_sigint_while_the_frames_are_rendered_stops_and_keeps_them(tmp_path):
    # the in-process simulator renders the frames after the motion: Ctrl-C there was
    # ignored (even twice) and the sweep completed with exit 0
    err_path = tmp_path / "stderr.txt"
    out = tmp_path / "rec"
    argv = [sys.executable, "-m", "usacq.cli", "sweep", "--sim", "phantom_0", "--protocol",
            "fast", "--length", "100", "--out", str(out)]
    with err_path.open("w") as err_file:
        proc = subprocess.Popen(
            argv, stdout=subprocess.DEVNULL, stderr=err_file, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        try:
            deadline = time.monotonic() + 60
            while "render:" not in err_path.read_text() and time.monotonic() < deadline:
                assert proc.poll() is None, err_path.read_text()
                time.sleep(0.05)
            time.sleep(0.3)
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    err = err_path.read_text()
    assert proc.returncode == 128 + signal.SIGINT, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("usacq sweep: stopped: safety stop (SIGINT)"), last
    assert "Traceback" not in err
    seq = read_sequence(out / "sweep_001.igs.mha")
    assert 0 < len(seq.frames) < 400  # 411 frames in the whole sweep
    assert f"{len(seq.frames)} frame(s) before it kept" in last
    gt = np.load(out / "sweep_001.gt.npz")
    assert int(gt["shape"][0]) == len(seq.frames)
