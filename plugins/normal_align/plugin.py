"""normal_align as a usacq plugin: align the probe before every sweep.

Registered in ``pyproject.toml`` under the ``usacq.plugins`` entry-point group.
Settings (``[plugins.normal_align]`` in the session configuration)::

    method = "improved"       # or "paper", "reaction-force", "min-force"
    protocol = "precise"      # "fast", "precise" or "thorough" (ours), "paper", "default"
    tilt_deg = 0.0            # requested tilt theta_t from the normal
    tilt_axis = "x"           # "x": out of the image plane, "y": in it
    lift = 0.03               # m, lift for the free-air calibration when none is stored
    max_repeats = 1           # how often a "repeat" rotation is performed again
    centre_on_pressure = true # precise/thorough, calibrated sensor: TCP onto the pressure
    refine_range_deg = 3.0    # precise/thorough: half-range of each refinement's sweep
    refine_velocity = 0.1     # rad/s, the refinement's speed

A wider, faster refinement (e.g. 12 deg at 0.2 rad/s, the same 4.2 s per rotation as
15 deg at 0.25) measured better on an independent contact simulator's limbs and on our
phantoms, worse on three of our simulator's limb regions (``docs/normal_align.md``,
"The refinement's range"); the protocols keep 3 deg at 0.1 rad/s until the whole
benchmark says otherwise.

The contact force is the sweep's (``[sweep] force_n``): one setpoint for the alignment
and the sweep, handed over as ``context.extras["force_setpoint"]``; a ``force`` setting
here is refused with a pointer to it.  The probe, the mounting and the sensor's clock
come from the session's rig (``context.extras["rig"]``, :class:`usacq.rig.Rig`).

The free-air calibration is done once per session (lifting the probe off the
tissue along ``-z_tcp``) and reused; the session may also provide one in
``context.extras["normal_align.calibration"]``.  ``context.extras["normal_align.on_rotation"]``,
when given, sees each contact rotation as soon as it is estimated
(:data:`normal_align.procedure.RotationCallback`; the GUI draws it).

Every frame of a recording carries the requested tilt and the last alignment's outcome
(hook ``recording_fields``; ``docs/formats.md``): ``TiltSetpoint`` (rad), ``TiltAxis``
(``x``/``y``), and after an alignment ``AlignmentNormal`` (the estimated outward normal in
Reference, unit) and ``AlignmentVerdict`` (``ok``/``repeat``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from normal_align.procedure import PROTOCOLS, AlignmentProtocol, align, calibrate_in_free_air
from usacq.io.alignment_log import write_alignment_log

__all__ = ["NormalAlignPlugin"]

_SETTINGS = {
    "method", "protocol", "tilt_deg", "tilt_axis", "lift", "max_repeats", "centre_on_pressure",
    "refine_range_deg", "refine_velocity",
}
#: Bounds of the refinement's settings: half-range (deg) and speed (rad/s).
REFINE_RANGE_DEG_MAX = 20.0
REFINE_VELOCITY_MAX = 0.5


class NormalAlignPlugin:
    """Plugin object; hooks are called by :class:`usacq.plugins.PluginHost`."""

    name = "normal_align"

    def __init__(self, free_air_records: tuple[Any, ...] = ()) -> None:
        """``free_air_records``: the rotations of a free-air calibration done elsewhere
        (given with ``context.extras["normal_align.calibration"]``), kept in the logs."""
        self._calibration: Any = None
        self._free_air: tuple[Any, ...] = tuple(free_air_records)
        self.alignments = 0
        self.last_outcome: Any = None

    @staticmethod
    def protocol_from_settings(
        settings: dict[str, Any], force: float | None = None
    ) -> AlignmentProtocol:
        """The protocol the settings describe, holding ``force`` N (default the
        protocol's own); raises ValueError naming a bad setting."""
        if "force" in settings:
            raise ValueError(
                "plugins.normal_align.force: the contact force has one source, the sweep's "
                "([sweep] force_n), used by the alignment too"
            )
        unknown = set(settings) - _SETTINGS
        if unknown:
            raise ValueError(
                f"plugins.normal_align: unknown setting(s) {sorted(unknown)}; "
                f"known: {sorted(_SETTINGS)}"
            )
        kind = settings.get("protocol", "precise")
        makers: dict[str, Callable[..., AlignmentProtocol]] = {
            **PROTOCOLS,
            "default": AlignmentProtocol,
        }
        if kind not in makers:
            raise ValueError(
                f"plugins.normal_align.protocol: expected one of {sorted(makers)}, got {kind!r}"
            )
        changes: dict[str, Any] = {}
        if "method" in settings:
            changes["method"] = str(settings["method"])
        if force is not None:
            changes["force"] = float(force)
        if "tilt_deg" in settings:
            changes["tilt"] = math.radians(float(settings["tilt_deg"]))
        if "tilt_axis" in settings:
            changes["tilt_axis"] = str(settings["tilt_axis"])
        if "max_repeats" in settings:
            changes["max_repeats"] = int(settings["max_repeats"])
        if "centre_on_pressure" in settings:
            changes["centre_on_pressure"] = bool(settings["centre_on_pressure"])
        if "refine_range_deg" in settings:
            changes["refine_range"] = math.radians(float(settings["refine_range_deg"]))
        if "refine_velocity" in settings:
            changes["refine_velocity"] = float(settings["refine_velocity"])
        return makers[kind](**changes)

    def validate_settings(self, settings: dict[str, Any]) -> None:
        """Hook: check ``[plugins.normal_align]`` at load, before any motion."""
        where = "plugins.normal_align"
        for key, kind in (
            ("tilt_deg", "number"),
            ("lift", "number"),
            ("max_repeats", "int"),
            ("refine_range_deg", "number"),
            ("refine_velocity", "number"),
        ):
            if key in settings:
                v = settings[key]
                ok = isinstance(v, int) if kind == "int" else isinstance(v, int | float)
                if isinstance(v, bool) or not ok:
                    raise ValueError(f"{where}.{key}: expected a {kind}, got {v!r}")
        if "centre_on_pressure" in settings and not isinstance(
            settings["centre_on_pressure"], bool
        ):
            raise ValueError(
                f"{where}.centre_on_pressure: expected true or false, "
                f"got {settings['centre_on_pressure']!r}"
            )
        axis = settings.get("tilt_axis", "x")
        if axis not in ("x", "y"):
            raise ValueError(f"{where}.tilt_axis: expected 'x' or 'y', got {axis!r}")
        if "lift" in settings and not 0 < settings["lift"] <= 0.1:
            raise ValueError(f"{where}.lift: expected 0 < lift <= 0.1 m, got {settings['lift']!r}")
        for key, top, unit in (
            ("refine_range_deg", REFINE_RANGE_DEG_MAX, "deg"),
            ("refine_velocity", REFINE_VELOCITY_MAX, "rad/s"),
        ):
            if key in settings and not 0 < settings[key] <= top:  # also refuses nan
                hint = " (deg/s given as rad/s?)" if unit == "rad/s" and settings[key] > 1 else ""
                raise ValueError(
                    f"{where}.{key}: expected 0 < {key} <= {top:g} {unit}, "
                    f"got {settings[key]!r}{hint}"
                )
        try:
            self.protocol_from_settings(settings)
        except ValueError as exc:
            text = str(exc)
            raise ValueError(text if text.startswith(where) else f"{where}: {text}") from None

    @property
    def calibration(self) -> Any:
        """The free-air load calibration in use (``None`` before the first)."""
        return self._calibration

    def calibrate_load(
        self,
        robot: Any,
        sensor: Any,
        rig: Any,
        lift: float = 0.03,
        method: str = "improved",
        on_progress: Callable[[str], None] | None = None,
    ) -> Any:
        """Identify the probe load in free air (eq. 16/17) and keep it for the alignments.

        Lifts the probe ``lift`` m along ``-z_tcp``, rotates it +-20 deg about ``x_tcp``
        and ``y_tcp``, and lowers it by 90 % of the lift.  Returns the
        :class:`normal_align.estimate.Calibration`.
        """
        say = on_progress or (lambda _m: None)
        say(
            f"free-air load calibration: lift {lift * 1e3:.0f} mm, rotate +-20 deg about "
            "x_tcp and y_tcp"
        )
        robot.exit_force_mode()
        robot.move_linear(np.array([0.0, 0.0, -lift]), 0.02)
        self._calibration, self._free_air = calibrate_in_free_air(
            robot,
            sensor,
            rig.probe,
            rig.sensor2tcp,
            rig.tcp2flange,
            rig.sensor_clock_offset,
            method=method,
        )
        robot.move_linear(np.array([0.0, 0.0, lift * 0.9]), 0.02)
        load = self._calibration.load
        say(
            f"  probe weight {np.linalg.norm(load.weight_base):.3f} N, sensor offset "
            f"{np.linalg.norm(load.offset_sensor):.3f} N, force lag "
            f"{self._calibration.latency * 1e3:.1f} ms, fit residual "
            f"{self._calibration.fitness:.4f} N"
        )
        return self._calibration

    def calibrate_sensor(
        self,
        robot: Any,
        sensor: Any,
        rig: Any,
        lift: float = 0.0,
        dwell: float = 3.0,
        on_progress: Callable[[str], None] | None = None,
    ) -> Any:
        """Identify the sensor's mounting and axis coupling from static poses in free air.

        :func:`normal_align.sensor_calibration.calibrate_sensor` (``usacq
        calibrate-sensor``): the probe hangs in free air (``lift`` m above where it is)
        and is held still at 45 and 90 deg from probe-down about both face axes.
        ``sensor`` is the raw sensor (not read through a coupling).  The load calibration
        kept for the alignments is dropped (it was made through the old mounting).  Returns the
        :class:`~normal_align.sensor_calibration.SensorCalibration`; raises its
        ``SensorCalibrationError``.
        """
        from normal_align.sensor_calibration import calibrate_sensor

        cal = calibrate_sensor(
            robot, sensor, rig.sensor2tcp, dwell=dwell, on_progress=on_progress, lift=lift
        )
        # the load was identified through the old mounting: the next alignment
        # calibrates again (through the new one, once the session applies it)
        self._calibration, self._free_air = None, ()
        return cal

    def before_sweep(self, context: Any) -> None:
        settings = dict(context.settings.get(self.name, {}))
        ex = context.extras
        proto = self.protocol_from_settings(settings, ex.get("force_setpoint"))
        rig = ex["rig"]
        probe, s2t, t2f = rig.probe, rig.sensor2tcp, rig.tcp2flange
        offset = rig.sensor_clock_offset
        robot, sensor = context.robot, context.sensor
        if "normal_align.calibration" in ex:
            self._calibration = ex["normal_align.calibration"]
        if self._calibration is None:
            self.calibrate_load(
                robot,
                sensor,
                rig,
                float(settings.get("lift", 0.03)),
                "improved" if proto.method == "improved" else "lstsq",
                ex.get("progress"),
            )
        outcome = align(
            robot,
            sensor,
            self._calibration,
            probe,
            s2t,
            t2f,
            proto,
            offset,
            free_air_records=self._free_air,
            true_normal_base=ex.get("true_normal_base"),
            source=str(ex.get("source", "session")),
            on_progress=ex.get("progress"),
            on_rotation=ex.get("normal_align.on_rotation"),
            # the sensor read through the rig's identified coupling (usacq calibrate-sensor)
            sensor_calibrated=getattr(rig, "force_coupling", None) is not None,
        )
        outcome = _with_final_truth(outcome, ex.get("true_normal_now"))
        self.alignments += 1
        self.last_outcome = outcome
        result: dict[str, Any] = {"outcome": outcome}
        if context.output_dir:
            # The session names the log after its sweep (alignment_NNN.h5 beside
            # sweep_NNN); a host without that name gets the plugin's own count.
            path = ex.get("alignment_log") or os.path.join(
                context.output_dir, f"alignment_{self.alignments:03d}.h5"
            )
            write_alignment_log(path, outcome.log)
            result["log_path"] = path
        context.results[self.name] = result

    def recording_fields(self, context: Any) -> dict[str, Any]:
        """Hook: the fields every frame of a recording carries (module docstring).

        The tilt is read from the settings when the recording starts, so a tilt applied
        after the alignment (the GUI's) is the one recorded.
        """
        proto = self.protocol_from_settings(dict(context.settings.get(self.name, {})))
        fields: dict[str, Any] = {"TiltSetpoint": [proto.tilt], "TiltAxis": proto.tilt_axis}
        if self.last_outcome is not None:
            est = self.last_outcome.estimate
            fields["AlignmentNormal"] = [float(v) for v in est.normal_base]
            fields["AlignmentVerdict"] = str(est.verdict)
        return fields


def _with_final_truth(outcome: Any, truth_now: Callable[[], Any] | None) -> Any:
    """The outcome judged against the ground truth under the final TCP, when known.

    A simulated session knows the true normal where the TCP is after the alignment (the
    ``true_normal_now`` extra); the protocols move the TCP (onto the centre of pressure,
    and the contact creeps on a curved limb), so the truth at the first contact is not
    the one the final normal is to be judged against.  The log records the final truth
    (so that ``usacq align-offline`` reports the same error) and the first one as its
    ``true_normal_at_first_contact`` attribute, as ``usacq.sim.trials`` does.
    """
    if truth_now is None:
        return outcome
    from dataclasses import replace

    from usacq.geometry import angle_between

    truth = np.asarray(truth_now(), dtype=np.float64)
    log = outcome.log
    attributes = dict(log.attributes)
    if log.true_normal_base is not None:
        first = np.asarray(log.true_normal_base, dtype=np.float64)
        attributes["true_normal_at_first_contact"] = " ".join(f"{v:.9f}" for v in first)
    log = replace(log, true_normal_base=truth, attributes=attributes)
    est = replace(outcome.estimate, error=float(angle_between(outcome.estimate.normal_base, truth)))
    return replace(outcome, log=log, estimate=est)
