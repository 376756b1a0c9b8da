"""Session configuration in TOML, validated at load with errors that name the key.

Example (``docs/acquisition.md`` has the full reference)::

    [session]
    output_dir = "recordings"

    [probe]
    model = "linear"                  # "linear" (L14-5/38) or "convex" (C5-2/60)

    [robot]
    backend = "sim"                   # "sim" or "igtl" (the bridge of docs/protocol.md)
    host = "127.0.0.1"
    port = 18945
    token = ""                        # the motion token the robot side printed at start
                                      #   (default: $USACQ_TOKEN; docs/safety.md)
    heartbeat_s = 1.0                 # the robot side stops when the host is silent this
                                      #   long (docs/protocol.md); 0: no heartbeat

    [force_sensor]
    backend = "sim"                   # "sim" or "netft"
    host = "192.168.1.1"
    clock_offset_s = 0.0              # robot_time = sensor_time + offset
    calibration_file = ""             # a netftapi2.xml to use instead of the sensor's own

    [image_source]
    backend = "sim"                   # "sim" or "igtl" (PLUS server, ultrasound machine)
    host = "127.0.0.1"
    port = 18944
    device = "Image_Probe"
    frame_rate_hz = 20.0
    temporal_calibration_s = 0.0      # robot_time = image_time + offset

    [mounting]                        # sensor and TCP (usacq calibrate-sensor); default:
    # the paper's set-up, 4x4 row by row, translation in mm
    sensor2tcp_mm = [0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, -200, 0, 0, 0, 1]
    tcp2flange_mm = [0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1, 235, 0, 0, 0, 1]
    # force_coupling = [1, 0, 0, 0, 1, 0, 0, 0, 1]   # 3x3 row by row (usacq calibrate-sensor)

    [image_calibration]               # when the source sends images without a probe pose
    image2probe_mm = [1, 0, 0, -19, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]   # 4x4 row by row

    [sim]
    scene = "forearm"
    seed = 0
    tilt_in_deg = -6.0
    tilt_out_deg = 4.0

    [sweep]
    length_mm = 50.0
    speed_mm_s = 5.0
    force_n = 5.0
    direction = "y"                   # TCP axis of the sweep: "y" across the image plane
    force_control = "tracking"        # or "spring": the paper's eq. (15) about a fixed P_0
    normal_tracking = false           # keep the angle to the local normal from the lateral force
    start = "centered"                # the aligned point mid-sweep ("contact": starts there)

    [live]
    slicer_port = 18944               # 3D Slicer (OpenIGTLinkIF client) sees each frame; 0 = off
    volume = false                    # also a volume compounded during the sweep (IMAGE)
    volume_spacing_mm = 0.5
    volume_extent_mm = 60.0
    volume_every = 10                 # frames between two volumes sent

    [safety]                          # the host's safety monitor (docs/safety.md)
    max_force_n = 15.0                # |F - F_start| of the F/T reading
    max_torque_nm = 1.5
    force_samples = 2                 # consecutive samples beyond a limit that stop
    max_speed_mm_s = 100.0
    max_angular_speed_deg_s = 40.0
    # workspace_min_mm = [300, -300, 0]   # a box in the robot base (both or neither);
    # workspace_max_mm = [900, 300, 500]  #   default: workspace_margin_mm about the start
    workspace_margin_mm = 250.0
    max_tilt_deg = 40.0               # in contact during an alignment, from where it touched
    pose_timeout_ms = 50.0            # watchdogs: the longest gap between new samples
    force_timeout_ms = 50.0
    image_timeout_ms = 250.0          #   (images: while recording)
    clock_tolerance_ms = 500.0        # a step between the robot and F/T clocks
    preflight_timeout_s = 2.0         # every stream fresh before any motion

    [plugins]
    enabled = ["normal_align"]

    [plugins.normal_align]
    protocol = "precise"
    tilt_deg = 0.0

Lengths in mm and angles in degrees at this edge (what a lab types); everything is
converted to SI on load.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from usacq.acquisition.safety import SafetyLimits
from usacq.geometry import as_transform, transform_from_mm
from usacq.rig import (
    FORCE_SETPOINT_MAX,
    ProbeGeometry,
    Rig,
    RigError,
    check_force_coupling,
    check_force_setpoint,
    nominal_mounting,
)
from usacq.security import validate_token

__all__ = [
    "FORCE_CONTROLS",
    "SWEEP_STARTS",
    "ConfigError",
    "ForceSensorConfig",
    "ImageSourceConfig",
    "LiveVolumeConfig",
    "RobotConfig",
    "SessionConfig",
    "SimConfig",
    "SweepConfig",
    "load_config",
    "parse_config",
]


#: Force control of a sweep along ``z_tcp`` (see :class:`SweepConfig`).
FORCE_CONTROLS = ("tracking", "spring")
#: Where a sweep starts relative to the aligned point (see :class:`SweepConfig`).
SWEEP_STARTS = ("centered", "contact")


class ConfigError(ValueError):
    """Invalid configuration; the message names the file and the key."""


_SECTIONS = {
    "session",
    "probe",
    "robot",
    "force_sensor",
    "image_source",
    "image_calibration",
    "mounting",
    "live",
    "sim",
    "sweep",
    "safety",
    "plugins",
}


def _backends() -> tuple[str, ...] | None:
    """The installed backends (``usacq.backends``); ``None`` (any name) when none is
    registered, so that a source checkout without its metadata still parses."""
    from usacq.backends import available_backends

    return available_backends() or None


class _Table:
    """Typed access to one TOML table, recording which keys were used."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
        self.data = data
        self.where = where
        self.used: set[str] = set()

    def _get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def number(
        self,
        key: str,
        default: float,
        lo: float | None = None,
        hi: float | None = None,
        strict_lo: bool = False,
    ) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{self.where}.{key}: expected a number, got {v!r}")
        if lo is not None and (v < lo or (strict_lo and v == lo)):
            raise ConfigError(
                f"{self.where}.{key}: expected {'>' if strict_lo else '>='} {lo}, got {v}"
            )
        if hi is not None and v > hi:
            raise ConfigError(f"{self.where}.{key}: expected <= {hi}, got {v}")
        return float(v)

    def integer(self, key: str, default: int, lo: int = 0, hi: int = 2**31) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(f"{self.where}.{key}: expected an integer in [{lo}, {hi}], got {v!r}")
        return int(v)

    def string(self, key: str, default: str, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise ConfigError(f"{self.where}.{key}: expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(f"{self.where}.{key}: expected one of {list(choices)}, got {v!r}")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{self.where}.{key}: expected true or false, got {v!r}")
        return v

    def vector_mm(self, key: str) -> tuple[float, float, float] | None:
        """Three numbers in mm, in m; ``None`` when the key is absent."""
        raw = self._get(key, None)
        if raw is None:
            return None
        if not (
            isinstance(raw, list)
            and len(raw) == 3
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw)
            and all(math.isfinite(v) for v in raw)
        ):
            raise ConfigError(f"{self.where}.{key}: expected 3 numbers (x, y, z mm), got {raw!r}")
        return (raw[0] / 1e3, raw[1] / 1e3, raw[2] / 1e3)

    def transform_mm(self, key: str) -> NDArray[np.float64] | None:
        """A rigid 4x4 transform given as 16 numbers row by row, translation in mm, in
        m; ``None`` when the key is absent."""
        raw = self._get(key, None)
        if raw is None:
            return None
        arr = np.asarray(raw, dtype=object)
        if arr.shape != (16,) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in arr
        ):
            raise ConfigError(
                f"{self.where}.{key}: expected 16 numbers (4x4 row by row, mm), got {raw!r}"
            )
        mat = transform_from_mm(np.asarray(raw, dtype=np.float64).reshape(4, 4))
        try:
            return as_transform(mat, f"{self.where}.{key}")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def coupling(self, key: str) -> NDArray[np.float64] | None:
        """A force coupling given as 9 numbers row by row (:func:`usacq.rig.check_force_coupling`);
        ``None`` when the key is absent."""
        raw = self._get(key, None)
        if raw is None:
            return None
        if not (
            isinstance(raw, list)
            and len(raw) == 9
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw)
        ):
            raise ConfigError(
                f"{self.where}.{key}: expected 9 numbers (3x3 row by row), got {raw!r}"
            )
        try:
            return check_force_coupling(np.reshape(np.asarray(raw, dtype=np.float64), (3, 3)),
                                        f"{self.where}.{key}")
        except RigError as exc:
            raise ConfigError(str(exc)) from None

    def finish(self, extra_ok: tuple[str, ...] = ()) -> None:
        unknown = sorted(set(self.data) - self.used - set(extra_ok))
        if unknown:
            raise ConfigError(f"{self.where}: unknown key(s) {unknown}")


@dataclass(frozen=True)
class RobotConfig:
    backend: str = "sim"
    host: str = "127.0.0.1"
    port: int = 18945
    token: str | None = field(default=None, repr=False)  # the motion token, never shown
    heartbeat: float | None = 1.0  # s; None: no heartbeat


@dataclass(frozen=True)
class ForceSensorConfig:
    backend: str = "sim"
    host: str = "127.0.0.1"
    port: int = 49152
    http_port: int = 80
    clock_offset: float = 0.0
    calibration_file: str | None = None


@dataclass(frozen=True)
class ImageSourceConfig:
    backend: str = "sim"
    host: str = "127.0.0.1"
    port: int = 18944
    device: str = "Image_Probe"
    frame_rate: float = 20.0
    temporal_calibration: float = 0.0


@dataclass(frozen=True)
class SimConfig:
    scene: str = "forearm"
    seed: int = 0
    tilt_in: float = math.radians(-6.0)
    tilt_out: float = math.radians(4.0)


#: The shortest sweep, m (1 mm).
MIN_SWEEP_LENGTH = 0.001
#: The slowest sweep, m/s (0.1 mm/s: 300 mm take 50 min); slower is a speed given in m/s
#: where mm/s was asked.
MIN_SWEEP_SPEED = 1e-4


@dataclass(frozen=True)
class SweepConfig:
    """A linear sweep under compliant force control (SI units).

    Attributes
    ----------
    length : float, m
    speed : float, m/s
    force : float, N
    direction : {"x", "y"}
        TCP axis of the motion: ``"y"`` moves across the image plane (the usual sweep
        for 3D compounding), ``"x"`` along it.
    force_control : {"tracking", "spring"}
        ``"tracking"`` (default): the reference along ``z_tcp`` follows the surface
        so that the contact force tracks ``force`` (``Robot.enter_force_tracking``);
        ``"spring"``: the paper's eq. (15), a spring about the position where the
        force settled, which loses the force where the surface falls away.
    normal_tracking : bool
        With force tracking: keep the probe's angle to the local surface normal
        during the sweep from the lateral force and the centre of pressure (off by
        default).
    start : {"centered", "contact"}
        ``"centered"`` (default): the probe first moves back by half the length (under
        force control, not recorded), so the aligned point is the middle of the
        sweep; ``"contact"``: the sweep starts at the aligned point.
    """

    length: float = 0.05
    speed: float = 0.005
    force: float = 5.0
    direction: str = "y"
    force_control: str = "tracking"
    normal_tracking: bool = False
    start: str = "centered"

    def __post_init__(self) -> None:
        # a sweep shorter than MIN_SWEEP_LENGTH (slower than MIN_SWEEP_SPEED) is a length
        # (speed) given in m (m/s) where mm (mm/s) was asked
        checks = (
            ("length", self.length, MIN_SWEEP_LENGTH, 0.3, "m", "<="),
            ("speed", self.speed, MIN_SWEEP_SPEED, 0.05, "m/s", "<="),
        )
        for name, v, lo, hi, unit, op in checks:
            above = lo <= v if op == "<=" else lo < v
            if not (isinstance(v, int | float) and math.isfinite(v) and above and v <= hi):
                raise ValueError(
                    f"SweepConfig.{name}: expected {lo} {op} {name} <= {hi} {unit}, got {v!r}"
                )
        try:
            check_force_setpoint(self.force, "SweepConfig.force")
        except RigError as exc:
            raise ValueError(str(exc)) from None
        if self.direction not in ("x", "y"):
            raise ValueError(f"SweepConfig.direction: expected 'x' or 'y', got {self.direction!r}")
        if self.force_control not in FORCE_CONTROLS:
            raise ValueError(
                f"SweepConfig.force_control: expected one of {FORCE_CONTROLS}, "
                f"got {self.force_control!r}"
            )
        if self.start not in SWEEP_STARTS:
            raise ValueError(
                f"SweepConfig.start: expected one of {SWEEP_STARTS}, got {self.start!r}"
            )
        if not isinstance(self.normal_tracking, bool):
            raise ValueError(
                f"SweepConfig.normal_tracking: expected true or false, got {self.normal_tracking!r}"
            )
        if self.normal_tracking and self.force_control != "tracking":
            raise ValueError(
                "SweepConfig.normal_tracking needs force_control = 'tracking' (the spring "
                "of eq. 15 has no normal tracking)"
            )


@dataclass(frozen=True)
class LiveVolumeConfig:
    """A volume compounded during each sweep and sent to Slicer (``[live] volume``).

    Attributes
    ----------
    enabled : bool
    spacing : float, m
    extent : float, m
        Edge of the cube around the first frame.
    every : int
        Frames between two volumes sent.
    """

    enabled: bool = False
    spacing: float = 5e-4
    extent: float = 0.06
    every: int = 10


@dataclass(frozen=True)
class SessionConfig:
    output_dir: str = "recordings"
    probe: str = "linear"
    robot: RobotConfig = field(default_factory=RobotConfig)
    force_sensor: ForceSensorConfig = field(default_factory=ForceSensorConfig)
    image_source: ImageSourceConfig = field(default_factory=ImageSourceConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    plugins_enabled: tuple[str, ...] | None = None
    plugin_settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    image_calibration: NDArray[np.float64] | None = None
    live_port: int = 0
    live_volume: LiveVolumeConfig = field(default_factory=lambda: LiveVolumeConfig())
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    source: str = "<defaults>"
    sensor2tcp: NDArray[np.float64] | None = None
    tcp2flange: NDArray[np.float64] | None = None
    force_coupling: NDArray[np.float64] | None = None
    sections: tuple[str, ...] = ()

    def rig(self, clock_offset: float | None = None) -> Rig:
        """The rig this configuration describes (``usacq.rig``): the probe, the
        ``[mounting]`` (default the nominal one), the image calibration and the clocks.

        Raises
        ------
        ConfigError
            For a mounting that is not a rigid transform, naming the file.
        """
        probe = ProbeGeometry.by_name(self.probe)
        s2t, t2f = nominal_mounting(probe)
        try:
            return Rig(
                probe,
                self.sensor2tcp if self.sensor2tcp is not None else s2t,
                self.tcp2flange if self.tcp2flange is not None else t2f,
                self.image_calibration,
                self.force_sensor.clock_offset if clock_offset is None else clock_offset,
                self.image_source.temporal_calibration,
                self.force_sensor.calibration_file,
                self.force_coupling,
            )
        except RigError as exc:
            raise ConfigError(f"{self.source}: {exc}") from None


def _token(table: _Table) -> str | None:
    """``[robot] token``: None when empty; checked without quoting it in the error."""
    raw = table.string("token", "")
    if not raw:
        return None
    try:
        return validate_token(raw, f"{table.where}.token")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def parse_config(data: dict[str, Any], source: str = "<config>") -> SessionConfig:
    """Validate a parsed TOML document; see the module docstring for the keys."""
    unknown = sorted(set(data) - _SECTIONS)
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {unknown}; known: {sorted(_SECTIONS)}")

    def table(name: str) -> _Table:
        return _Table(data.get(name, {}), f"{source}: {name}")

    s = table("session")
    output_dir = s.string("output_dir", "recordings")
    s.finish()
    p = table("probe")
    probe = p.string("model", "linear", ("linear", "convex"))
    p.finish()
    r = table("robot")
    robot = RobotConfig(
        r.string("backend", "sim", _backends()),
        r.string("host", "127.0.0.1"),
        r.integer("port", 18945, 1, 65535),
        _token(r),
        r.number("heartbeat_s", 1.0, 0.0, 10.0) or None,
    )
    r.finish()
    f = table("force_sensor")
    force = ForceSensorConfig(
        f.string("backend", "sim", _backends()),
        f.string("host", "127.0.0.1"),
        f.integer("port", 49152, 1, 65535),
        f.integer("http_port", 80, 1, 65535),
        f.number("clock_offset_s", 0.0),
        f.string("calibration_file", "") or None,
    )
    f.finish()
    i = table("image_source")
    image = ImageSourceConfig(
        i.string("backend", "sim", _backends()),
        i.string("host", "127.0.0.1"),
        i.integer("port", 18944, 1, 65535),
        i.string("device", "Image_Probe"),
        i.number("frame_rate_hz", 20.0, 0.0, 200.0, strict_lo=True),
        i.number("temporal_calibration_s", 0.0, -1.0, 1.0),
    )
    i.finish()
    m = table("sim")
    sim = SimConfig(
        m.string("scene", "forearm"),
        m.integer("seed", 0),
        math.radians(m.number("tilt_in_deg", -6.0, -20.0, 20.0)),
        math.radians(m.number("tilt_out_deg", 4.0, -20.0, 20.0)),
    )
    m.finish()
    w = table("sweep")
    try:
        sweep = SweepConfig(
            w.number("length_mm", 50.0, MIN_SWEEP_LENGTH * 1e3, 300.0) / 1000.0,
            w.number("speed_mm_s", 5.0, MIN_SWEEP_SPEED * 1e3, 50.0) / 1000.0,
            w.number("force_n", 5.0, 0.0, FORCE_SETPOINT_MAX, strict_lo=True),
            w.string("direction", "y", ("x", "y")),
            w.string("force_control", "tracking", FORCE_CONTROLS),
            w.boolean("normal_tracking", False),
            w.string("start", "centered", SWEEP_STARTS),
        )
    except ValueError as exc:
        raise ConfigError(f"{source}: sweep: {exc}") from None
    w.finish()
    c = table("image_calibration")
    calibration = c.transform_mm("image2probe_mm")
    c.finish()
    mt = table("mounting")
    sensor2tcp = mt.transform_mm("sensor2tcp_mm")
    tcp2flange = mt.transform_mm("tcp2flange_mm")
    force_coupling = mt.coupling("force_coupling")
    mt.finish()
    lv = table("live")
    live_port = lv.integer("slicer_port", 0, 0, 65535)
    live_volume = LiveVolumeConfig(
        lv.boolean("volume", False),
        lv.number("volume_spacing_mm", 0.5, 0.0, 10.0, strict_lo=True) / 1000.0,
        lv.number("volume_extent_mm", 60.0, 0.0, 500.0, strict_lo=True) / 1000.0,
        lv.integer("volume_every", 10, 1, 10000),
    )
    lv.finish()
    safety = _parse_safety(table("safety"), source)
    g = table("plugins")
    enabled = g._get("enabled", None)
    if enabled is not None and (
        not isinstance(enabled, list) or not all(isinstance(e, str) for e in enabled)
    ):
        raise ConfigError(f"{source}: plugins.enabled: expected a list of names, got {enabled!r}")
    settings: dict[str, dict[str, Any]] = {}
    for key, value in g.data.items():
        if key == "enabled":
            continue
        if not isinstance(value, dict):
            raise ConfigError(
                f"{source}: plugins.{key}: expected a table of settings, got {value!r}"
            )
        settings[key] = dict(value)
    return SessionConfig(
        output_dir=output_dir,
        probe=probe,
        robot=robot,
        force_sensor=force,
        image_source=image,
        sim=sim,
        sweep=sweep,
        plugins_enabled=tuple(enabled) if enabled is not None else None,
        plugin_settings=settings,
        image_calibration=calibration,
        live_port=live_port,
        live_volume=live_volume,
        safety=safety,
        source=source,
        sensor2tcp=sensor2tcp,
        tcp2flange=tcp2flange,
        force_coupling=force_coupling,
        sections=tuple(sorted(data)),
    )


def _parse_safety(t: _Table, source: str) -> SafetyLimits:
    """``[safety]``: the monitor's limits (mm, deg, ms here; SI in :class:`SafetyLimits`)."""
    d = SafetyLimits()
    deg, ms = math.radians, 1e-3
    try:
        limits = SafetyLimits(
            max_force=t.number("max_force_n", d.max_force, 0.0, 200.0, strict_lo=True),
            max_torque=t.number("max_torque_nm", d.max_torque, 0.0, 50.0, strict_lo=True),
            force_samples=t.integer("force_samples", d.force_samples, 1, 100),
            max_speed=t.number("max_speed_mm_s", 100.0, 0.0, 1000.0, strict_lo=True) / 1e3,
            max_angular_speed=deg(
                t.number("max_angular_speed_deg_s", 40.0, 0.0, 360.0, strict_lo=True)
            ),
            workspace_min=t.vector_mm("workspace_min_mm"),
            workspace_max=t.vector_mm("workspace_max_mm"),
            workspace_margin=t.number("workspace_margin_mm", 250.0, 0.0, 2000.0, strict_lo=True)
            / 1e3,
            max_tilt=deg(t.number("max_tilt_deg", 40.0, 0.0, 90.0, strict_lo=True)),
            pose_timeout=t.number("pose_timeout_ms", 50.0, 0.0, 10000.0, strict_lo=True) * ms,
            force_timeout=t.number("force_timeout_ms", 50.0, 0.0, 10000.0, strict_lo=True) * ms,
            image_timeout=t.number("image_timeout_ms", 250.0, 0.0, 10000.0, strict_lo=True) * ms,
            clock_tolerance=t.number("clock_tolerance_ms", 500.0, 0.0, 3.6e6, strict_lo=True)
            * ms,
            preflight_timeout=t.number("preflight_timeout_s", 2.0, 0.0, 60.0, strict_lo=True),
        )
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: safety: {exc}") from None
    t.finish()
    return limits


def load_config(path: str | Path) -> SessionConfig:
    """Read and validate a TOML configuration file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:  # a binary file (an .h5 log given for lab.toml)
        raise ConfigError(f"{p}: not a TOML text file (not UTF-8 at byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    return parse_config(data, str(p))
