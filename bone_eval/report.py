"""Report of a tilt study: markdown tables, a Fig. 3-style bar plot, a per-frame CSV.

Files written by :func:`write_report` into the output folder:

``tilt_study.md``          the histogram table per tilt beside the paper's numbers (the
                           annotated frames), the table of what needs no annotation per
                           tilt (every frame; labelled as not lambda_c), a table per
                           sweep, the settings;
``tilt_study.png``         grouped bars: the four lambda_c bins on x, one bar per tilt,
                           the paper's published fractions as black markers;
``tilt_study_frames.csv``  one row per evaluated frame (:data:`CSV_COLUMNS`).
"""

from __future__ import annotations

import csv
import datetime as _dt
import math
import os
from pathlib import Path

from bone_eval.metrics import LAMBDA_BIN_LABELS
from bone_eval.results import FrameResult, TiltStudyResult

__all__ = [
    "CSV_COLUMNS",
    "format_report",
    "plot_histogram",
    "write_frames_csv",
    "write_report",
]

#: Columns of the per-frame CSV, in order (``nan`` for undefined values).
CSV_COLUMNS: tuple[str, ...] = (
    "sweep",
    "frame",
    "timestamp",
    "tilt_deg",
    "lambda_c",
    "detector",
    "precision",
    "recall",
    "f1",
    "mean_distance_mm",
    "frame_number",
    "gt_columns",
    "detected_columns",
    "annotated",
    "detected_length_mm",
    "echo",
    "confidence",
)


def _pct(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{100 * v:.0f} %"


def _num(v: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{digits}f}"


def _header(columns: list[str]) -> list[str]:
    return ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def format_report(result: TiltStudyResult, figure: str | None = "tilt_study.png") -> str:
    """The markdown report of a study."""
    when = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    gt = (
        "all bone on the image plane (`full_bone_mask`): bone made invisible by the tilt "
        "still counts as missed"
        if result.ground_truth == "full"
        else "visible bone only (`bone_mask`): frames without a visible echo are 'no bone'"
    )
    lines = [
        "# Bone detection vs probe tilt",
        "",
        f"Detector `{result.detector}`; ground truth: {gt}; middle {100 * result.middle:.0f} % "
        f"of each sweep; precision / recall within {result.tolerance_mm:g} mm. Written {when}.",
        "",
        "lambda_c = |DET ∩ GT| / (G_r - G_l) (Jiang et al. 2021, eq. 1). Fractions are of the "
        "evaluated frames with bone in the ground truth; 'no bone' frames are counted apart. "
        "Paper: Jiang et al. 2021, Sec. II-B and Fig. 3 (forearm, linear probe, 5 N, five "
        "195-frame sweeps, Salehi et al.'s CNN detector); '–' where the paper gives no number.",
        "",
    ]
    unannotated = [s.name for s in result.sweeps if s.annotated == 0]
    if unannotated:
        lines += [
            f"**No ground truth** for {len(unannotated)} of {len(result.sweeps)} sweep(s) "
            f"({', '.join(unannotated)}): they have no lambda_c; see 'Without annotation'.",
            "",
        ]
    annotated = [t for t in result.tilts if t.annotated]
    if annotated:
        lines += _header(
            ["tilt (deg)", "sweeps", "frames (bone / none)", *LAMBDA_BIN_LABELS, "< 0.25 paper"]
            + [">= 0.5", ">= 0.5 paper", ">= 0.75", ">= 0.75 paper", "mean lambda_c"]
            + ["precision", "recall", "F1", "distance (mm)"]
        )
    else:
        lines.append("No sweep has ground truth: no lambda_c.")
    for t in annotated:
        lines.append(
            f"| {t.tilt_deg:g} | {t.sweeps} | {t.with_bone} / {t.no_bone} | "
            + " | ".join(_pct(f) for f in t.fractions)
            + f" | {_pct(t.paper_below_025)} | {_pct(t.at_least_050)}"
            f" | {_pct(t.paper_at_least_050)} | {_pct(t.at_least_075)}"
            f" | {_pct(t.paper_at_least_075)} | {_num(t.mean_lambda_c)} | {_num(t.precision)}"
            f" | {_num(t.recall)} | {_num(t.f1)} | {_num(t.mean_distance_mm)} |"
        )
    lines += [
        "",
        "## Without annotation (not lambda_c)",
        "",
        "What the detection gives on every evaluated frame, annotated or not: these need no "
        "ground truth and are **not lambda_c** (a detector that follows speckle has a length "
        "and a confidence too). `detected`: frames with any detected column; `length`: the "
        "detected surface's length, mean over the frames (0 without detection); `echo`: mean "
        "grey level on the detected surface (fraction of full scale); `confidence`: the "
        "detector's own bone probability on its surface (0-1); both over the frames with a "
        "detection.",
        "",
    ]
    lines += _header(
        ["tilt (deg)", "sweeps", "frames", "annotated", "detected", "length (mm)", "echo"]
        + ["confidence"]
    )
    for t in result.tilts:
        lines.append(
            f"| {t.tilt_deg:g} | {t.sweeps} | {t.evaluated} | {t.annotated} | "
            f"{_pct(t.detection_rate)} | {_num(t.mean_detected_length_mm, 1)} | "
            f"{_num(t.mean_echo)} | {_num(t.mean_confidence)} |"
        )
    lines += [
        "",
        "## Sweeps",
        "",
        "`measured` is the mean angle of the probe axis to the true surface normal of the "
        "sweep's alignment log (`<name>.alignment.h5`, when there is one); `axis` the angle "
        "between the sweep's mean probe axis and that of the sweep with the smallest tilt (on "
        "one contact point, the tilt difference actually recorded); `estimated` the mean angle "
        "of the probe axis to the normal the alignment estimated (the recorded "
        "`AlignmentNormal`), with its `verdict`. `no contact`: evaluated "
        "frames without any echo (mean grey level below 1 % of full scale: the probe did not "
        "couple), counted, never cropped away. `ground truth`: where it came from.",
        "",
    ]
    lines += _header(
        ["sweep", "tilt (deg)", "from", "ground truth", "frames", "evaluated (by)"]
        + ["no contact", "bone / none", *LAMBDA_BIN_LABELS, "mean lambda_c", "precision"]
        + ["recall", "F1", "measured (deg)", "axis (deg)", "estimated (deg)", "verdict"]
    )
    for s in result.sweeps:
        lines.append(
            f"| {s.name} | {s.tilt_deg:g} | {s.tilt_source} | {s.ground_truth_source} | "
            f"{s.frames} | {s.evaluated} ({s.selection}) | {s.no_contact} | "
            f"{s.with_bone} / {s.no_bone} | "
            + " | ".join(_pct(f) for f in s.fractions)
            + f" | {_num(s.mean_lambda_c)} | {_num(s.precision)} | {_num(s.recall)}"
            f" | {_num(s.f1)} | {_num(s.measured_tilt_deg, 1)} | {_num(s.axis_angle_deg, 1)}"
            f" | {_num(s.estimated_tilt_deg, 1)} | {s.alignment_verdict or '–'} |"
        )
    if figure:
        lines += ["", f"![lambda_c histogram per tilt]({figure})"]
    lines += [
        "",
        "Per-frame values: `tilt_study_frames.csv`. Edge cases of eq. 1 (docs/bone_eval.md): "
        "no annotated column -> no bone (nan); one annotated column -> denominator 1; empty "
        "detection -> 0; detections outside GT do not count; values above 1 (possible as "
        "printed) fall in the top bin.",
        "",
    ]
    return "\n".join(lines)


def plot_histogram(result: TiltStudyResult, path: str | os.PathLike[str]) -> Path:
    """Fig. 3-style grouped bar plot (PNG, matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    tilts = [t for t in result.tilts if t.annotated]  # lambda_c needs ground truth
    n = max(len(tilts), 1)
    width = 0.8 / n
    x = np.arange(4)
    fig, ax = plt.subplots(figsize=(8.5, 4.2), dpi=120)
    cmap = plt.get_cmap("viridis")
    paper_drawn = False
    for k, t in enumerate(tilts):
        off = (k - (n - 1) / 2) * width
        frac = np.nan_to_num(np.asarray(t.fractions, dtype=float), nan=0.0)
        ax.bar(
            x + off,
            100 * frac,
            width * 0.95,
            color=cmap(k / max(n - 1, 1) * 0.9),
            label=f"{t.tilt_deg:g}° ({t.with_bone} frames)",
        )
        for b, v in ((0, t.paper_below_025), (3, t.paper_at_least_075)):
            if math.isfinite(v):
                ax.plot(
                    [x[b] + off - width * 0.45, x[b] + off + width * 0.45],
                    [100 * v, 100 * v],
                    color="black",
                    lw=2,
                    label=None if paper_drawn else "Jiang et al. 2021",
                )
                paper_drawn = True
    ax.set_xticks(x, [f"λc ∈ {b}" for b in LAMBDA_BIN_LABELS])
    ax.set_ylabel("frames (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"Bone detection vs probe tilt ({result.detector}, {result.ground_truth} GT)")
    if tilts:
        ax.legend(
            fontsize=8,
            title="tilt θt",
            title_fontsize=8,
            loc="upper left",
            bbox_to_anchor=(1.01, 1),
        )
    else:
        ax.text(1.5, 50, "no annotated sweep: no lambda_c", ha="center", va="center")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def _cell(v: object) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else repr(v)
    return str(v)


def write_frames_csv(frames: tuple[FrameResult, ...], path: str | os.PathLike[str]) -> Path:
    """The per-frame table (:data:`CSV_COLUMNS`)."""
    out = Path(path)
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in frames:
            w.writerow([_cell(getattr(r, c)) for c in CSV_COLUMNS])
    return out


def write_report(result: TiltStudyResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write the three files into ``out_dir`` (created); name to path."""
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    fig = plot_histogram(result, folder / "tilt_study.png")
    csv_path = write_frames_csv(result.frames, folder / "tilt_study_frames.csv")
    md = folder / "tilt_study.md"
    md.write_text(format_report(result, fig.name), encoding="utf-8")
    return {"report": md, "figure": fig, "frames": csv_path}
