"""Plots of a rotation's lateral force and the estimated zero crossings (cf. Fig. 5).

matplotlib is imported lazily so that the estimators do not pay for it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np

from normal_align.estimate import Calibration, true_zero_crossing_angle
from normal_align.improved import rotation_samples
from normal_align.result import NormalEstimate
from usacq.io.alignment_log import AlignmentLog

__all__ = ["plot_fit"]

_LATERAL = {"x": (1, "F_y"), "y": (0, "F_x")}


def plot_fit(
    path: str | os.PathLike[str],
    log: AlignmentLog,
    calibration: Calibration,
    estimates: Sequence[NormalEstimate],
) -> None:
    """Write a PNG: per contact rotation, the compensated lateral force against the
    measured rotation angle, the zero crossing of each estimate, the ground truth
    when known, and the improved method's fitted model.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [k for k in ("out_of_plane", "in_plane") if log.has(k)]
    fig, axes = plt.subplots(1, len(kinds), figsize=(6.0 * len(kinds), 4.2), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        rec = log.rotation(kind)
        s2t = calibration.sensor2tcp if calibration.sensor2tcp is not None else log.sensor2tcp
        s = rotation_samples(
            rec, calibration.load, s2t, log.sensor_clock_offset, calibration.latency
        )
        idx, label = _LATERAL[rec.command.axis]
        ang = np.degrees(s.angle)
        ax.plot(ang, s.reaction_tcp[:, idx], ".", ms=2, color="0.6", label=f"measured tcp {label}")
        for est in estimates:
            for r in est.rotations:
                if r.kind != kind:
                    continue
                line = ax.axvline(math.degrees(r.angle), lw=1.2, ls="--", label=f"{est.method}")
                if r.method == "improved":
                    a = float(r.details["lateral_gain_a"])  # type: ignore[arg-type]
                    fz = float(np.mean(-s.reaction_tcp[:, 2]))
                    grid = np.linspace(s.angle.min(), s.angle.max(), 200)
                    ax.plot(
                        np.degrees(grid),
                        a * np.tan(grid - r.angle) * fz,
                        color=line.get_color(),
                        lw=1.5,
                        label="improved model",
                    )
        if log.true_normal_base is not None:
            phi_true = true_zero_crossing_angle(
                rec.tcp2base[0], rec.command.axis, log.true_normal_base
            )
            ax.axvline(math.degrees(phi_true), color="k", lw=1.5, label="ground truth")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel(f"rotation about {rec.command.axis}_tcp from first pose (deg)")
        ax.set_ylabel(f"reaction force tcp {label} (N)")
        ax.set_title(kind.replace("_", "-") + " rotation")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=120)
    plt.close(fig)
