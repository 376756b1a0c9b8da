"""The lambda_c tilt study on the simulated forearm (Jiang et al. 2021, Fig. 3).

Run::

    python benchmarks/tilt_study.py [--data data] [--dataset tilt_study_forearm_linear]

Generates the dataset with ``usacq.datasets`` if it is not in ``--data`` yet (five
aligned, compliant 50 mm sweeps of 195 frames at theta_t = 0, 5, 10, 15, 20 deg),
runs the tilt study with each detector, timed, and writes JSON to stdout and
``docs/results/bone_eval.md`` with the paper's numbers beside ours.  The detectors'
precision, recall and speed on held-out frames are in ``bone_cnn.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BINS = ("[0, 0.25)", "[0.25, 0.5)", "[0.5, 0.75)", "[0.75, 1]")


def main(argv: list[str] | None = None) -> int:
    from bone_eval.tilt_study import tilt_study
    from usacq import datasets

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT / "data"))
    p.add_argument("--dataset", default="tilt_study_forearm_linear")
    p.add_argument("--detectors", default="classical,cnn")
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "bone_eval.md"))
    args = p.parse_args(argv)
    folder = Path(args.data) / args.dataset
    t0 = time.perf_counter()
    if not (folder / "manifest.json").is_file():
        datasets.make(args.dataset, args.data)
    t_make = time.perf_counter() - t0
    sweeps = sorted(folder.glob("*.igs.mha"))
    if not sweeps:
        print(f"bone_eval benchmark: no sweeps in {folder}", file=sys.stderr)
        return 2
    out_dir = Path(args.out).parent / "bone_eval"
    result: dict = {
        "benchmark": "bone_eval", "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, load {os.getloadavg()[0]:.1f}",
        "dataset": args.dataset, "sweeps": [s.name for s in sweeps],
        "dataset_seconds": t_make, "detectors": {},
    }
    for name in [d.strip() for d in args.detectors.split(",") if d.strip()]:
        t1 = time.perf_counter()
        res = tilt_study(sweeps, name, out_dir=out_dir / name, progress=False)
        seconds = time.perf_counter() - t1
        rows = []
        for t in res.tilts:
            rows.append({
                "tilt_deg": t.tilt_deg, "frames_with_bone": t.with_bone,
                "frames_without_contact": sum(
                    s.no_contact for s in res.sweeps if s.tilt_deg == t.tilt_deg
                ),
                "fractions": list(t.fractions), "mean_lambda_c": t.mean_lambda_c,
                "precision": t.precision, "recall": t.recall, "f1": t.f1,
                "paper_below_025": t.paper_below_025, "paper_at_least_075": t.paper_at_least_075,
            })
        result["detectors"][name] = {"seconds": seconds, "tilts": rows}
    result["targets"] = _targets(result)
    print(json.dumps(result, indent=2, default=str))
    Path(args.out).write_text(_markdown(result, argv))
    return 0


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f} %"


def _targets(r: dict) -> list[str]:
    out = []
    for name, d in r["detectors"].items():
        top = [t["fractions"][3] for t in d["tilts"]]
        low = [t["fractions"][0] for t in d["tilts"]]
        falls = top[0] > top[-1] and all(a >= b - 0.05 for a, b in zip(top, top[1:], strict=False))
        rises = low[-1] > low[0]
        out.append(
            f"{name}: share with lambda_c >= 0.75 falls from {_pct(top[0])} to {_pct(top[-1])} "
            f"({'met' if falls else '**not met**'}: falls with tilt), share below 0.25 rises from "
            f"{_pct(low[0])} to {_pct(low[-1])} ({'met' if rises else '**not met**'}); "
            f"five sweeps in {d['seconds']:.1f} s (target <= 60 s: "
            f"{'met' if d['seconds'] <= 60 else '**not met**'})"
        )
    return out


def _markdown(r: dict, argv: list[str] | None) -> str:
    cmd = "python benchmarks/tilt_study.py " + " ".join(argv if argv is not None else sys.argv[1:])
    L = [
        "# Bone detection against probe tilt (lambda_c, eq. 1; Fig. 3)",
        "",
        f"Run on {r['date']} with `{cmd.strip()}` ({r['machine']}). Dataset `{r['dataset']}` "
        f"(`datasets/{r['dataset']}/README.md`): the simulated forearm, linear probe, 5 N, "
        "normal_align's precise alignment then the requested out-of-plane tilt, 50 mm sweeps "
        "of 195 frames under force tracking; every frame of each sweep evaluated against the "
        "annotated bone area (all bone on the image plane), frames without contact counted "
        "(the paper evaluated the middle part; `bone-eval tilt-study --middle 0.5` does that).",
        "",
    ]
    for name, d in r["detectors"].items():
        L += [f"## Detector `{name}` ({d['seconds']:.1f} s for {len(r['sweeps'])} sweeps)", "",
              "| tilt (deg) | frames | no contact | " + " | ".join(BINS)
              + " | paper < 0.25 | paper >= 0.75 | mean lambda_c | F1 |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for t in d["tilts"]:
            f = t["fractions"]
            L.append(
                f"| {t['tilt_deg']:.0f} | {t['frames_with_bone']} | {t['frames_without_contact']} | "
                f"{_pct(f[0])} | {_pct(f[1])} | "
                f"{_pct(f[2])} | {_pct(f[3])} | {_pct(t['paper_below_025'])} | "
                f"{_pct(t['paper_at_least_075'])} | {t['mean_lambda_c']:.2f} | {t['f1']:.2f} |"
            )
        L += ["", f"![{name}](bone_eval/{name}/tilt_study.png)", ""]
    L += ["## Targets", ""] + [f"- {t}" for t in r["targets"]] + [""]
    L += ["## Reading the tables", ""] + [f"- {line}" for line in _reading(r)] + [""]
    return "\n".join(L)


def _reading(r: dict) -> list[str]:
    """Where each detector's histogram turns over, against the paper's gradual spread."""
    out = []
    for name, d in r["detectors"].items():
        tilts = d["tilts"]
        fall = next(
            (
                (a["tilt_deg"], b["tilt_deg"])
                for a, b in zip(tilts, tilts[1:], strict=False)
                if a["fractions"][3] >= 0.5 > b["fractions"][3]
            ),
            None,
        )
        where = (
            f"between {fall[0]:.0f} and {fall[1]:.0f} deg" if fall else "nowhere in the range"
        )
        out.append(f"`{name}`: the share with lambda_c >= 0.75 drops below half {where}.")
    out.append(
        "The paper's histograms spread gradually (Fig. 3: 70 % of frames >= 0.75 at 0 deg, "
        "6 to 34 % below 0.25 at every tilt); the simulated ones turn over within one 5 deg "
        "step. In the simulated forearm (longitudinal view, out-of-plane tilt) the bone "
        "band's intensity is 0.08 of its 0 deg value at 5 deg and 0.007 at 10 deg "
        "(docs/ultrasound_sim.md), and the smooth bone mesh gives nearly the same incidence "
        "in every frame of a sweep, so a frame shows the bone clearly or not at all; in vivo "
        "the cortex's local curvature and roughness and the subject's motion vary the "
        "incidence from frame to frame, which spreads the histogram."
    )
    out.append(
        "lambda_c and F1 are both scored against all bone on the image plane (visible or "
        "not, `ground_truth=\"full\"`): a detector that marked shadowed bone whose echo is "
        "gone would score 1 at every tilt, which is what the CNN did before its training "
        "set went past 20 deg (docs/bone_eval.md, the CNN detector)."
    )
    return out


if __name__ == "__main__":
    sys.exit(main())
