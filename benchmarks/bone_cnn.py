"""CNN bone detector benchmark: inference speed on 2 CPU threads, accuracy vs the classical detector.

Run::

    python benchmarks/bone_cnn.py [--out docs/results/bone_cnn.md] [--frames 200]
                                  [--repeats 7] [--no-active]

Prints JSON to stdout; with ``--out`` also writes the markdown report.

Speed: 256 x 256 frames of the held-out set, ``torch.set_num_threads(2)``, batch 1
(``detect``) and batch 16 (``detect_batch``), for the network alone and for the whole
detector (resize, network, surface extraction). Timings are medians of ``--repeats``
runs; each is also given as a ratio to a baseline timed in the same process on the same
input: one plain ``torch.nn.Conv2d(1, 16, 3)`` over the 256 x 256 frame (the first layer
of a conventional full-resolution U-Net), so the ratios survive a busy machine better
than the absolute numbers. OpenMP threads sleep while waiting (``OMP_WAIT_POLICY=
PASSIVE``, what ``bone_eval.cnn`` sets); unless ``--no-active``, the speed part is also
run in a child process with spinning threads (``ACTIVE``, the OpenMP default) to show
what the policy is worth on a shared machine.

Accuracy (``bone_eval.metrics.surface_scores``, 1 mm tolerance; micro-averaged over
columns, frame-mean F1, symmetric mean surface distance; lambda_c of eq. 1) of the CNN
and of ``bone_eval.detectors.ClassicalDetector`` on the evaluation sets of
``usacq.train_cnn.build_sets`` (read from the training run's cache when present):
``heldout`` (the training distribution, unseen poses and tissue), ``robustness``
(``usacq.datasets`` ``bone_heldout``: convex probe, gain outside the training range,
unseen speckle seeds) and ``micro_convex`` (a third probe), with F1 per tilt bin.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# Run as a script, this folder is sys.path[0]: keep benchmarks/bone_eval.py (another
# benchmark) from shadowing the bone_eval package.
if sys.path and os.path.realpath(sys.path[0]) == os.path.dirname(os.path.realpath(__file__)):
    sys.path.pop(0)

import argparse
import json
import math
import platform
import subprocess
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bone_eval import metrics
from bone_eval.cnn import CNNDetector, count_parameters, normalise
from usacq.train_cnn import SimulatedSet, build_sets

TILT_BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 20.0), (20.0, 25.0), (25.0, 30.5))
TARGET_FPS = 50.0
#: Detectors of a set entry, in report order (``cnn_compare`` only with ``--compare``).
REPORTED = ("cnn", "cnn_compare", "classical")


def _median_time(fn: Any, repeats: int) -> float:
    fn()  # warm-up (primitive creation)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def macs(model: torch.nn.Module, shape: tuple[int, int]) -> int:
    """Multiply-accumulates of one forward pass of a (1, 1, H, W) input (conv layers)."""
    total = 0

    def hook(mod: torch.nn.Module, inp: Any, out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(mod, torch.nn.ConvTranspose2d):
            k = mod.kernel_size[0] * mod.kernel_size[1]
            total += inp[0].numel() * mod.out_channels * k // mod.groups
        elif isinstance(mod, torch.nn.Conv2d):
            k = mod.kernel_size[0] * mod.kernel_size[1]
            total += out.numel() * mod.in_channels * k // mod.groups

    hs = [m.register_forward_hook(hook) for m in model.modules()]
    with torch.inference_mode():
        model(torch.zeros(1, 1, *shape))
    for h in hs:
        h.remove()
    return total


def speed(images: np.ndarray, repeats: int, threads: int = 2) -> dict[str, Any]:
    """Frames/s of the network and the detector at batch 1 and 16, and the baseline."""
    det = CNNDetector(device="cpu", num_threads=threads)
    torch.set_num_threads(threads)
    base = torch.nn.Conv2d(1, 16, 3, padding=1).eval()
    out: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "memory_format": str(det.memory_format),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_average_start": list(os.getloadavg()),
        "parameters": count_parameters(det.model),
        "gmac_per_frame": macs(det.model, (256, 256)) / 1e9,
        "baseline": "torch.nn.Conv2d(1, 16, 3, padding=1) on the same (B, 1, 256, 256) input",
    }
    for b in (1, 16):
        frames = np.ascontiguousarray(images[:b])
        x = normalise(frames).to(memory_format=det.memory_format)
        with torch.inference_mode():
            t_net = _median_time(lambda x=x: det.model(x), repeats)
            t_base = _median_time(lambda x=x: base(x), repeats)
        if b == 1:
            t_det = _median_time(lambda f=frames: det.detect(f[0], (1.5e-4, 1.5625e-4)), repeats)
        else:
            t_det = _median_time(lambda f=frames: det.detect_batch(f, (1.5e-4, 1.5625e-4)), repeats)
        out[f"batch{b}"] = {
            "network_fps": b / t_net,
            "detector_fps": b / t_det,
            "baseline_fps": b / t_base,
            "network_ms_per_frame": 1e3 * t_net / b,
            "detector_ms_per_frame": 1e3 * t_det / b,
            "baseline_ms_per_frame": 1e3 * t_base / b,
            "network_x_baseline": t_net / t_base,
            "detector_x_baseline": t_det / t_base,
        }
    out["load_average_end"] = list(os.getloadavg())
    if torch.cuda.is_available():  # pragma: no cover - no GPU on the development machine
        gdet = CNNDetector(device="cuda")
        frames = np.ascontiguousarray(images[:16])
        gdet.detect_batch(frames, (1.5e-4, 1.5625e-4))
        torch.cuda.synchronize()
        t = _median_time(lambda: (gdet.detect_batch(frames, (1.5e-4, 1.5625e-4)), torch.cuda.synchronize()), repeats)
        out["cuda_batch16_detector_fps"] = 16 / t
        out["cuda_device"] = torch.cuda.get_device_name(0)
    return out


# --------------------------------------------------------------------------- accuracy


def _tilt(meta: dict[str, Any]) -> float:
    if "tilt_deg" in meta:
        return float(meta["tilt_deg"])
    return math.hypot(float(meta.get("out_of_plane_deg", 0.0)), float(meta.get("in_plane_deg", 0.0)))


def _micro(scores: list[metrics.SurfaceScores]) -> dict[str, float | None]:
    det = sum(s.detected for s in scores)
    tru = sum(s.truth for s in scores)
    p = sum(s.precision * s.detected for s in scores if s.detected) / det if det else math.nan
    r = sum(s.recall * s.truth for s in scores if s.truth) / tru if tru else math.nan
    f1 = 2 * p * r / (p + r) if det and tru and p + r > 0 else 0.0
    msd = [s.mean_distance_mm for s in scores if math.isfinite(s.mean_distance_mm)]
    f1s = [s.f1 for s in scores if math.isfinite(s.f1)]

    def fin(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {
        "precision": fin(p),
        "recall": fin(r),
        "f1": fin(f1),
        "frame_mean_f1": fin(float(np.mean(f1s))) if f1s else None,
        "mean_distance_mm": fin(float(np.mean(msd))) if msd else None,
    }


def accuracy(name: str, data: SimulatedSet, rows: np.ndarray, seconds: float) -> dict[str, Any]:
    scores = [metrics.surface_scores(rows[i], data.rows[i], data.spacing[i]) for i in range(len(data))]
    lam = [metrics.lambda_c(rows[i], data.masks[i]) for i in range(len(data))]
    lam_ok = [v for v in lam if math.isfinite(v)]
    out: dict[str, Any] = {
        "detector": name,
        "frames": len(data),
        **_micro(scores),
        "mean_lambda_c": float(np.mean(lam_ok)) if lam_ok else None,
        "false_frames": int(
            sum(1 for s in scores if s.truth == 0 and s.detected > 0)
        ),  # frames without bone where something was detected
        "ms_per_frame": 1e3 * seconds / max(len(data), 1),
    }
    if data.meta:
        tilts = np.array([_tilt(m) for m in data.meta])
        by = {}
        for lo, hi in TILT_BINS:
            idx = np.flatnonzero((tilts >= lo) & (tilts < hi))
            if idx.size:
                by[_bin(lo, hi)] = {"frames": int(idx.size), **_micro([scores[i] for i in idx])}
        out["by_tilt_deg"] = by
    return out


def _bin(lo: float, hi: float) -> str:
    return f"{lo:g}-{math.floor(hi):g}"


def evaluate(
    sets: dict[str, tuple[SimulatedSet, dict[str, Any]]], compare: Path | None = None
) -> dict[str, Any]:
    det = CNNDetector(device="cpu")
    other = CNNDetector(device="cpu", weights=compare) if compare is not None else None
    try:
        from bone_eval.detectors import ClassicalDetector

        classical: Any = ClassicalDetector()
    except ImportError:
        classical = None
    res: dict[str, Any] = {}
    for key, (data, info) in sets.items():
        t0 = time.perf_counter()
        rows = det.detect_batch(data.images, data.spacing)
        t_cnn = time.perf_counter() - t0
        entry = {"set": info, "with_bone": int(np.isfinite(data.rows).any(axis=1).sum()),
                 "cnn": accuracy("cnn", data, rows, t_cnn)}
        if classical is not None:
            t0 = time.perf_counter()
            crow = np.stack([classical.detect(data.images[i], tuple(data.spacing[i])) for i in range(len(data))])
            entry["classical"] = accuracy("classical", data, crow, time.perf_counter() - t0)
        if other is not None:
            t0 = time.perf_counter()
            orow = other.detect_batch(data.images, data.spacing)
            entry["cnn_compare"] = accuracy("cnn_compare", data, orow, time.perf_counter() - t0)
        res[key] = entry
    return res


# --------------------------------------------------------------------------- report


def _fmt(v: Any, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(res: dict[str, Any], argv: list[str]) -> str:
    sp, env = res["speed"], res["environment"]
    lines = [
        "# CNN bone detector benchmark",
        "",
        f"Run on {env['date']} with `python benchmarks/bone_cnn.py {' '.join(argv)}` "
        f"({env['machine']}, {env['cpu']}, {env['cpus']} CPUs, Python {env['python']}, torch "
        f"{env['torch']}; shared machine, 1-min load average {sp['load_average_start'][0]:.1f} at "
        f"the start of the speed runs and {sp['load_average_end'][0]:.1f} at their end).",
        "",
        f"Model: U-Net, {sp['parameters']:,} parameters, {sp['gmac_per_frame']:.3f} GMAC per "
        "256 x 256 frame (stride-2 stem, 4 levels of 8-64 channels, 128-channel bottleneck; "
        f"batch norm folded at load). Weights: `bone_eval/weights/unet_bone.pt`, "
        f"{env['weights_bytes'] / 1e6:.2f} MB.",
        "",
        "## Inference speed, 256 x 256, CPU, 2 threads",
        "",
        f"Baseline: {sp['baseline']}, timed in the same process. Medians of {env['repeats']} runs.",
        "`detector` = resize check + network + surface extraction (the `detect` / `detect_batch` "
        "call); `network` = the forward pass alone.",
        "",
        "| OMP wait policy | batch | network frames/s | detector frames/s | target | baseline frames/s | network x baseline | detector x baseline |",
        "|---|---|---|---|---|---|---|---|",
    ]
    runs = [("PASSIVE (default of bone_eval.cnn)", sp)]
    if res.get("speed_active"):
        runs.append(("ACTIVE (OpenMP default)", res["speed_active"]))
    for label, s in runs:
        for b in (1, 16):
            r = s[f"batch{b}"]
            ok = "met" if r["detector_fps"] >= TARGET_FPS else "missed"
            lines.append(
                f"| {label} | {b} | {r['network_fps']:.1f} | {r['detector_fps']:.1f} | >= 50 ({ok}) | "
                f"{r['baseline_fps']:.1f} | {r['network_x_baseline']:.2f} | {r['detector_x_baseline']:.2f} |"
            )
    if "cuda_batch16_detector_fps" in sp:
        lines += ["", f"CUDA ({sp['cuda_device']}): {sp['cuda_batch16_detector_fps']:.0f} frames/s at batch 16."]
    lines += [
        "",
        "## Accuracy: CNN vs classical",
        "",
        "Surface scores of `bone_eval.metrics.surface_scores` (a point within 1 mm of the other "
        "curve is matched): precision / recall micro-averaged over all columns of the set, F1 of "
        "those, the mean of the per-frame F1, the symmetric mean surface distance (mm, frames "
        "where both curves exist), the mean lambda_c (eq. 1) over frames with bone, and the "
        "frames without bone where something was detected. Ground truth: the centre of the "
        "annotated (visible) bone band per column.",
        "",
        "| set | frames (with bone) | detector | precision | recall | F1 | frame-mean F1 | mean distance (mm) | lambda_c | false frames | ms/frame |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, e in res["accuracy"].items():
        for name in REPORTED:
            if name not in e:
                continue
            a = e[name]
            lines.append(
                f"| {key} | {a['frames']} ({e['with_bone']}) | {name} | {_fmt(a['precision'])} | "
                f"{_fmt(a['recall'])} | **{_fmt(a['f1'])}** | {_fmt(a['frame_mean_f1'])} | "
                f"{_fmt(a['mean_distance_mm'], 2)} | {_fmt(a['mean_lambda_c'])} | {a['false_frames']} | "
                f"{a['ms_per_frame']:.1f} |"
            )
    if res.get("compare"):
        lines += [
            "",
            f"`cnn_compare`: the same network with the weights `{res['compare']}`, on the same "
            "frames.",
        ]
    lines += ["", "F1 by tilt of the probe from the bone-facing pose (deg):", ""]
    bins = [_bin(lo, hi) for lo, hi in TILT_BINS]
    lines += ["| set | detector | " + " | ".join(bins) + " |", "|---|---|" + "---|" * len(bins)]
    for key, e in res["accuracy"].items():
        for name in REPORTED:
            by = e.get(name, {}).get("by_tilt_deg")
            if not by:
                continue
            cells = [
                f"{_fmt(by[b]['f1'])} ({by[b]['frames']})" if b in by else "-" for b in bins
            ]
            lines.append(f"| {key} | {name} | " + " | ".join(cells) + " |")
    lines += ["", "Sets:", ""]
    for key, e in res["accuracy"].items():
        info = {k: v for k, v in e["set"].items() if k in ("source", "name", "seed", "probes", "speckle_seeds", "gain_db", "seed_block")}
        lines.append(f"* `{key}`: {json.dumps(info)}")
    lines += [
        "",
        "`heldout` is the training distribution (linear probe; forearm, upper arm, leg, lower "
        "back) with other poses and tissue seeds; `robustness` is the `usacq.datasets` held-out "
        "split (convex C5-2 probe, gains 6-12 dB from nominal, disjoint speckle seeds); "
        "`micro_convex` a third probe no set trains on (20 mm radius, 6.5 MHz, gains 7-10 dB "
        "from nominal, phantoms included). The training report with the loss curve is "
        "`bone_eval/weights/unet_bone.json`.",
        "",
    ]
    return "\n".join(lines)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="markdown report")
    ap.add_argument("--frames", type=int, default=200, help="frames per evaluation set")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--cache", type=Path, default=Path("build/bone_cnn"))
    ap.add_argument("--no-active", action="store_true", help="skip the ACTIVE wait-policy run")
    ap.add_argument("--speed-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument(
        "--compare", type=Path, default=None,
        help="another CNN weights file scored on the same sets (e.g. an earlier release)",
    )
    a = ap.parse_args(args)
    sets = build_sets(1, a.frames, 0, a.cache, workers=2, progress=False, train=False)
    images = sets["heldout"][0].images
    sp = speed(images, a.repeats)
    if a.speed_only:
        print(json.dumps(sp))
        return 0
    res: dict[str, Any] = {"speed": sp}
    if not a.no_active:
        env = {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}
        cmd = [sys.executable, __file__, "--speed-only", "--frames", str(a.frames),
               "--repeats", str(a.repeats), "--cache", str(a.cache)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        res["speed_active"] = json.loads(proc.stdout) if proc.returncode == 0 else None
    res["accuracy"] = evaluate(sets, a.compare)
    res["compare"] = str(a.compare) if a.compare is not None else None
    from bone_eval import cnn

    res["environment"] = {
        "date": date.today().isoformat(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "cpu": _cpu_name(),
        "cpus": os.cpu_count(),
        "repeats": a.repeats,
        "weights_bytes": len(cnn._resource_path().read_bytes()),
    }
    print(json.dumps(res, indent=2))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(markdown(res, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
