"""CNN bone detector benchmark: held-out image sources, per tilt and depth; inference speed.

Run::

    python benchmarks/bone_cnn.py [--out docs/results/bone_cnn.md] [--frames 96]
                                  [--poses 8] [--repeats 7] [--no-active] [--compare W.pt]

Prints JSON to stdout; with ``--out`` also writes the markdown report.

Accuracy, per image source, of ``get_detector("cnn")`` and ``get_detector("classical")``
(``bone_eval.metrics``: surface precision / recall / F1 at 1 mm, micro over columns,
against the *visible* bone band; lambda_c of eq. 1 against every bone surface on the
plane, visible or not; false detections in the acoustic shadow, more than 2 mm below
the bone in their column; detections in frames without bone). Sources:

* ``sim_heldout``: ``usacq.sim`` in the training distribution (``HELDOUT_SPEC``: unseen
  sweeps and tissue seeds) -- the reference, not a held-out source;
* ``sim_beyond``: ``usacq.sim`` with its physics beyond every training range
  (``BEYOND_SPEC``: centre frequency, gain, dynamic range, speckle size, bone line);
* ``sim_micro_convex``: ``usacq.sim`` with a probe never trained on (``ROBUST_SPEC``);
* ``independent``: ``benchmarks/independent_bmode.py``, another simulator with other
  physics, never trained on (its failures were probed once: no longer blind);
* ``independent_rf``: ``benchmarks/independent_rf.py``, RF scan lines of point
  scatterers, a third physics, never used for training or tuning (the blind source).

Each ``usacq.sim`` source is ``--frames`` random frames (sweeps of the generator) and a
tilt series (``usacq.train_cnn.tilt_series``: ``--poses`` contacts, each untilted and
tilted 5-20 deg in and out of the image plane); each independent source is a tilt series
of ``--poses`` phantoms per angle and axis and a depth series (bone at 5-60 mm, 0 deg).
The echo's own fall with tilt is reported beside lambda_c: the simulator's
``bone_contrast_db`` (mean bone echo over tissue speckle), the independent
simulator's specular amplitude and the RF simulator's reflection law, each as an
amplitude ratio to the untilted frame.

No source but the training distribution's own generator is trained on: training
(``usacq.train_cnn``) never imports ``benchmarks``, and every source here is rendered
from seeds disjoint from the training set's.

Speed: 256 x 256 frames, ``torch.set_num_threads(2)``, batch 1 (``detect``) and 16
(``detect_batch``), the network alone and the whole detector, each also as a ratio to a
baseline timed in the same process (one ``torch.nn.Conv2d(1, 16, 3)`` over the frame);
unless ``--no-active``, also with spinning OpenMP threads (``OMP_WAIT_POLICY=ACTIVE``).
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
import hashlib
import json
import math
import pickle
import platform
import subprocess
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr

from bone_eval import metrics
from bone_eval.cnn import CNNDetector, count_parameters, normalise
from bone_eval.detectors import get_detector
from usacq.train_cnn import (
    BEYOND_SPEC,
    GENERATOR_VERSION,
    HELDOUT_SPEC,
    ROBUST_SPEC,
    DataSpec,
    simulate_set,
    tilt_series,
)

sys.path.append(os.path.dirname(os.path.realpath(__file__)))
import independent_bmode  # noqa: E402 - the held-out simulator next to this file
import independent_rf  # noqa: E402 - the second held-out simulator (RF scan lines)

TARGET_FPS = 50.0
#: A detection this far below the bone (mm) is in its acoustic shadow: past the 1.5 mm
#: annotated band's lower half (0.75 mm) and the 1 mm matching tolerance.
SHADOW_MM = 2.0
TILTS = (0.0, 5.0, 10.0, 15.0, 20.0)
DEPTHS_MM = (5.0, 10.0, 20.0, 30.0, 45.0, 60.0)
DEPTH_BINS = ((0.0, 7.5), (7.5, 15.0), (15.0, 25.0), (25.0, 37.5), (37.5, 52.5), (52.5, 70.0))
#: Detectors, in report order (``cnn_compare`` only with ``--compare``).
REPORTED = ("cnn", "cnn_compare", "classical")
#: ``usacq.sim`` sources: name -> (spec, held out from training).
SIM_SOURCES: dict[str, tuple[DataSpec, bool]] = {
    "sim_heldout": (HELDOUT_SPEC, False),
    "sim_beyond": (BEYOND_SPEC, True),
    "sim_micro_convex": (ROBUST_SPEC, True),
}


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

        def run_cuda() -> None:
            gdet.detect_batch(frames, (1.5e-4, 1.5625e-4))
            torch.cuda.synchronize()

        t = _median_time(run_cuda, repeats)
        out["cuda_batch16_detector_fps"] = 16 / t
        out["cuda_device"] = torch.cuda.get_device_name(0)
    return out


# --------------------------------------------------------------------------- sources


def _record(image: np.ndarray, spacing: Any, mask: np.ndarray, full: np.ndarray,
            meta: dict[str, Any]) -> dict[str, Any]:
    """One evaluation frame; rows and columns of padding (no echo at all) cut off.

    The generator pads a frame shallower than the training grid's 256 rows with zeros;
    a recorded frame has no such padding, and its edge would look like a bright line
    over a shadow to the classical detector.
    """
    lit_r = np.flatnonzero(image.any(axis=1))
    lit_c = np.flatnonzero(image.any(axis=0))
    if lit_r.size and lit_c.size:
        h, w = lit_r[-1] + 1, lit_c[-1] + 1
        image, mask, full = image[:h, :w], mask[:h, :w], full[:h, :w]
    rows = metrics.surface_from_mask(mask)
    return {
        "image": np.ascontiguousarray(image, dtype=np.uint8),
        "spacing": (float(spacing[0]), float(spacing[1])),
        "mask": mask,
        "rows": rows,
        "full_mask": full,
        "full_rows": metrics.surface_from_mask(full),
        # what a detector that finds exactly the visible band scores (eq. 1 counts every
        # bone surface on the plane, visible or not)
        "ceiling_lambda_c": metrics.lambda_c(rows, full) if full.any() else None,
        "meta": meta,
    }


def sim_source(spec: DataSpec, n_frames: int, poses: int, seed: int,
               cache: Path | None) -> list[dict[str, Any]]:
    """Random frames of ``spec`` and its tilt series (echo as dB over tissue)."""
    out = []
    if n_frames > 0:
        data = simulate_set(spec, n_frames, seed, workers=1, progress=False, cache=cache)
        for i in range(len(data)):
            m = data.meta[i]
            out.append(_record(data.images[i], data.spacing[i], data.masks[i], data.masks[i], {
                "part": "random", "in_plane_deg": m["in_plane_deg"],
                "out_of_plane_deg": m["out_of_plane_deg"], "bone_depth_mm": m.get("bone_depth_mm"),
            }))
    for f in tilt_series(spec, TILTS, poses, seed):
        m = f["meta"]
        out.append(_record(f["image"], f["spacing"], f["mask"], f["full_mask"], {
            "part": "tilt", "axis": m["axis"], "tilt_deg": m["tilt_deg"], "pose": m["pose"],
            "bone_depth_mm": m["bone_depth_mm"], "echo_db": f["echo_db"],
        }))
    return out


def independent_source(poses: int, seed: int, module: Any = None) -> list[dict[str, Any]]:
    """Tilt series (in and out of plane) and depth series of an independent simulator.

    ``module``: ``independent_bmode`` (default) or ``independent_rf``; both have
    ``render_set(n, seed, **fixed)`` and frames with ``image, spacing, mask, echo,
    settings.bone_depth_mm``.
    """
    mod = independent_bmode if module is None else module
    out = []
    for axis in ("in_plane", "out_of_plane"):
        for t in TILTS:
            for k, f in enumerate(mod.render_set(poses, seed, **{f"{axis}_deg": t})):
                out.append(_record(f.image, f.spacing, f.mask, f.mask, {
                    "part": "tilt", "axis": axis, "tilt_deg": t, "pose": k,
                    "bone_depth_mm": f.settings.bone_depth_mm, "echo": f.echo,
                }))
    for j, d in enumerate(DEPTHS_MM):
        standoff = 0.0 if d < 8 else 3.0
        if mod is independent_bmode:
            dy = independent_bmode.IndependentSettings().spacing_mm[1]
            size: dict[str, Any] = {
                "shape": (max(256, int(math.ceil((d + 12.0) / dy / 32.0)) * 32), 256)
            }
        else:
            size = {"depth_mm": max(38.4, d + 12.0)}
        frames = mod.render_set(poses, seed + 100 + j, bone_depth_mm=d, standoff_mm=standoff,
                                **size)
        for k, f in enumerate(frames):
            out.append(_record(f.image, f.spacing, f.mask, f.mask, {
                "part": "depth", "tilt_deg": 0.0, "pose": k, "bone_depth_mm": d, "echo": f.echo,
            }))
    return out


# --------------------------------------------------------------------------- scoring


def detect_all(det: Any, frames: list[dict[str, Any]]) -> tuple[list[np.ndarray], float]:
    t0 = time.perf_counter()
    rows = [np.asarray(det.detect(f["image"], f["spacing"]), dtype=np.float64) for f in frames]
    return rows, time.perf_counter() - t0


def _micro(scores: list[metrics.SurfaceScores]) -> dict[str, float | None]:
    det = sum(s.detected for s in scores)
    tru = sum(s.truth for s in scores)
    p = sum(s.precision * s.detected for s in scores if s.detected) / det if det else math.nan
    r = sum(s.recall * s.truth for s in scores if s.truth) / tru if tru else math.nan
    f1 = 2 * p * r / (p + r) if det and tru and p + r > 0 else 0.0

    def fin(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {"precision": fin(p), "recall": fin(r), "f1": fin(f1)}


def _mean(v: list[float]) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def score(frames: list[dict[str, Any]], rows: list[np.ndarray]) -> list[dict[str, Any]]:
    """Per frame: surface scores, lambda_c, shadow detections, false detection."""
    out = []
    for f, r in zip(frames, rows, strict=True):
        s = metrics.surface_scores(r, f["rows"], f["spacing"])
        has_full = bool(f["full_mask"].any())
        out.append({
            "scores": s,
            "lambda_c": metrics.lambda_c(r, f["full_mask"]) if has_full else None,
            "shadow_columns": metrics.shadow_detections(
                r, f["full_rows"], f["spacing"], SHADOW_MM
            ),
            "below_1mm_columns": metrics.shadow_detections(r, f["full_rows"], f["spacing"], 1.0),
            "false_frame": (not f["mask"].any()) and bool(np.isfinite(r).any()),
        })
    return out


def _zero_deg(frames: list[dict[str, Any]]) -> list[int]:
    """Untilted frames with bone on the plane, each once (the tilt series lists them twice)."""
    idx = []
    for i, f in enumerate(frames):
        m = f["meta"]
        if m["part"] == "depth" or (m["part"] == "tilt" and m["tilt_deg"] == 0.0 and (
            m["axis"] == "in_plane"
        )):
            if f["full_mask"].any():
                idx.append(i)
    return idx


def summarise(frames: list[dict[str, Any]], sc: list[dict[str, Any]], seconds: float
              ) -> dict[str, Any]:
    lam = [s["lambda_c"] for s in sc if s["lambda_c"] is not None]
    zero = _zero_deg(frames)
    z_ok = [sc[i]["lambda_c"] >= 0.75 for i in zero if sc[i]["lambda_c"] is not None]
    # the untilted frames whose visible bone lets a detector reach 0.75 at all
    reach = [i for i in zero if (frames[i]["ceiling_lambda_c"] or 0.0) >= 0.75]
    r_ok = [sc[i]["lambda_c"] >= 0.75 for i in reach if sc[i]["lambda_c"] is not None]
    out: dict[str, Any] = {
        "frames": len(frames),
        **_micro([s["scores"] for s in sc]),
        "mean_lambda_c": _mean(lam),
        "zero_deg_frames": len(z_ok),
        "zero_deg_lambda_ge_075": (sum(z_ok) / len(z_ok)) if z_ok else None,
        "zero_deg_visible_ge_075": (len(reach) / len(zero)) if zero else None,
        "zero_deg_reachable_frames": len(r_ok),
        "zero_deg_reachable_lambda_ge_075": (sum(r_ok) / len(r_ok)) if r_ok else None,
        "shadow_columns": int(sum(s["shadow_columns"] for s in sc)),
        "shadow_frames": int(sum(1 for s in sc if s["shadow_columns"] > 0)),
        "below_1mm_columns": int(sum(s["below_1mm_columns"] for s in sc)),
        "false_frames": int(sum(1 for s in sc if s["false_frame"])),
        "frames_without_bone": int(sum(1 for f in frames if not f["mask"].any())),
        "ms_per_frame": 1e3 * seconds / max(len(frames), 1),
    }
    # per tilt and axis (tilt series)
    by_tilt: dict[str, dict[str, Any]] = {}
    for axis in ("in_plane", "out_of_plane"):
        for t in TILTS:
            idx = [i for i, f in enumerate(frames) if f["meta"]["part"] == "tilt"
                   and f["meta"]["axis"] == axis and f["meta"]["tilt_deg"] == t]
            if not idx:
                continue
            by_tilt[f"{axis}:{t:g}"] = {
                "frames": len(idx),
                "mean_lambda_c": _mean([sc[i]["lambda_c"] for i in idx]),
                **_micro([sc[i]["scores"] for i in idx]),
            }
    out["by_tilt"] = by_tilt
    by_depth: dict[str, dict[str, Any]] = {}
    for lo, hi in DEPTH_BINS:
        idx = [i for i, f in enumerate(frames) if f["meta"].get("bone_depth_mm") is not None
               and lo <= f["meta"]["bone_depth_mm"] < hi]
        if idx:
            by_depth[f"{lo:g}-{hi:g}"] = {
                "frames": len(idx),
                "mean_lambda_c": _mean([sc[i]["lambda_c"] for i in idx]),
                **_micro([sc[i]["scores"] for i in idx]),
            }
    out["by_depth_mm"] = by_depth
    return out


def echo_by_tilt(frames: list[dict[str, Any]]) -> dict[str, float | None]:
    """Mean echo amplitude at each tilt over the untilted one's, per axis (tilt series)."""
    out: dict[str, float | None] = {}
    for axis in ("in_plane", "out_of_plane"):
        per_pose: dict[int, dict[float, float]] = {}
        for f in frames:
            m = f["meta"]
            if m["part"] != "tilt" or m["axis"] != axis:
                continue
            if "echo" in m:
                val = float(m["echo"])
            elif m.get("echo_db") is not None:
                val = 10.0 ** (float(m["echo_db"]) / 20.0)
            else:
                continue
            per_pose.setdefault(int(m["pose"]), {})[float(m["tilt_deg"])] = val
        for t in TILTS:
            ratios = [d[t] / d[0.0] for d in per_pose.values() if t in d and d.get(0.0)]
            out[f"{axis}:{t:g}"] = float(np.median(ratios)) if ratios else None
    return out


def _echo(meta: dict[str, Any]) -> float | None:
    if "echo" in meta:
        return float(meta["echo"])
    if meta.get("echo_db") is not None:
        return 10.0 ** (float(meta["echo_db"]) / 20.0)
    return None


def falls_with_echo(frames: list[dict[str, Any]], sc: list[dict[str, Any]]) -> dict[str, Any]:
    """Per axis: does lambda_c fall where the echo falls, frame by frame?

    Spearman's rank correlation of lambda_c and the echo amplitude over the tilt series'
    frames with bone on the plane (the echo as the source's physics measured it: a pose
    whose untilted frame does not face the bone gains echo as it tilts, so the nominal
    tilt alone is not the echo). ``falls``: rho >= 0.5.
    """
    out: dict[str, Any] = {}
    for axis in ("in_plane", "out_of_plane"):
        pairs = []
        for f, s in zip(frames, sc, strict=True):
            m = f["meta"]
            e = _echo(m)
            if m["part"] == "tilt" and m["axis"] == axis and e is not None \
                    and s["lambda_c"] is not None:
                pairs.append((s["lambda_c"], e))
        if len(pairs) < 5:
            out[axis] = {"spearman_rho": None, "frames": len(pairs), "falls": None}
            continue
        a, b = np.array(pairs).T
        rho = float(spearmanr(a, b).statistic) if np.ptp(a) > 0 and np.ptp(b) > 0 else None
        out[axis] = {"spearman_rho": rho, "frames": len(pairs),
                     "falls": bool(rho is not None and rho >= 0.5)}
    return out


def evaluate(sources: dict[str, tuple[list[dict[str, Any]], bool]],
             compare: Path | None = None) -> dict[str, Any]:
    dets: dict[str, Any] = {
        "cnn": get_detector("cnn", device="cpu"),
        "classical": get_detector("classical"),
    }
    if compare is not None:
        dets["cnn_compare"] = CNNDetector(device="cpu", weights=compare)
    res: dict[str, Any] = {}
    for name, (frames, held_out) in sources.items():
        echo = echo_by_tilt(frames)
        entry: dict[str, Any] = {"held_out": held_out, "frames": len(frames), "echo": echo}
        for key, det in dets.items():
            rows, dt = detect_all(det, frames)
            sc = score(frames, rows)
            summ = summarise(frames, sc, dt)
            summ["falls_with_echo"] = falls_with_echo(frames, sc)
            entry[key] = summ
        res[name] = entry
    return res


def targets(acc: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets on every held-out source."""
    out = {}
    for name, e in acc.items():
        if not e["held_out"]:
            continue
        c, k = e["cnn"], e["classical"]
        out[name] = {
            "cnn_f1_ge_classical": (c["f1"] or 0.0) >= (k["f1"] or 0.0),
            "cnn_zero_deg_ge_90pct": (c["zero_deg_lambda_ge_075"] or 0.0) >= 0.9,
            "cnn_zero_deg_reachable_ge_90pct": (
                c["zero_deg_reachable_lambda_ge_075"] or 0.0
            ) >= 0.9,
            "cnn_no_shadow_detections": c["shadow_columns"] == 0,
            "classical_no_shadow_detections": k["shadow_columns"] == 0,
            "lambda_falls_with_echo": all(
                bool(e[d]["falls_with_echo"][ax]["falls"])
                for d in ("cnn", "classical") for ax in ("in_plane", "out_of_plane")
                if e[d]["falls_with_echo"][ax]["falls"] is not None
            ),
        }
    return out


# --------------------------------------------------------------------------- report


def _fmt(v: Any, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def _yes(v: bool) -> str:
    return "**met**" if v else "**not met**"


def markdown(res: dict[str, Any], argv: list[str]) -> str:
    env, acc = res["environment"], res["accuracy"]
    dets = [d for d in REPORTED if any(d in e for e in acc.values())]
    lines = [
        "# CNN bone detector: held-out image sources, tilt and depth; speed",
        "",
        f"Run on {env['date']} with `python benchmarks/bone_cnn.py {' '.join(argv)}` "
        f"({env['machine']}, {env['cpu']}, {env['cpus']} CPUs, Python {env['python']}, torch "
        f"{env['torch']}; shared machine, load average {env['load_start'][0]:.1f} at the start "
        f"and {env['load_end'][0]:.1f} at the end). Weights: `bone_eval/weights/unet_bone.pt` "
        "(training card `bone_eval/weights/unet_bone.md`).",
        "",
        "Sources (rows): `sim_heldout` is the training distribution (`usacq.sim`, unseen sweeps "
        "and tissue seeds), the reference; the others are **held out**: `sim_beyond` "
        "(`usacq.sim` with centre frequency, gain, dynamic range, speckle size and bone line "
        "beyond every training range), `sim_micro_convex` (a probe never trained on), "
        "`independent` (`benchmarks/independent_bmode.py`: another simulator, other physics, "
        "never trained on; its failures were probed to find the CNN's pixel-scale speckle "
        "weakness, so it is no longer blind) and `independent_rf` "
        "(`benchmarks/independent_rf.py`: RF scan lines of point scatterers, a third physics, "
        "written before any detector was run on it and never used for training or tuning: "
        "the blind one). Every source is held out from training; the network is trained once, "
        "on `usacq.sim` only (no per-fold retraining: the independent sources may never be "
        "trained on).",
        "",
        "Scores: surface precision / recall / F1 at 1 mm against the visible bone band "
        "(micro over columns); lambda_c (eq. 1) against every bone surface on the plane; "
        "`0 deg >= 0.75`: share of the untilted frames with lambda_c >= 0.75; `shadow`: "
        "columns (frames) where the detection lies inside the bone's "
        "acoustic shadow (more than 2 mm below: past the annotated band and the 1 mm "
        "tolerance; `1-2 mm` counts the columns between 1 and 2 mm below, which are the "
        "cortical tail, not the shadow); `false frames`: frames without visible bone where "
        "something was detected.",
        "",
        "## Per source",
        "",
        "| source | held out | detector | frames | precision | recall | F1 | mean lambda_c | "
        "0 deg >= 0.75 | shadow columns (frames) | 1-2 mm | false frames (of) | ms/frame |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in acc.items():
        for d in dets:
            if d not in e:
                continue
            a = e[d]
            lines.append(
                f"| {name} | {'yes' if e['held_out'] else 'no'} | {d} | {a['frames']} | "
                f"{_fmt(a['precision'])} | {_fmt(a['recall'])} | **{_fmt(a['f1'])}** | "
                f"{_fmt(a['mean_lambda_c'])} | {_pct(a['zero_deg_lambda_ge_075'])} of "
                f"{a['zero_deg_frames']} | {a['shadow_columns']} ({a['shadow_frames']}) | "
                f"{a['below_1mm_columns'] - a['shadow_columns']} | "
                f"{a['false_frames']} ({a['frames_without_bone']}) | {a['ms_per_frame']:.0f} |"
            )
    lines += [
        "",
        "## Untilted frames: what the visible bone allows",
        "",
        "lambda_c (eq. 1) counts every bone surface on the plane, visible or not; where a "
        "bone's echo does not reach the probe even untilted (a flank turned away, a second "
        "bone behind the first) no detector of the echo reaches 0.75. `visible band >= "
        "0.75`: the share of the untilted frames where the annotated visible band itself "
        "scores 0.75 (a detector that finds exactly what is visible); the detectors' share "
        "is then given on all untilted frames and on those frames only.",
        "",
        "| source | untilted frames | visible band >= 0.75 | "
        + " | ".join(f"{d}: all / where reachable (frames)" for d in dets) + " |",
        "|---|---|---|" + "---|" * len(dets),
    ]
    for name, e in acc.items():
        first = next(d for d in dets if d in e)
        cells = [
            f"{_pct(e[d]['zero_deg_lambda_ge_075'])} / "
            f"{_pct(e[d]['zero_deg_reachable_lambda_ge_075'])} "
            f"({e[d]['zero_deg_reachable_frames']})" if d in e else "-"
            for d in dets
        ]
        lines.append(
            f"| {name} | {e[first]['zero_deg_frames']} | "
            f"{_pct(e[first]['zero_deg_visible_ge_075'])} | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "## Per tilt: lambda_c beside the echo's own fall",
        "",
        "Tilt series (untilted, then tilted in the image plane or out of it about the "
        "contact). `echo`: the bone echo's amplitude over the untilted frame's, measured "
        "by the source's own physics (`usacq.sim`: `bone_contrast_db`; independent: the "
        "specular amplitude; independent_rf: its reflection law at the incidence). Cells: mean "
        "lambda_c (F1).",
        "",
        "| source | axis | tilt (deg) | echo | "
        + " | ".join(f"{d} lambda_c (F1)" for d in dets) + " |",
        "|---|---|---|---|" + "---|" * len(dets),
    ]
    for name, e in acc.items():
        for axis in ("in_plane", "out_of_plane"):
            for t in TILTS:
                k = f"{axis}:{t:g}"
                if k not in e["cnn"]["by_tilt"]:
                    continue
                cells = [
                    f"{_fmt(e[d]['by_tilt'][k]['mean_lambda_c'], 2)} "
                    f"({_fmt(e[d]['by_tilt'][k]['f1'], 2)})" for d in dets
                ]
                lines.append(f"| {name} | {axis.replace('_', '-')} | {t:g} | "
                             f"{_fmt(e['echo'].get(k), 2)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Does lambda_c fall with tilt as the echo does? Spearman's rank correlation of "
        "lambda_c and the echo amplitude over the tilt series' frames (frame by frame: a "
        "contact whose untilted frame does not face the bone gains echo as it tilts); "
        "`falls`: rho >= 0.5. The `echo` column above is the median over contacts.",
        "",
        "| source | detector | in-plane rho (frames) | in-plane falls | out-of-plane rho "
        "(frames) | out-of-plane falls |",
        "|---|---|---|---|---|---|",
    ]
    for name, e in acc.items():
        for d in dets:
            fw = e[d]["falls_with_echo"]
            lines.append(
                f"| {name} | {d} | {_fmt(fw['in_plane']['spearman_rho'], 2)} "
                f"({fw['in_plane']['frames']}) | {fw['in_plane']['falls']} | "
                f"{_fmt(fw['out_of_plane']['spearman_rho'], 2)} ({fw['out_of_plane']['frames']}) "
                f"| {fw['out_of_plane']['falls']} |"
            )
    bins = [f"{lo:g}-{hi:g}" for lo, hi in DEPTH_BINS]
    lines += [
        "",
        "## Per depth of the bone (mm): F1 (frames)",
        "",
        "| source | detector | " + " | ".join(bins) + " |",
        "|---|---|" + "---|" * len(bins),
    ]
    for name, e in acc.items():
        for d in dets:
            by = e[d]["by_depth_mm"]
            cells = [f"{_fmt(by[b]['f1'], 2)} ({by[b]['frames']})" if b in by else "-"
                     for b in bins]
            lines.append(f"| {name} | {d} | " + " | ".join(cells) + " |")
    lines += ["", "## Targets (issue 13), on every held-out source", "",
              "`CNN 0 deg >= 0.75 on >= 90 %` on every untilted frame, and on those whose "
              "visible bone lets a detector reach 0.75 (see the untilted frames' table).",
              "",
              "| source | CNN F1 >= classical | CNN 0 deg >= 0.75 on >= 90 % (all) | (where "
              "reachable) | CNN no shadow detections | classical no shadow detections | "
              "lambda_c falls with the echo |",
              "|---|---|---|---|---|---|---|"]
    for name, t in res["targets"].items():
        lines.append(
            f"| {name} | {_yes(t['cnn_f1_ge_classical'])} | {_yes(t['cnn_zero_deg_ge_90pct'])} | "
            f"{_yes(t['cnn_zero_deg_reachable_ge_90pct'])} | "
            f"{_yes(t['cnn_no_shadow_detections'])} | {_yes(t['classical_no_shadow_detections'])} | "
            f"{_yes(t['lambda_falls_with_echo'])} |"
        )
    if res.get("compare"):
        lines += ["", f"`cnn_compare`: the same network with the weights `{res['compare']}`."]
    sp = res.get("speed")
    if sp:
        lines += [
            "",
            "## Inference speed, 256 x 256, CPU, 2 threads",
            "",
            f"U-Net, {sp['parameters']:,} parameters, {sp['gmac_per_frame']:.3f} GMAC per "
            f"256 x 256 frame. Baseline: {sp['baseline']}, timed in the same process; medians "
            f"of {env['repeats']} runs (load {sp['load_average_start'][0]:.1f} -> "
            f"{sp['load_average_end'][0]:.1f}). `detector` = the `detect` / `detect_batch` call "
            "(grid resampling, normalisation, network, surface); `network` = the forward pass.",
            "",
            "| OMP wait policy | batch | network frames/s | detector frames/s | target | "
            "baseline frames/s | network x baseline | detector x baseline |",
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
                    f"| {label} | {b} | {r['network_fps']:.1f} | {r['detector_fps']:.1f} | "
                    f">= 50 ({ok}) | {r['baseline_fps']:.1f} | {r['network_x_baseline']:.2f} | "
                    f"{r['detector_x_baseline']:.2f} |"
                )
    lines.append("")
    return "\n".join(lines)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def environment() -> dict[str, Any]:
    """Date, Python, torch, machine, CPU and CPU count of this run (for the reports)."""
    return {
        "date": date.today().isoformat(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "cpu": _cpu_name(),
        "cpus": os.cpu_count(),
    }


def _cached(cache: Path | None, name: str, key: list[Any], make: Any) -> Any:
    """``make()``, kept in ``cache`` as ``name_<hash of key>.pkl``."""
    path = None
    if cache is not None:
        blob = json.dumps(key, sort_keys=True, default=str)
        path = cache / f"{name}_{hashlib.sha1(blob.encode()).hexdigest()[:12]}.pkl"
        if path.is_file():
            with path.open("rb") as fh:
                return pickle.load(fh)  # noqa: S301 - our own cache
    out = make()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".part")
        with tmp.open("wb") as fh:
            pickle.dump(out, fh)
        tmp.replace(path)
    return out


def build_sources(frames: int, poses: int, seed: int, cache: Path | None
                  ) -> dict[str, tuple[list[dict[str, Any]], bool]]:
    """Every source's frames; kept in ``cache`` under a key of everything they depend on
    (the second independent simulator apart, so that adding it kept the others' frames)."""

    def first() -> dict[str, Any]:
        out = {}
        for name, (spec, held) in SIM_SOURCES.items():
            out[name] = (sim_source(spec, frames, poses, seed, cache), held)
        out["independent"] = (independent_source(poses, seed + 7), True)
        return out

    key = [frames, poses, seed, {k: v[0].to_dict() for k, v in SIM_SOURCES.items()},
           Path(independent_bmode.__file__).read_text(), TILTS, DEPTHS_MM, GENERATOR_VERSION]
    cached = dict(_cached(cache, "sources", key, first))
    rf_key = [poses, seed, Path(independent_rf.__file__).read_text(), TILTS, DEPTHS_MM]
    cached["independent_rf"] = _cached(
        cache, "independent_rf", rf_key,
        lambda: (independent_source(poses, seed + 11, independent_rf), True),
    )
    return {k: ([_record(f["image"], f["spacing"], f["mask"], f["full_mask"], f["meta"])
                 for f in fr], held) for k, (fr, held) in cached.items()}


def add_source_arguments(ap: argparse.ArgumentParser, poses: int = 8) -> None:
    """``--frames``, ``--poses`` and ``--cache``: which sources' frames (:func:`build_sources`),
    for this benchmark and the others that score on its frames."""
    ap.add_argument("--frames", type=int, default=96, help="random frames per usacq.sim source")
    ap.add_argument(
        "--poses", type=int, default=poses, help="contacts / phantoms per tilt series"
    )
    ap.add_argument("--cache", type=Path, default=Path("build/bone_cnn"))


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="markdown report")
    add_source_arguments(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-speed", action="store_true", help="skip the speed runs")
    ap.add_argument("--no-active", action="store_true", help="skip the ACTIVE wait-policy run")
    ap.add_argument("--speed-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--sources-only", action="store_true",
                    help="render the sources into --cache and stop")
    ap.add_argument(
        "--compare", type=Path, default=None,
        help="another CNN weights file scored on the same frames (e.g. an earlier release)",
    )
    a = ap.parse_args(args)
    if a.frames < 0 or a.poses < 1:
        ap.error("--frames: expected >= 0 and --poses >= 1")
    if a.sources_only:
        build_sources(a.frames, a.poses, a.seed, a.cache)
        return 0
    load_start = list(os.getloadavg())
    speed_frames = simulate_set(HELDOUT_SPEC, 16, a.seed, progress=False, cache=a.cache).images
    if a.speed_only:
        print(json.dumps(speed(speed_frames, a.repeats)))
        return 0
    res: dict[str, Any] = {}
    if not a.no_speed:
        res["speed"] = speed(speed_frames, a.repeats)
        if not a.no_active:
            env = {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}
            cmd = [sys.executable, __file__, "--speed-only", "--repeats", str(a.repeats),
                   "--cache", str(a.cache), "--seed", str(a.seed)]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
            res["speed_active"] = json.loads(proc.stdout) if proc.returncode == 0 else None
    sources = build_sources(a.frames, a.poses, a.seed, a.cache)
    res["accuracy"] = evaluate(sources, a.compare)
    res["targets"] = targets(res["accuracy"])
    res["compare"] = str(a.compare) if a.compare is not None else None
    res["environment"] = {
        **environment(),
        "repeats": a.repeats,
        "load_start": load_start,
        "load_end": list(os.getloadavg()),
    }
    print(json.dumps(res, indent=2))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(markdown(res, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
