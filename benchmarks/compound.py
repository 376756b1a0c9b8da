"""Volume reconstruction speed, memory and geometry (``usacq.compound``).

Run::

    python benchmarks/compound.py                     # speed + geometry, writes docs/results/compound.md
    python benchmarks/compound.py --frames 300 --reference-frames 2 --no-write

Speed: a synthetic sweep of 640 x 480 uint8 frames (0.06 x 0.083 mm pixels, 38.4 x 40 mm,
tilted 10 deg, 0.2 mm between frames) into a 0.3 mm grid; each engine and method runs in
its own process (so its peak memory is its own), after a warm-up (numba compiles once,
cached on disk), and is compared in the same run with a plain per-pixel reference (a
Python loop over every pixel: transform, round, accumulate) on a few frames, which also
checks that the engine gives the same voxels.  Geometry: the simulated tilt-study sweep
(``usacq datasets make tilt_study_forearm_linear``, generated if absent) compounded; the
bone surface taken from the volume against the scene's true bone mesh; and a phantom
point grid.  JSON on stdout, markdown in ``docs/results/compound.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
H, W = 480, 640
PIXEL = (0.06e-3, 40e-3 / 480)
STEP = 0.2e-3


def _poses(n: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = np.tile(np.eye(4), (n, 1, 1))
    r = Rotation.from_euler("xyz", [180.0 + 10.0, 4.0, 2.0], degrees=True).as_matrix()
    i2p = np.array([[1.0, 0, 0, -0.0192], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
    for i in range(n):
        p = np.eye(4)
        p[:3, :3] = r
        p[:3, 3] = [0.40, 0.02 + i * STEP, 0.12]
        out[i] = p @ i2p
    return out


def synthetic_sweep(n: int) -> Any:
    from usacq.io.sequence import SequenceHeader, TrackedFrame, TrackedSequence

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(n, H, W), dtype=np.uint8)
    poses = _poses(n)
    frames = tuple(
        TrackedFrame(images[i], 0.05 * i, i, transforms={"ImageToReference": poses[i]})
        for i in range(n)
    )
    return TrackedSequence(SequenceHeader(element_spacing=PIXEL), images, frames)


def reference_per_pixel(seq: Any, grid: Any, frames: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Plain per-pixel PNN mean over the first ``frames`` frames: (s per frame, sum, count)."""
    s = np.zeros(grid.shape)
    c = np.zeros(grid.shape)
    o = np.asarray(grid.origin)
    t0 = time.perf_counter()
    for f in seq.frames[:frames]:
        m = f.transforms["ImageToReference"]
        img = f.image
        for r in range(H):
            for col in range(W):
                p = m @ np.array([col * PIXEL[0], r * PIXEL[1], 0.0, 1.0])
                ijk = np.floor((p[:3] - o) / grid.spacing + 0.5).astype(int)
                if np.all(ijk >= 0) and np.all(ijk < grid.shape):
                    s[tuple(ijk)] += img[r, col]
                    c[tuple(ijk)] += 1
    return (time.perf_counter() - t0) / frames, s, c


def reference_per_pixel_linear(
    seq: Any, grid: Any, frames: int
) -> tuple[float, np.ndarray, np.ndarray]:
    """Plain per-pixel trilinear splatting (MEAN) over the first ``frames`` frames:
    (s per frame, weighted sum, weight sum)."""
    s = np.zeros(grid.shape)
    c = np.zeros(grid.shape)
    o = np.asarray(grid.origin)
    n0, n1, n2 = grid.shape
    t0 = time.perf_counter()
    for f in seq.frames[:frames]:
        m = f.transforms["ImageToReference"]
        img = f.image
        for r in range(H):
            for col in range(W):
                p = m @ np.array([col * PIXEL[0], r * PIXEL[1], 0.0, 1.0])
                x, y, z = ((p[:3] - o) / grid.spacing).tolist()
                i0, j0, k0 = math.floor(x), math.floor(y), math.floor(z)
                ax, ay, az = x - i0, y - j0, z - k0
                v = float(img[r, col])
                for di, wx in ((0, 1.0 - ax), (1, ax)):
                    for dj, wy in ((0, 1.0 - ay), (1, ay)):
                        for dk, wz in ((0, 1.0 - az), (1, az)):
                            i, j, k = i0 + di, j0 + dj, k0 + dk
                            wt = wx * wy * wz
                            if wt > 0 and 0 <= i < n0 and 0 <= j < n1 and 0 <= k < n2:
                                s[i, j, k] += wt * v
                                c[i, j, k] += wt
    return (time.perf_counter() - t0) / frames, s, c


def worker(args: argparse.Namespace) -> dict[str, Any]:
    """One engine/method in this process: warm-up, timed run, peak memory."""
    import tracemalloc

    from usacq.compound import compound

    if args.threads:
        try:
            import torch

            torch.set_num_threads(args.threads)
        except ImportError:
            pass
    seq = synthetic_sweep(args.frames)
    kw: dict[str, Any] = dict(
        spacing=3e-4,
        method=args.method,
        engine=args.engine,
        fan=None,
        threads=args.cpu_threads or None,
        image_frame="Image",
        reference_frame="Reference",
    )
    compound(synthetic_sweep(4), **kw)  # warm-up: numba cache / torch kernels
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    c0 = time.process_time()
    t0 = time.perf_counter()
    vol = compound(seq, **kw)
    wall = time.perf_counter() - t0
    splat = [vol.report.seconds]
    walls = [wall]
    cpus = [time.process_time() - c0]
    for _ in range(args.repeats - 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        again = compound(seq, **kw)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        splat.append(again.report.seconds)
        del again
    splat_s, wall = float(np.median(splat)), float(np.median(walls))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out: dict[str, Any] = {
        "engine": args.engine,
        "cpu_threads": args.cpu_threads if args.engine == "numpy" else args.threads,
        "device": vol.report.device,
        "method": args.method,
        "frames": args.frames,
        "grid": list(vol.grid.shape),
        "voxels": vol.grid.n_voxels,
        "repeats": args.repeats,
        "splat_s": splat_s,
        "splat_s_all": splat,
        "frames_per_s": args.frames / splat_s,
        "wall_s": wall,
        "frames_per_s_wall": args.frames / wall,
        "cpu_s": float(np.median(cpus)),
        "frames_per_cpu_s": args.frames / float(np.median(cpus)),
        "tracemalloc_peak_mb": peak / 2**20,
        "maxrss_growth_mb": max(rss1 - rss0, 0) / 1024.0,
        "maxrss_mb": rss1 / 1024.0,
        "input_mb": seq.images.nbytes / 2**20,
    }
    if args.engine == "numpy" and args.cpu_threads == 1:
        # 1 and 2 threads alternately, so that both see the same load from other work.
        inter: dict[str, list[float]] = {"1": [], "2": []}
        for _ in range(args.interleave):
            for th in (1, 2):
                r = compound(seq, **{**kw, "threads": th})
                inter[str(th)].append(args.frames / r.report.seconds)
        out["interleaved_frames_per_s"] = inter
        out["load_during"] = os.getloadavg()[0]
    if args.engine == "torch":
        # the CPU engine on the same frames: the same volume, voxel by voxel
        kw_np: dict[str, Any] = {**kw, "engine": "numpy", "threads": None}
        ref_np = compound(seq, **kw_np)
        out["numpy_same_voxels"] = bool(np.array_equal(ref_np.alpha > 0, vol.alpha > 0))
        out["numpy_max_abs_diff"] = float(np.abs(ref_np.values - vol.values).max())
    if args.reference_frames:
        ref_fn = reference_per_pixel if args.method == "pnn" else reference_per_pixel_linear
        per, s, c = ref_fn(seq, vol.grid, args.reference_frames)
        sub = compound(
            seq.frames[: args.reference_frames], grid=vol.grid, element_spacing=PIXEL, **kw
        )
        k = c > 0
        ref = np.zeros(vol.grid.shape)
        ref[k] = s[k] / c[k]
        # A pixel on the grid's edge may give a corner a weight of 1e-15 in one
        # implementation and none in the other (the position's last bit): such voxels are
        # counted apart, and values are compared where the reference weight is not tiny.
        odd = (sub.alpha > 0) != k
        solid = c > 1e-9
        out["reference_s_per_frame"] = per
        out["reference_frames_per_s"] = 1.0 / per
        out["speedup_vs_reference"] = out["frames_per_s"] / out["reference_frames_per_s"]
        out["reference_max_abs_diff"] = float(np.abs(sub.values - ref)[solid].max())
        out["reference_edge_voxels"] = int(odd.sum())
        out["reference_same_voxels"] = bool(not np.any(odd & solid))
    return out


def geometry(data: Path) -> dict[str, Any]:
    from tests.compound import phantoms as ph
    from usacq import datasets
    from usacq.compound import compound
    from usacq.io.sequence import read_sequence
    from usacq.registration import bone_points_from_volume, surface_distance

    folder = data / "tilt_study_forearm_linear"
    if not (folder / "manifest.json").exists():
        datasets.make("tilt_study_forearm_linear", data)
    man = json.loads((folder / "manifest.json").read_text())
    bone = datasets.study_scene("forearm", man["parameters"]["placement"]).bone_meshes()["radius"]
    out: dict[str, Any] = {"bone_surface": []}
    for tilt in (0, 10, 20):
        seq = read_sequence(folder / f"forearm_tilt{tilt:02d}.igs.mha")
        m = seq[0].transforms["ProbeToReference"] @ seq[0].transforms["ImageToProbe"]
        for method, crit in (("pnn", "peak"), ("linear", "peak"), ("linear", "shadow")):
            vol = compound(seq, spacing=3e-4, method=method)  # type: ignore[arg-type]
            bp = bone_points_from_volume(vol, m[:3, 1], criterion=crit)
            d = surface_distance(bp.points, bone)
            out["bone_surface"].append(
                {
                    "tilt_deg": tilt,
                    "method": method,
                    "criterion": crit,
                    "points": int(bp.points.shape[0]),
                    "mean_mm": d["mean"] * 1e3,
                    "rms_mm": d["rms"] * 1e3,
                    "mean_voxels": d["mean"] / 3e-4,
                }
            )
    c = ph.sweep_centre()
    pts = c + np.array([[-1, -1, -1], [1, 1, 0.5], [1, -1, 0], [-1, 1, 1]]) * 1e-3
    errs = {}
    for method in ("pnn", "linear"):
        vol = compound(ph.sweep(ph.point_grid(pts)), spacing=3e-4, method=method)  # type: ignore[arg-type]
        e = []
        for p in pts:
            ijk = np.round(vol.grid.to_index(p)).astype(int)
            sub = np.zeros(vol.values.shape, dtype=bool)
            sub[tuple(slice(k - 3, k + 4) for k in ijk)] = True
            sel = sub & (vol.values > 0)
            w = vol.values[sel].astype(float)
            q = vol.grid.to_reference((np.argwhere(sel) * w[:, None]).sum(0) / w.sum())
            e.append(float(np.linalg.norm(q - p)) / 3e-4)
        errs[method] = {"max_voxels": max(e), "mean_voxels": float(np.mean(e))}
    out["phantom_points"] = errs
    return out


def _thread_note(res: dict[str, Any]) -> str:
    parts = []
    for r in res["speed"]:
        inter = r.get("interleaved_frames_per_s")
        if not inter:
            continue
        a, b = np.array(inter["1"]), np.array(inter["2"])
        parts.append(
            f"numpy {r['method']} gave {np.median(a):.0f} frames/s with 1 thread "
            f"(range {a.min():.0f}-{a.max():.0f}) and {np.median(b):.0f} with 2 "
            f"(range {b.min():.0f}-{b.max():.0f}): {np.median(b) / np.median(a):.2f}x"
        )
    if not parts:
        return ""
    return (
        f"The rows above ran one after the other while the host's load from other work "
        f"changed (load average {res['load']:.1f} at the start, {res['load_end']:.1f} at the "
        "end, on 2 cores), so their ratios say little. Run alternately in one process, "
        f"{len(a)} times each, " + "; ".join(parts) + "."
    )


def _markdown(res: dict[str, Any], argv: list[str]) -> str:
    rows = []
    for r in res["speed"]:
        ref = r.get("speedup_vs_reference")
        rows.append(
            f"| {r['engine']} ({r['device']}, {r['cpu_threads']} thread{'s' if r['cpu_threads'] != 1 else ''}) | "
            f"{r['method']} | {r['frames']} | {r['frames_per_s']:.0f} | "
            f"{r['frames_per_s_wall']:.0f} | {r['frames_per_cpu_s']:.0f} | "
            + (f"{ref:.0f}x ({r['reference_frames_per_s']:.2f} frames/s)" if ref else "-")
            + f" | {r['tracemalloc_peak_mb']:.0f} | {r['maxrss_growth_mb']:.0f} |"
        )
    g = res["geometry"]
    geo = [
        f"| {b['tilt_deg']} | {b['method']} | {b['criterion']} | {b['points']} | {b['mean_mm']:.3f} | "
        f"{b['mean_voxels']:.2f} | {b['rms_mm']:.3f} |"
        for b in g["bone_surface"]
    ]
    pp = g["phantom_points"]
    s0 = res["speed"][0]
    return "\n".join(
        [
            "# Volume reconstruction: speed, memory, geometry",
            "",
            f"Measured {res['date']} on {res['machine']} ({res['cpus']} CPUs, shared with other "
            f"work; load average {res['load']:.1f} at the start), usacq {res['version']}, "
            f"numpy {res['numpy']}, numba {res['numba']}, torch {res['torch']}. No GPU was "
            "available for this run: the torch engine is timed on the CPU only.",
            "",
            "Reproduce: `" + " ".join(["python", "benchmarks/compound.py", *argv]) + "`",
            "",
            "## Speed and memory",
            "",
            f"{s0['frames']} synthetic 640 x 480 uint8 frames (0.06 x 0.083 mm pixels, tilted "
            f"10 deg, 0.2 mm apart) into a 0.3 mm grid of {s0['grid'][0]} x {s0['grid'][1]} x "
            f"{s0['grid'][2]} voxels ({s0['voxels'] / 1e6:.1f} M), from memory "
            f"({s0['input_mb']:.0f} MB of frames). Each engine in its own process after a "
            "warm-up. *splat* is the reconstruction pass; *call* the whole `compound()` "
            "(placing the frames, bounds, fan search, finishing); *frames per CPU-second* "
            "divides by the process's CPU time instead of the wall time, which on a host "
            "shared with other work says what the engine gets out of the CPU it is given. "
            "The per-pixel references are plain Python loops over every pixel (transform, "
            "round and accumulate for PNN; transform, eight trilinear weights and accumulate "
            "for linear), run in the same process on the first frames; they give the same "
            "voxels as the engine (checked: same coverage "
            + ", ".join(
                f"{r['method']} {'yes' if r['reference_same_voxels'] else 'NO'} "
                f"({r.get('reference_edge_voxels', 0)} voxels with a weight below 1e-9 in "
                f"one and none in the other), max |difference| {r['reference_max_abs_diff']:.2g}"
                for r in res["speed"]
                if "reference_same_voxels" in r
            )
            + "). The torch engine was checked against the numpy one on its frames: same "
            "coverage "
            + ", ".join(
                f"{r['method']} {'yes' if r['numpy_same_voxels'] else 'NO'}, max |difference| "
                f"{r['numpy_max_abs_diff']:.2g}"
                for r in res["speed"]
                if "numpy_same_voxels" in r
            )
            + ". "
            "The numpy engine ran with 1 thread (its default) and with 2 (frames alternating "
            "between two accumulator sets); each numpy row is the median of "
            f"{s0.get('repeats', 1)} runs; torch was given 2 threads, on fewer frames (it is slow on a "
            "CPU; it is meant for a GPU).",
            "",
            "| engine | method | frames | frames/s (splat) | frames/s (call) | frames per CPU-second (call) | "
            "vs per-pixel reference (splat) | tracemalloc peak, MB | max RSS growth, MB |",
            "|---|---|---|---|---|---|---|---|---|",
            *rows,
            "",
            _thread_note(res),
            "",
            *(
                [
                    f"At a load average of {res['load']:.0f} on 2 cores the engines got a "
                    "small, changing share of a core: the wall-time columns measure the host's "
                    "other work as much as the engine, the CPU-second column what the engine "
                    "does with the CPU it gets (itself slowed by the other work's use of the "
                    "caches and the cores' second hardware threads).",
                    "",
                ]
                if res["load"] > 4
                else []
            ),
            "tracemalloc counts numpy's allocations (the accumulators, two float64 volumes, "
            "and the output); torch's own allocator is not traced, so for torch the RSS "
            "growth is the figure. The frames themselves (input) are not counted in either.",
            "",
            "## Geometry",
            "",
            "The simulated tilt-study sweeps (forearm, linear probe, 195 frames, exact poses) "
            "compounded at 0.3 mm; the bone surface taken from the volume along the beam "
            "(`bone_points_from_volume`: *peak*, the brightest measured sample per line above "
            "the 99th percentile; *shadow*, where the acoustic shadow starts) against the "
            "scene's true radius mesh. From 10 deg on the simulated bone echo has faded (its "
            "shadow remains): *peak* then finds the skin line, *shadow* the shadow's edge.",
            "",
            "| tilt, deg | method | criterion | surface points | mean distance, mm | in voxels | RMS, mm |",
            "|---|---|---|---|---|---|---|",
            *geo,
            "",
            "Phantom point grid (4 points, `tests/compound/phantoms.py`), the centroid of each "
            "compounded point against the truth: PNN max "
            f"{pp['pnn']['max_voxels']:.2f} voxel (mean {pp['pnn']['mean_voxels']:.2f}), "
            f"linear max {pp['linear']['max_voxels']:.2f} (mean "
            f"{pp['linear']['mean_voxels']:.2f}).",
            "",
            "## Targets",
            "",
            *res["targets"],
            "",
        ]
    )


def _targets(res: dict[str, Any]) -> list[str]:
    speed, geo = res["speed"], res["geometry"]
    npnn = next(
        r for r in speed if (r["engine"], r["method"], r["cpu_threads"]) == ("numpy", "pnn", 1)
    )
    speed_linear = next(
        r for r in speed if (r["engine"], r["method"], r["cpu_threads"]) == ("numpy", "linear", 1)
    )
    inter = npnn.get("interleaved_frames_per_s", {"1": [npnn["frames_per_s"]], "2": [0.0]})
    med1, med2 = float(np.median(inter["1"])), float(np.median(inter["2"]))
    il = speed_linear.get(
        "interleaved_frames_per_s", {"1": [speed_linear["frames_per_s"]], "2": [0.0]}
    )
    lin1, lin2 = float(np.median(il["1"])), float(np.median(il["2"]))
    lin_cpu = speed_linear["frames_per_cpu_s"]
    pnn_cpu = npnn["frames_per_cpu_s"]
    bone0 = [b for b in geo["bone_surface"] if b["tilt_deg"] == 0 and b["criterion"] == "peak"]
    load = f"load average {res['load']:.1f} to {res['load_end']:.1f} on its 2 cores"
    return [
        f"* >= 300 frames/s, 640 x 480 into 0.3 mm on 2 cores, PNN: numpy "
        f"{med1:.0f} frames/s with 1 thread, {med2:.0f} with 2 (medians of the alternating "
        f"runs; {pnn_cpu:.0f} frames per CPU-second; {npnn['speedup_vs_reference']:.0f}x the "
        f"per-pixel reference): **{'met' if max(med1, med2) >= 300 else 'not met'}**"
        + ("" if max(med1, med2) >= 300 else f" in wall time on this host ({load})")
        + ".",
        f"* the same, trilinear splatting: numpy {lin1:.0f} frames/s with 1 thread, "
        f"{lin2:.0f} with 2 ({speed_linear['speedup_vs_reference']:.0f}x its per-pixel "
        f"reference), {lin_cpu:.0f} frames per CPU-second with 1 thread: "
        + (
            "**met**."
            if max(lin1, lin2) >= 300
            else (
                f"**not met** in wall time on this host ({load}); "
                + (
                    f"in CPU time one core does {lin_cpu:.0f} frames/s, which a core given "
                    "wholly to it would reach (not measured on an idle host here)."
                    if lin_cpu >= 300
                    else f"not in CPU time either ({lin_cpu:.0f} frames per CPU-second on one core)."
                )
            )
        ),
        "* bone surface within one voxel (mean), 0 deg: "
        + ", ".join(f"{b['method']} {b['mean_voxels']:.2f} voxel" for b in bone0)
        + f": **{'met' if all(b['mean_voxels'] < 1 for b in bone0) else 'not met'}**.",
        f"* phantom point within 0.5 voxel: max {max(v['max_voxels'] for v in geo['phantom_points'].values()):.2f}: "
        f"**{'met' if all(v['max_voxels'] < 0.5 for v in geo['phantom_points'].values()) else 'not met'}**.",
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--reference-frames", type=int, default=2)
    p.add_argument("--reference-frames-linear", type=int, default=1)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--torch-frames", type=int, default=60, help="frames for the torch engine")
    p.add_argument("--cpu-threads", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--repeats", type=int, default=3, help="numpy runs per row (median)")
    p.add_argument(
        "--interleave", type=int, default=5, help="alternating 1- and 2-thread runs (numpy PNN)"
    )
    p.add_argument("--data", default=str(ROOT / "data"))
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "compound.md"))
    p.add_argument("--no-write", action="store_true")
    p.add_argument(
        "--render", metavar="JSON", help="write the markdown of a previous run's JSON output"
    )
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--engine", default="numpy", help=argparse.SUPPRESS)
    p.add_argument("--method", default="pnn", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.render:
        res = json.loads(Path(args.render).read_text())
        res["targets"] = _targets(res)
        Path(args.out).write_text(_markdown(res, res.get("argv", [])))
        return 0
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    import numba
    import torch

    import usacq

    load = os.getloadavg()[0]
    speed = []
    runs = (
        ("numpy", "pnn", 1),
        ("numpy", "pnn", 2),
        ("numpy", "linear", 1),
        ("numpy", "linear", 2),
        ("torch", "pnn", 0),
        ("torch", "linear", 0),
    )
    for engine, method, cpu in runs:
        n = args.frames if engine == "numpy" else args.torch_frames
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            "--engine",
            engine,
            "--method",
            method,
            "--frames",
            str(n),
            "--threads",
            str(args.threads),
            "--cpu-threads",
            str(cpu),
            "--repeats",
            str(args.repeats if engine == "numpy" else 1),
            "--interleave",
            str(args.interleave),
            "--reference-frames",
            str(
                args.reference_frames
                if (engine, method, cpu) == ("numpy", "pnn", 1)
                else (args.reference_frames_linear if (engine, cpu) == ("numpy", 1) else 0)
            ),
        ]
        print(f"compound benchmark: {engine} {method}", file=sys.stderr)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
        if r.returncode != 0:  # say why, and try once more (a shared host runs out of things)
            print(f"compound benchmark: {engine} {method} failed:\n{r.stderr}", file=sys.stderr)
            r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, check=True)
        speed.append(json.loads(r.stdout.strip().splitlines()[-1]))
    print("compound benchmark: geometry", file=sys.stderr)
    geo = geometry(Path(args.data))
    res = {
        "date": date.today().isoformat(),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load": load,
        "version": usacq.__version__,
        "numpy": np.__version__,
        "numba": numba.__version__,
        "torch": torch.__version__,
        "load_end": os.getloadavg()[0],
        "speed": speed,
        "geometry": geo,
        "argv": [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--no-write"],
    }
    res["targets"] = _targets(res)
    print(json.dumps(res, indent=2))
    if not args.no_write:
        Path(args.out).write_text(_markdown(res, argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
