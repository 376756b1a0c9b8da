"""Bone CNN: is its recall on held-out sources limited by the surface extraction's threshold?

Run::

    python benchmarks/cnn_threshold.py [--out docs/results/cnn_threshold.md]

Prints JSON to stdout; with ``--out`` also writes the markdown report.

On the held-out sources of ``docs/results/bone_cnn.md`` the shipped CNN is precise and
misses bone (the development source ``independent``: precision 0.995, recall 0.726). If
the network saw that bone with a probability just under the extraction's threshold (0.5,
stored with the weights), a lower threshold, or hysteresis (Canny's rule: pixels down to
a low threshold kept where their connected region reaches the high one), would recover
it. This benchmark scores, on the same frames with the same scoring as
``benchmarks/bone_cnn.py``, the surface extraction of :class:`bone_eval.cnn.CNNDetector`
(:func:`bone_eval.cnn.surface_from_probability`) at thresholds 0.5 (shipped), 0.4 and
0.3, and with hysteresis 0.25 / 0.5 and 0.15 / 0.5. The network runs once per frame; the
shipped variant is checked to reproduce ``CNNDetector.detect`` exactly.

It was run once, as a probe, after ``docs/results/bone_cnn.md``. With one network there
is no seed spread to weigh a change against (``benchmarks/cnn_seeds.py``), so the rule is
strict: a variant replaces the shipped extraction only if its F1 is lower on none of the
deciding sources (our simulator's three and the development source ``independent``) and
higher on one. The blind source ``independent_rf`` is reported and never decides.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage as ndi

sys.path.append(os.path.dirname(os.path.realpath(__file__)))
import bone_cnn  # noqa: E402 - the sources and scoring of the CNN benchmark

from bone_eval.cnn import CNNDetector, _resample_rows, surface_from_probability  # noqa: E402

#: Sources whose scores decide (``benchmarks/cnn_seeds.py``); ``independent_rf`` never does.
DECIDING = ("sim_heldout", "sim_beyond", "sim_micro_convex", "independent")


def hysteresis_surface(
    probability: np.ndarray, low: float, high: float, min_area: int, rel_area: float
) -> np.ndarray:
    """:func:`surface_from_probability` on the regions of ``probability >= low`` that
    reach ``high`` somewhere (their areas filtered as there), one row per column."""
    seg = probability >= low
    if not seg.any():
        return np.full(probability.shape[1], np.nan)
    labels, n = ndi.label(seg, structure=np.ones((3, 3), dtype=bool))
    strong = np.concatenate(
        [[False], ndi.maximum(probability, labels, index=np.arange(1, n + 1)) >= high]
    )
    areas = np.bincount(labels.ravel(), minlength=n + 1)
    areas[0] = 0
    largest = int(np.where(strong, areas, 0).max())
    keep = strong & (areas >= max(min_area, rel_area * largest))
    # the kept regions at their own probabilities, lifted over 0.5 for the extraction
    q = np.where(keep[labels], np.maximum(probability, 0.5), 0.0)
    return surface_from_probability(q, 0.5, 1, 0.0, 0)


def variants(det: CNNDetector) -> dict[str, Any]:
    """name -> rows of a probability map on the network's grid."""
    a, r = det.min_area, det.rel_area

    def plain(t: float) -> Any:
        return lambda p: surface_from_probability(p, t, a, r, det.smooth_columns)

    return {
        f"threshold {det.threshold:g} (shipped)": plain(det.threshold),
        "threshold 0.4": plain(0.4),
        "threshold 0.3": plain(0.3),
        "hysteresis 0.25 / 0.5": lambda p: hysteresis_surface(p, 0.25, 0.5, a, r),
        "hysteresis 0.15 / 0.5": lambda p: hysteresis_surface(p, 0.15, 0.5, a, r),
    }


def run(frames: int, poses: int, seed: int, cache: Path) -> dict[str, Any]:
    sources = bone_cnn.build_sources(frames, poses, seed, cache)
    det = CNNDetector(num_threads=2)
    ways = variants(det)
    shipped = next(iter(ways))
    out: dict[str, Any] = {}
    for name, (fr, held) in sources.items():
        t0 = time.perf_counter()
        probs = []
        for f in fr:  # one frame at a time: the frames' sizes and spacings differ
            img = np.ascontiguousarray(np.asarray(f["image"], dtype=np.uint8)[None])
            sp = det._spacing(f["spacing"], img)
            probs.append(det._probability(img, sp)[0].astype(np.float64))
        seconds = time.perf_counter() - t0
        rows_by: dict[str, list[np.ndarray]] = {}
        for vname, extract in ways.items():
            rows_by[vname] = [
                _resample_rows(extract(p), f["image"].shape[1], f["image"].shape[0] / p.shape[0])
                for p, f in zip(probs, fr, strict=True)
            ]
        # the shipped extraction here is the detector's (same rows on a few frames)
        for i in range(0, len(fr), max(1, len(fr) // 5)):
            np.testing.assert_allclose(
                rows_by[shipped][i], det.detect(fr[i]["image"], fr[i]["spacing"]), atol=1e-9
            )
        out[name] = {
            "held_out": held,
            "deciding": name in DECIDING,
            "variants": {
                v: bone_cnn.summarise(fr, bone_cnn.score(fr, rows), seconds)
                for v, rows in rows_by.items()
            },
        }
    verdicts = {}
    for v in ways:
        if v == shipped:
            continue
        d = {s: out[s]["variants"][v]["f1"] - out[s]["variants"][shipped]["f1"] for s in DECIDING}
        verdicts[v] = {
            "f1_change": d,
            "replaces": all(x >= 0 for x in d.values()) and any(x > 0 for x in d.values()),
        }
    return {
        "environment": bone_cnn.environment(),
        "sources": out,
        "shipped": shipped,
        "verdicts": verdicts,
    }


def markdown(res: dict[str, Any], argv: list[str]) -> str:
    env = res["environment"]
    lines = [
        "# Bone CNN: the surface extraction's threshold",
        "",
        f"Run on {env['date']} with `python benchmarks/cnn_threshold.py {' '.join(argv)}` "
        f"({env['machine']}, {env['cpu']}, {env['cpus']} CPUs, Python {env['python']}, torch "
        f"{env['torch']}; the frames and scoring of `benchmarks/bone_cnn.py`, shipped weights). "
        "Micro precision / recall / F1 at 1 mm "
        "against the visible bone band; `0 deg >= 0.75`: share of the untilted frames with "
        "lambda_c >= 0.75; `shadow`: columns detected more than 2 mm below the bone.",
        "",
        "| source | deciding | extraction | precision | recall | F1 | mean lambda_c | "
        "0 deg >= 0.75 | shadow columns | false frames |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in res["sources"].items():
        for v, a in s["variants"].items():
            lines.append(
                f"| {name} | {'yes' if s['deciding'] else 'no (blind)'} | {v} | "
                f"{a['precision']:.3f} | {a['recall']:.3f} | **{a['f1']:.3f}** | "
                f"{a['mean_lambda_c']:.3f} | {bone_cnn._pct(a['zero_deg_lambda_ge_075'])} | "
                f"{a['shadow_columns']} | {a['false_frames']} |"
            )
    lines += ["", "## Verdicts", ""]
    for v, d in res["verdicts"].items():
        ch = ", ".join(f"{s} {x:+.3f}" for s, x in d["f1_change"].items())
        word = "replaces the shipped extraction" if d["replaces"] else "does **not** replace it"
        lines.append(f"- {v}: F1 change {ch}: {word}")
    src = res["sources"]
    base = res["shipped"]
    recall = [
        src[n]["variants"][v]["recall"] - src[n]["variants"][base]["recall"]
        for n in src
        for v in src[n]["variants"]
    ]
    shadow = {n: [a["shadow_columns"] for a in src[n]["variants"].values()] for n in src}
    most = max(abs(x) for x in recall)
    reading = (
        "what the network misses it gives a probability near 0, not just under the threshold"
        if most < 0.05
        else "part of what the network misses lies just under the threshold"
    )
    lines += [
        "",
        f"Recall moves by at most {most:.3f} over every source and variant: {reading}. "
        "Shadow columns per source, shipped first: "
        + "; ".join(f"{n} {', '.join(str(c) for c in cs)}" for n, cs in shadow.items())
        + " (the network's own detections, which no threshold removes).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="markdown report")
    bone_cnn.add_source_arguments(ap, poses=32)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(args)
    if a.frames < 0 or a.poses < 1:
        ap.error("--frames: expected >= 0 and --poses >= 1")
    res = run(a.frames, a.poses, a.seed, a.cache)
    print(json.dumps(res, indent=2, default=str))
    if a.out is not None:
        a.out.write_text(markdown(res, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
