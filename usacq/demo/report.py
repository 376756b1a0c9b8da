"""The demo's HTML report: one self-contained page (plots as embedded PNG), with every
step's status, its numbers and what they mean, the files written and the command that
reproduces the run."""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from usacq.demo.run import DemoRun

__all__ = ["write_report"]

# What each number means (shown beside it).
_MEANING = {
    "probe_weight_N": "weight of probe and holder identified in free air (eq. 16/17)",
    "latency_ms": "lag of the force readings behind the poses, identified in free air",
    "fit_residual_N": "RMS residual of the load model over the free-air rotations",
    "offset_sensor_N": "the F/T sensor's offset (sensor frame)",
    "normal_base": "estimated surface normal, robot base frame",
    "true_error_deg": "angle between the estimate and the simulator's true skin normal",
    "verdict": "ok: both rotations' fits trusted and the normal certain to 1 deg at two "
    "sigma (docs/normal_align.md, the verdict); repeat otherwise",
    "reasons": "why the verdict is not ok",
    "leak_before_percent": "axial force read as lateral through the nominal mounting, x and y "
    "(what an uncalibrated rig's alignment reads as a tilt)",
    "leak_known_to_percent": "one-sigma uncertainty of that leak after the calibration",
    "rotation_change_deg": "angle between the nominal and the identified sensor mounting",
    "readings": "static readings fitted to gravity",
    "skipped_poses": "calibration poses the arm could not reach",
    "residual_N": "RMS residual of the gravity fit",
    "repeated_rotations": "rotations swept again because the first fit was not trusted",
    "tilt_requested_deg": "tilt from the normal asked for after the alignment",
    "tilt_reached_deg": "angle between the probe axis and the true normal after the alignment",
    "robot_time_s": "simulated robot time of the step",
    "frames": "B-mode frames recorded",
    "skipped_frames": "frames outside the pose stream's time span (not recorded)",
    "contact_force_mean_N": "contact force along z_tcp during the sweep (load removed)",
    "contact_force_std_N": "its standard deviation over the sweep",
    "frames_used": "frames compounded",
    "voxels_measured": "voxels hit by at least one pixel",
    "voxels_filled": "voxels set by hole filling",
    "mean_lambda_c": "mean share of the true bone surface detected per frame (eq. 1)",
    "median_lambda_c": "median over the frames with bone",
    "measured_tilt_deg": "mean angle of the probe axis to the true normal during the sweep",
    "precision": "detected bone pixels within 1 mm of the true surface",
    "recall": "true surface pixels with a detection within 1 mm",
    "mean_distance_mm": "mean distance of the detections to the true surface",
    "points": "bone points mapped into the robot base",
    "points_to_true_surface_rms_mm": "RMS distance of those points to the true bone mesh",
    "tre_start_mm": "mean landmark error of the start (the model's displacement)",
    "tre_mm": "mean landmark error after registration (16 landmarks near the sweep)",
    "fitness_mm": "RMS point-to-surface distance of the inliers after registration",
    "inlier_ratio": "share of points within 1 mm of the registered model",
    "constrained_motions": "rigid motions (of 6) that the points constrain",
    "incidence_bias_mm": "estimated shift of obliquely imaged bone towards the probe, per "
    "unit sin(incidence)",
}


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _plot_alignment(run: DemoRun) -> str | None:
    outcome = run.state.get("alignment")
    session_cal = run.state.get("calibration")
    if outcome is None or session_cal is None:
        return None
    from normal_align.plots import plot_fit

    path = run.out_dir / "alignment_fit.png"
    plot_fit(path, outcome.log, session_cal, [outcome.estimate])
    run.files["alignment_plot"] = path
    return base64.b64encode(path.read_bytes()).decode("ascii")


def _plot_forces(run: DemoRun) -> str | None:
    f = run.state.get("forces")
    if f is None:
        return None
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    for k, name in enumerate(("Fx", "Fy", "Fz")):
        ax.plot(f["t"], f["tcp"][:, k], lw=1.2, label=f"{name} (TCP)")
    ax.axhline(f["setpoint"], color="k", ls="--", lw=1, label="setpoint")
    ax.set_xlabel("time in the sweep, s")
    ax.set_ylabel("contact force, N")
    ax.set_title("Contact force during the sweep (measured wrench minus the probe load)")
    ax.legend(loc="best", fontsize=8, ncol=4)
    ax.grid(alpha=0.3)
    return _png(fig)


def _plot_lambda(run: DemoRun) -> str | None:
    ev = run.state.get("evaluation")
    if ev is None:
        return None
    import matplotlib.pyplot as plt

    from bone_eval import LAMBDA_BIN_EDGES

    lam = np.array([fr.lambda_c for fr in ev.frames], dtype=np.float64)
    idx = np.array([fr.frame for fr in ev.frames])
    fig, (a, b) = plt.subplots(1, 2, figsize=(9.5, 3.2))
    a.plot(idx, lam, ".", ms=3)
    a.set_xlabel("frame")
    a.set_ylabel("lambda_c")
    a.set_ylim(-0.05, 1.05)
    a.set_title("lambda_c per frame (nan: no bone in the frame)")
    a.grid(alpha=0.3)
    good = lam[np.isfinite(lam)]
    edges = np.asarray(LAMBDA_BIN_EDGES, dtype=np.float64)
    edges = edges[np.isfinite(edges)]
    b.hist(good, bins=20 if edges.size < 2 else np.unique(np.r_[0.0, edges, 1.0]), rwidth=0.9)
    b.set_xlabel("lambda_c")
    b.set_ylabel("frames")
    b.set_title(f"histogram ({good.size} frames with bone)")
    return _png(fig)


def _plot_volume(run: DemoRun) -> str | None:
    vol = run.state.get("volume")
    if vol is None:
        return None
    import matplotlib.pyplot as plt

    v = np.asarray(vol.values)
    sp = vol.grid.spacing * 1e3
    nx, ny, nz = v.shape
    # maximum intensity projections along each robot-base axis, z (up) drawn upwards
    cuts = (
        ("along x", v.max(axis=0).T, (0, ny * sp, 0, nz * sp), "y, mm", "z, mm"),
        ("along y", v.max(axis=1).T, (0, nx * sp, 0, nz * sp), "x, mm", "z, mm"),
        ("along z", v.max(axis=2).T, (0, nx * sp, 0, ny * sp), "x, mm", "y, mm"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for ax, (name, img, ext, xl, yl) in zip(axes, cuts, strict=True):
        ax.imshow(img, cmap="gray", extent=ext, origin="lower", aspect="equal")
        ax.set_title(f"projection {name}", fontsize=10)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    fig.suptitle("Compounded volume: maximum intensity, robot base axes from the grid's corner")
    return _png(fig)


def _value(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def write_report(run: DemoRun) -> Path:
    """Write ``report.html`` into the run's folder; plots that cannot be drawn are named."""
    import matplotlib

    matplotlib.use("Agg")
    e = html.escape
    o = run.options
    ok = run.ok
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>usacq demo: {e(o.scene)}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;"
        "padding:3px 8px;text-align:left;vertical-align:top}.ok{color:#080}.failed{color:#b00}"
        ".skipped{color:#888}code{background:#f4f4f4;padding:1px 4px}"
        "img{max-width:100%;height:auto}"
        "</style></head><body>",
        f"<h1>usacq demo on the simulated {e(o.scene)}</h1>",
        f"<p><b class='{'ok' if ok else 'failed'}'>"
        f"{'every step succeeded' if ok else 'not every step succeeded'}</b>. "
        f"Output folder <code>{e(str(run.out_dir))}</code>. Reproduce with "
        f"<code>{e(o.command(run.out_dir.parent))}</code> (a new folder under "
        f"<code>{e(str(run.out_dir.parent))}</code>).</p>",
        "<p>Truths (true normal, bone mesh, bone masks) come from the simulated scene; the "
        "methods never see them.</p>",
        "<h2>Steps</h2><table><tr><th>#</th><th>step</th><th>status</th><th>time, s</th>"
        "<th>result</th></tr>",
    ]
    for k, s in enumerate(run.steps, 1):
        text = s.error if s.status == "failed" else s.summary
        parts.append(
            f"<tr><td>{k}</td><td>{e(s.title)}</td><td class='{e(s.status)}'>{e(s.status)}</td>"
            f"<td>{s.seconds:.1f}</td><td>{e(text)}</td></tr>"
        )
    parts.append("</table>")
    plots = {
        "align": ("Alignment: lateral force against the rotation angle, and the fits",
                  _plot_alignment),
        "sweep": ("Sweep: contact force", _plot_forces),
        "compound": ("Compounded volume", _plot_volume),
        "evaluate": ("Bone visibility", _plot_lambda),
    }
    for s in run.steps:
        if s.status != "ok":
            continue
        parts.append(f"<h2>{e(s.title[0].upper() + s.title[1:])}</h2>")
        parts.append("<table><tr><th>quantity</th><th>value</th><th>meaning</th></tr>")
        for key, v in s.numbers.items():
            parts.append(
                f"<tr><td>{e(key)}</td><td>{e(_value(v))}</td>"
                f"<td>{e(_MEANING.get(key, ''))}</td></tr>"
            )
        parts.append("</table>")
        if s.name in plots:
            title, fn = plots[s.name]
            try:
                data = fn(run)
            except Exception as exc:  # noqa: BLE001 - a plot never stops the report
                parts.append(f"<p class='failed'>plot not drawn: {e(type(exc).__name__)}: "
                             f"{e(str(exc))}</p>")
                continue
            if data:
                parts.append(f"<p><b>{e(title)}</b><br><img alt='{e(title)}' "
                             f"src='data:image/png;base64,{data}'></p>")
    parts.append("<h2>Files</h2><table><tr><th>what</th><th>path</th></tr>")
    for role, p in sorted(run.files.items()):
        parts.append(f"<tr><td>{e(role)}</td><td><code>{e(str(p))}</code></td></tr>")
    parts.append(
        "</table><p>Formats: <code>docs/formats.md</code> (alignment logs, sweep sequences "
        "that open in 3D Slicer), <code>docs/compound.md</code> (volumes, transforms), "
        "<code>docs/bone_eval.md</code> (lambda_c).</p></body></html>"
    )
    out = run.out_dir / "report.html"
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join(parts))
    tmp.replace(out)
    return out
