"""The simulator behind the GUI: ``usacq sim serve`` in its own process, reached over the
network like the lab's devices, plus what only a simulation knows (the scene's meshes,
the true normal).

The GUI on ``--sim SCENE`` runs the same session code as on hardware: the served peers
are paced to the wall clock, so the live view, the device rates and STOP behave as they
do in the lab, and the simulator's servo loop never shares an interpreter with the page.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SIM_CLOCK_TOLERANCE_MS", "SIM_WATCHDOG_MS", "ServedSimulator", "scene_truth"]

#: Pose, force and image watchdogs on the served simulator, ms (see :meth:`ServedSimulator.start`).
SIM_WATCHDOG_MS = 1000.0
#: The step between the robot and F/T clocks the served simulator's monitor tolerates, ms.
SIM_CLOCK_TOLERANCE_MS = 2000.0


def _toml(v: Any) -> str:
    return json.dumps(v) if isinstance(v, str) else repr(v)


class ServedSimulator:
    """``usacq sim serve`` on free loopback ports, and a ``lab.toml`` that reaches it.

    Parameters
    ----------
    scene, probe, seed
        As for ``usacq sim serve``.
    output_dir : path
        The session's output folder (written into the configuration).
    plugin_settings : dict, optional
        ``[plugins.normal_align]`` settings.
    frame_rate : float, Hz
        B-mode frames per second (``usacq sim serve --frame-rate``).
    """

    def __init__(
        self,
        scene: str,
        probe: str = "linear",
        seed: int = 0,
        output_dir: str | os.PathLike[str] = "recordings",
        plugin_settings: dict[str, Any] | None = None,
        frame_rate: float = 20.0,
    ) -> None:
        self.scene, self.probe, self.seed = scene, probe, seed
        self.frame_rate = float(frame_rate)
        self.output_dir = Path(output_dir)
        self.plugin_settings = dict(plugin_settings or {})
        self.proc: subprocess.Popen[str] | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="usacq-gui-")
        self.config_path = Path(self._dir.name) / "lab.toml"

    def start(self, timeout: float = 60.0) -> Path:
        """Start the peers; returns the ``lab.toml`` path (raises RuntimeError if they fail)."""
        from usacq.sim.scenes import check_scenes

        check_scenes(self.scene)
        args = [sys.executable, "-m", "usacq.cli", "sim", "serve", "--scene", self.scene]
        args += ["--probe", self.probe, "--seed", str(self.seed)]
        args += ["--frame-rate", f"{self.frame_rate:g}"]
        for opt in ("--robot-port", "--netft-port", "--netft-http-port", "--image-port"):
            args += [opt, "0"]
        # The served robot moves only for clients that present its motion token
        # (usacq.security): one token for the peers and this process's robot client.
        token = os.environ.get("USACQ_TOKEN") or secrets.token_urlsafe(24)
        os.environ["USACQ_TOKEN"] = token
        self.proc = subprocess.Popen(
            args,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "USACQ_TOKEN": token},
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            self.close()
            tail = err.strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"usacq sim serve did not start: {tail[0]}")
        tables = json.loads(line)["config"]
        lines = [
            f"# the simulated {self.scene} scene served by usacq sim serve (pid {self.proc.pid})",
            "[session]",
            f"output_dir = {_toml(str(self.output_dir))}",
            "[probe]",
            f"model = {_toml(self.probe)}",
        ]
        for name, table in tables.items():
            lines.append(f"[{name}]")
            lines += [f"{k} = {_toml(v)}" for k, v in table.items()]
        # The served peers share this host's CPUs with the page and the acquisition, not
        # the lab's dedicated controller: on a two-core host loaded by other work their
        # streams stall for up to a second, so the watchdogs here allow SIM_WATCHDOG_MS
        # and the clocks SIM_CLOCK_TOLERANCE_MS (the lab's defaults: 50 ms for poses and
        # forces, 250 ms for images, 500 ms; docs/safety.md; every other limit is the
        # default).
        lines += ["[safety]", f"pose_timeout_ms = {SIM_WATCHDOG_MS}"]
        lines += [f"force_timeout_ms = {SIM_WATCHDOG_MS}"]
        lines += [f"image_timeout_ms = {SIM_WATCHDOG_MS}"]
        lines += [f"clock_tolerance_ms = {SIM_CLOCK_TOLERANCE_MS}"]
        lines += ["[plugins]", 'enabled = ["normal_align"]']
        if self.plugin_settings:
            lines.append("[plugins.normal_align]")
            lines += [f"{k} = {_toml(v)}" for k, v in self.plugin_settings.items()]
        self.config_path.touch(mode=0o600)  # it may hold the motion token: owner only
        self.config_path.write_text("\n".join(lines) + "\n")
        return self.config_path

    def close(self) -> None:
        """Stop the peers (idempotent)."""
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
            for stream in (self.proc.stdout, self.proc.stderr):
                if stream is not None:
                    stream.close()
            self.proc = None
        self._dir.cleanup()


def scene_truth(scene: str) -> dict[str, Any]:
    """What the simulation knows of ``scene``, base frame, metres.

    Returns
    -------
    dict
        ``skin`` and ``bones`` (trimesh meshes), ``contact_point`` (3,) where the served
        probe starts above, ``true_normal`` (3,) the skin's outward normal there.
    """
    from usacq.sim.scenes import load_scene

    sc = load_scene(scene)
    point: NDArray[np.float64] = sc.contact_point_base
    return {
        "skin": sc.skin_mesh,
        "bones": sc.bone_meshes(),
        "contact_point": point,
        "true_normal": sc.true_normal(point),
        "scene": sc,
    }
