"""The acquisition GUI: a web page served by the acquisition process (``usacq gui``).

One module per concept: ``state`` (the latest-value snapshot the page reads), ``feed``
(the devices behind tees that copy their streams to it), ``actions`` (the worker that
runs connect, calibrate, align, tilt, sweep, compound, evaluate, and STOP),
``simulated`` (the served simulator), ``evaluation`` (volume slices, lambda_c), ``page``
(the NiceGUI layout), ``cli``.  NiceGUI is the ``gui`` extra: ``pip install ".[gui]"``.

From Python::

    from usacq.gui import serve
    serve("forearm", port=8080)              # a simulated scene, or serve("lab.toml")
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["serve"]


def serve(
    config_or_scene: str | os.PathLike[str],
    *,
    probe: str = "linear",
    seed: int = 0,
    frame_rate: float = 20.0,
    output_dir: str | os.PathLike[str] = "recordings",
    host: str = "127.0.0.1",
    port: int = 8080,
    connect: bool = False,
    show: bool = False,
    on_ready: Any = None,
) -> Any:
    """Serve the GUI until interrupted (blocks); returns the :class:`Acquisition` it served.

    Parameters
    ----------
    config_or_scene : path or str
        A ``lab.toml`` (a path that exists or ends in ``.toml``) or a simulated scene name.
    probe, seed : simulated probe and seed (scenes only)
    frame_rate : float, Hz
        B-mode frames per second of the simulated ultrasound machine (scenes only).
    output_dir : path
        Recordings of a simulated scene (a configuration names its own).
    host, port : where the page is served (loopback by default)
    connect : bool
        Connect to the devices at start instead of on the Connect button.
    show : bool
        Open a browser.
    on_ready : callable, optional
        ``on_ready(acquisition)`` once the server runs (``usacq demo --gui`` drives the
        steps from it).
    """
    from nicegui import app, ui

    from usacq.gui.actions import Acquisition, SessionSource
    from usacq.gui.page import build_page

    text = os.fspath(config_or_scene)
    if text.endswith(".toml") or Path(text).exists():
        source = SessionSource(config=text)
    else:
        source = SessionSource(
            scene=text, probe=probe, seed=seed, output_dir=str(output_dir), frame_rate=frame_rate
        )
    acq = Acquisition(source)
    build_page(acq)

    def started() -> None:
        if connect:
            acq.submit("connect")
        if on_ready is not None:
            on_ready(acq)

    app.on_startup(started)
    app.on_shutdown(acq.close)
    try:
        ui.run(
            host=host,
            port=int(port),
            title="usacq acquisition",
            reload=False,
            show=show,
            favicon="🩻",
            reconnect_timeout=10.0,
        )
    except KeyboardInterrupt:  # Ctrl-C: the server has shut down (and closed acq)
        pass
    return acq
