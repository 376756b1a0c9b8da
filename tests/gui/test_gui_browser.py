"""The GUI in a real browser: Debian's chromium driven by Playwright, on the served simulator.

``usacq gui --sim forearm --connect`` runs in its own process (it starts ``usacq sim
serve`` itself); the test presses the page's buttons like a user.  It checks that the live
image and the force plot update, that the alignment draws its rotations and shows the
estimate with its verdict and true error, that STOP halts the robot mid-sweep through the
session's emergency stop (the safety banner, motions locked until reset) with the
recording closed and readable, that the stopped sweep compounds and evaluates (slices,
lambda_c histogram), and that ``usacq demo --gui`` runs the demo on the page and exits 0.
Screenshots go to ``USACQ_TEST_ARTEFACTS`` (default ``test-artefacts``)/gui, to look at;
``5_results.png`` is the README's ``docs/images/gui.png``.

Without chromium, NiceGUI or Playwright the test is skipped, except when ``CI`` is set:
then it fails (a CI run must not pass without its browser test).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ARTEFACTS = Path(os.environ.get("USACQ_TEST_ARTEFACTS", "test-artefacts")) / "gui"
# 30 s of sweep after 15 s of moving back to its start: STOP comes well before its end even
# when the screenshot before it takes 15 s on a loaded host (a 16 s sweep once ended first)
SWEEP_MM, SPEED_MM_S = 60.0, 2.0


def _missing() -> str | None:
    for module in ("nicegui", "playwright"):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed (pip install -e '.[dev]')"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is missing (apt-get install -y chromium)"
    return None


@pytest.fixture(scope="module")
def browser_ready() -> None:
    why = _missing()
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI is set: {why}", pytrace=False)
        pytest.skip(why)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _program(argv: list[str], tmp: Path, name: str) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m usacq.cli ARGV`` as a user starts it; its output kept as an artefact."""
    log = open(tmp / f"{name}.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [sys.executable, "-m", "usacq.cli", *argv],
        stdout=log,
        stderr=subprocess.STDOUT,
        # NiceGUI takes PYTEST_CURRENT_TEST for its own test harness: the GUI here is a
        # program of its own
        env={
            k: v for k, v in os.environ.items() if k not in ("USACQ_TOKEN", "PYTEST_CURRENT_TEST")
        },
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # Ctrl-C, as a user stops it
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        log.close()
        ARTEFACTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tmp / f"{name}.log", ARTEFACTS / f"{name}.log")


def _wait_listening(url: str, timeout: float) -> None:
    host, port = url.split("//")[1].rstrip("/").split(":")
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=1.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


@contextlib.contextmanager
def _page(url: str, tmp: Path) -> Iterator[Any]:
    """A chromium page on ``url`` (retried while the server starts)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp / "chromium-profile"),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1500, "height": 1250},
        )
        page = context.new_page()
        try:
            _wait_listening(url, 90.0)  # the server takes a few seconds to listen
            page.goto(url, timeout=60_000)
            yield page
        finally:
            context.close()


@pytest.fixture
def gui(tmp_path: Path, browser_ready: None) -> Iterator[tuple[str, Path]]:
    port = _free_port()
    argv = ["gui", "--sim", "forearm", "--port", str(port), "--out", str(tmp_path / "rec")]
    # 10 frames/s, not 20: the served simulator's renderer, the page and chromium share the
    # host's two cores with the evaluation worker (what is checked does not need 20)
    argv += ["--frame-rate", "10"]
    with _program([*argv, "--connect"], tmp_path, "gui"):
        yield f"http://127.0.0.1:{port}/", tmp_path


def _reset_a_stop_before_motion(page: Any) -> None:
    """The served simulator shares this host's CPUs: on a loaded host its streams can stall
    past a watchdog before anything moves. The banner then names it, the test keeps the
    screenshot and resets as an operator would; a stop during a motion still fails."""
    banner = page.get_by_text(re.compile(r"^SAFETY STOP: "))
    if banner.is_visible():
        _shot(page, "0_stopped_before_motion.png")
        print(f"reset before motion: {banner.inner_text()}")
        page.get_by_role("button", name="Reset safety", exact=True).click()
        banner.wait_for(state="hidden", timeout=5_000)


def _press_until(page: Any, button: str, started: re.Pattern[str], tries: int = 4) -> None:
    """Press ``button`` until the log shows ``started``: a press while a device's data is
    momentarily not fresh (a loaded host) is refused with a notice, as for a user."""
    for _ in range(tries):
        page.get_by_role("button", name=button, exact=True).click()
        try:
            page.get_by_text(started).first.wait_for(timeout=8_000)
            return
        except Exception:  # noqa: BLE001 - refused: press again
            continue
    raise AssertionError(f"{button} never started ({tries} presses)")


def _shot(page: Any, name: str) -> None:
    """A screenshot of the page from its top (checks scroll the page down), kept."""
    page.evaluate(
        "for (const e of [document.scrollingElement, ...document.querySelectorAll('*')])"
        " if (e && e.scrollTop) e.scrollTop = 0"
    )
    page.wait_for_timeout(300)
    page.screenshot(path=str(ARTEFACTS / name))


_T0 = [time.monotonic()]


def _step(name: str) -> None:
    """Print when a step was reached (pytest shows it when the test fails)."""
    print(f"[{time.monotonic() - _T0[0]:6.1f} s] {name}")


def _log_text(page: Any) -> str:
    """The page's log as text, for a failure's message."""
    try:
        return "the page's log:\n" + page.locator(".nicegui-log").first.inner_text()
    except Exception as exc:  # noqa: BLE001 - a failure message must not fail
        return f"(the page's log could not be read: {exc})"


def _tcp_mm(page: Any) -> np.ndarray:
    """The TCP position the page shows, mm."""
    text = page.get_by_text(re.compile(r"^TCP \(mm\)")).inner_text()
    return np.array([float(v) for v in re.findall(r"[xyz] (-?[\d.]+)", text)])


def _drawn(png: bytes) -> int:
    """Pixels of a chart screenshot that are neither white nor grey (lines drawn)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
    spread = img.max(axis=2) - img.min(axis=2)
    return int(np.count_nonzero(spread > 60))


@pytest.mark.slow
def test_align_sweep_and_stop_in_the_browser(gui):
    from playwright.sync_api import expect

    from usacq.io import read_sequence

    url, tmp = gui
    _T0[0] = time.monotonic()
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    with _page(url, tmp) as page:
        _step("page open")
        try:
            # every device fresh: the motion buttons unlock
            page.wait_for_function(
                "[...document.querySelectorAll('.q-chip')].filter("
                "c => c.innerText.includes('fresh')).length == 3",
                timeout=90_000,
            )
            frame_text = page.get_by_text(re.compile(r"^frame \d+ ")).inner_text()
            force_text = page.get_by_text(re.compile(r"^now Fx")).inner_text()
            plot = page.locator(".nicegui-echart").first
            before = plot.screenshot()
            page.wait_for_timeout(1500)
            assert page.get_by_text(re.compile(r"^frame \d+ ")).inner_text() != frame_text
            assert page.get_by_text(re.compile(r"^now Fx")).inner_text() != force_text
            assert plot.screenshot() != before, "the force plot did not update"
            _shot(page, "1_connected.png")
            _step("connected")

            _reset_a_stop_before_motion(page)
            _press_until(page, "Align", re.compile(r"free-air load calibration|rotation about"))
            page.get_by_text(re.compile(r"true error|align: stopped")).first.wait_for(
                timeout=150_000
            )
            page.wait_for_timeout(1000)  # the slow timer draws the rotations
            estimate = page.locator(".nicegui-markdown").filter(has_text="true error")
            estimate = estimate.inner_text()
            assert re.search(r"verdict (ok|repeat|fail)", estimate), estimate
            # a verdict that is not "ok" says why (the simulated sensor is read through
            # its nominal mounting here: the reasons name usacq calibrate-sensor)
            if "verdict ok" not in estimate:
                assert "why not ok" in estimate and "calibrate-sensor" in estimate, estimate
            err = float(re.search(r"true error ([\d.]+) deg", estimate).group(1))
            assert err < 3.0, estimate
            charts = page.locator(".nicegui-echart")
            # the force plot, then the two rotations: measured points and fit drawn
            for k in (1, 2):
                assert _drawn(charts.nth(k).screenshot()) > 400, f"rotation chart {k} is empty"
            _shot(page, "2_aligned.png")
            _step("aligned")

            page.get_by_label("length mm").fill(f"{SWEEP_MM:g}")
            page.get_by_label("speed mm/s").fill(f"{SPEED_MM_S:g}")
            along = re.compile(rf"sweep {SWEEP_MM:.0f} mm along")
            _press_until(page, "Sweep", re.compile(rf"moving back|{along.pattern}"))
            page.get_by_text(along).first.wait_for(timeout=60_000)
            _step("sweep started")
            page.wait_for_timeout(1500)
            page.screenshot(path=str(ARTEFACTS / "3_sweeping.png"))  # as it is: no scrolling
            page.get_by_role("button", name="STOP", exact=True).click()
            _step("STOP clicked")
            ended = page.get_by_text(re.compile(r"sweep: (stopped|done) in"))
            ended.first.wait_for(timeout=30_000)
            # 'done': the sweep ended before the click reached the server
            assert "stopped" in ended.first.inner_text(), _log_text(page)
            held = _tcp_mm(page)
            page.wait_for_timeout(1500)
            moved = float(np.linalg.norm(_tcp_mm(page) - held))
            assert moved < 0.3, f"the robot moved {moved:.2f} mm after STOP"  # 5 mm/s before
            files = page.get_by_text(re.compile(r"sweep: /")).inner_text()
            # STOP went through the session's emergency stop: the safety monitor's banner,
            # motions refused until the operator resets it
            banner = page.get_by_text(re.compile(r"^SAFETY STOP: "))
            assert "STOP pressed in the GUI" in banner.inner_text()
            align = page.get_by_role("button", name="Align", exact=True)
            assert align.is_disabled()
            _shot(page, "4_stopped.png")
            _step("stopped")
            page.get_by_role("button", name="Reset safety", exact=True).click()
            banner.wait_for(state="hidden", timeout=5_000)
            expect(align).to_be_enabled(timeout=10_000)

            # the stopped sweep is the last sweep: compound it and evaluate it
            for action in ("compound", "evaluate"):
                page.get_by_role("button", name=f"{action.title()} last sweep", exact=True).click()
                done = page.get_by_text(re.compile(rf"^\[.*\] {action}: (done|stopped) in"))
                done.first.wait_for(timeout=90_000)
                assert ": done in" in done.first.inner_text(), _log_text(page)
                _step(f"{action} done")
            page.wait_for_timeout(1200)  # the slow timer draws the results
            lam = page.get_by_text(re.compile(r"^mean lambda_c [\d.]+ over \d+ frames"))
            assert lam.is_visible()
            assert _drawn(page.locator(".nicegui-echart").nth(3).screenshot()) > 200, (
                "the lambda_c histogram is empty"
            )
            volume = page.locator(".q-card").filter(has_text="Last volume").locator("img")
            assert volume.count() == 3
            page.set_viewport_size({"width": 1500, "height": 1700})  # every card, no scroll
            page.wait_for_timeout(800)
            _shot(page, "5_results.png")
        except BaseException:
            page.screenshot(path=str(ARTEFACTS / "failed.png"), full_page=True)
            raise
    path = Path(re.search(r"sweep: (\S+\.igs\.mha)", files).group(1))
    assert path.exists()
    seq = read_sequence(path)  # closed valid: it reads back
    assert len(seq.frames) >= 5
    p = np.array([f.transforms["ProbeToReference"][:3, 3] for f in seq.frames])
    travel = float(np.linalg.norm(p[-1] - p[0]))
    # stopped before the end (a whole sweep travels SWEEP_MM; the click reaches the server
    # a few seconds late on a loaded machine, so "a third of the way" is not asserted): the
    # robot holding after STOP is checked above
    assert 0.002 < travel < 0.95 * SWEEP_MM / 1e3, f"travel {travel * 1e3:.1f} mm"


@pytest.mark.slow
def test_usacq_demo_gui_runs_the_demo_on_the_page(tmp_path, browser_ready):
    port = _free_port()
    out = tmp_path / "demo"
    argv = ["demo", "--gui", "--quick", "--length", "6", "--no-browser", "--port", str(port)]
    with _program([*argv, "--out", str(out)], tmp_path, "demo_gui") as proc:
        with _page(f"http://127.0.0.1:{port}/", tmp_path) as page:
            try:
                page.get_by_text(re.compile(r"demo: done in")).wait_for(timeout=150_000)
                page.wait_for_timeout(1200)  # the slow timer draws the results
                estimate = page.locator(".nicegui-markdown").filter(has_text="true error")
                estimate = estimate.inner_text()
                assert float(re.search(r"true error ([\d.]+) deg", estimate).group(1)) < 3.0
                lam = page.get_by_text(re.compile(r"^mean lambda_c [\d.]+ over \d+ frames"))
                assert lam.is_visible()
                assert _drawn(page.locator(".nicegui-echart").nth(3).screenshot()) > 200, (
                    "the lambda_c histogram is empty"
                )
                assert page.locator("img[src^='data:image/png']").count() == 3  # the slices
                report = page.get_by_text(re.compile(r"report: /")).inner_text()
                page.set_viewport_size({"width": 1500, "height": 1700})
                _shot(page, "6_demo.png")
            except BaseException:
                page.screenshot(path=str(ARTEFACTS / "failed_demo.png"), full_page=True)
                raise
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, "usacq demo --gui: not every step succeeded"
    terminal = (tmp_path / "demo_gui.log").read_text()  # progress in the terminal too
    assert "step 1/8 open the simulated devices" in terminal
    assert "step 2/8 calibrate the F/T sensor's mounting (static poses): done" in terminal
    assert "step 8/8 register the bone: done" in terminal
    path = Path(re.search(r"report: (\S+\.html)", report).group(1))
    assert path.parent.parent == out and path.exists()
    assert "every step succeeded" in path.read_text()
