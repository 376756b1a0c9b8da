"""The annotation view in a real browser (Debian's chromium driven by Playwright): open a
recorded sweep, click the bone line on a frame, propagate, save; the saved file is the
sweep's ground truth for bone-eval.

Without chromium, NiceGUI or Playwright the test is skipped, except when ``CI`` is set:
then it fails.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
ARTEFACTS = Path(os.environ.get("USACQ_TEST_ARTEFACTS", "test-artefacts")) / "gui"
N, H, W = 11, 128, 100  # frames of 100 x 128 pixels, 0.2 x 0.1 mm


def true_rows(k: int) -> np.ndarray:
    """The bone line of frame k: sloped, moving 0.6 rows deeper per frame."""
    return 60.0 + 0.6 * k + 0.05 * np.arange(W)


def frame_image(k: int, rng: np.random.Generator) -> np.ndarray:
    """Speckle, the bone's echo on ``true_rows(k)`` and its shadow."""
    rr = np.arange(H)[:, None]
    r = true_rows(k)[None, :]
    img = rng.rayleigh(25.0, (H, W)) + 170.0 * np.exp(-0.5 * ((rr - r) / 1.0) ** 2)
    img[rr > r + 3] *= 0.15
    return np.clip(img, 0, 255).astype(np.uint8)


def _missing() -> str | None:
    for module in ("nicegui", "playwright"):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed (pip install -e '.[dev]')"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is missing (apt-get install -y chromium)"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_annotate_a_sweep_in_the_browser(tmp_path: Path) -> None:
    why = _missing()
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI is set: {why}", pytrace=False)
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    from bone_eval.annotations import load_annotations
    from usacq.io.sequence import SequenceHeader, TrackedFrame, read_sequence, write_sequence

    rng = np.random.default_rng(3)

    sweep = write_sequence(
        tmp_path / "sweep_009.igs.mha",
        [
            TrackedFrame(image=frame_image(k, rng), timestamp=0.1 * k, frame_number=k)
            for k in range(N)
        ],
        SequenceHeader(element_spacing=(2e-4, 1e-4)),
    )
    port = _free_port()
    log = open(tmp_path / "gui.log", "w")  # noqa: SIM115 - closed below
    env = {k: v for k, v in os.environ.items() if k not in ("USACQ_TOKEN", "PYTEST_CURRENT_TEST")}
    argv = ["gui", "--sim", "phantom_5", "--port", str(port), "--out", str(tmp_path / "rec")]
    proc = subprocess.Popen(
        [sys.executable, "-m", "usacq.cli", *argv], stdout=log, stderr=subprocess.STDOUT, env=env
    )
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=CHROMIUM, args=["--headless", "--no-sandbox", "--disable-gpu"]
            )
            page = browser.new_page(viewport={"width": 1500, "height": 1600})
            deadline = time.monotonic() + 90
            while True:
                try:
                    page.goto(f"http://127.0.0.1:{port}/", timeout=60_000)
                    break
                except Exception as exc:
                    if "ERR_CONNECTION_REFUSED" not in str(exc) or time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            page.get_by_label("sweep (.igs.mha)").fill(str(sweep))
            page.get_by_role("button", name="Open", exact=True).click()
            page.get_by_text("frame 0 of 10: not annotated").wait_for(timeout=60_000)
            img = page.locator('img[src^="data:image/png"]').last
            img.scroll_into_view_if_needed()
            box = img.bounding_box()
            assert box is not None
            scale = box["width"] / W
            assert box["height"] == pytest.approx(H * scale, rel=0.02)
            for c in (3, 50, 96):
                r = true_rows(0)[c]
                page.mouse.click(box["x"] + (c + 0.5) * scale, box["y"] + (r + 0.5) * scale)
                page.wait_for_timeout(300)
            page.get_by_text("frame 0 of 10: drawn").wait_for(timeout=30_000)
            page.get_by_role("button", name="Propagate").click()
            page.get_by_text("5 propagated").wait_for(timeout=60_000)
            ARTEFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTEFACTS / "annotate.png"), full_page=True)
            page.get_by_role("button", name="Save").click()
            page.get_by_text("saved ").first.wait_for(timeout=30_000)
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()
    saved = tmp_path / "sweep_009.bone.json"
    gt = load_annotations(saved, read_sequence(sweep))
    assert gt.annotated.tolist() == [k <= 5 for k in range(N)]
    for k in range(6):  # clicked within a pixel, then tracked along the sweep
        err = np.abs(gt.bone_rows[k][4:96] - true_rows(k)[4:96])
        assert np.nanmax(err) < 1.5, (k, np.nanmax(err))
