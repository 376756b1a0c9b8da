"""Bone CNN: how much of a held-out score is the training seed, and does a variant help?

Run::

    python benchmarks/cnn_seeds.py [--seeds 0,1,2] [--variants paper,shin]
                                   [--out docs/results/cnn_seeds.md]

Prints JSON to stdout; with ``--out`` also writes the markdown report.

A held-out score of one trained network is one draw: the training seed picks the
training frames (``usacq.train_cnn.simulate_set``) and the initial weights, and off the
training distribution two seeds of the same recipe differ by more than most changes of
the recipe do. This benchmark trains the shipped recipe (``bone_eval/weights/unet_bone.md``:
``python -m usacq.train_cnn --frames 3200 --epochs 10 --crop 160 --val-frames 100``) once
per seed and per variant, into ``build/cnn_seeds/<variant>_s<seed>.pt`` (a file there
is reused; delete it to train again: about 8 minutes per network on 2 threads, 11 for
``filter``), and scores every network on the sources of ``benchmarks/bone_cnn.py`` (the
same frames as ``docs/results/bone_cnn.md``) with its scoring, plus ``sim_shallow``: the ``shin``
scene (bone 3-6 mm under the skin) with the training distribution's physics and unseen
tissue seeds. The shipped weights are scored beside them.

Variants (``--variants``):

* ``paper``: ``usacq.train_cnn.TRAIN_SPEC`` as shipped (the paper's eight scenes);
* ``shin``: the same and the ``shin`` scene (``--scenes``);
* ``filter``: the same frames, and the network also takes the classical detector's
  filter maps (local phase symmetry and the shadow test) as input channels
  (``--inputs image,symmetry,shadow``; :func:`bone_eval.cnn.network_input`), the
  filter-layer guidance that bone CNNs use to carry over to other ultrasound machines;
* ``grain``: ``paper`` with the pixel-scale speckle grain augmentation
  (``--speckle-grain 0.5``, :func:`usacq.train_cnn.augment`);
* ``blur``: ``paper`` with an input filter, a Gaussian low-pass of 0.2 mm before the
  normalisation in training and at inference (``--input-blur-mm 0.2``,
  :func:`bone_eval.cnn.low_pass`): the shipped network's misses on the development source
  vanished under that blur at inference alone.

``paper``, ``shin`` and ``filter`` train with ``--speckle-grain 0``: the recipe as it was
before the grain (bit for bit: no draw is made for it).

Rule for a variant: it replaces the recipe if, on at least one of our simulator's
sources (``sim_heldout``, ``sim_beyond``, ``sim_micro_convex``), its mean F1 over seeds
is higher by more than twice the standard error of the difference of the means
(``sqrt(sd_a^2 / n_a + sd_b^2 / n_b)``), and lower by that much on none. (The first rule,
written before the 3-seed run of 2026-12-24, asked only for "higher on one, lower on none
by more than the larger seed spread", which a gain of one spread met; this one was
written before seeds 3 and 4 were trained.) Since 2026-12-25 the rule also reads the
first independent simulator (``independent``): its failures were probed to find the
grain weakness, so it is a development source now, written into the rule before the
``grain`` networks were trained; the second, ``independent_rf``
(``benchmarks/independent_rf.py``), is reported and never decides (it is not used for
training or tuning). With one seed on either side there is no standard error and the
rule decides nothing (the report says "not decided").

Ensembles (``--ensembles``): for each variant, the mean of the bone probabilities of two
networks (every pair of seeds) and of all of them, on the network's grid, then the
surface extraction of :class:`bone_eval.cnn.CNNDetector` as for one network.  They ask
whether averaging draws removes the seed lottery.  They are measured, not candidates
for shipping: K networks cost K forward passes, and one already runs at about 1.5x
the 50 frames/s target at batch 16 (``docs/results/bone_cnn.md``).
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
import dataclasses
import itertools
import json
import math
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from bone_eval.cnn import CNNDetector
from usacq.train_cnn import HELDOUT_SPEC, PAPER_SCENES

sys.path.append(os.path.dirname(os.path.realpath(__file__)))
import bone_cnn  # noqa: E402 - the held-out sources and their scoring, next to this file

#: Training variants: name -> extra ``python -m usacq.train_cnn`` arguments (none: as shipped).
VARIANTS: dict[str, tuple[str, ...]] = {
    "paper": ("--speckle-grain", "0"),
    "shin": ("--scenes", ",".join((*PAPER_SCENES, "shin")), "--speckle-grain", "0"),
    "filter": ("--inputs", "image,symmetry,shadow", "--speckle-grain", "0"),
    "grain": ("--speckle-grain", "0.5"),
    "blur": ("--speckle-grain", "0", "--input-blur-mm", "0.2"),
}
#: The shipped recipe (``bone_eval/weights/unet_bone.md``).
RECIPE = ("--frames", "3200", "--epochs", "10", "--crop", "160", "--val-frames", "100",
          "--workers", "2", "--threads", "2", "--quiet", "--no-classical")
OUR_SOURCES = ("sim_heldout", "sim_beyond", "sim_micro_convex")
#: The sources the rule reads: ours and ``independent``, a development source since its
#: failures were probed (2026-12-25); ``independent_rf`` is reported and never decides.
DECIDING = (*OUR_SOURCES, "independent")
SHALLOW_SPEC = dataclasses.replace(HELDOUT_SPEC, name="shallow", scenes=("shin",), seed_block=5)
SHIPPED = Path("bone_eval/weights/unet_bone.pt")


def train(variant: str, seed: int, folder: Path) -> tuple[Path, float | None]:
    """The network of ``variant`` and ``seed`` (trained unless already in ``folder``)."""
    out = folder / f"{variant}_s{seed}.pt"
    if out.is_file():
        return out, None
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "usacq.train_cnn", "--out", str(out), "--seed", str(seed),
           *RECIPE]
    cmd += list(VARIANTS[variant])
    print(f"training {out} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out, time.perf_counter() - t0


def sources(frames: int, poses: int, cache: Path) -> dict[str, list[dict[str, Any]]]:
    """``benchmarks/bone_cnn.py``'s sources and ``sim_shallow``."""
    out = {k: fr for k, (fr, _) in bone_cnn.build_sources(frames, poses, 0, cache).items()}
    out["sim_shallow"] = bone_cnn.sim_source(SHALLOW_SPEC, frames, poses, 0, cache)
    return out


class EnsembleDetector(CNNDetector):
    """Mean bone probability of several networks (same grid), one surface extraction."""

    def __init__(self, weights: list[Path]) -> None:
        super().__init__(device="cpu", weights=weights[0])
        self.members = [CNNDetector(device="cpu", weights=w) for w in weights]
        grids = {m.grid_spacing for m in self.members}
        if len(grids) != 1:
            raise ValueError(f"ensemble: the networks run on different grids {sorted(grids)}")

    def _forward(self, grid: NDArray[np.uint8]) -> NDArray[np.float32]:
        probs = [m._forward(grid) for m in self.members]
        return np.asarray(np.mean(probs, axis=0), dtype=np.float32)


def score(weights: Path | list[Path], srcs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Per source: F1, share of untilted frames with lambda_c >= 0.75, shadow columns."""
    det = (CNNDetector(device="cpu", weights=weights) if isinstance(weights, Path)
           else EnsembleDetector(weights))
    out = {}
    for name, frames in srcs.items():
        rows, dt = bone_cnn.detect_all(det, frames)
        s = bone_cnn.summarise(frames, bone_cnn.score(frames, rows), dt)
        out[name] = {"f1": s["f1"], "zero_deg": s["zero_deg_lambda_ge_075"],
                     "shadow_columns": s["shadow_columns"]}
    return out


def ensembles(nets: dict[int, Path], srcs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Scores of every pair of seeds and of all seeds together (module docstring)."""
    seeds = sorted(nets)
    combos: list[tuple[int, ...]] = list(itertools.combinations(seeds, 2))
    if len(seeds) > 2:
        combos.append(tuple(seeds))
    return {"+".join(map(str, c)): score([nets[k] for k in c], srcs) for c in combos}


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0, "mean": float("nan"), "sd": float("nan"), "min": float("nan"),
                "max": float("nan")}
    return {"n": len(values), "mean": statistics.fmean(values),
            "sd": statistics.stdev(values) if len(values) > 1 else 0.0,
            "min": min(values), "max": max(values)}


def summarise(runs: dict[str, dict[int, dict[str, Any]]], names: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for v, by_seed in runs.items():
        out[v] = {
            n: {key: _stats([r[n][key] for r in by_seed.values() if r[n][key] is not None])
                for key in ("f1", "zero_deg")}
            for n in names
        }
    return out


def verdicts(summary: dict[str, Any]) -> dict[str, Any]:
    """The rule of the module docstring, for every variant against ``paper``."""
    base = summary.get("paper")
    out = {}
    for v, s in summary.items():
        if v == "paper" or base is None:
            continue
        diffs = {n: s[n]["f1"]["mean"] - base[n]["f1"]["mean"] for n in DECIDING}
        se = {n: math.sqrt(s[n]["f1"]["sd"] ** 2 / s[n]["f1"]["n"]
                           + base[n]["f1"]["sd"] ** 2 / base[n]["f1"]["n"]) for n in DECIDING}
        if min(min(s[n]["f1"]["n"], base[n]["f1"]["n"]) for n in DECIDING) < 2:
            # one network per side: no standard error, the rule cannot decide
            out[v] = {"f1_difference": diffs, "standard_error": None, "higher_on": [],
                      "lower_on": [], "replaces_recipe": None}
            continue
        better = [n for n in DECIDING if diffs[n] > 2.0 * se[n]]
        worse = [n for n in DECIDING if diffs[n] < -2.0 * se[n]]
        out[v] = {"f1_difference": diffs, "standard_error": se, "higher_on": better,
                  "lower_on": worse, "replaces_recipe": bool(better) and not worse}
    return out


def _f(v: float | None, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(res: dict[str, Any], argv: list[str]) -> str:
    env = res["environment"]
    names = res["sources"]
    lines = [
        "# Bone CNN: training seeds and a training variant on held-out sources",
        "",
        f"Run on {env['date']} with `python benchmarks/cnn_seeds.py {' '.join(argv)}` "
        f"({env['machine']}, {env['cpus']} CPUs, Python {env['python']}, torch {env['torch']}). "
        "Every network is the shipped recipe (`python -m usacq.train_cnn "
        f"{' '.join(RECIPE)} --seed K`), trained once per seed; the seed picks the training "
        "frames and the initial weights. Sources: those of `benchmarks/bone_cnn.py` (the "
        "frames of `docs/results/bone_cnn.md`) and `sim_shallow` (the `shin` scene: bone 3-6 "
        "mm deep, the training physics, unseen tissue seeds). Variants: `paper` = "
        "`TRAIN_SPEC` as shipped (the paper's eight scenes), `shin` = the same and the `shin` "
        "scene, `filter` = the paper's frames and the classical detector's filter maps "
        "(phase symmetry, shadow) as input channels beside the B-mode "
        "(`--inputs image,symmetry,shadow`), `grain` = `paper` with the pixel-scale speckle "
        "grain augmentation (`--speckle-grain 0.5`; the others train with 0), `blur` = `paper` "
        "with a 0.2 mm Gaussian input filter in training and at inference "
        "(`--input-blur-mm 0.2`). The rule reads "
        f"{', '.join(f'`{n}`' for n in DECIDING)} (`independent` is a development source since "
        "its failures were probed); `independent_rf` is reported and never decides.",
        "",
        "## Every network: F1 (share of untilted frames with lambda_c >= 0.75)",
        "",
        "| network | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    rows = [("shipped (`bone_eval/weights/unet_bone.pt`)", res["shipped"])]
    for v, by_seed in res["runs"].items():
        rows += [(f"{v}, seed {k}", r) for k, r in sorted(by_seed.items())]
    for label, r in rows:
        cells = [f"{_f(r[n]['f1'])} ({_f(r[n]['zero_deg'], 2)})" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Per variant over seeds: F1 mean +- sd [min, max]",
        "",
        "| variant | seeds | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for v, s in res["summary"].items():
        cells = [f"{s[n]['f1']['mean']:.3f} +- {s[n]['f1']['sd']:.3f} "
                 f"[{s[n]['f1']['min']:.3f}, {s[n]['f1']['max']:.3f}]" for n in names]
        lines.append(f"| {v} | {len(res['runs'][v])} | " + " | ".join(cells) + " |")
    lines += ["", "Share of untilted frames with lambda_c >= 0.75, mean +- sd "
              "[min, max] over seeds:", "",
              "| variant | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for v, s in res["summary"].items():
        cells = [f"{s[n]['zero_deg']['mean']:.2f} +- {s[n]['zero_deg']['sd']:.2f} "
                 f"[{s[n]['zero_deg']['min']:.2f}, {s[n]['zero_deg']['max']:.2f}]"
                 for n in names]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    if res.get("ensembles"):
        lines += [
            "",
            "## Ensembles: mean probability of several networks of one variant",
            "",
            "F1 (share of untilted frames with lambda_c >= 0.75). `pairs` = mean +- sd "
            "[min, max] over every pair of seeds; beside it the single networks of the same "
            "seeds.",
            "",
            "| variant | networks | " + " | ".join(names) + " |",
            "|---|---|" + "---|" * len(names),
        ]
        for v, combos in res["ensembles"].items():
            for c, r in combos.items():
                cells = [f"{_f(r[n]['f1'])} ({_f(r[n]['zero_deg'], 2)})" for n in names]
                lines.append(f"| {v} | seeds {c} | " + " | ".join(cells) + " |")
            pairs = [r for c, r in combos.items() if c.count("+") == 1]
            for label, group in (("pairs", pairs), ("single", list(res["runs"][v].values()))):
                cells = []
                for n in names:
                    st = _stats([r[n]["f1"] for r in group if r[n]["f1"] is not None])
                    cells.append(f"{st['mean']:.3f} +- {st['sd']:.3f} "
                                 f"[{st['min']:.3f}, {st['max']:.3f}]")
                lines.append(f"| {v} | {label} ({len(group)}) | " + " | ".join(cells) + " |")
    lines += ["", "## Verdicts (rule of the benchmark's docstring)", ""]
    for v, d in res["verdicts"].items():
        if d["standard_error"] is None:
            diffs = ", ".join(f"{n} {x:+.3f}" for n, x in d["f1_difference"].items())
            lines.append(
                f"- `{v}` against `paper`, F1 difference: {diffs}; **not decided**: one seed "
                "per variant gives no standard error (the rule needs two or more; one "
                "training run is one draw)."
            )
            continue
        diffs = ", ".join(
            f"{n} {d['f1_difference'][n]:+.3f} (standard error {d['standard_error'][n]:.3f})"
            for n in d["f1_difference"]
        )
        lines.append(
            f"- `{v}` against `paper`, mean F1 difference: {diffs}; "
            f"{'replaces the recipe' if d['replaces_recipe'] else 'does not replace the recipe'}"
            f" (higher by more than two standard errors on {', '.join(d['higher_on']) or 'none'}"
            f"; lower by that much on {', '.join(d['lower_on']) or 'none'})."
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="markdown report")
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"training variants (default {','.join(VARIANTS)})")
    bone_cnn.add_source_arguments(ap)
    ap.add_argument("--folder", type=Path, default=Path("build/cnn_seeds"),
                    help="where the trained networks are kept (reused when present)")
    ap.add_argument("--ensembles", action="store_true",
                    help="also score every pair of seeds and all seeds as one ensemble")
    a = ap.parse_args(args)
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds: expected comma-separated integers, got {a.seeds!r}")
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if not seeds or not variants or bad:
        ap.error(f"--seeds / --variants: expected some of {list(VARIANTS)}, got {a.variants!r}")
    if a.frames < 1 or a.poses < 1:
        ap.error("--frames and --poses: expected >= 1")
    torch.set_num_threads(2)
    trained: dict[str, float] = {}
    nets: dict[str, dict[int, Path]] = {v: {} for v in variants}
    for v in variants:
        for k in seeds:
            path, seconds = train(v, k, a.folder)
            nets[v][k] = path
            if seconds is not None:
                trained[str(path)] = seconds
    srcs = sources(a.frames, a.poses, a.cache)
    names = list(srcs)
    runs = {v: {k: score(p, srcs) for k, p in by.items()} for v, by in nets.items()}
    res: dict[str, Any] = {
        "sources": names,
        "shipped": score(SHIPPED, srcs),
        "runs": runs,
        "trained_now_s": trained,
        "ensembles": ({v: ensembles(by, srcs) for v, by in nets.items() if len(by) > 1}
                      if a.ensembles else {}),
    }
    res["summary"] = summarise(runs, names)
    res["verdicts"] = verdicts(res["summary"])
    res["environment"] = bone_cnn.environment()
    print(json.dumps(res, indent=2, default=str))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(markdown(res, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
