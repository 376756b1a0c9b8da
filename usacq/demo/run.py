"""The records of one run of the main job: its options, each step's result, the state the
steps share, and the run's own folder (``usacq.demo.steps`` runs the steps,
``usacq.demo.report`` writes the report of a :class:`DemoRun`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["DemoOptions", "DemoRun", "StepResult", "new_run_dir"]


@dataclass(frozen=True)
class DemoOptions:
    """What the demo runs.

    Attributes
    ----------
    scene : str
        A simulated scene (``usacq.sim.scenes.available_scenes()``).
    probe : {"linear", "convex"}
    seed : int
    protocol : {"fast", "precise", "thorough", "paper"}
        The alignment protocol (normal_align).
    tilt_deg : float, deg
        Requested tilt from the normal after the alignment (out of the image plane).
    length, speed, force : float
        Sweep length (m), speed (m/s), contact force setpoint (N).
    spacing : float, m
        Voxel size of the compounded volume.
    quick : bool
        The short variant (tests): a 15 mm sweep, the fast protocol, 0.5 mm voxels.
    sensor_calibration : bool
        Identify the F/T sensor's mounting and coupling first (``usacq calibrate-sensor``,
        what a lab does once per mounting); False reads the sensor through its nominal
        mounting, as an uncalibrated rig does.
    """

    scene: str = "forearm"
    probe: str = "linear"
    seed: int = 0
    protocol: str = "precise"
    tilt_deg: float = 0.0
    length: float = 0.05
    speed: float = 0.005
    force: float = 5.0
    spacing: float = 3e-4
    quick: bool = False
    sensor_calibration: bool = True

    @classmethod
    def quick_variant(cls, **changes: Any) -> DemoOptions:
        """A short demo (about a tenth of the frames): for tests and a first look."""
        base: dict[str, Any] = {
            "protocol": "fast",
            "length": 0.015,
            "speed": 0.01,
            "spacing": 5e-4,
            "quick": True,
        }
        return cls(**{**base, **changes})

    def command(self, out: str | Path) -> str:
        """The command line that reproduces this run (into a new folder under ``out``)."""
        words = ["usacq", "demo", "--out", str(out), "--scene", self.scene]
        if self.quick:
            words.append("--quick")
        if not self.sensor_calibration:
            words.append("--nominal-mounting")
        defaults = DemoOptions.quick_variant() if self.quick else DemoOptions()
        for name, flag, scale in (
            ("probe", "--probe", None),
            ("seed", "--seed", None),
            ("protocol", "--protocol", None),
            ("tilt_deg", "--tilt", None),
            ("length", "--length", 1e3),
            ("speed", "--speed", 1e3),
            ("force", "--force", None),
            ("spacing", "--spacing", 1e3),
        ):
            v, d = getattr(self, name), getattr(defaults, name)
            if v != d:
                words += [flag, f"{v * scale:g}" if scale else f"{v}"]
        return " ".join(words)


@dataclass
class StepResult:
    """One step's outcome: ``status`` ``"ok"``, ``"failed"`` or ``"skipped"``."""

    name: str
    title: str
    status: str = "pending"
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    summary: str = ""
    error: str = ""
    numbers: dict[str, Any] = field(default_factory=dict)


@dataclass
class DemoRun:
    """The state the steps share: options, the output folder, the session, the results.

    Attributes
    ----------
    options : DemoOptions
    out_dir : Path
        The run's own folder (every file of the run is under it).
    steps : list of StepResult
    files : dict of str to Path
        What was written, by role (``sweep``, ``volume``, ``report``...).
    state : dict
        What a step hands to the next (the session, the sweep result, the volume...).
    """

    options: DemoOptions
    out_dir: Path
    steps: list[StepResult] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every step ran and succeeded."""
        return bool(self.steps) and all(s.status == "ok" for s in self.steps)

    def step(self, name: str) -> StepResult:
        return next(s for s in self.steps if s.name == name)

    def close(self) -> None:
        session = self.state.pop("session", None)
        if session is not None:
            session.close()


def new_run_dir(parent: str | Path) -> Path:
    """A new folder ``parent/run_NNN`` (the first free number; never an existing one)."""
    root = Path(parent)
    root.mkdir(parents=True, exist_ok=True)
    taken = [int(p.name[4:]) for p in root.glob("run_[0-9][0-9][0-9]*") if p.name[4:].isdigit()]
    n = max(taken, default=0) + 1
    while True:
        path = root / f"run_{n:03d}"
        try:
            path.mkdir()  # atomic: two runs at once never share a folder
            return path
        except FileExistsError:
            n += 1
