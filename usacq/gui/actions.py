"""What the GUI's buttons do: one action at a time in a worker thread, and STOP.

:class:`Acquisition` owns the session.  Each action (connect, calibrate the sensor's
mounting, calibrate the load, align,
set a tilt, sweep, compound, evaluate; or ``demo``, the steps of ``usacq demo`` on their
own simulated session) runs in its own worker thread, never in the page's event loop,
and reports through :class:`~usacq.gui.state.LiveState`: progress lines and
bars (a :class:`usacq.progress.Progress` drawn on the page), results, files.  A second
action while one runs is refused.  Motion actions are refused until every device reports
fresh data.

STOP is :func:`stop_motion`, the one path from the button to the devices: it does not
wait for the worker (which is blocked in the motion); the robot stops at once and the
blocked motion raises, so the running sweep closes its recording with the frames so far.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from usacq.gui.feed import DeviceFeed
from usacq.gui.state import LiveState, RotationCurve
from usacq.progress import Progress

__all__ = ["Acquisition", "GuiProgress", "SessionSource", "stop_motion"]

MOTION_ACTIONS = ("sensor", "calibrate", "align", "tilt", "sweep")
#: A library bar's name to the page's bar it fills.
_BAR_OF = {"detect bone": "evaluate"}


@dataclass(frozen=True)
class SessionSource:
    """Where the devices come from: a lab configuration, or a simulated scene.

    Attributes
    ----------
    config : path or None
        ``lab.toml`` (real devices, or a served simulator).
    scene : str or None
        A simulated scene, served by ``usacq sim serve`` in its own process.
    probe, seed : the simulated probe and seed
    output_dir : path
        Where recordings go (``--sim``; a configuration names its own).
    frame_rate : float, Hz
        B-mode frames per second of the simulated ultrasound machine (``--sim``).
    """

    config: str | None = None
    scene: str | None = None
    probe: str = "linear"
    seed: int = 0
    output_dir: str = "recordings"
    frame_rate: float = 20.0

    def __post_init__(self) -> None:
        if (self.config is None) == (self.scene is None):
            raise ValueError("give exactly one of a configuration (lab.toml) or a scene")

    @property
    def label(self) -> str:
        return f"simulated {self.scene}" if self.scene else f"devices of {self.config}"


def _contact_rotations(protocol: str) -> int:
    """Contact rotations an alignment with the named protocol draws, repeats aside."""
    from normal_align.procedure import PROTOCOLS

    return PROTOCOLS[protocol]().contact_rotations if protocol in PROTOCOLS else 2


class GuiProgress(Progress):
    """Progress lines and bars drawn on the page instead of a terminal."""

    def __init__(
        self,
        state: LiveState,
        hook: Callable[[str], None] | None = None,
        echo: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(enabled=True, bars=False)
        self.state = state
        self.hook = hook
        self.echo = echo  # also where each line goes (usacq demo --gui: the terminal)

    def say(self, message: str) -> None:
        super().say(message)
        if self.hook is not None:
            self.hook(message)

    __call__ = say

    def write_line(self, line: str) -> None:
        self.state.log(line)
        if self.echo is not None:
            self.echo(line)

    def on_bar(self, desc: str, done: int, total: int) -> None:
        self.state.set_progress(_BAR_OF.get(desc, desc), done, total)


def stop_motion(session: Any) -> None:
    """STOP: the one path from the GUI to the robot's stop (from any thread, never blocks).

    The session's emergency stop (its safety monitor stops the robot within one control
    period; the running motion ends with a ``SafetyStop``, its recording closed with
    every frame before it; motions are refused until the safety is reset); a session
    without a monitor stops the robot directly.
    """
    estop = getattr(session, "emergency_stop", None)
    if estop is not None:
        estop("STOP pressed in the GUI", "gui")
    else:
        session.robot.stop()


def _rotate_onto(robot: Any, target: NDArray[np.float64], velocity: float) -> None:
    """Rotate about the TCP onto the orientation ``target`` (3, 3): ``R^T R_t = Rx Ry Rz``
    (intrinsic), one rotation about each TCP axis."""
    cur = np.asarray(robot.current_pose())[:3, :3]
    angles = Rotation.from_matrix(cur.T @ target).as_euler("XYZ")
    for axis, ang in zip("xyz", angles, strict=True):
        if abs(ang) > 5e-4:
            robot.rotate(axis, float(ang), velocity)


class Acquisition:
    """The session behind the page (module docstring).

    Parameters
    ----------
    source : SessionSource
    state : LiveState, optional
    """

    def __init__(self, source: SessionSource, state: LiveState | None = None) -> None:
        self.source = source
        self.state = state or LiveState()
        self.session: Any = None
        self.feed: DeviceFeed | None = None
        self.served: Any = None
        self.truth: dict[str, Any] | None = None
        self.alignment: Any = None
        self.last_sweep: Any = None
        self.last_volume: Path | None = None
        self.tilt = (0.0, "x")
        self.demo_run: Any = None  # the last run of usacq demo's steps (action "demo")
        self.echo: Callable[[str], None] | None = None  # progress lines also go here
        self._exclusive = threading.Lock()  # held by the running action
        self._worker: threading.Thread | None = None
        self.busy: str | None = None
        self.state.set_value("busy", None)
        self.state.set_value("source", source.label)

    # ------------------------------------------------------------------ queries
    @property
    def connected(self) -> bool:
        return self.session is not None

    def devices_fresh(self) -> bool:
        """Every device connected and delivering (motion is allowed)."""
        if self.feed is None:
            return False
        return all(d.fresh for d in self.feed.status().values())

    def can_run(self, action: str) -> str | None:
        """Why ``action`` cannot start now, or ``None``."""
        if self.busy is not None:
            return f"{self.busy} is running"
        if action in ("connect", "demo"):
            return "connected" if self.connected else None
        if not self.connected:
            return "not connected"
        if action in MOTION_ACTIONS and not self.devices_fresh():
            return "waiting for fresh data from every device"
        if action in MOTION_ACTIONS and self.safety_stop() is not None:
            return "safety stop: reset the safety first"
        if action == "tilt" and self.alignment is None:
            return "align first"
        if action in ("compound", "evaluate") and self.last_sweep is None:
            return "no sweep yet"
        return None

    # ------------------------------------------------------------------ running
    def submit(self, action: str, **kw: Any) -> str | None:
        """Start ``action`` in a worker thread; returns why not, or ``None``."""
        why = self.can_run(action)
        if why is not None:
            return why
        fn = getattr(self, f"_do_{action}")
        self.busy = action
        self.state.set_value("busy", action)
        self._worker = threading.Thread(
            target=self._run, args=(action, fn, kw), name=f"usacq-gui-{action}", daemon=True
        )
        self._worker.start()
        return None

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the running action; True when none runs."""
        w = self._worker
        if w is not None:
            w.join(timeout)
        return self.busy is None

    def _run(self, action: str, fn: Callable[..., None], kw: dict[str, Any]) -> None:
        progress = GuiProgress(self.state, self._on_message, self.echo)
        t0 = time.perf_counter()
        self.state.set_progress(action, 0, 1)
        ok = False
        try:
            with self._exclusive:
                fn(progress, **kw)
            ok = True
        except Exception as exc:  # noqa: BLE001 - every failure is shown, one line
            progress(f"{action} failed: {type(exc).__name__}: {exc}")
            self.state.set_value("error", f"{action}: {exc}")
        finally:
            self.state.set_progress(action, 1 if ok else 0, 1)
            progress(f"{action}: {'done' if ok else 'stopped'} in {time.perf_counter() - t0:.1f} s")
            self.busy = None
            self.state.set_value("busy", None)

    def _on_message(self, message: str) -> None:
        if message.startswith("sweep ") and self.feed is not None:
            pose = self.session.robot.current_pose()
            self.state.set_value("sweep_origin", np.asarray(pose)[:3, 3].copy())

    def stop(self) -> None:
        """STOP (see :func:`stop_motion`)."""
        if self.session is not None:
            stop_motion(self.session)
            self.state.log("STOP pressed: motion stopped")

    def safety_stop(self) -> str | None:
        """Why the safety monitor stopped the robot (until reset), or ``None``."""
        safety = getattr(self.session, "safety", None)
        if safety is None or not safety.tripped:
            return None
        return str(safety.reason or "stop requested")

    def reset_safety(self) -> None:
        """Accept motions again after a stop (the operator checked the scene)."""
        if self.session is not None and hasattr(self.session, "reset_safety"):
            self.session.reset_safety()
            self.state.log("safety reset: motions accepted again")

    def close(self) -> None:
        """Close the feed, the session and the simulator (idempotent)."""
        if self.busy is not None:
            self.stop()
            self.wait(10.0)
        if self.feed is not None:
            self.feed.close()
            self.feed = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.served is not None:
            self.served.close()
            self.served = None

    # ------------------------------------------------------------------ actions
    def _plugin(self) -> Any:
        for p in self.session.plugins.plugins:
            if p.name == "normal_align":
                return p
        raise RuntimeError("the normal_align plugin is not enabled in this configuration")

    def _do_connect(self, progress: Progress) -> None:
        from usacq.acquisition import Session

        src = self.source
        config = src.config
        if src.scene is not None:
            from usacq.gui.simulated import ServedSimulator, scene_truth

            progress(f"starting the simulated {src.scene} (usacq sim serve)")
            self.truth = scene_truth(src.scene)
            self.served = ServedSimulator(
                src.scene, src.probe, src.seed, src.output_dir, frame_rate=src.frame_rate
            )
            config = str(self.served.start())
            self.state.set_file("simulator configuration", config)
        assert config is not None
        progress(f"connecting to the devices of {config}")
        session = Session.from_config(config)
        if self.truth is not None:
            session.extras["true_normal_base"] = self.truth["true_normal"]
            session.extras["source"] = f"sim:{src.scene} (served)"
            sc = self.truth["scene"]
            session.config = replace(
                session.config, sweep=replace(session.config.sweep, direction=sc.sweep_direction)
            )
        self.session = session
        self.state.set_setpoint(session.config.sweep.force)

        def load() -> Any:
            return getattr(self._plugin_or_none(), "calibration", None)

        self.feed = DeviceFeed(
            session, self.state, load, exclusive=self._exclusive if session.in_process else None
        ).start()
        self.state.set_value("connected", True)
        self.state.set_value("sweep_defaults", session.config.sweep)
        self.state.set_file("recordings", str(Path(session.config.output_dir).resolve()))
        progress("connected: " + ", ".join(session.plugins.names) + " plugin(s)")

    def _plugin_or_none(self) -> Any:
        try:
            return self._plugin()
        except RuntimeError:
            return None

    def _do_demo(
        self, progress: Progress, options: Any = None, out_dir: str | None = None
    ) -> None:
        """``usacq demo``'s steps (:mod:`usacq.demo`) on their own simulated session, shown
        here as they run: the same job and report as on the command line, with the live
        image, forces, rotations, histogram, slices and files on the page."""
        from usacq.demo.steps import DemoOptions, new_run_dir, run_demo

        opts = options if options is not None else DemoOptions()
        out = Path(out_dir) if out_dir is not None else new_run_dir(self.source.output_dir)
        self.state.set_file("demo run", str(out.resolve()))
        self.state.set_setpoint(opts.force)
        self.state.set_value("sweep_plan", {"length": opts.length})
        self.state.clear_rotations()
        self.state.set_value("estimate", None)
        run = run_demo(opts, out, progress, observer=self._show_demo_step)
        self.demo_run = run
        if not run.ok:
            bad = next(s for s in run.steps if s.status != "ok")
            raise RuntimeError(
                f"step {bad.name} {bad.status}: {bad.error or bad.summary} "
                f"(report {run.files.get('report')})"
            )

    def _show_demo_step(self, name: str, run: Any) -> None:
        """What a finished demo step shows on the page (``run_demo``'s observer)."""
        if name == "connect":
            session = run.state["session"]
            world = session.extras["world"]
            sc = world.scene
            self.truth = {
                "skin": sc.skin_mesh,
                "bones": sc.bone_meshes(),
                "contact_point": world.contact_point_base,
                "true_normal": sc.true_normal(world.contact_point_base),
                "scene": sc,
            }
            self.session = session
            self.feed = DeviceFeed(
                session,
                self.state,
                lambda: getattr(self._plugin_or_none(), "calibration", None),
                exclusive=self._exclusive,
            ).start()
            self.feed.pump()
            self.state.set_value("connected", True)
            expected = _contact_rotations(run.options.protocol)
            session.extras["normal_align.on_rotation"] = self._rotation_hook(expected)
            self.state.set_file("recordings", str(run.out_dir.resolve()))
        elif name == "close":
            if self.feed is not None:
                self.feed.close()
                self.feed = None
            self.session = None
            self.state.set_value("connected", False)
        elif name in ("sensor", "calibrate", "align", "sweep", "compound", "evaluate", "register"):
            self._show_demo_result(name, run)
        elif name == "report":
            self.state.set_file("report", str(run.files["report"].resolve()))
            self.state.set_file("summary", str(run.files["summary"].resolve()))
        self.state.set_progress(name, 1, 1)

    def _show_demo_result(self, name: str, run: Any) -> None:
        step = run.step(name)
        nums = step.numbers
        if name == "sensor":
            self.state.set_value("calibration", f"sensor: {step.summary}")
        elif name == "calibrate":
            self.state.set_value("calibration", step.summary)
        elif name == "align":
            self.alignment = run.state["alignment"]
            self.tilt = (float(run.options.tilt_deg), "x")
            self.state.set_value(
                "estimate",
                {
                    "normal": nums["normal_base"],
                    "verdict": nums["verdict"],
                    "reasons": list(nums.get("reasons", [])),
                    "repeats": int(nums["repeated_rotations"]),
                    "seconds": float(nums["robot_time_s"]),
                    "true_error_deg": float(nums["true_error_deg"]),
                    "tilt_reached_deg": float(nums["tilt_reached_deg"]),
                    "tilt_requested_deg": float(nums["tilt_requested_deg"]),
                },
            )
            if "alignment_log" in run.files:
                self.state.set_file("alignment log", str(run.files["alignment_log"].resolve()))
        elif name == "sweep":
            self.last_sweep = run.files["sweep"]
            self.state.set_file("sweep", str(self.last_sweep.resolve()))
            self.state.set_value("sweep_result", step.summary)
        elif name == "compound":
            from usacq.gui.evaluation import slice_images

            self.last_volume = run.files["volume"]
            self.state.set_value("slices", slice_images(run.state["volume"].values))
            self.state.set_file("volume", str(self.last_volume.resolve()))
        elif name == "evaluate":
            from bone_eval.metrics import lambda_histogram

            lam = np.array([f.lambda_c for f in run.state["evaluation"].frames], dtype=float)
            fractions, with_bone, no_bone = lambda_histogram(lam)
            self.state.set_value(
                "lambda",
                {
                    "lambda_c": lam,
                    "histogram": [float(v) for v in fractions],
                    "with_bone": int(with_bone),
                    "no_bone": int(no_bone),
                    "mean": float(nums["mean_lambda_c"]),
                },
            )
            self.state.set_file("evaluation", str((run.out_dir / "evaluation").resolve()))
        elif name == "register":
            self.state.set_value("registration", step.summary)
            self.state.set_file("registration", str(run.files["registration"].resolve()))

    def _rotation_hook(self, expected: int) -> Callable[[Any, Any, Any], None]:
        """``normal_align.on_rotation``: each rotation's curve and fit drawn as it comes."""
        done = [0]

        def on_rotation(record: Any, estimate: Any, calibration: Any) -> None:
            done[0] += 1
            self.state.set_progress("align", min(done[0], expected), expected)
            self.state.set_rotation(self._curve(record, estimate, calibration))

        self.state.set_progress("align", 0, expected)
        return on_rotation

    def _do_sensor(self, progress: Progress, clear: bool = False, dwell: float = 3.0) -> None:
        """The sensor's mounting and coupling from static poses (``usacq calibrate-sensor``).

        The probe turns up to 90 deg about its TCP: on a lab's devices it must hang in free
        air, 0.15 m clear of everything (``clear``, the page's checkbox, says so); on the
        simulator it is lifted 0.1 m off the skin first.  The session then reads the sensor
        through what was identified, the load is calibrated again at the next alignment,
        and the ``[mounting]`` table for ``lab.toml`` goes to the log.  ``dwell``: seconds
        held still at each pose.
        """
        from usacq.devices.force_coupling import CoupledForceSensor

        s = self.session
        simulated = self.source.scene is not None
        if not simulated and not clear:
            raise RuntimeError(
                "the probe turns up to 90 deg about its TCP: hang it in free air, 0.15 m clear "
                "of everything, pointing down, and tick 'probe hangs clear'"
            )
        under_tee = self.feed.sensor if self.feed is not None else None
        if isinstance(under_tee, CoupledForceSensor):
            # the configuration's coupling is applied under the page's tee: what the
            # calibration would identify is relative to it, and the table it prints would
            # not be the one to paste into lab.toml
            raise RuntimeError(
                "this session reads the sensor through lab.toml's [mounting] force_coupling: "
                "to calibrate again, run usacq calibrate-sensor --config LAB.TOML --clear, or "
                "remove force_coupling from lab.toml and connect again"
            )
        plugin = self._plugin()
        raw = s.sensor.sensor if isinstance(s.sensor, CoupledForceSensor) else s.sensor
        s.robot.exit_force_mode()
        cal = plugin.calibrate_sensor(
            s.robot, raw, s.rig, lift=0.1 if simulated else 0.0, dwell=dwell, on_progress=progress
        )
        s.apply_mounting(cal.sensor2tcp, cal.force_coupling)
        leak = 100.0 * np.abs(np.asarray(cal.leak, dtype=float))
        left = 100.0 * float(np.max(cal.leak_std))
        summary = (
            f"sensor calibrated: the nominal mounting leaked {leak[0]:.2f} % / {leak[1]:.2f} % "
            f"into x / y, now known to +-{left:.2f} %; the load is calibrated again at the "
            "next alignment"
        )
        self.state.set_value("calibration", summary)
        progress(summary)
        from usacq.geometry import transform_to_mm

        progress("[mounting] for lab.toml (usacq calibrate-sensor prints the same):")
        mm = transform_to_mm(cal.sensor2tcp).ravel()
        progress("sensor2tcp_mm = [" + ", ".join(f"{float(v):.6g}" for v in mm) + "]")
        coupling = ", ".join(f"{float(v):.6g}" for v in np.asarray(cal.force_coupling).ravel())
        progress(f"force_coupling = [{coupling}]")

    def _do_calibrate(self, progress: Progress) -> None:
        s = self.session
        plugin = self._plugin()
        settings = s.config.plugin_settings.get("normal_align", {})
        method = "lstsq" if settings.get("protocol") == "paper" else "improved"
        cal = plugin.calibrate_load(s.robot, s.sensor, s.rig, 0.03, method, progress)
        self.state.set_value(
            "calibration",
            f"probe weight {np.linalg.norm(cal.load.weight_base):.3f} N, force lag "
            f"{cal.latency * 1e3:.1f} ms, fit residual {cal.fitness:.4f} N",
        )

    def _do_align(self, progress: Progress, protocol: str = "fast", force: float = 5.0) -> None:
        s = self.session
        settings = s.config.plugin_settings.setdefault("normal_align", {})
        settings["protocol"] = protocol
        settings.setdefault("tilt_deg", 0.0)
        self.state.clear_rotations()
        self.state.set_value("estimate", None)
        expected = _contact_rotations(protocol)
        s.extras["normal_align.on_rotation"] = self._rotation_hook(expected)
        try:
            results = s.align(force=force, on_progress=progress)
        finally:
            s.extras.pop("normal_align.on_rotation", None)
        res = results["normal_align"]
        outcome = res["outcome"]
        self.alignment = outcome
        self.tilt = (float(settings.get("tilt_deg", 0.0)), str(settings.get("tilt_axis", "x")))
        est = outcome.estimate
        out = {
            "normal": [float(v) for v in est.normal_base],
            "verdict": est.verdict,
            "reasons": list(est.reasons),
            "repeats": int(outcome.repeats),
            "seconds": float(outcome.duration),
        }
        out.update(self._truth_at_probe(est.normal_base))
        self.state.set_value("estimate", out)
        if res.get("log_path"):
            self.state.set_file("alignment log", str(Path(res["log_path"]).resolve()))

    def _truth_at_probe(self, normal: NDArray[np.float64]) -> dict[str, float]:
        """On the simulator: the estimate's true error and the tilt the probe reached,
        against the skin's true normal under the probe now, deg."""
        if self.truth is None:
            return {}
        from usacq.geometry import angle_between

        pose = np.asarray(self.session.robot.current_pose())
        true = self.truth["scene"].true_normal(pose[:3, 3])
        return {
            "true_error_deg": math.degrees(float(angle_between(normal, true))),
            "tilt_reached_deg": math.degrees(float(angle_between(-pose[:3, 2], true))),
        }

    def _curve(self, record: Any, estimate: Any, calibration: Any) -> RotationCurve:
        from normal_align.estimate import true_zero_crossing_angle
        from normal_align.improved import rotation_samples

        s = self.session
        s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else s.rig.sensor2tcp
        smp = rotation_samples(
            record, calibration.load, s2t, s.rig.sensor_clock_offset, calibration.latency
        )
        idx, label = (1, "F_y") if record.command.axis == "x" else (0, "F_x")
        ang, force = smp.angle, smp.reaction_tcp[:, idx]
        step = max(1, len(ang) // 400)
        fit_a, fit_f = np.zeros(0), np.zeros(0)
        gain = estimate.details.get("lateral_gain_a")
        if gain is not None and len(ang):
            fz = float(np.mean(-smp.reaction_tcp[:, 2]))
            fit_a = np.linspace(float(ang.min()), float(ang.max()), 100)
            fit_f = float(gain) * np.tan(fit_a - estimate.angle) * fz  # eq. 11
        true_zero = None
        if self.truth is not None:
            true_zero = math.degrees(
                true_zero_crossing_angle(
                    record.tcp2base[0], record.command.axis, self.truth["true_normal"]
                )
            )
        return RotationCurve(
            estimate.kind,
            label,
            np.degrees(ang[::step]),
            force[::step],
            np.degrees(fit_a),
            fit_f,
            math.degrees(estimate.angle),
            estimate.quality.verdict,
            true_zero,
        )

    def _do_tilt(self, progress: Progress, tilt_deg: float = 0.0, axis: str = "x") -> None:
        from normal_align.estimate import aligned_pose

        if axis not in ("x", "y"):
            raise ValueError(f"tilt axis: expected 'x' or 'y', got {axis!r}")
        if not (math.isfinite(tilt_deg) and 0.0 <= tilt_deg <= 30.0):
            raise ValueError(f"tilt: expected 0 <= tilt <= 30 deg, got {tilt_deg}")
        robot = self.session.robot
        normal = self.alignment.estimate.normal_base
        target = aligned_pose(robot.current_pose(), normal, math.radians(tilt_deg), axis)
        progress(f"tilt {tilt_deg:g} deg about {axis}_tcp from the estimated normal")
        _rotate_onto(robot, target[:3, :3], 0.15)
        robot.wait(0.3)
        self.tilt = (float(tilt_deg), axis)
        settings = self.session.config.plugin_settings.setdefault("normal_align", {})
        settings.update({"tilt_deg": float(tilt_deg), "tilt_axis": axis})
        est = dict(self.state.snapshot()["values"].get("estimate") or {})
        est.update(self._truth_at_probe(normal))
        est["tilt_requested_deg"] = float(tilt_deg)
        self.state.set_value("estimate", est)
        if "tilt_reached_deg" in est:
            progress(f"  tilt reached {est['tilt_reached_deg']:.2f} deg from the true normal")

    def _do_sweep(
        self,
        progress: Progress,
        length_mm: float = 50.0,
        speed_mm_s: float = 5.0,
        force: float = 5.0,
        align: bool = False,
    ) -> None:
        from usacq.acquisition import SweepConfig

        s = self.session
        plan = SweepConfig(
            length_mm / 1e3, speed_mm_s / 1e3, force, direction=s.config.sweep.direction
        )
        self.state.set_setpoint(force)
        self.state.set_value("sweep_plan", {"length": plan.length})
        self.last_sweep = None
        try:
            result = s.sweep(plan, on_progress=progress, align=align or self.alignment is None)
        finally:
            self._keep_partial_sweep()
        self.last_sweep = Path(result.path)
        self.state.set_file("sweep", str(self.last_sweep.resolve()))
        self.state.set_value("sweep_result", f"{result.frames} frames, {result.skipped} skipped")

    def _keep_partial_sweep(self) -> None:
        """After a STOP or a fault the recording closed with the frames so far: the newest
        sweep file in the output folder is the last sweep."""
        out = Path(self.session.config.output_dir)
        files = sorted(out.glob("*.igs.mha"), key=lambda p: p.stat().st_mtime)
        if files:
            self.last_sweep = files[-1]
            self.state.set_file("sweep", str(files[-1].resolve()))

    def _do_compound(self, progress: Progress) -> None:
        from usacq.gui.worker import run_in_process

        assert self.last_sweep is not None
        out = self.last_sweep.with_name(self.last_sweep.name.replace(".igs.mha", "") + ".nrrd")
        if out.exists():
            raise FileExistsError(f"{out} exists (nothing is overwritten)")
        # in a process of its own: the acquisition's threads here keep the interpreter
        slices = run_in_process("compound", (str(self.last_sweep), str(out)), progress)
        self.last_volume = out
        self.state.set_value("slices", slices)
        self.state.set_file("volume", str(out.resolve()))

    def _do_evaluate(self, progress: Progress) -> None:
        from usacq.gui.worker import run_in_process
        from usacq.io.ground_truth import ground_truth_path

        assert self.last_sweep is not None
        gt = ground_truth_path(self.last_sweep)
        truth = None
        if not gt.exists():
            if self.source.scene is None:
                raise FileNotFoundError(
                    f"{gt}: no ground truth beside the sweep (lambda_c needs the true bone)"
                )
            truth = (self.source.scene, self.source.probe, self.source.seed)
        out_dir = self.last_sweep.with_name(self.last_sweep.name.replace(".igs.mha", "") + "_eval")
        if out_dir.exists():
            raise FileExistsError(f"{out_dir} exists (nothing is overwritten)")
        res = run_in_process(
            "evaluate", (str(self.last_sweep), str(out_dir), float(self.tilt[0]), truth), progress
        )
        if truth is not None:
            self.state.set_file("ground truth", str(gt.resolve()))
        self.state.set_value("lambda", res)
        self.state.set_file("evaluation", str(out_dir.resolve()))
