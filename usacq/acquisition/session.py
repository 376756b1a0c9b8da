"""Sessions: devices, clocks, plugins, and aligned sweeps recorded to disk.

Python API for scripts::

    from usacq.acquisition import Session

    # or Session.from_config("lab.toml")
    with Session.simulated(scene="forearm", seed=1) as s:
        result = s.sweep()  # aligns (normal_align), sweeps, records
        print(result.path, result.frames)

A sweep: the plugins' ``before_sweep`` hooks run (normal_align aligns the probe and
applies the requested tilt), then the probe moves along a straight line under 1-DOF
force control along ``z_tcp`` (5-DOF position control; by default force tracking, so
the force holds where the surface falls away, or the spring of eq. 15 of Jiang et al.;
optionally with normal tracking, see ``SweepConfig``) while
every B-mode frame is written to a PLUS sequence file (``.igs.mha``) with the probe
pose interpolated (Slerp) to the frame time, the interpolated wrench as a custom
field, the plugins' fields (hook ``recording_fields``: normal_align's requested tilt,
estimated normal and verdict) and the image-to-probe calibration; ``on_frame`` hooks
see each frame and ``after_sweep`` hooks run at the end, also after a failure.

Clocks: poses are on the robot clock; image time + ``temporal_calibration`` and
sensor time + ``clock_offset`` map the other streams onto it.

Streaming: with network devices the motion runs in a worker thread and frames are
written while the probe moves; with the in-process simulator nothing happens in
wall time during a motion (it advances simulated time), so the frames are rendered
and written one by one right after it.  Either way each frame is on disk as soon as
it is written (``SequenceWriter``), so a crash loses at most the frame in flight.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from usacq.acquisition.config import ConfigError, SessionConfig, SweepConfig, load_config
from usacq.acquisition.safety import GuardedRobot, SafetyMonitor, SafetyStop
from usacq.backends import ROLES, BackendError, load_backend
from usacq.devices.base import (
    DeviceError,
    DeviceSet,
    ForceSensor,
    ImageFrame,
    ImageSource,
    PoseBatch,
    Robot,
    WrenchBatch,
)
from usacq.devices.force_coupling import CoupledForceSensor
from usacq.geometry import PoseTrajectory, invert_transform
from usacq.io.ground_truth import GroundTruthFrames, ground_truth_path, write_ground_truth
from usacq.io.partial import partial_recording_dir
from usacq.io.sequence import SequenceWriter
from usacq.io.tracked_frame import SequenceHeader, TrackedFrame
from usacq.plugins import PluginError, PluginHost, SweepContext
from usacq.rig import ProbeGeometry, Rig, check_force_coupling

__all__ = ["Session", "SweepResult"]


@dataclass(frozen=True)
class SweepResult:
    """What a sweep produced.

    Attributes
    ----------
    path : Path
        The ``.igs.mha`` sequence.
    frames : int
    skipped : int
        Frames outside the pose stream's time span (not recorded, counted).
    ground_truth : Path or None
        ``.gt.npz`` with the simulator's per-frame ground truth (bone masks, surface).
    duration : float, s
        Robot-clock duration of the sweep motion.
    plugin_results : dict
        What the hooks reported (normal_align: the alignment outcome and log path).
    """

    path: Path
    frames: int
    skipped: int
    ground_truth: Path | None
    duration: float
    plugin_results: dict[str, Any] = field(default_factory=dict)


class Session:
    """Devices plus what is needed to record with them.

    Use :meth:`simulated` or :meth:`from_config`; a context manager closes devices.

    Parameters
    ----------
    robot, sensor, images
        Device objects (see ``usacq.devices``).
    rig : usacq.rig.Rig
        Probe, sensor mounting, TCP, image calibration and clocks.
    config : SessionConfig
    plugins : PluginHost, optional
        Default: discover the ``usacq.plugins`` entry points enabled in the config.
    extras : dict
        Passed to hooks (e.g. the simulator's ground truth).
    closers : list of callables
        Called on :meth:`close`.
    in_process : bool
        Devices advance simulated time in the caller's thread (see module docstring).
    """

    def __init__(
        self,
        robot: Robot,
        sensor: ForceSensor,
        images: ImageSource,
        rig: Rig,
        config: SessionConfig,
        plugins: PluginHost | None = None,
        extras: dict[str, Any] | None = None,
        closers: list[Callable[[], None]] | None = None,
        in_process: bool = False,
    ) -> None:
        self.rig = rig
        self.config = config
        # The host's safety monitor (docs/safety.md) watches the raw devices; motions go
        # through the guard, so that a stop ends them and refuses the next.
        self.safety = SafetyMonitor(
            config.safety,
            robot,
            sensor,
            images,
            sensor_clock_offset=rig.sensor_clock_offset,
            in_process=in_process,
        )
        self.robot: Any = GuardedRobot(robot, self.safety)
        # The rig's identified axis coupling (usacq calibrate-sensor): everything that
        # reads forces, the alignment and the recordings, reads them corrected.
        self.sensor: Any = (
            CoupledForceSensor(sensor, rig.force_coupling)
            if rig.force_coupling is not None
            else sensor
        )
        self.images = images
        if hasattr(images, "buffering"):
            images.buffering = False  # frames nobody records are not kept (see _record)
        self.plugins = (
            plugins if plugins is not None else PluginHost(enabled=config.plugins_enabled)
        )
        # at load, before any motion: a typo in a plugin setting is named here
        self.plugins.validate_settings(config.plugin_settings, config.source)
        self.extras = dict(extras or {})
        self._closers = list(closers or [])
        self.in_process = in_process
        self._sweeps = 0
        self._closed = False
        self.live: Any = None
        if config.live_port:
            from usacq.acquisition.live import SlicerLink

            self.live = SlicerLink(config.live_port).start()
            self._closers.append(self.live.close)
        self.safety.start()
        self._closers.append(self.safety.close)  # closed first (closers run in reverse)

    @property
    def probe(self) -> ProbeGeometry:
        """The rig's probe."""
        return self.rig.probe

    # ------------------------------------------------------------------ construction
    @classmethod
    def simulated(
        cls,
        scene: str = "forearm",
        probe: str = "linear",
        seed: int = 0,
        config: SessionConfig | None = None,
        plugins: PluginHost | None = None,
        output_dir: str | None = None,
        **sim_kw: Any,
    ) -> Session:
        """A session on the in-process simulator (robot, F/T sensor, ultrasound machine),
        the ``sim`` backend; ``sim_kw`` go to ``SimWorld.create``."""
        cfg = config or SessionConfig()
        if output_dir is not None:
            cfg = _replace(cfg, output_dir=output_dir)
        devices = load_backend("sim").open_all(
            cfg, scene, probe, seed, scene_sweep_direction=config is None, **sim_kw
        )
        return cls._from_devices(devices, cfg, plugins)

    @classmethod
    def _from_devices(
        cls, devices: DeviceSet, cfg: SessionConfig, plugins: PluginHost | None
    ) -> Session:
        cfg = _replace(cfg, **devices.config_changes) if devices.config_changes else cfg
        return cls(
            devices.robot,
            devices.force_sensor,
            devices.image_source,
            devices.rig,
            cfg,
            plugins,
            devices.extras,
            devices.closers,
            in_process=devices.in_process,
        )

    @classmethod
    def from_config(cls, path: str | Path, plugins: PluginHost | None = None) -> Session:
        """A session from a TOML file (``usacq.acquisition.config``): each device from
        the backend its section names (``usacq.backends``)."""
        cfg = load_config(path)
        if not {"robot", "force_sensor", "image_source", "sim"} & set(cfg.sections):
            raise ConfigError(
                f"{cfg.source}: no [robot], [force_sensor], [image_source] or [sim] section: "
                "name the devices (docs/acquisition.md), or the simulator with [sim] scene = ..."
            )
        names = {role: getattr(cfg, role).backend for role in ROLES}
        try:
            backends = {role: load_backend(name, role) for role, name in names.items()}
            if len(set(names.values())) == 1 and hasattr(backends["robot"], "open_all"):
                return cls._from_devices(backends["robot"].open_all(cfg), cfg, plugins)
            owners = [r for r, b in backends.items() if not hasattr(b, "open")]
            if owners:
                raise BackendError(
                    f"backend {names[owners[0]]!r} drives robot, force_sensor and image_source "
                    "together; use 'usacq sim serve' and network backends to mix"
                )
            devices = {role: backends[role].open(cfg, role) for role in ROLES}
        except BackendError as exc:
            text = str(exc)
            msg = text if text.startswith(cfg.source) else f"{cfg.source}: {text}"
            raise ConfigError(msg) from None
        return cls._networked(cfg, devices, plugins)

    @classmethod
    def _networked(
        cls, cfg: SessionConfig, devices: dict[str, Any], plugins: PluginHost | None
    ) -> Session:
        robot, sensor, images = (devices[r] for r in ROLES)
        rig = cfg.rig()  # the configured mounting, never the simulator's constants
        closers: list[Callable[[], None]] = []
        try:
            for dev in (robot, sensor, images):
                dev.start()
                closers.append(dev.close)
        except BaseException:
            for fn in reversed(closers):
                fn()
            raise
        if cfg.force_sensor.clock_offset == 0.0:
            # Net F/T samples carry the host's monotonic receive time; the poses carry
            # the robot clock.  Map one onto the other from the latest pose (its lag,
            # under a pose period plus the network, is absorbed by the latency that the
            # improved calibration estimates in free air).
            offsets = []
            for _ in range(5):
                robot.wait(0.02)
                offsets.append(robot.now() - time.monotonic())
            force = replace(cfg.force_sensor, clock_offset=float(np.median(offsets)))
            cfg = replace(cfg, force_sensor=force)
            rig = replace(rig, sensor_clock_offset=cfg.force_sensor.clock_offset)
        return cls(
            robot,
            sensor,
            images,
            rig,
            cfg,
            plugins,
            {"source": "network"},
            closers,
            in_process=False,
        )

    def apply_mounting(self, sensor2tcp: Any, force_coupling: Any) -> None:
        """Read the sensor through an identified mounting from now on.

        What ``usacq calibrate-sensor`` identifies (``[mounting]`` of ``lab.toml``), for
        a session that calibrated its sensor after it opened (the demo on the
        simulator): the rig gets ``sensor2tcp`` and ``force_coupling``, and every later
        reading (load calibration, alignment, recordings) is corrected by the coupling.

        Parameters
        ----------
        sensor2tcp : (4, 4) float
            The identified mounting (its translation as measured).
        force_coupling : (3, 3) float
            ``P`` (:func:`usacq.rig.check_force_coupling`).

        Raises
        ------
        usacq.rig.RigError
            If either is not what it must be (nothing is changed then).
        """
        coupling = check_force_coupling(force_coupling)
        rig = replace(self.rig, sensor2tcp=sensor2tcp, force_coupling=coupling)
        raw = self.sensor.sensor if isinstance(self.sensor, CoupledForceSensor) else self.sensor
        self.rig = rig
        self.sensor = CoupledForceSensor(raw, coupling)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        errors = []
        for fn in reversed(self._closers):
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - close everything, report after
                errors.append(str(exc))
        if errors:
            raise DeviceError("closing devices: " + "; ".join(errors))

    # ------------------------------------------------------------------ safety
    def emergency_stop(self, reason: str = "emergency stop", source: str = "api") -> None:
        """Stop the robot now, from any thread (a GUI's STOP, a signal handler, a script).

        Never blocks: the safety monitor commands the stop within one control period
        (``Robot.stop``: the pose held, force mode off); the running sweep or alignment
        then ends with :class:`~usacq.acquisition.safety.SafetyStop`, its recording
        closed with every frame before the stop, the plugins told
        (``on_safety_stop``).  Motions are refused until :meth:`reset_safety`.
        ``self.safety.wait_stopped(timeout)`` waits for the stop to be commanded.
        """
        self.safety.trip(reason, source)

    def reset_safety(self) -> None:
        """Accept motions again after a safety stop (the operator checked the scene)."""
        self.safety.reset()

    def _check_plan(self, plan: SweepConfig) -> None:
        """A sweep the safety limits would stop is refused before any motion."""
        lim = self.config.safety
        where = f"{self.config.source}: safety"
        if plan.speed > lim.max_speed:
            raise ConfigError(
                f"sweep speed {plan.speed * 1e3:g} mm/s is above {where}.max_speed_mm_s "
                f"{lim.max_speed * 1e3:g} (nothing was moved)"
            )
        if plan.force >= lim.max_force:
            raise ConfigError(
                f"force setpoint {plan.force:g} N is not below {where}.max_force_n "
                f"{lim.max_force:g} (nothing was moved)"
            )

    def _guarded(self, ctx: SweepContext, phase: str, run: Callable[[], Any]) -> Any:
        """Run ``run`` in a safety phase; on a stop tell the plugins; on any failure
        after motion began leave the robot commanded to hold."""
        self.safety.begin(phase)
        try:
            return run()
        except (SafetyStop, PluginError) as exc:
            stop = exc if isinstance(exc, SafetyStop) else exc.__cause__
            if not isinstance(stop, SafetyStop):  # a plugin failed otherwise: hold
                self._hold()
                raise
            self.plugins.call("on_safety_stop", ctx, stop)
            raise stop from None
        except BaseException:
            self._hold()
            raise
        finally:
            self.safety.begin("idle")

    def _hold(self) -> None:
        """Whatever failed, the robot is not left moving."""
        try:
            self.robot.stop()
        except Exception:  # noqa: BLE001 - the original error is what matters
            pass

    # ------------------------------------------------------------------ sweeps
    def align(
        self, force: float | None = None, on_progress: Callable[[str], None] | None = None
    ) -> dict[str, Any]:
        """Run the plugins' ``before_sweep`` hooks without sweeping (normal_align aligns
        the probe and applies the requested tilt) and return what they reported.

        ``force`` (N) defaults to the configured sweep's, the one setpoint.  The hooks
        get ``extras["alignment_log"]``: the first ``alignment_NNN.h5`` in the output
        folder not there yet, so that no earlier log is overwritten.
        """
        if self._closed:
            raise DeviceError("session is closed")
        if force is None:
            force = self.config.sweep.force
        say = on_progress or (lambda _m: None)
        out_dir = Path(self.config.output_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.plugins.validate_settings(self.config.plugin_settings, self.config.source)
        self.safety.check()
        self.safety.preflight()  # every device delivering fresh data, before any motion
        ctx = SweepContext(
            robot=self.robot,
            sensor=self.sensor,
            settings=self.config.plugin_settings,
            output_dir=str(out_dir),
            extras={
                "rig": self.rig,
                "force_setpoint": force,
                "progress": say,
                "alignment_log": str(_free_alignment_log(out_dir)),
                **self.extras,
            },
        )
        try:
            self._guarded(ctx, "alignment", lambda: self.plugins.call("before_sweep", ctx))
        finally:
            self.plugins.call("after_sweep", ctx)
        return dict(ctx.results)

    def sweep(
        self,
        sweep: SweepConfig | None = None,
        output: str | Path | None = None,
        on_progress: Callable[[str], None] | None = None,
        *,
        overwrite: bool = False,
        align: bool = True,
    ) -> SweepResult:
        """Align (plugins), sweep under force control, record; see the module docstring.

        ``align=False`` skips the plugins' ``before_sweep`` hooks: the probe sweeps from
        where it is, e.g. right after :meth:`align` (``on_frame`` and ``after_sweep``
        still run).

        Without ``output`` the sweep is ``sweep_NNN.igs.mha`` in the output folder, the
        first number whose file (and partial recording, and when aligning its alignment
        log ``alignment_NNN.h5``) is not there yet: nothing recorded is overwritten.  The
        hooks get the alignment log's path in ``extras["alignment_log"]`` (with an
        ``output``: the first ``alignment_NNN.h5`` not there yet).  An ``output`` that
        exists is refused unless ``overwrite``; a partial recording left at it (a crash)
        is always refused, before any motion, so that it can be recovered
        (``usacq.io.recover_sequence``).
        """
        if self._closed:
            raise DeviceError("session is closed")
        plan = sweep or self.config.sweep
        say = on_progress or (lambda _m: None)
        out_dir = Path(self.config.output_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if output:
            path = Path(output)
            if path.exists() and not overwrite:
                raise FileExistsError(
                    f"{path} exists: pass overwrite=True to replace it (nothing was moved)"
                )
            log = _free_alignment_log(out_dir)
        else:
            while True:
                self._sweeps += 1
                path = out_dir / f"sweep_{self._sweeps:03d}.igs.mha"
                log = _alignment_log(out_dir, self._sweeps)
                taken = path.exists() or partial_recording_dir(path).exists()
                if not taken and not (align and log.exists()):
                    break
        leftover = partial_recording_dir(path)
        if leftover.exists():
            raise FileExistsError(
                f"{leftover}: a partial recording of an interrupted sweep is there; recover "
                "it (usacq.io.recover_sequence) or remove it (nothing was moved)"
            )
        ctx = SweepContext(
            robot=self.robot,
            sensor=self.sensor,
            settings=self.config.plugin_settings,
            output_dir=str(out_dir),
            extras={
                "rig": self.rig,
                "force_setpoint": plan.force,  # one setpoint for the alignment and the sweep
                "progress": say,
                "alignment_log": str(log),  # paired with the sweep by its number
                **self.extras,
            },
        )
        self.plugins.validate_settings(self.config.plugin_settings, self.config.source)
        self._check_plan(plan)
        self.safety.check()
        self.safety.preflight()  # every device delivering fresh data, before any motion
        try:
            if align:
                self._guarded(ctx, "alignment", lambda: self.plugins.call("before_sweep", ctx))
            return self._guarded(ctx, "idle", lambda: self._record(plan, path, ctx, say))
        finally:
            self.plugins.call("after_sweep", ctx)

    def _record(
        self, plan: SweepConfig, path: Path, ctx: SweepContext, say: Callable[[str], None]
    ) -> SweepResult:
        robot, sensor, images = self.robot, self.sensor, self.images
        extra_fields = _recording_fields(self.plugins, ctx)  # checked before the motion
        if plan.force_control == "tracking":
            robot.enter_force_tracking(plan.force, normal_tracking=plan.normal_tracking)
        else:
            robot.enter_force_mode(plan.force)
        displacement = np.zeros(3)
        displacement[0 if plan.direction == "x" else 1] = plan.length
        if plan.start == "centered":
            say(f"moving back {plan.length * 500:.0f} mm: the aligned point is mid-sweep")
            aligned = robot.current_pose()[:3, :3]
            robot.move_linear(-0.5 * displacement, plan.speed)
            # the sweep runs along the aligned frame's axis, whatever normal tracking did
            displacement = robot.current_pose()[:3, :3].T @ (aligned @ displacement)
        # Discard what came before the sweep.
        self.safety.begin("sweep")  # the image watchdog too, from here
        if hasattr(images, "buffering"):
            images.buffering = True
        robot.drain_poses()
        sensor.drain()
        if hasattr(images, "skip"):
            images.skip()
        else:
            images.drain()
        control = "force tracking" if plan.force_control == "tracking" else "eq. 15 spring"
        if plan.normal_tracking:
            control += " + normal tracking"
        say(
            f"sweep {plan.length * 1e3:.0f} mm along {plan.direction}_tcp at "
            f"{plan.speed * 1e3:.1f} mm/s, {plan.force:.1f} N ({control})"
        )
        lvc = self.config.live_volume
        if self.live is not None and lvc.enabled:
            from usacq.compound.live import LiveVolume

            # a fresh volume for every sweep, centred on its first frame
            self.live.attach_volume(LiveVolume(lvc.spacing, lvc.extent, every=lvc.every))
        t0 = robot.now()
        recorder = _Recorder(path, self.rig, plan, self.plugins, ctx, self.live, extra_fields)
        try:
            if self.in_process:
                try:
                    robot.move_linear(displacement, plan.speed)
                    robot.wait(0.2)
                finally:
                    # Also after a fault mid-sweep: the frames before it are kept.  A stop
                    # while they are rendered (Ctrl-C) ends the rendering, and the sweep.
                    before = self.safety.tripped
                    frames = _drain_images(
                        images, say, lambda: not before and self.safety.tripped
                    )
                    recorder.feed(robot.drain_poses(), sensor.drain(), frames, final=True)
                self.safety.check()
            else:
                self._record_while_moving(recorder, displacement, plan.speed)
        except BaseException as exc:
            failed = recorder.abort()
            if isinstance(exc, DeviceError | OSError):
                kept = (
                    f"{recorder.count} frame(s) before it kept in {path}"
                    if recorder.count
                    else "no frame recorded"
                )
                exc.add_note(failed or kept)
                exc.recorded = (path, recorder.count)  # type: ignore[union-attr]
            raise
        finally:
            if hasattr(images, "buffering"):
                images.buffering = False
        duration = robot.now() - t0
        result = recorder.close()
        say(f"recorded {result[0]} frames to {path}")
        return SweepResult(path, result[0], result[1], result[2], duration, dict(ctx.results))

    def _record_while_moving(
        self, recorder: _Recorder, displacement: NDArray[np.float64], speed: float
    ) -> None:
        failure: list[BaseException] = []

        def move() -> None:
            try:
                self.robot.move_linear(displacement, speed)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                failure.append(exc)

        worker = threading.Thread(target=move, name="usacq-sweep-motion", daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(0.05)
            recorder.feed(self.robot.drain_poses(), self.sensor.drain(), self.images.drain())
        recorder.feed(
            self.robot.drain_poses(), self.sensor.drain(), self.images.drain(), final=True
        )
        if failure:
            raise failure[0]


class _Recorder:
    """Pairs frames with poses and wrenches and writes them as they become complete."""

    def __init__(
        self,
        path: Path,
        rig: Rig,
        plan: SweepConfig,
        plugins: PluginHost,
        ctx: SweepContext,
        live: Any = None,
        extra_fields: dict[str, Any] | None = None,
    ) -> None:
        self.rig = rig
        self.extra_fields = dict(extra_fields or {})
        self.live = live
        self.path = path
        self.plan = plan
        self.plugins = plugins
        self.ctx = ctx
        self.writer: SequenceWriter | None = None
        self.poses: list[PoseBatch] = []
        self.wrenches: list[WrenchBatch] = []
        self.pending: list[ImageFrame] = []
        self.last_time: float | None = None  # robot time of the last frame written
        self.count = 0
        self.skipped = 0
        self.truth: dict[str, list[Any]] = {
            "bone_mask": [],
            "bone_rows": [],
            "g_left": [],
            "g_right": [],
            "full_bone_mask": [],
            "timestamp": [],
        }
        self.has_truth = False

    def feed(
        self, poses: PoseBatch, wrenches: WrenchBatch, frames: list[ImageFrame], final: bool = False
    ) -> None:
        if len(poses):
            self.poses.append(poses)
        if len(wrenches):
            self.wrenches.append(wrenches)
        self.pending.extend(frames)
        if not self.poses:
            return
        p = PoseBatch.concatenate(self.poses)
        self.poses = [p]
        if len(p) < 2:
            return
        traj = PoseTrajectory(p.times, p.tcp2base, name="robot poses")
        w = WrenchBatch.concatenate(self.wrenches) if self.wrenches else None
        self.wrenches = [w] if w is not None else []
        keep: list[ImageFrame] = []
        for frame in self.pending:
            t = frame.timestamp + self.rig.image_temporal_calibration
            if t > p.times[-1]:
                if final:
                    self.skipped += 1
                else:
                    keep.append(frame)  # its pose has not arrived yet
                continue
            if t < p.times[0]:
                self.skipped += 1
                continue
            self._write(frame, t, traj, w)
            self.last_time = t
        self.pending = keep
        self._trim(p, w)

    def _trim(self, p: PoseBatch, w: WrenchBatch | None) -> None:
        """Forget the poses and wrenches no frame can need any more (frames come in time
        order), so that a long sweep costs the same per frame at its end as at its start
        and its memory stays bounded."""
        cal = self.rig.image_temporal_calibration
        needed = [f.timestamp + cal for f in self.pending]
        needed.append(self.last_time if self.last_time is not None else p.times[-1] - 5.0)
        lo = min(needed) - 0.1  # a margin: two finite wrench samples around a frame
        i = max(0, int(np.searchsorted(p.times, lo)) - 1)
        if i > 0 and len(p) - i >= 2:
            self.poses = [PoseBatch(p.times[i:], p.tcp2base[i:])]
        if w is not None:
            j = max(0, int(np.searchsorted(w.times + self.rig.sensor_clock_offset, lo)) - 1)
            if j > 0:
                self.wrenches = [WrenchBatch(w.times[j:], w.wrench[j:])]

    def _write(
        self, frame: ImageFrame, t: float, traj: PoseTrajectory, w: WrenchBatch | None
    ) -> None:
        tcp2base = traj.interpolate([t])[0]
        fields: dict[str, Any] = {**self.extra_fields, "ForceSetpoint": [self.plan.force]}
        finite = None if w is None else np.all(np.isfinite(w.wrench), axis=1)
        if w is not None and finite is not None and int(finite.sum()) >= 2:
            # a non-finite sample (a sensor fault) is left out, never interpolated into a frame
            ts = w.times[finite] + self.rig.sensor_clock_offset
            ww = w.wrench[finite]
            fields["SensorWrench"] = [float(np.interp(t, ts, ww[:, k])) for k in range(6)]
        if frame.image2probe is not None:
            image2probe = frame.image2probe
        elif "image2reference" in frame.extras:
            # The source placed the image in Reference (= the robot base here): the
            # calibration at this frame is the probe pose undone.
            image2probe = invert_transform(tcp2base) @ np.asarray(frame.extras["image2reference"])
        elif self.rig.image2probe is not None:
            image2probe = self.rig.image2probe
        else:
            raise DeviceError(
                f"frame {frame.frame_number} from {frame.device!r} carries no image pose and "
                "the configuration has no [image_calibration]"
            )
        if self.writer is None:
            header = SequenceHeader(element_spacing=frame.spacing)
            self.writer = SequenceWriter(self.path, header, overwrite=True)
        # Spacing per frame: the file has one ElementSpacing (the first frame's); a frame
        # imaged at another pixel size (a depth or zoom change mid-sweep) keeps its true
        # geometry through its ImageToProbe, scaled as PLUS does, and says so in a field.
        sx0, sy0 = self.writer.header.element_spacing
        sx, sy = float(frame.spacing[0]), float(frame.spacing[1])
        fields["PixelSpacing"] = [sx, sy]
        if abs(sx - sx0) > 1e-12 or abs(sy - sy0) > 1e-12:
            image2probe = image2probe @ np.diag([sx / sx0, sy / sy0, 1.0, 1.0])
        tracked = TrackedFrame(
            image=frame.image,
            timestamp=t,
            frame_number=self.count,
            unfiltered_timestamp=frame.timestamp,
            transforms={"ProbeToReference": tcp2base, "ImageToProbe": image2probe},
            fields=fields,
        )
        self.writer.write(tracked)
        self.count += 1
        if "bone_mask" in frame.extras:
            self.has_truth = True
            for key in self.truth:
                self.truth[key].append(t if key == "timestamp" else frame.extras[key])
        if self.live is not None:
            # Live view only: never blocks, drops (and counts) when Slicer is slow or absent.
            self.live.send_frame(frame.image, frame.spacing, tcp2base @ image2probe, t)
            self.live.send_transform("ProbeToReference", tcp2base, t)
        self.plugins.call("on_frame", self.ctx, tracked)

    def abort(self) -> str | None:
        """Keep what was written: close the writer so the file is complete and readable.

        Returns what became of the frames when the file could not be assembled (the
        disk is full): they stay in the partial recording, for
        ``usacq.io.recover_sequence``.
        """
        if self.writer is None:
            return None
        try:
            self.writer.close()
        except OSError as exc:
            return (
                f"{self.path} not assembled ({exc.strerror or exc}): its {self.count} frame(s) "
                f"stay in {partial_recording_dir(self.path)}, recover them with "
                "usacq.io.recover_sequence"
            )
        try:
            self._write_truth()  # the kept frames keep their ground truth
        except OSError as exc:
            return (
                f"{self.count} frame(s) kept in {self.path}, their ground truth not written "
                f"({exc.strerror or exc})"
            )
        return None

    def close(self) -> tuple[int, int, Path | None]:
        if self.writer is None:
            raise DeviceError(
                "sweep recorded no frame: the image source delivered none inside the pose "
                "stream's time span (check temporal_calibration and the image source)"
            )
        self.writer.close()
        return self.count, self.skipped, self._write_truth()

    def _write_truth(self) -> Path | None:
        """The simulator's ground truth of the frames written (``.gt.npz`` beside them)."""
        if not self.has_truth:
            return None
        g = self.truth
        return write_ground_truth(
            ground_truth_path(self.path),
            GroundTruthFrames(
                np.stack(g["bone_mask"]),
                np.stack(g["full_bone_mask"]),
                np.stack(g["bone_rows"]),
                np.array([-1 if v is None else v for v in g["g_left"]]),
                np.array([-1 if v is None else v for v in g["g_right"]]),
                np.array(g["timestamp"]),
            ),
        )


#: The per-frame fields the recorder writes itself (a plugin may not give them).
_SESSION_FIELDS = ("ForceSetpoint", "SensorWrench", "PixelSpacing")


def _recording_fields(plugins: PluginHost, ctx: SweepContext) -> dict[str, Any]:
    """The plugins' fields for every frame (hook ``recording_fields``), checked as a
    frame would check them, so that a bad one is named before anything moves."""
    fields = plugins.recording_fields(ctx)
    taken = sorted(set(fields) & set(_SESSION_FIELDS))
    if taken:
        raise PluginError(f"recording fields {taken} are written by the session itself")
    try:
        TrackedFrame(np.zeros((1, 1), np.uint8), 0.0, 0, fields=fields)
    except ValueError as exc:
        raise PluginError(f"recording fields from the plugins: {exc}") from None
    return fields


def _drain_images(
    images: ImageSource, say: Callable[[str], None], stopped: Callable[[], bool]
) -> list[ImageFrame]:
    """The frames since the last drain; a source that renders them lazily (the simulator's:
    ``due()`` then ``render(request)``) is rendered one by one, shown on a progress bar
    when ``say`` can draw one (:class:`usacq.progress.Progress`), until ``stopped()``
    (an e-stop: the frames rendered before it are returned)."""
    due, render = getattr(images, "due", None), getattr(images, "render", None)
    if due is None or render is None:
        return images.drain()
    requests = due()
    make_bar = getattr(say, "bar", None)
    if make_bar is None:
        say(f"rendering {len(requests)} frames")
    out = []
    shown = make_bar(len(requests), "render", "frame") if make_bar else None
    with shown if shown is not None else contextlib.nullcontext() as bar:
        for r in requests:
            if stopped():
                break
            out.append(render(r))
            if bar is not None:
                bar.update()
    return out


def _alignment_log(out_dir: Path, number: int) -> Path:
    """The alignment log paired with ``sweep_NNN.igs.mha`` by its number."""
    return out_dir / f"alignment_{number:03d}.h5"


def _free_alignment_log(out_dir: Path) -> Path:
    """The first ``alignment_NNN.h5`` in ``out_dir`` not there yet."""
    number = 1
    while _alignment_log(out_dir, number).exists():
        number += 1
    return _alignment_log(out_dir, number)


def _replace(cfg: SessionConfig, **changes: Any) -> SessionConfig:
    from dataclasses import replace

    return replace(cfg, **changes)
