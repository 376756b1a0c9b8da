"""The ``usacq`` command line: a face over the library, holding no logic of its own."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main"]

EXIT_USAGE = 2


def _out_file_problem(flag: str, path: str | os.PathLike[str], overwrite: bool) -> str | None:
    """Why a file cannot be written at ``path`` once the work is done (checked before it:
    before any motion), or None."""
    p = Path(path)
    if p.is_dir():
        return f"{flag} {path}: is a folder, expected a file name"
    folder = p.parent
    if not folder.is_dir():
        return f"{flag} {path}: the folder {folder} does not exist"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{flag} {path}: the folder {folder} is not writable"
    if p.exists() and not overwrite:
        return f"{flag} {path}: exists (--overwrite replaces it)"
    return None


def _out_dir_problem(flag: str, path: str | os.PathLike[str]) -> str | None:
    """Why the folder ``path`` cannot take the outputs (it is made where missing), or None."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{flag} {path}: exists and is not a folder"
    there = p
    while not there.exists() and there != there.parent:
        there = there.parent
    if not there.is_dir():
        return f"{flag} {path}: {there} is not a folder"
    if not os.access(there, os.W_OK | os.X_OK):
        return f"{flag} {path}: {there} is not writable"
    return None


def _sim_start_problem(args: argparse.Namespace) -> str | None:
    """``--seed``, ``--tilt-in`` and ``--tilt-out`` of a simulated alignment in the command
    line's words, before the world is built (the simulator checks the same:
    ``SimWorld.create``, ``rng_streams``), or None."""
    if args.seed < 0:
        return f"--seed: expected an integer >= 0, got {args.seed}"
    for flag, v in (("--tilt-in", args.tilt_in), ("--tilt-out", args.tilt_out)):
        if not (math.isfinite(v) and abs(v) < 60):
            return f"{flag}: expected a finite angle within +-60 deg, got {v:g}"
    return None


def _plot_path(flag: str, path: str) -> tuple[Path, str | None]:
    """The file a plot at ``path`` goes to (``.png`` added to a name without a suffix, as
    matplotlib does) and why it cannot be written there, or None."""
    from matplotlib.backend_bases import FigureCanvasBase

    p = Path(path)
    if p.is_dir():
        return p, f"{flag} {path}: is a folder, expected a file name (e.g. fit.png)"
    if not p.suffix:
        p = p.with_name(p.name + ".png")
    formats = FigureCanvasBase.get_supported_filetypes()
    if p.suffix[1:].lower() not in formats:
        return p, (
            f"{flag} {path}: {p.suffix!r} is not an image format matplotlib writes "
            f"(one of {', '.join(sorted(formats))})"
        )
    return p, _out_file_problem(flag, p, overwrite=True)


def _session_dir_problem(config: str, output_dir: str) -> str | None:
    """Why the configuration's output folder cannot take the recordings, or None."""
    problem = _out_dir_problem("session.output_dir", output_dir)
    return None if problem is None else f"{config}: {problem}"


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


def _estimate_to_dict(est: Any, calibration: Any) -> dict[str, Any]:

    out: dict[str, Any] = {
        "method": est.method,
        "normal_base": [float(v) for v in est.normal_base],
        "error_deg": _deg(est.error),
        "verdict": est.verdict,
        "normal_std_deg": _deg(est.std) if math.isfinite(est.std) else None,
        "calibration": {
            "method": calibration.method,
            "latency_s": calibration.latency,
            "fitness_N": calibration.fitness,
            "weight_base_N": [float(v) for v in calibration.load.weight_base],
            "offset_sensor_N": [float(v) for v in calibration.load.offset_sensor],
        },
        "rotations": [],
    }
    for r in est.rotations:
        item: dict[str, Any] = {
            "kind": r.kind,
            "t_f_s": r.t_f,
            "angle_deg": math.degrees(r.angle),
            "probe_axis_base": [float(v) for v in r.probe_axis_base],
            "quality": r.quality.as_dict(),
            "details": r.details,
        }
        out["rotations"].append(item)
    return out


_VERDICT_MEANING = {
    "ok": (
        "every rotation's fit is trusted; improved: the normal within 1 deg at two sigma "
        "of its error model"
    ),
    "repeat": (
        "a rotation's fit is not trusted, or the normal not certain to 1 deg "
        "(normal_align.md, the verdict)"
    ),
    "fail": "a rotation's fit is not usable",
}


def _print_human(d: dict[str, Any], truth: np.ndarray | None, log: Any) -> None:

    n = d["normal_base"]
    print(f"method        {d['method']}")
    print(f"normal (base) [{n[0]: .5f} {n[1]: .5f} {n[2]: .5f}]")
    if d["error_deg"] is not None:
        print(f"error         {d['error_deg']:.3f} deg to the ground truth")
    cal = d["calibration"]
    print(
        f"calibration   {cal['method']}: latency {cal['latency_s'] * 1e3:.1f} ms, "
        f"fitness {cal['fitness_N']:.4f} N"
    )
    for r in d["rotations"]:
        q = r["quality"]
        line = (
            f"{r['kind']:<13} zero crossing {r['angle_deg']: .3f} deg  "
            f"R^2 {q['r_squared']:.4f}  +-{q['zero_crossing_std_deg']:.3f} deg  "
            f"n={q['samples_used']}  {q['verdict']}"
        )
        print(line)
        for reason in q["reasons"]:
            print(f"{'':14}- {reason}")
    std = d.get("normal_std_deg")
    if std is not None:
        print(f"normal std    +-{std:.3f} deg (the rotations' composed, one sigma)")
    print(f"verdict       {d['verdict']}: {_VERDICT_MEANING.get(d['verdict'], '')}".rstrip(": "))


def _cmd_align_offline(args: argparse.Namespace) -> int:
    from usacq.progress import Progress

    if args.plot:  # checked before the estimate, which takes a while
        args.plot, problem = _plot_path("--plot", args.plot)
        if problem is not None:
            print(f"usacq align-offline: {problem}", file=sys.stderr)
            return EXIT_USAGE
    progress = Progress(enabled=not args.quiet)
    progress("usacq align-offline: loading normal_align")
    from normal_align.estimate import calibrate, estimate_normal, partial_normal_error
    from usacq.io.alignment_log import AlignmentLogError, read_alignment_log

    progress(f"reading {args.log}")
    try:
        log = read_alignment_log(args.log)
        free_air = read_alignment_log(args.calibration) if args.calibration else None
    except AlignmentLogError as exc:
        print(f"usacq align-offline: {exc}", file=sys.stderr)
        return EXIT_USAGE
    progress(
        f"load calibration from the free-air rotations, then the {args.method} estimate of "
        "both rotations"
        + (
            " (the paper's PSO calibration is the slow part)"
            if args.method.startswith("paper")
            else ""
        )
    )
    try:
        if free_air is not None:
            try:
                cal = calibrate(free_air, args.method, seed=args.seed)
            except ValueError as exc:
                print(f"usacq align-offline: {args.calibration}: {exc}", file=sys.stderr)
                return EXIT_USAGE
        else:
            cal = calibrate(log, args.method, seed=args.seed)
        est = estimate_normal(
            log,
            args.method,
            calibration=cal,
            tilt=math.radians(args.tilt),
            tilt_axis=args.tilt_axis,
            seed=args.seed,
        )
    except ValueError as exc:
        print(f"usacq align-offline: {args.log}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    d = _estimate_to_dict(est, cal)
    progress(f"estimated: verdict {est.verdict}")
    if log.true_normal_base is not None:
        for item, r in zip(d["rotations"], est.rotations, strict=True):
            item["partial_error_deg"] = math.degrees(partial_normal_error(r, log.true_normal_base))
    if args.plot:
        from normal_align.plots import plot_fit

        progress(f"plotting the fit to {args.plot}")
        plot_fit(args.plot, log, cal, [est])
        d["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        _print_human(d, log.true_normal_base, log)
        if args.plot:
            print(f"plot          {args.plot}")
    return 0


def _mm_row(t: Any) -> str:
    from usacq.geometry import transform_to_mm

    m = transform_to_mm(t)
    return "[" + ", ".join(f"{v:.6g}" for v in m.ravel()) + "]"


def _cmd_identify_mounting(args: argparse.Namespace) -> int:
    """``usacq identify-mounting LOG``: the sensor mounting from a log's free-air rotations."""
    from normal_align.estimate import calibrate
    from usacq.geometry import angle_between
    from usacq.io.alignment_log import AlignmentLogError, read_alignment_log

    try:
        log = read_alignment_log(args.log)
    except AlignmentLogError as exc:  # it names the file
        print(f"usacq identify-mounting: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, ValueError) as exc:
        print(f"usacq identify-mounting: {args.log}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # the mounting's rotation shows in the gravity directions of rotations about two
    # axes; from fewer the fit keeps the log's own mounting, which is no identification
    axes = {r.command.axis for r in log.rotations if r.command.kind == "free_air"}
    if missing := sorted({"x", "y"} - axes):
        print(
            f"usacq identify-mounting: {args.log}: the mounting cannot be identified from "
            f"these free-air rotations (none about {' or '.join(m + '_tcp' for m in missing)}):"
            " it needs rotations about x_tcp and y_tcp, as usacq align records them",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        cal = calibrate(log, "improved")
    except ValueError as exc:
        print(f"usacq identify-mounting: {args.log}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if cal.sensor2tcp is None:  # the log's own mounting is no identification
        print(f"usacq identify-mounting: {args.log}: the fit identified no mounting",
              file=sys.stderr)
        return EXIT_USAGE
    s2t = cal.sensor2tcp
    r0, r1 = np.asarray(log.sensor2tcp)[:3, :3], np.asarray(s2t)[:3, :3]
    turn = max(float(angle_between(r0[:, k], r1[:, k])) for k in range(3))
    out = {
        "log": str(args.log),
        "sensor2tcp_mm": _mm_row(s2t),
        "tcp2flange_mm": _mm_row(log.tcp2flange),
        "rotation_change_deg": math.degrees(turn),
        "probe_weight_n": float(np.linalg.norm(cal.load.weight_base)),
        "latency_ms": cal.latency * 1e3,
        "fitness_n": cal.fitness,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"# identified from the free-air rotations of {args.log}: the sensor's axes turned "
        f"{out['rotation_change_deg']:.2f} deg from the log's mounting;"
    )
    print(
        f"# probe weight {out['probe_weight_n']:.2f} N, force lag {out['latency_ms']:.1f} ms, "
        f"fitness {out['fitness_n']:.4f} N. Paste into lab.toml:"
    )
    print("[mounting]")
    print(f"sensor2tcp_mm = {out['sensor2tcp_mm']}")
    print(f"tcp2flange_mm = {out['tcp2flange_mm']}")
    return 0


def _cmd_calibrate_sensor(args: argparse.Namespace) -> int:
    """``usacq calibrate-sensor``: the sensor's mounting and coupling from static poses."""
    from normal_align.sensor_calibration import SensorCalibrationError, calibrate_sensor
    from usacq.acquisition import ConfigError, Session
    from usacq.devices.base import DeviceError
    from usacq.devices.force_coupling import CoupledForceSensor
    from usacq.plugins import PluginError
    from usacq.progress import Progress
    from usacq.rig import Rig
    from usacq.sim.scenes import SceneError, check_scenes
    from usacq.sim.trials import SENSOR_CALIBRATION_LIFT
    from usacq.sim.world import SimWorld

    say = Progress(enabled=not args.quiet)
    where = args.config or f"sim:{args.sim} probe={args.probe} seed={args.seed}"
    if not (math.isfinite(args.dwell) and 0 < args.dwell <= 60):
        print(f"usacq calibrate-sensor: --dwell: expected 0-60 s, got {args.dwell}",
              file=sys.stderr)
        return EXIT_USAGE
    if args.config and not args.clear:
        print(
            "usacq calibrate-sensor: the probe turns up to 90 deg about its TCP: hang it in "
            "free air, 0.15 m clear of everything, pointing down, and pass --clear",
            file=sys.stderr,
        )
        return EXIT_USAGE
    stack = contextlib.ExitStack()
    try:
        if args.config:
            session = stack.enter_context(Session.from_config(args.config))
            sensor = session.sensor
            robot, rig = session.robot, session.rig
            raw = sensor.sensor if isinstance(sensor, CoupledForceSensor) else sensor
            lift = 0.0
        else:
            # only the arm and the F/T sensor (no ultrasound machine rendering meanwhile);
            # the simulated probe starts just above the skin: lifted clear for the turns
            check_scenes(args.sim)
            world = SimWorld.create(args.sim, args.probe, seed=args.seed)
            robot, raw, lift = world.robot, world.sensor, SENSOR_CALIBRATION_LIFT
            rig = Rig(world.probe, world.sensor2tcp, world.tcp2flange)
    except (ConfigError, PluginError, SceneError, ValueError, DeviceError) as exc:
        stack.close()
        print(f"usacq calibrate-sensor: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with stack:
        try:
            say(f"sensor calibration on {where}: static poses 45 and 90 deg from probe-down, "
                f"{args.dwell:g} s each")
            cal = calibrate_sensor(
                robot, raw, rig.sensor2tcp, dwell=args.dwell, on_progress=say, lift=lift
            )
        except (SensorCalibrationError, DeviceError) as exc:
            print(f"usacq calibrate-sensor: {where}: {exc}", file=sys.stderr)
            return 1
    coupling = [float(v) for v in np.asarray(cal.force_coupling).ravel()]
    out: dict[str, object] = {
        "source": where,
        "sensor2tcp_mm": _mm_row(cal.sensor2tcp),
        "tcp2flange_mm": _mm_row(rig.tcp2flange),
        "force_coupling": coupling,
        "rotation_change_deg": cal.rotation_change_deg,
        "leak_before": [float(v) for v in cal.leak],
        "leak_std": [float(v) for v in cal.leak_std],
        "probe_weight_n": cal.weight,
        "residual_rms_n": cal.residual_rms,
        "readings": cal.readings,
        "skipped": list(cal.skipped),
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    lk = np.degrees(np.arctan(np.abs(cal.leak)))
    print(
        f"# sensor calibration on {where}: {cal.readings} static readings, "
        f"{len(cal.skipped)} poses skipped; the mounting turned {cal.rotation_change_deg:.2f} "
        f"deg; the configured mounting leaked {100 * abs(cal.leak[0]):.2f} % / "
        f"{100 * abs(cal.leak[1]):.2f} % of the axial force into x / y (a tilt of "
        f"{lk[0]:.2f} / {lk[1]:.2f} deg), known now to +-{100 * cal.leak_std.max():.2f} %;"
    )
    print(f"# probe weight {cal.weight:.3f} N, residual {cal.residual_rms * 1e3:.1f} mN. "
          "Paste into lab.toml:")
    print("[mounting]")
    print(f"sensor2tcp_mm = {out['sensor2tcp_mm']}")
    print(f"tcp2flange_mm = {out['tcp2flange_mm']}")
    print("force_coupling = [" + ", ".join(f"{v:.6g}" for v in coupling) + "]")
    return 0


def _cmd_align(args: argparse.Namespace) -> int:
    from usacq.progress import Progress

    if args.config and args.sensor_calibration:
        print(
            "usacq align: --sensor-calibration is for --sim; with --config the sensor is "
            "read through lab.toml's [mounting] table (usacq calibrate-sensor prints it)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if args.out and (problem := _out_file_problem("--out", args.out, args.overwrite)):
        print(f"usacq align: {problem}", file=sys.stderr)
        return EXIT_USAGE
    progress = Progress(enabled=not args.quiet)
    progress(
        "usacq align: loading normal_align and "
        + (f"the devices of {args.config}" if args.config else f"the simulated {args.sim}")
    )
    return _cmd_align_config(args, progress) if args.config else _cmd_align_sim(args, progress)


def _repeats_text(repeats: int) -> str:
    """What the repeat count means, for the verdict line."""
    if not repeats:
        return "no rotation swept again"
    return f"{repeats} rotation(s) swept again after a fit that was not trusted"


def _cmd_align_config(args: argparse.Namespace, progress: Any) -> int:
    """``usacq align --config lab.toml``: align on the configured devices (the robot)."""
    import shutil

    from normal_align.procedure import AlignmentError
    from usacq.acquisition import ConfigError, Session
    from usacq.acquisition.safety import PreflightError, stop_on_signals
    from usacq.devices.base import DeviceError
    from usacq.plugins import PluginError

    say = progress
    try:
        session = Session.from_config(args.config)
    except (ConfigError, PluginError, ValueError, DeviceError) as exc:
        print(f"usacq align: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with session, stop_on_signals(session.emergency_stop) as signals:
        if problem := _session_dir_problem(args.config, session.config.output_dir):
            print(f"usacq align: {problem}", file=sys.stderr)  # the log goes there
            return EXIT_USAGE
        if "normal_align" not in session.plugins.names:
            print(
                f"usacq align: {args.config}: the normal_align plugin is not enabled "
                "([plugins] enabled)",
                file=sys.stderr,
            )
            return EXIT_USAGE
        na = session.config.plugin_settings.setdefault("normal_align", {})
        na["protocol"] = args.protocol
        na["tilt_deg"] = args.tilt
        na["tilt_axis"] = args.tilt_axis
        if args.method:
            na["method"] = args.method
        try:
            results = session.align(on_progress=say)
        except (ConfigError, PluginError, ValueError, PreflightError) as exc:
            moved = (DeviceError, AlignmentError)  # the probe moved, and holds
            if not isinstance(exc, PluginError) or not isinstance(exc.__cause__, moved):
                print(f"usacq align: {exc}", file=sys.stderr)  # before any motion
                return EXIT_USAGE
            return _stopped("usacq align", exc, signals)
        except DeviceError as exc:
            return _stopped("usacq align", exc, signals)
    res = results["normal_align"]
    outcome = res["outcome"]
    est = outcome.estimate
    axis = np.asarray(outcome.final_tcp2base)[:3, 2]
    out = {
        "config": str(args.config),
        "protocol": args.protocol,
        "normal_base": [float(v) for v in est.normal_base],
        "verdict": est.verdict,
        "reasons": list(est.reasons),
        "error_deg": None if est.error is None else math.degrees(est.error),
        "repeats": outcome.repeats,
        "tilt_requested_deg": args.tilt,
        # without a ground truth: the tilt reached from the estimated normal
        "tilt_from_estimate_deg": math.degrees(
            math.acos(float(np.clip(-axis @ est.normal_base / np.linalg.norm(axis), -1, 1)))
        ),
        "log": res.get("log_path"),
    }
    if args.out and out["log"]:
        shutil.copyfile(out["log"], args.out)
        out["log"] = str(args.out)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        n = out["normal_base"]
        print(f"devices       {args.config} ({args.protocol} protocol)")
        print(f"normal (base) [{n[0]: .5f} {n[1]: .5f} {n[2]: .5f}]")
        print(f"verdict       {out['verdict']} ({_repeats_text(out['repeats'])})")
        for reason in out["reasons"]:
            print(f"{'':14}- {reason}")
        print(
            f"tilt          {out['tilt_from_estimate_deg']:.2f} deg from the estimated normal "
            f"(requested {args.tilt:g} deg)"
        )
        if out["error_deg"] is not None:
            print(f"true error    {out['error_deg']:.3f} deg")
        print(f"log           {out['log']}")
    return 0


def _cmd_align_sim(args: argparse.Namespace, progress: Any) -> int:
    from normal_align.procedure import PROTOCOLS, AlignmentError
    from usacq.devices.base import DeviceError
    from usacq.io.alignment_log import write_alignment_log
    from usacq.sim.scenes import SceneError, check_scenes
    from usacq.sim.trials import TrialSpec, run_trial

    try:
        check_scenes(args.sim)
    except SceneError as exc:
        print(f"usacq align: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if (problem := _sim_start_problem(args)) is not None:
        print(f"usacq align: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        proto = PROTOCOLS[args.protocol](
            **({"method": args.method} if args.method else {}),
            tilt=math.radians(args.tilt),
            tilt_axis=args.tilt_axis,
        )
        spec = TrialSpec(
            scene=args.sim,
            probe=args.probe,
            seed=args.seed,
            tilt_in=math.radians(args.tilt_in),
            tilt_out=math.radians(args.tilt_out),
            protocol=proto,
            sensor_calibration=args.sensor_calibration,
        )
    except ValueError as exc:
        print(f"usacq align: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        result, outcome = run_trial(spec, on_progress=progress, keep_log=True)
    except (AlignmentError, DeviceError) as exc:  # the simulated probe holds where it is
        print(f"usacq align: {exc}", file=sys.stderr)
        return 1
    assert outcome is not None
    out = {
        "scene": args.sim,
        "probe": args.probe,
        "seed": args.seed,
        "protocol": args.protocol,
        **result.online,
        "normal_base": [float(v) for v in outcome.estimate.normal_base],
        "sim_time_s": result.sim_time,
        "wall_time_s": result.wall_time,
        "realtime_factor": result.realtime_factor,
        "reasons": list(outcome.estimate.reasons),
    }
    if args.out:
        write_alignment_log(args.out, outcome.log)
        out["log"] = str(args.out)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        n = out["normal_base"]
        print(
            f"scene         {args.sim} ({args.probe} probe, seed {args.seed}, "
            f"{args.protocol} protocol"
            + (", sensor calibrated)" if args.sensor_calibration else ")")
        )
        print(f"method        {out['method']}")
        print(f"normal (base) [{n[0]: .5f} {n[1]: .5f} {n[2]: .5f}]")
        print(
            f"true error    {out['e_normal']:.3f} deg"
            + (
                f" (out-of-plane {out['e_out']:.3f}, in-plane {out['e_in']:.3f})"
                if out["e_out"] is not None and out["e_in"] is not None
                else ""
            )
        )
        print(
            f"duration      {out['duration']:.1f} s robot time "
            f"({result.realtime_factor:.0f}x real time)"
        )
        print(f"verdict       {out['verdict']} ({_repeats_text(out['repeats'])})")
        for reason in out["reasons"]:
            print(f"{'':14}- {reason}")
        if out.get("tilt_reached") is not None:
            print(
                f"tilt          {out['tilt_reached']:.2f} deg reached (probe axis to the true "
                f"normal; requested {args.tilt:g} deg)"
            )
        if args.out:
            print(f"log           {args.out}")
    return 0


def _port_free(host: str, port: int) -> bool:
    """Whether a TCP port can be bound on ``host`` now (to name the one in use)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _cmd_sim_serve(args: argparse.Namespace) -> int:
    from usacq.sim.scenes import SceneError, check_scenes
    from usacq.sim.serve import SimServer, frame_rate_problem

    try:
        check_scenes(args.scene)
    except SceneError as exc:
        print(f"usacq sim serve: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.write_config and (
        problem := _out_file_problem("--write-config", args.write_config, args.overwrite)
    ):
        print(f"usacq sim serve: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if (problem := frame_rate_problem(args.frame_rate)) is not None:
        print(f"usacq sim serve: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"usacq sim serve: --duration: expected > 0 s, got {args.duration:g}",
              file=sys.stderr)
        return EXIT_USAGE
    ports = (args.robot_port, args.netft_port, args.netft_http_port, args.image_port)
    flags = ("--robot-port", "--netft-port", "--netft-http-port", "--image-port")
    for flag, port in zip(flags, ports, strict=True):
        if not 0 <= port <= 65535:
            print(f"usacq sim serve: {flag}: expected 0..65535, got {port}", file=sys.stderr)
            return EXIT_USAGE
    taken: dict[int, str] = {}
    for flag, port in zip(flags, ports, strict=True):
        if port and port in taken:  # 0: any free port
            print(f"usacq sim serve: {flag} and {taken[port]} are both {port}: each peer needs "
                  "its own port", file=sys.stderr)
            return EXIT_USAGE
        taken[port] = flag
    try:
        server = SimServer(
            args.scene,
            args.probe,
            args.seed,
            args.host,
            ports,
            speed=args.speed,
            frame_rate=args.frame_rate,
            stream_delay=args.stream_delay / 1000.0,
            niceness=None if args.nice is None else args.nice,
            realtime_priority=args.rt_priority or None,
        )
    except ValueError as exc:  # a remote --host (the simulator serves loopback only), ...
        text = str(exc).replace("host:", "--host:", 1).replace(
            "(pass allow_remote=True to serve it)", "(the simulator serves this machine only)"
        )
        print(f"usacq sim serve: {text}", file=sys.stderr)
        return EXIT_USAGE
    try:
        try:
            server.start()
        except OSError as exc:  # a port in use
            busy = [f"{flag} {port}" for flag, port in zip(flags, ports, strict=True)
                    if port and not _port_free(args.host, port)]
            which = f" ({', '.join(busy)} in use)" if busy else ""
            print(f"usacq sim serve: cannot listen on {args.host}{which}: {exc}",
                  file=sys.stderr)
            return EXIT_USAGE
        p = server.ports
        if args.write_config:
            _write_lab_toml(Path(args.write_config), p.as_config(), args)
        print(json.dumps({"ports": p.__dict__, "config": p.as_config()}), flush=True)
        try:
            server.wait(args.duration)
        except KeyboardInterrupt:
            pass
    finally:
        server.close()
    return 0


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string is a JSON string
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _write_lab_toml(path: Path, tables: dict[str, dict[str, Any]], args: Any) -> None:
    """The ``lab.toml`` that points a session at the served peers (written atomically)."""
    lines = [
        f"# Written by 'usacq sim serve --write-config' for the {args.scene} scene "
        f"({args.probe} probe, seed {args.seed}):",
        "# 'usacq align --config' / 'usacq sweep --config' reach the served simulator.",
        "",
        "[probe]",
        f"model = {_toml_value(args.probe)}",
        "",
    ]
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    lines += ["[plugins]", 'enabled = ["normal_align"]', ""]
    tmp = path.with_name(path.name + ".tmp")
    tmp.touch(mode=0o600)  # it holds the motion token: readable by its owner only
    tmp.chmod(0o600)
    tmp.write_text("\n".join(lines))
    tmp.replace(path)


def _sweep_option_error(exc: ValueError) -> str:
    """A SweepConfig error in the command line's words (mm, mm/s, option names)."""
    from usacq.acquisition.config import MIN_SWEEP_LENGTH, MIN_SWEEP_SPEED

    text = str(exc)
    for field, option, unit, expected in (
        ("length", "--length", "mm", f"{MIN_SWEEP_LENGTH * 1e3:g} <= length <= 300 mm"),
        ("speed", "--speed", "mm/s", f"{MIN_SWEEP_SPEED * 1e3:g} <= speed <= 50 mm/s"),
    ):
        if text.startswith(f"SweepConfig.{field}:"):
            got = text.rsplit("got ", 1)[-1]
            try:
                got = f"{float(got) * 1e3:g}"
            except ValueError:
                pass
            return f"{option}: expected {expected}, got {got} (the unit is {unit})"
    return (
        text.replace("SweepConfig.force_control", "--force-control")
        .replace("SweepConfig.normal_tracking", "--normal-tracking")
        .replace("SweepConfig.force", "--force")
        .replace("SweepConfig.direction", "--direction")
        .replace("SweepConfig.start", "--start")
    )


def _cmd_sweep(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from usacq.acquisition import ConfigError, Session
    from usacq.acquisition.config import SweepConfig
    from usacq.acquisition.safety import PreflightError, stop_on_signals
    from usacq.devices.base import DeviceError
    from usacq.plugins import PluginError
    from usacq.progress import Progress

    say = Progress(enabled=not args.quiet)
    if args.out is not None and (problem := _out_dir_problem("--out", args.out)):
        print(f"usacq sweep: {problem}", file=sys.stderr)
        return EXIT_USAGE
    say("usacq sweep: opening " + (args.config if args.config else f"the simulated {args.sim}"))
    try:
        if args.config:
            session = Session.from_config(args.config)
            if args.out is not None:  # the command line wins over [session] output_dir
                session.config = replace(session.config, output_dir=args.out)
        else:
            session = Session.simulated(
                args.sim, args.probe, args.seed, output_dir=args.out or "recordings"
            )
    except (ConfigError, PluginError, ValueError, DeviceError) as exc:
        print(f"usacq sweep: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with session, stop_on_signals(session.emergency_stop) as signals:
        if args.config and args.out is None and (
            problem := _session_dir_problem(args.config, session.config.output_dir)
        ):
            print(f"usacq sweep: {problem}", file=sys.stderr)
            return EXIT_USAGE
        if args.protocol:
            na = session.config.plugin_settings.setdefault("normal_align", {})
            na["protocol"] = args.protocol
        plan = session.config.sweep
        try:
            plan = SweepConfig(
                (args.length if args.length is not None else plan.length * 1e3) / 1e3,
                (args.speed if args.speed is not None else plan.speed * 1e3) / 1e3,
                args.force if args.force is not None else plan.force,
                args.direction or plan.direction,
                args.force_control or plan.force_control,
                args.normal_tracking or plan.normal_tracking,
                args.start or plan.start,
            )
        except ValueError as exc:  # before any motion
            print(f"usacq sweep: {_sweep_option_error(exc)}", file=sys.stderr)
            return EXIT_USAGE
        try:
            result = session.sweep(plan, on_progress=say)
        except (FileExistsError, ConfigError, PreflightError) as exc:  # before any motion
            print(f"usacq sweep: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except (DeviceError, PluginError) as exc:
            return _stopped("usacq sweep", exc, signals)
    out: dict[str, Any] = {
        "sequence": str(result.path),
        "frames": result.frames,
        "skipped": result.skipped,
        "ground_truth": str(result.ground_truth) if result.ground_truth else None,
        "duration_s": result.duration,
    }
    align = result.plugin_results.get("normal_align")
    if align:
        est = align["outcome"].estimate
        out["alignment"] = {
            "log": align.get("log_path"),
            "error_deg": None if est.error is None else math.degrees(est.error),
        }
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


def _stopped(prog: str, exc: BaseException, signals: list[int]) -> int:
    """A motion that ended on a fault or a stop: one line (the recording is closed and
    the robot holding), exit 1, or 128 + the signal that stopped it."""
    notes = getattr(exc, "__notes__", None) or getattr(exc.__cause__, "__notes__", None) or []
    print(f"{prog}: stopped: {'; '.join([str(exc), *notes])}", file=sys.stderr)
    return 128 + signals[0] if signals else 1


def _cmd_datasets(args: argparse.Namespace) -> int:
    from usacq import datasets

    if args.datasets_command == "list":
        items = datasets.list_datasets()
        if args.json:
            print(json.dumps([datasets.describe(d) for d in items], indent=2))
            return 0
        width = max(len(d.name) for d in items)
        for d in items:
            print(f"{d.name:<{width}}  {d.size:>7}  {d.time:>6}  {d.summary}")
        return 0
    try:
        path = datasets.make(
            args.name, args.out, seed=args.seed, quick=args.quick, progress=not args.no_progress
        )
    except (ValueError, FileExistsError) as exc:
        print(f"usacq datasets make: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(path)
    return 0


def _build_parser() -> argparse.ArgumentParser:
    from usacq import __version__

    p = argparse.ArgumentParser(
        prog="usacq",
        description="Robotic ultrasound acquisition: force-based normal alignment, sweeps, "
        "recording, evaluation.",
    )
    p.add_argument("--version", action="version", version=f"usacq {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    a = sub.add_parser(
        "align-offline",
        help="estimate the surface normal from a recorded alignment log",
        description="Estimate the surface normal from an alignment log (HDF5, docs/formats.md).",
    )
    a.add_argument("log", help="alignment log file (.h5)")
    a.add_argument(
        "--method",
        choices=["paper", "paper-phase", "improved", "reaction-force", "min-force"],
        default="improved",
        help="estimator (docs/normal_align.md): paper (the published chain), paper-phase, "
        "improved (ours, default), reaction-force and min-force (the paper's baselines)",
    )
    a.add_argument(
        "--calibration",
        metavar="FREE_AIR_LOG",
        help="alignment log whose free-air rotations calibrate the load (default: LOG's own)",
    )
    a.add_argument("--tilt", type=float, default=0.0, help="requested tilt from the normal, deg")
    a.add_argument(
        "--tilt-axis",
        choices=["x", "y"],
        default="x",
        help="TCP axis of the tilt: x out of the image plane (default), y in it",
    )
    a.add_argument("--seed", type=int, default=0, help="seed of the paper's PSO")
    a.add_argument("--json", action="store_true", help="print JSON on stdout")
    a.add_argument("--quiet", action="store_true", help="no progress on stderr")
    a.add_argument("--plot", metavar="FILE", help="write a PNG of the fit (cf. the paper's Fig. 5)")
    a.set_defaults(func=_cmd_align_offline)

    s = sub.add_parser(
        "align",
        help="run the closed-loop alignment (on the simulator with --sim)",
        description="Calibrate the probe load in free air, approach the tissue under force "
        "control, perform the fan rotations, estimate and move onto the surface normal.",
    )
    src_a = s.add_mutually_exclusive_group(required=True)
    src_a.add_argument(
        "--sim",
        metavar="SCENE",
        help="simulated scene (phantom_0/5/10/15, forearm, upper_arm, leg, lower_back)",
    )
    src_a.add_argument(
        "--config",
        metavar="LAB.TOML",
        help="the lab's devices (the real robot, or 'usacq sim serve --write-config')",
    )
    s.add_argument(
        "--probe", choices=["linear", "convex"], default="linear", help="simulated probe (--sim)"
    )
    s.add_argument(
        "--protocol",
        choices=["fast", "precise", "thorough", "paper"],
        default="precise",
        help="precise (default: ours, two passes), fast (ours, one pass), thorough (ours, "
        "three passes, about 36 s), paper (published)",
    )
    s.add_argument(
        "--method",
        choices=["paper", "paper-phase", "improved", "reaction-force", "min-force"],
        default=None,
        help="estimator (default: the protocol's own)",
    )
    s.add_argument("--seed", type=int, default=0, help="simulator seed (--sim)")
    s.add_argument("--tilt-in", type=float, default=-6.0, help="initial in-plane offset, deg")
    s.add_argument("--tilt-out", type=float, default=4.0, help="initial out-of-plane offset, deg")
    s.add_argument("--tilt", type=float, default=0.0, help="requested final tilt, deg")
    s.add_argument(
        "--tilt-axis",
        choices=["x", "y"],
        default="x",
        help="TCP axis of the tilt: x out of the image plane (default), y in it",
    )
    s.add_argument(
        "--sensor-calibration",
        action="store_true",
        help="(--sim) calibrate the simulated sensor's mounting and coupling first, as "
        "usacq calibrate-sensor does once per mounting (with --config: lab.toml's "
        "[mounting] table)",
    )
    s.add_argument("--out", metavar="LOG", help="write the alignment log (.h5)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    s.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")
    s.set_defaults(func=_cmd_align)

    im = sub.add_parser(
        "identify-mounting",
        help="the F/T sensor's mounting from an alignment log's free-air rotations",
        description="Identify the sensor mounting (its rotation about the nominal one, from "
        "the gravity directions of the free-air rotations), the probe weight and the force "
        "lag; prints the [mounting] table for lab.toml (docs/acquisition.md).",
    )
    im.add_argument("log", metavar="LOG", help="alignment log (.h5) with free-air rotations")
    im.add_argument("--json", action="store_true", help="print JSON instead of the table")
    im.set_defaults(func=_cmd_identify_mounting)

    cs = sub.add_parser(
        "calibrate-sensor",
        help="the F/T sensor's mounting and axis coupling from static poses in free air",
        description="Hold the probe still in free air at 45 and 90 deg from probe-down about "
        "both lateral axes and fit the readings to gravity: the sensor's mounting rotation and "
        "its axis coupling (the leak of the axial force into the lateral one that the "
        "alignment reads). Prints the [mounting] table for lab.toml (docs/acquisition.md).",
    )
    src_c = cs.add_mutually_exclusive_group(required=True)
    src_c.add_argument("--sim", metavar="SCENE", help="simulated scene (its sensor's seed)")
    src_c.add_argument("--config", metavar="LAB.TOML", help="the lab's devices")
    cs.add_argument(
        "--probe", choices=["linear", "convex"], default="linear", help="simulated probe (--sim)"
    )
    cs.add_argument("--seed", type=int, default=0, help="simulator seed (--sim)")
    cs.add_argument("--dwell", type=float, default=3.0, help="seconds held at each pose")
    cs.add_argument("--clear", action="store_true",
                    help="(--config) the probe hangs in free air, 0.15 m clear of everything")
    cs.add_argument("--json", action="store_true", help="print JSON instead of the table")
    cs.add_argument("--quiet", action="store_true", help="no progress on stderr")
    cs.set_defaults(func=_cmd_calibrate_sensor)

    w = sub.add_parser(
        "sweep",
        help="align (normal_align) and record a sweep",
        description="Align the probe (normal_align), sweep under force control and record "
        "every B-mode frame with its pose and wrench to OUT/sweep_NNN.igs.mha (PLUS format, "
        "opens in 3D Slicer; docs/formats.md); the result as JSON on stdout, progress on "
        "stderr.",
    )
    src = w.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", metavar="LAB.TOML", help="session configuration")
    src.add_argument("--sim", metavar="SCENE", help="the in-process simulator")
    w.add_argument(
        "--probe", choices=["linear", "convex"], default="linear", help="simulated probe (--sim)"
    )
    w.add_argument("--seed", type=int, default=0, help="simulator seed (--sim)")
    w.add_argument(
        "--out",
        default=None,
        help="output folder (default: recordings, or the configuration's [session] output_dir)",
    )
    w.add_argument(
        "--protocol",
        choices=["fast", "precise", "thorough", "paper"],
        default=None,
        help="alignment protocol (default: the configuration's, else precise)",
    )
    w.add_argument("--length", type=float, default=None, help="sweep length, mm")
    w.add_argument("--speed", type=float, default=None, help="sweep speed, mm/s")
    w.add_argument("--force", type=float, default=None, help="contact force setpoint, N")
    w.add_argument(
        "--direction",
        choices=["x", "y"],
        default=None,
        help="TCP axis of the sweep (default: the scene's with --sim, e.g. along the limb; "
        "the configuration's with --config)",
    )
    w.add_argument(
        "--force-control",
        choices=["tracking", "spring"],
        default=None,
        help="tracking (default): the contact force follows the setpoint wherever the surface "
        "goes; spring: the paper's eq. (15) about the settled position",
    )
    w.add_argument(
        "--start",
        choices=["centered", "contact"],
        default=None,
        help="centered (default): the aligned point is the middle of the sweep; contact: the "
        "sweep starts there",
    )
    w.add_argument(
        "--normal-tracking",
        action="store_true",
        help="keep the probe's angle to the local normal during the sweep (lateral force)",
    )
    w.add_argument("--json", action="store_true", help="print the result JSON on one line")
    w.add_argument("--quiet", action="store_true", help="no progress on stderr")
    w.set_defaults(func=_cmd_sweep)

    sim = sub.add_parser(
        "sim",
        help="the simulator as network peers",
        description="The simulator behind the lab's network protocols (robot bridge, Net F/T, "
        "OpenIGTLink images): sessions reach it through a lab.toml as they reach real devices.",
    )
    simsub = sim.add_subparsers(dest="sim_command", required=True)
    sv = simsub.add_parser(
        "serve",
        help="serve robot, F/T sensor and ultrasound on 127.0.0.1",
        description="Serve the simulated robot (OpenIGTLink bridge, docs/protocol.md), ATI "
        "Net F/T (RDT over UDP and its HTTP calibration, docs/netft.md) and ultrasound machine "
        "(OpenIGTLink IMAGE, docs/igtl.md); prints the ports as JSON. --write-config writes "
        "the lab.toml that 'usacq align --config' and 'usacq sweep --config' use.",
    )
    sv.add_argument("--scene", default="forearm", help="simulated scene (default forearm)")
    sv.add_argument(
        "--probe", choices=["linear", "convex"], default="linear", help="probe (default linear)"
    )
    sv.add_argument("--seed", type=int, default=0, help="simulator seed")
    sv.add_argument(
        "--host", default="127.0.0.1", help="loopback address to listen on (this machine only)"
    )
    sv.add_argument(
        "--robot-port", type=int, default=18945, help="robot bridge, OpenIGTLink TCP port"
    )
    sv.add_argument("--netft-port", type=int, default=49152, help="Net F/T RDT UDP port")
    sv.add_argument(
        "--netft-http-port", type=int, default=18080,
        help="Net F/T HTTP port (netftapi2.xml; not 8080, the GUI's page)",
    )
    sv.add_argument(
        "--image-port", type=int, default=18946, help="ultrasound images, OpenIGTLink TCP port"
    )
    sv.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second")
    sv.add_argument(
        "--frame-rate",
        type=float,
        default=20.0,
        metavar="HZ",
        help="B-mode frames per second the simulated ultrasound machine streams (1-100, "
        "default 20)",
    )
    sv.add_argument("--duration", type=float, default=None, help="stop after this many s")
    sv.add_argument(
        "--stream-delay",
        type=float,
        default=40.0,
        help="ms between a sample's robot time and its send time (absorbs late servo steps)",
    )
    sv.add_argument(
        "--nice",
        type=int,
        default=-10,
        help="scheduling niceness asked for (default -10: the peers stand in for real-time "
        "devices; not permitted without CAP_SYS_NICE, then the default priority)",
    )
    sv.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        choices=range(0, 100),
        metavar="0-99",
        help="FIFO real-time priority of the peers' threads (default 10; the render workers "
        "stay at the normal policy; 0: none, niceness only; refused by the host: niceness only)",
    )
    sv.add_argument(
        "--write-config",
        metavar="LAB.TOML",
        help="write the configuration a session needs to reach these peers",
    )
    sv.add_argument("--overwrite", action="store_true", help="replace an existing --write-config")
    sv.set_defaults(func=_cmd_sim_serve)

    d = sub.add_parser(
        "datasets",
        help="simulated data sets: list, make",
        description="The simulated data sets (docs/datasets.md): list them, or generate one.",
    )
    dsub = d.add_subparsers(dest="datasets_command", required=True)
    ls = dsub.add_parser(
        "list",
        help="the registered data sets (name, size, time, summary)",
        description="The registered data sets: name, size on disk, time to make, summary.",
    )
    ls.add_argument("--json", action="store_true", help="everything, as JSON")
    mk = dsub.add_parser(
        "make",
        help="generate a data set into OUT/NAME/ (docs/datasets.md)",
        description="Generate a data set into OUT/NAME/ with its manifest (docs/datasets.md). "
        "An existing OUT/NAME/ is replaced only if it is an earlier generation of NAME holding "
        "nothing but the files its manifest lists; anything else (other files, no manifest or "
        "another tool's) is refused, and nothing is deleted.",
    )
    mk.add_argument("name", help="data set name (usacq datasets list)")
    mk.add_argument("--out", default="data", help="parent folder (default %(default)s)")
    mk.add_argument("--seed", type=int, default=None, help="seed (default: the data set's)")
    mk.add_argument("--quick", action="store_true", help="a tiny version (tests, CI)")
    mk.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.set_defaults(func=_cmd_datasets)

    from usacq.compound.cli import add_parser as add_compound

    add_compound(sub)
    from usacq.registration.cli import add_parser as add_register

    add_register(sub)
    from usacq.demo.cli import add_parser as add_demo

    add_demo(sub).set_defaults(func=_cmd_demo)
    from usacq.gui.cli import add_parser as add_gui

    add_gui(sub)
    return p


def _gui_demo(options: Any, args: argparse.Namespace) -> int:
    """``usacq demo --gui``: the demo's steps run by the web GUI, visibly (the same job and
    report); the page stays up until Ctrl-C, the exit status is the demo's."""
    try:
        import nicegui  # noqa: F401 - the gui extra

        from usacq.gui import serve
    except ImportError as exc:
        print(
            f"usacq demo: --gui: the GUI is not available in this installation ({exc}); "
            "install it with pip install -e \".[gui]\", or run 'usacq demo' without --gui",
            file=sys.stderr,
        )
        return EXIT_USAGE
    import threading

    from usacq.demo.steps import new_run_dir

    try:
        out = new_run_dir(args.out)
    except OSError as exc:
        print(f"usacq demo: --out {args.out}: {exc}", file=sys.stderr)
        return EXIT_USAGE

    def drive(acq: Any) -> None:
        if not args.quiet:
            acq.echo = lambda line: print(line, file=sys.stderr, flush=True)

        def run() -> None:
            why = acq.submit("demo", options=options, out_dir=str(out))
            if why is not None:
                print(f"usacq demo --gui: {why}", file=sys.stderr)
                return
            acq.wait()
            r = acq.demo_run
            verdict = "every step succeeded" if r is not None and r.ok else "NOT every step"
            report = r.files.get("report") if r is not None else None
            print(
                f"usacq demo --gui: {verdict}; report {report}; Ctrl-C closes the page",
                file=sys.stderr,
            )

        threading.Thread(target=run, name="usacq-demo-gui", daemon=True).start()

    print(
        f"usacq demo --gui: writing into {out}; the page is http://127.0.0.1:{args.port}/",
        file=sys.stderr,
    )
    acq = serve(
        options.scene,
        probe=options.probe,
        seed=options.seed,
        output_dir=args.out,
        port=args.port,
        show=not args.no_browser,
        on_ready=drive,
    )
    run = acq.demo_run
    return 0 if run is not None and run.ok else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from usacq.demo.cli import run

    return run(args, gui=_gui_demo)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``usacq`` console script."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    args = parser.parse_args(args_list)
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
