"""bone-eval on recordings as a real rig makes them: tilt and alignment from the frames'
fields, and what needs no annotation beside lambda_c.

Run::

    python benchmarks/real_recordings.py [--tilts 0,10,20] [--length-mm 15]

1. **Over the network.** ``usacq sim serve --scene forearm`` in its own process, a
   session on the network backends (as on the rig: no simulator's ``.gt.npz``, file
   names that do not say the tilt), normal_align's fast alignment then the requested tilt
   (``[plugins.normal_align] tilt_deg``) before each sweep. ``bone-eval``'s study reads
   each sweep's tilt from its ``TiltSetpoint`` field and the alignment's normal and
   verdict from ``AlignmentNormal`` / ``AlignmentVerdict``; it reports what needs no
   annotation (detected length, echo on the surface, the detector's confidence).
2. **In process, with the truth.** The same sweeps on the in-process simulator, which
   writes the ``.gt.npz``: lambda_c beside the same annotation-free measures, to see
   whether they fall with the tilt as lambda_c does.

Writes JSON to stdout and ``docs/results/bone_eval_real.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _lab_toml(config: dict[str, Any], out: Path, tilt: float) -> str:
    lines = [
        f'[session]\noutput_dir = "{out}"\n',
        '[plugins]\nenabled = ["normal_align"]\n',
        f'[plugins.normal_align]\nprotocol = "fast"\ntilt_deg = {tilt}\n',
        # the shared machine: stream gaps beyond the 50 ms watchdogs are not what this measures
        "[safety]\npose_timeout_ms = 2000\nforce_timeout_ms = 2000\nimage_timeout_ms = 5000\n"
        "clock_tolerance_ms = 3600000\n",
    ]
    # a host starved for a second by the shared machine is not a hung host here
    config = {**config, "robot": {**config.get("robot", {}), "heartbeat_s": 5.0}}
    for section, table in config.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}")
        lines.append("")
    return "\n".join(lines)


def record_network(
    tilts: list[float], scene: str, plan: Any, work: Path
) -> tuple[list[Path], float]:
    """One sweep per tilt over the network, each from a freshly served simulator (the
    probe starts where the scene puts it); paths, seconds."""
    from usacq.acquisition import Session

    args = [sys.executable, "-m", "usacq.cli", "sim", "serve", "--scene", scene]
    for port in ("--robot-port", "--netft-port", "--netft-http-port", "--image-port"):
        args += [port, "0"]
    t0 = time.perf_counter()
    paths = []
    for k, tilt in enumerate(tilts):
        proc = subprocess.Popen(
            [*args, "--duration", "3600"],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            line = proc.stdout.readline() if proc.stdout else ""
            if not line:
                raise RuntimeError("usacq sim serve did not start")
            lab = work / f"lab_{k + 1}.toml"
            lab.write_text(_lab_toml(json.loads(line)["config"], work / "network", tilt))
            with Session.from_config(lab) as s:
                out = work / "network" / f"sweep_{k + 1:03d}.igs.mha"
                paths.append(Path(s.sweep(plan, output=out, overwrite=True).path))
        finally:
            proc.kill()
            proc.wait(10)
    return paths, time.perf_counter() - t0


def record_in_process(
    tilts: list[float], scene: str, plan: Any, work: Path
) -> tuple[list[Path], float]:
    """The same sweeps on the in-process simulator (with its .gt.npz)."""
    from usacq.acquisition import Session

    t0 = time.perf_counter()
    paths = []
    for k, tilt in enumerate(tilts):
        with Session.simulated(scene, seed=k, output_dir=str(work / "in_process")) as s:
            s.config.plugin_settings.setdefault("normal_align", {}).update(
                {"protocol": "fast", "tilt_deg": tilt}
            )
            out = work / "in_process" / f"sweep_{k + 1:03d}.igs.mha"
            paths.append(Path(s.sweep(plan, output=out, overwrite=True).path))
    return paths, time.perf_counter() - t0


def _f(v: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{digits}f}"


def _pct(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{100 * v:.0f} %"


def main(argv: list[str] | None = None) -> int:
    from bone_eval.tilt_study import tilt_study
    from usacq.acquisition import SweepConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tilts", default="0,10,20")
    p.add_argument("--scene", default="forearm")
    p.add_argument("--length-mm", type=float, default=15.0)
    p.add_argument("--speed-mm-s", type=float, default=5.0)
    p.add_argument("--work", default=str(ROOT / "build" / "real_recordings"))
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "bone_eval_real.md"))
    args = p.parse_args(argv)
    tilts = [float(t) for t in args.tilts.split(",") if t.strip()]
    work = Path(args.work)
    (work / "network").mkdir(parents=True, exist_ok=True)
    (work / "in_process").mkdir(parents=True, exist_ok=True)
    plan = SweepConfig(args.length_mm / 1e3, args.speed_mm_s / 1e3, 5.0)
    load0 = os.getloadavg()[0]
    net, t_net = record_network(tilts, args.scene, plan, work)
    sim, t_sim = record_in_process(tilts, args.scene, plan, work)
    t1 = time.perf_counter()
    res_net = tilt_study(net, "classical", progress=False)  # tilts from the fields
    res_sim = tilt_study(sim, "classical", progress=False)
    t_eval = time.perf_counter() - t1
    result: dict[str, Any] = {
        "benchmark": "bone_eval_real",
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, load {load0:.1f} -> {os.getloadavg()[0]:.1f}",
        "scene": args.scene,
        "sweep": {"length_mm": args.length_mm, "speed_mm_s": args.speed_mm_s, "force_n": 5.0},
        "seconds": {"network": t_net, "in_process": t_sim, "evaluation": t_eval},
        "network": [
            {
                "sweep": s.name,
                "requested_tilt_deg": tilt,
                "tilt_deg": s.tilt_deg,
                "tilt_source": s.tilt_source,
                "ground_truth": s.ground_truth_source,
                "estimated_tilt_deg": s.estimated_tilt_deg,
                "alignment_verdict": s.alignment_verdict,
                "frames": s.evaluated,
                "detection_rate": s.detection_rate,
                "length_mm": s.mean_detected_length_mm,
                "echo": s.mean_echo,
                "confidence": s.mean_confidence,
            }
            for s, tilt in zip(res_net.sweeps, tilts, strict=True)
        ],
        "in_process": [
            {
                "tilt_deg": t.tilt_deg,
                "frames": t.evaluated,
                "with_bone": t.with_bone,
                "no_bone": t.no_bone,
                "at_least_075": t.at_least_075,
                "mean_lambda_c": t.mean_lambda_c,
                "detection_rate": t.detection_rate,
                "length_mm": t.mean_detected_length_mm,
                "echo": t.mean_echo,
                "confidence": t.mean_confidence,
                "estimated_tilt_deg": s.estimated_tilt_deg,
                "measured_tilt_deg": s.measured_tilt_deg,
            }
            for t, s in zip(res_sim.tilts, res_sim.sweeps, strict=True)
        ],
    }
    print(json.dumps(result, indent=1))
    write_table(result, Path(args.out), " ".join(sys.argv[1:]))
    return 0


def write_table(result: dict[str, Any], out: Path, argv: str) -> None:
    cmd = "python benchmarks/real_recordings.py" + (f" {argv}" if argv else "")
    sw = result["sweep"]
    lines = [
        "# bone-eval on recordings without the simulator's ground truth",
        "",
        f"Run on {result['date']} with `{cmd}` ({result['machine']}). Scene "
        f"`{result['scene']}`, linear probe, normal_align's fast alignment then the "
        f"requested out-of-plane tilt, a {sw['length_mm']:g} mm sweep at "
        f"{sw['speed_mm_s']:g} mm/s and {sw['force_n']:g} N per tilt; classical detector. "
        f"Recording {result['seconds']['network']:.0f} s over the network, "
        f"{result['seconds']['in_process']:.0f} s in process; evaluation "
        f"{result['seconds']['evaluation']:.0f} s.",
        "",
        "## Over the network (no .gt.npz; tilt and alignment from the recorded fields)",
        "",
        "Each sweep's tilt is what `bone-eval` read, with where from; `estimated` is the "
        "mean angle of the probe axis to the normal the alignment estimated "
        "(`AlignmentNormal`). The last four columns need no annotation and are **not "
        "lambda_c**. Frames: what the image stream delivered over the loopback network on "
        "the shared machine during the sweep (fewer under load).",
        "",
        "| sweep | requested (deg) | read (deg) | from | ground truth | estimated (deg) "
        "| verdict | frames | detected | length (mm) | echo | confidence |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["network"]:
        lines.append(
            f"| {r['sweep']} | {r['requested_tilt_deg']:g} | {r['tilt_deg']:g} | "
            f"{r['tilt_source']} | {r['ground_truth']} | {_f(r['estimated_tilt_deg'], 1)} | "
            f"{r['alignment_verdict'] or '–'} | {r['frames']} | {_pct(r['detection_rate'])} | "
            f"{_f(r['length_mm'], 1)} | {_f(r['echo'])} | {_f(r['confidence'])} |"
        )
    lines += [
        "",
        "## In process, with the simulator's truth: lambda_c beside what needs none",
        "",
        "`bone / none`: frames with and without bone on the image plane in the "
        "simulator's truth (a sweep can leave the bone); lambda_c is over the former, what "
        "needs no annotation over all frames. `estimated`: as above, from the recorded "
        "fields.",
        "",
        "| tilt (deg) | frames | bone / none | lambda_c >= 0.75 | mean lambda_c | detected "
        "| length (mm) | echo | confidence | estimated (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["in_process"]:
        lines.append(
            f"| {r['tilt_deg']:g} | {r['frames']} | {r['with_bone']} / {r['no_bone']} | "
            f"{_pct(r['at_least_075'])} | "
            f"{_f(r['mean_lambda_c'])} | {_pct(r['detection_rate'])} | {_f(r['length_mm'], 1)} "
            f"| {_f(r['echo'])} | {_f(r['confidence'])} | {_f(r['estimated_tilt_deg'], 1)} |"
        )
    lines.append("")
    out.write_text("\n".join(lines), encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
