"""The main job on the simulator, step by step: calibrate the sensor and the load, align,
sweep, compound, evaluate, register, report.

Each step is a function of the :class:`DemoRun` (what the steps before it produced) and a
:class:`usacq.progress.Progress`; :func:`run_demo` runs them in order, each in its own
``try``, so a failed step is recorded with its one-line error, the steps that need it are
skipped, and the report is written with what failed.  The GUI runs the same steps
(:data:`STEPS`) with its own :class:`~usacq.progress.Progress`.

The truths the report compares against come from the simulated scene (the skin's normal,
the bone mesh, the per-frame bone masks), never from the methods evaluated.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from usacq.demo.run import DemoOptions, DemoRun, StepResult, new_run_dir
from usacq.progress import Progress

__all__ = [
    "STEPS",
    "DemoOptions",
    "DemoRun",
    "StepResult",
    "new_run_dir",
    "run_demo",
]




# ---------------------------------------------------------------------------- steps


def _study_setup(scene: str, probe: str) -> dict[str, Any] | None:
    """The set-up of the scene's tilt study (``usacq.datasets``), if it has one: the
    placement where the arm reaches the bone-facing skin point, the bone, the slope limit."""
    from usacq.datasets import DATASETS

    found = [
        d.parameters
        for d in DATASETS.values()
        if d.kind == "tilt_study"
        and d.parameters["region"] == scene
        and d.parameters.get("view", "auto") == "auto"
    ]
    found.sort(key=lambda p: p["probe"] != probe)
    return dict(found[0]) if found else None


def step_connect(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Open the simulated robot, F/T sensor and ultrasound machine (the ``sim`` backend).

    A scene with a tilt study is set up as that study is (``usacq.datasets``): placed where
    the arm reaches the skin point that faces the bone head-on, the probe's long axis along
    the limb (a longitudinal view of the bone); other scenes at their bundled placement.
    """
    import dataclasses

    from usacq.acquisition import Session
    from usacq.sim.scenes import check_scenes

    o = run.options
    check_scenes(o.scene)
    study = _study_setup(o.scene, o.probe)
    where = "at its bundled placement"
    if study is not None:
        from usacq.datasets import bone_contact_point, study_scene

        scene = study_scene(o.scene, study["placement"])
        mid = bone_contact_point(scene, study["bone"], max_slope_deg=study["max_slope_deg"])
        xy = scene.base2scene[:2, :2] @ mid.point_base[:2] + scene.base2scene[:2, 3]
        placed = dataclasses.replace(scene, contact_xy_scene=np.asarray(xy, dtype=float))
        session = Session.simulated(
            placed, o.probe, o.seed, output_dir=str(run.out_dir), heading=scene.probe_heading
        )
        run.state["bone"] = study["bone"]
        run.state["calibrate_apart"] = study["placement"] is not None
        where = (
            f"over the skin point facing the {study['bone']} head-on "
            f"({mid.incidence_deg:.1f} deg incidence, skin slope {mid.slope_deg:.0f} deg)"
        )
    else:
        session = Session.simulated(o.scene, o.probe, o.seed, output_dir=str(run.out_dir))
    run.state["session"] = session
    na = session.config.plugin_settings.setdefault("normal_align", {})
    na.update({"protocol": o.protocol, "tilt_deg": o.tilt_deg, "tilt_axis": "x"})
    if "normal_align" not in session.plugins.names:
        raise RuntimeError("the normal_align plugin is not installed")
    world = session.extras["world"]
    gap = float(world.robot.true_pose()[2, 3] - world.contact_point_base[2])
    progress(f"  {o.scene} scene {where}; the probe starts {gap * 1e3:.0f} mm above the skin")
    return {
        "scene": o.scene,
        "probe": o.probe,
        "seed": o.seed,
        "summary": f"simulated {o.scene} ({o.probe} probe, seed {o.seed}), {where}",
    }


def _plugin(session: Any) -> Any:
    return next(p for p in session.plugins.plugins if p.name == "normal_align")


def step_sensor(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """The F/T sensor's mounting and axis coupling from static poses in free air.

    What a lab does once per mounting (``usacq calibrate-sensor``, the ``[mounting]``
    table of ``lab.toml``): the probe hangs in free air and is held still at 45 and 90 deg
    from probe-down about both face axes, and the readings are fitted to gravity
    (normal_align, "Sensor calibration").  On the simulator it runs on the scene at its
    bundled placement, 0.1 m above the skin, where the arm has room for the turns (the
    sensor, its mounting error and its coupling are the seed's, as in the session); the
    session then reads the sensor through what was identified, so that the alignment's
    verdict counts what a calibrated sensor leaves instead of the nominal mounting's
    degree.  ``DemoOptions.sensor_calibration`` False skips it (an uncalibrated rig).
    """
    from usacq.sim.trials import SENSOR_CALIBRATION_LIFT
    from usacq.sim.world import SimWorld

    session = run.state["session"]
    o = run.options
    if not o.sensor_calibration:
        return {"summary": "not calibrated: the sensor is read through its nominal mounting "
                "(--nominal-mounting), as on an uncalibrated rig"}
    progress(f"  above the {o.scene} at its bundled placement, 0.1 m clear (room for the turns)")
    air = SimWorld.create(o.scene, o.probe, seed=o.seed)
    cal = _plugin(session).calibrate_sensor(
        air.robot, air.sensor, session.rig, lift=SENSOR_CALIBRATION_LIFT, on_progress=progress
    )
    session.apply_mounting(cal.sensor2tcp, cal.force_coupling)
    leak = [100.0 * abs(float(v)) for v in cal.leak]
    left = 100.0 * float(np.max(cal.leak_std))
    return {
        "leak_before_percent": leak,
        "leak_known_to_percent": left,
        "rotation_change_deg": float(cal.rotation_change_deg),
        "readings": int(cal.readings),
        "skipped_poses": list(cal.skipped),
        "residual_N": float(cal.residual_rms),
        "summary": f"the nominal mounting leaked {leak[0]:.2f} % / {leak[1]:.2f} % of the "
        f"axial force into x / y; the identified one turned {cal.rotation_change_deg:.2f} deg, "
        f"the leak known to +-{left:.2f} % ({cal.readings} readings)",
    }


def step_calibrate(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Free-air load calibration (normal_align, eq. 16/17): probe weight, offset, lag."""
    session = run.state["session"]
    o = run.options
    method = "lstsq" if o.protocol == "paper" else "improved"
    if run.state.get("calibrate_apart"):
        # As the tilt studies do: in free air above the scene at its bundled placement,
        # where the arm has room for the +-20 deg rotations (the placement over the bone
        # has none); the simulated probe and sensor (weight, preload) are those of the
        # same seed, and the protocol refreshes the offset in air before touching.
        from usacq.sim.world import SimWorld

        progress(f"  above the {o.scene} at its bundled placement (room for the rotations)")
        air = SimWorld.create(o.scene, o.probe, seed=o.seed, clearance=0.05)
        sensor: Any = air.sensor
        if session.rig.force_coupling is not None:  # read as the session reads its own
            from usacq.devices.force_coupling import CoupledForceSensor

            sensor = CoupledForceSensor(air.sensor, session.rig.force_coupling)
        cal = _plugin(session).calibrate_load(
            air.robot, sensor, session.rig, 0.0, method, progress
        )
    else:
        cal = _plugin(session).calibrate_load(
            session.robot, session.sensor, session.rig, 0.03, method, progress
        )
    run.state["calibration"] = cal
    w = float(np.linalg.norm(cal.load.weight_base))
    return {
        "probe_weight_N": w,
        "offset_sensor_N": [float(v) for v in cal.load.offset_sensor],
        "latency_ms": cal.latency * 1e3,
        "fit_residual_N": cal.fitness,
        "summary": f"probe weight {w:.3f} N, force lag {cal.latency * 1e3:.1f} ms, "
        f"fit residual {cal.fitness:.4f} N",
    }


def step_align(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Approach under force control, the two fan rotations, move onto the normal."""
    from usacq.geometry import angle_between

    session = run.state["session"]
    results = session.align(on_progress=progress)
    res = results["normal_align"]
    outcome = res["outcome"]
    est = outcome.estimate
    run.state["alignment"] = outcome
    if res.get("log_path"):
        run.files["alignment_log"] = Path(res["log_path"])
    world = session.extras["world"]
    truth = world.true_normal_base()  # at the final contact
    axis = world.robot.true_pose()[:3, 2]
    reached = math.degrees(float(angle_between(axis, -truth)))
    err = math.degrees(float(angle_between(est.normal_base, truth)))
    repeats = outcome.repeats
    why = "; why not ok: " + "; ".join(est.reasons) if est.reasons else ""
    return {
        "normal_base": [float(v) for v in est.normal_base],
        "true_error_deg": err,
        "verdict": est.verdict,
        "reasons": list(est.reasons),
        "repeated_rotations": repeats,
        "tilt_requested_deg": run.options.tilt_deg,
        "tilt_reached_deg": reached,
        "robot_time_s": outcome.duration,
        "summary": f"true error {err:.2f} deg; verdict {est.verdict} ("
        + (
            f"{repeats} rotation(s) swept again after a fit that was not trusted"
            if repeats
            else "no rotation swept again"
        )
        + f"); tilt reached {reached:.2f} deg (requested {run.options.tilt_deg:g})"
        + why,
    }


def step_sweep(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Sweep under force tracking from the aligned pose, recording every frame."""
    from usacq.acquisition import SweepConfig

    session = run.state["session"]
    o = run.options
    plan = SweepConfig(o.length, o.speed, o.force, direction=session.config.sweep.direction)
    result = session.sweep(plan, on_progress=progress, align=False)
    run.state["sweep"] = result
    run.files["sweep"] = Path(result.path)
    if result.ground_truth:
        run.files["ground_truth"] = Path(result.ground_truth)
    log = run.files.get("alignment_log")
    if log is not None:
        # beside the sweep under the name bone-eval looks for (the measured tilt)
        from bone_eval.tilt_study import alignment_log_path

        beside = alignment_log_path(result.path)
        shutil.copyfile(log, beside)
        run.files["sweep_alignment_log"] = beside
    forces = _contact_forces(run)
    run.state["forces"] = forces
    fz = forces["tcp"][:, 2]
    return {
        "frames": result.frames,
        "skipped_frames": result.skipped,
        "robot_time_s": result.duration,
        "length_mm": o.length * 1e3,
        "speed_mm_s": o.speed * 1e3,
        "force_setpoint_N": o.force,
        "contact_force_mean_N": float(np.mean(fz)),
        "contact_force_std_N": float(np.std(fz)),
        "summary": f"{result.frames} frames over {o.length * 1e3:.0f} mm; contact force "
        f"{np.mean(fz):.2f} +- {np.std(fz):.2f} N (setpoint {o.force:g} N)",
    }


def _contact_forces(run: DemoRun) -> dict[str, Any]:
    """Per recorded frame: the contact force in the TCP frame (the measured wrench minus
    the calibrated probe load), N."""
    from usacq.io.sequence import read_sequence

    seq = read_sequence(run.files["sweep"])
    cal = _plugin(run.state["session"]).calibration
    rig = run.state["session"].rig
    s2t = cal.sensor2tcp if cal.sensor2tcp is not None else rig.sensor2tcp
    t, poses, wrench = [], [], []
    for f in seq:
        w = f.fields.get("SensorWrench")
        if w is None:
            continue
        t.append(f.timestamp)
        poses.append(f.transforms["ProbeToReference"])
        wrench.append(np.asarray(w, dtype=np.float64)[:3])
    if not t:
        raise ValueError(f"{run.files['sweep']}: no SensorWrench field recorded")
    p = np.stack(poses)
    reaction_sensor = np.stack(wrench) - cal.load.predict_sensor(p, s2t)
    # the force the probe applies to the tissue (minus the reaction), in the TCP frame
    tcp = -reaction_sensor @ np.asarray(s2t)[:3, :3].T
    return {"t": np.asarray(t) - t[0], "tcp": tcp, "setpoint": run.options.force}


def step_compound(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Compound the sweep into a volume (PNN, mean, holes filled), written as ``.nrrd``."""
    from usacq.compound import alpha_path, compound, write_volume

    path = run.files["sweep"]
    frames = run.state["sweep"].frames
    with progress.bar(frames, "compound") as bar:
        vol = compound(
            path, spacing=run.options.spacing, method="pnn", fill=True, progress=bar.update
        )
    out = run.out_dir / "volume.nrrd"
    write_volume(out, vol.values, vol.grid)
    write_volume(alpha_path(out), vol.alpha, vol.grid)
    run.files["volume"] = out
    run.files["volume_alpha"] = alpha_path(out)
    run.state["volume"] = vol
    r = vol.report
    shape = " x ".join(str(n) for n in vol.grid.shape)
    progress(f"  {r.summary()}")
    return {
        "frames_used": r.used,
        "frames": r.frames,
        "voxels": list(vol.grid.shape),
        "voxel_mm": run.options.spacing * 1e3,
        "voxels_measured": r.covered,
        "voxels_filled": r.filled,
        "frames_per_s": r.used / r.seconds if r.seconds > 0 else None,
        "summary": f"{shape} voxels of {run.options.spacing * 1e3:g} mm from {r.used}/"
        f"{r.frames} frames; {r.covered} voxels measured, {r.filled} filled",
    }


class _SharedDetector:
    """A bone detector that counts the frames it does (for a progress bar) and keeps its
    answers, so that the evaluation and the registration detect each frame once."""

    def __init__(self, detector: Any) -> None:
        self._detector = detector
        self.name = str(detector.name)
        self.tick: Callable[[int], None] = lambda _n: None
        self._rows: dict[tuple[bytes, tuple[float, ...]], Any] = {}

    def detect(self, image: Any, spacing: Any) -> Any:
        import hashlib

        img = np.ascontiguousarray(image)
        key = (hashlib.sha1(img.tobytes()).digest(), (*img.shape, *map(float, spacing)))
        if key not in self._rows:
            self._rows[key] = np.array(self._detector.detect(img, spacing), dtype=np.float64)
        self.tick(1)
        return self._rows[key].copy()


def _detector(run: DemoRun) -> _SharedDetector:
    if "detector" not in run.state:
        from bone_eval import get_detector

        run.state["detector"] = _SharedDetector(get_detector("classical"))
    det: _SharedDetector = run.state["detector"]
    return det


def step_evaluate(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """lambda_c of every frame (bone_eval, classical detector) against the true bone."""
    from bone_eval import tilt_study

    frames = run.state["sweep"].frames
    det = _detector(run)
    with progress.bar(frames, "detect bone") as bar:
        det.tick = bar.update
        result = tilt_study(
            [run.files["sweep"]],
            det,
            tilts=[run.options.tilt_deg],
            out_dir=run.out_dir / "evaluation",
            progress=False,
            confidence=False,  # lambda_c against the true bone; a second pass not reported
        )
    run.state["evaluation"] = result
    for role, p in result.outputs.items():
        run.files[f"evaluation_{role}"] = Path(p)
    s = result.sweeps[0]
    lam = np.array([f.lambda_c for f in result.frames], dtype=np.float64)
    good = lam[np.isfinite(lam)]
    reached = s.measured_tilt_deg
    return {
        "frames_evaluated": s.evaluated,
        "frames_with_bone": s.with_bone,
        "frames_without_bone": s.no_bone,
        "mean_lambda_c": s.mean_lambda_c,
        "median_lambda_c": float(np.median(good)) if good.size else None,
        "precision": s.precision,
        "recall": s.recall,
        "mean_distance_mm": s.mean_distance_mm,
        "measured_tilt_deg": reached,
        "summary": f"mean lambda_c {s.mean_lambda_c:.2f} over {s.with_bone} frames with bone "
        f"(classical detector; precision {s.precision:.2f}, recall {s.recall:.2f}); probe "
        f"{reached:.2f} deg from the true normal during the sweep",
    }


def step_register(run: DemoRun, progress: Progress) -> dict[str, Any]:
    """Register the bone points of the sweep to a displaced copy of the true bone mesh."""
    from usacq.registration import (
        MeshModel,
        bone_points_from_sweep,
        landmarks_near,
        random_rigid,
        register,
        surface_distance,
        target_registration_error,
        write_points,
        write_transform,
    )

    path = run.files["sweep"]
    frames = run.state["sweep"].frames
    det = _detector(run)
    det.tick = lambda _n: None
    with progress.bar(frames, "bone points") as bar:
        bp = bone_points_from_sweep(path, det, progress=bar.update)
    pts = bp.points
    if pts.shape[0] < 12:
        raise ValueError(f"only {pts.shape[0]} bone points detected in {path}")
    world = run.state["session"].extras["world"]
    meshes = world.scene.bone_meshes()
    if not meshes:
        raise ValueError(f"the {run.options.scene} scene has no bone to register")
    name = run.state.get("bone")
    if name not in meshes:  # the bone the sweep looked at: the nearest to the points
        sample = pts[:: max(1, pts.shape[0] // 500)]
        near = {n: surface_distance(sample, m)["median"] for n, m in meshes.items()}
        name = min(near, key=lambda n: near[n])
    bone = meshes[name]
    centre = np.median(pts, axis=0)
    # The "CT model": the true bone displaced by a seeded rigid motion (5 deg, 3 mm),
    # started from the identity, so the start is off by the motion and the truth is
    # never shown to the registration.
    truth = random_rigid(np.random.default_rng(run.options.seed), 5.0, 3e-3, centre)
    model = bone.copy()
    model.apply_transform(np.linalg.inv(truth))
    inv = np.linalg.inv(truth)
    landmarks = landmarks_near(bone, centre, 0.02, count=16, seed=0)
    lm_model = landmarks @ inv[:3, :3].T + inv[:3, 3]
    progress(f"  {pts.shape[0]} points on the {name}; ICP from several starts")
    reg = register(
        pts, MeshModel(model, seed=run.options.seed), beams=bp.beams, seed=run.options.seed
    )
    tre = target_registration_error(reg.model2reference, truth, lm_model)
    tre0 = target_registration_error(np.eye(4), truth, lm_model)
    sd = surface_distance(pts, bone)
    out = run.out_dir / f"{name}_to_reference.h5"
    write_transform(out, reg.model2reference)
    run.files["registration"] = out
    pts_path = run.out_dir / "bone_points.fcsv"
    write_points(pts_path, pts)
    run.files["bone_points"] = pts_path
    run.state["registration"] = {"points": pts, "bone": name}
    return {
        "bone": name,
        "points": int(pts.shape[0]),
        "points_to_true_surface_rms_mm": sd["rms"] * 1e3,
        "tre_start_mm": float(tre0.mean() * 1e3),
        "tre_mm": float(tre.mean() * 1e3),
        "fitness_mm": reg.fitness * 1e3,
        "inlier_ratio": reg.inlier_ratio,
        "constrained_motions": reg.observable_dof(),
        "incidence_bias_mm": reg.incidence_bias * 1e3,
        "summary": f"{name}: mean TRE {tre.mean() * 1e3:.2f} mm at 16 landmarks (start "
        f"{tre0.mean() * 1e3:.2f} mm); points {sd['rms'] * 1e3:.2f} mm RMS from the true bone; "
        f"{reg.observable_dof()}/6 motions constrained by the sweep",
    }


StepFn = Callable[[DemoRun, Progress], dict[str, Any]]

#: (name, title, function, names of the steps it needs), in order.
STEPS: tuple[tuple[str, str, StepFn, tuple[str, ...]], ...] = (
    ("connect", "open the simulated devices", step_connect, ()),
    ("sensor", "calibrate the F/T sensor's mounting (static poses)", step_sensor, ("connect",)),
    ("calibrate", "calibrate the probe load in free air", step_calibrate, ("sensor",)),
    ("align", "align the probe with the surface normal", step_align, ("calibrate",)),
    ("sweep", "sweep and record", step_sweep, ("align",)),
    ("compound", "compound the sweep into a volume", step_compound, ("sweep",)),
    ("evaluate", "evaluate bone visibility (lambda_c)", step_evaluate, ("sweep",)),
    ("register", "register the bone", step_register, ("sweep",)),
)


def run_demo(
    options: DemoOptions,
    out_dir: str | Path,
    progress: Progress | None = None,
    only: Callable[[str], bool] | None = None,
    observer: Callable[[str, DemoRun], None] | None = None,
) -> DemoRun:
    """Run every step into ``out_dir`` (created; use :func:`new_run_dir` for a fresh one)
    and write the report (``report.html``, ``summary.json``), also when a step fails.

    Parameters
    ----------
    options : DemoOptions
    out_dir : path
    progress : Progress, optional
        Default: lines and bars on stderr.
    only : callable, optional
        ``only(name)`` False skips a step (marked ``skipped``).
    observer : callable, optional
        ``observer(name, run)`` after each step that succeeded, with ``"close"`` before the
        session closes and ``"report"`` once the report is written (the GUI shows the
        results as they come); what it raises is reported, never a step's failure.
    """
    from usacq.demo.report import write_report

    prog = progress if progress is not None else Progress()
    run = DemoRun(options, Path(out_dir))
    run.out_dir.mkdir(parents=True, exist_ok=True)
    run.steps = [StepResult(name, title) for name, title, _, _ in STEPS]
    n = len(STEPS)
    try:
        for k, (name, title, fn, needs) in enumerate(STEPS, 1):
            res = run.step(name)
            missing = [d for d in needs if run.step(d).status != "ok"]
            if only is not None and not only(name):
                res.status, res.summary = "skipped", "not selected"
                continue
            if missing:
                res.status = "skipped"
                res.summary = f"needs {', '.join(missing)}, which did not succeed"
                prog(f"step {k}/{n} {title}: skipped ({res.summary})")
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            prog(f"step {k}/{n} {title}")
            try:
                numbers = fn(run, prog)
            except Exception as exc:  # noqa: BLE001 - a failed step is reported, the rest go on
                res.seconds = time.perf_counter() - t0
                res.cpu_seconds = time.process_time() - c0
                res.status = "failed"
                res.error = f"{type(exc).__name__}: {exc}".splitlines()[0]
                prog(f"step {k}/{n} {title}: FAILED after {res.seconds:.1f} s: {res.error}")
                continue
            res.seconds = time.perf_counter() - t0
            res.cpu_seconds = time.process_time() - c0
            res.summary = str(numbers.pop("summary", ""))
            res.numbers = numbers
            res.status = "ok"
            prog(f"step {k}/{n} {title}: done in {res.seconds:.1f} s; {res.summary}")
            _notify(observer, name, run, prog)
    finally:
        _notify(observer, "close", run, prog)
        run.close()
    t0 = time.perf_counter()
    report = write_report(run)
    run.files["report"] = report
    summary = run.out_dir / "summary.json"
    summary.write_text(json.dumps(summary_dict(run), indent=2, default=_json_default) + "\n")
    run.files["summary"] = summary
    prog(f"report written in {time.perf_counter() - t0:.1f} s: {report}")
    _notify(observer, "report", run, prog)
    return run


def _notify(
    observer: Callable[[str, DemoRun], None] | None, name: str, run: DemoRun, prog: Progress
) -> None:
    if observer is None:
        return
    try:
        observer(name, run)
    except Exception as exc:  # noqa: BLE001 - a display fault never fails the job
        prog(f"  (showing {name} failed: {type(exc).__name__}: {exc})")


def _json_default(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


def summary_dict(run: DemoRun) -> dict[str, Any]:
    """The run as JSON-friendly data (``summary.json``)."""
    from dataclasses import asdict

    return {
        "ok": run.ok,
        "options": asdict(run.options),
        "out_dir": str(run.out_dir),
        "command": run.options.command(run.out_dir.parent),
        "steps": [asdict(s) for s in run.steps],
        "files": {k: str(v) for k, v in run.files.items()},
    }
