"""Regenerate the small sample files committed under datasets/samples/.

Run: ``python datasets/make_samples.py``.  Deterministic (fixed seeds).
"""

from __future__ import annotations

import math
from pathlib import Path

from usacq.io.alignment_log import write_alignment_log
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log

HERE = Path(__file__).resolve().parent / "samples"


def main() -> None:
    cfg = SyntheticLogConfig(
        latency=0.05,
        extra={"card": "datasets/samples/README.md", "case": "paper Fig. 5, 5 deg phantom"},
    )
    path = write_alignment_log(HERE / "fig5_phantom5_linear.h5", synthesize_log(cfg, seed=5))
    print(path)
    cfg_bf = cfg.with_(
        back_and_forth=True,
        angular_velocity=0.1,
        out_of_plane_range=(math.radians(-8.0), math.radians(8.0)),
        in_plane_range=(math.radians(-8.0), math.radians(8.0)),
        friction_bias=0.05,
        extra={"card": "datasets/samples/README.md", "case": "fast forth-and-back, friction"},
    )
    path = write_alignment_log(
        HERE / "fast_back_and_forth_friction.h5", synthesize_log(cfg_bf, seed=6)
    )
    print(path)


if __name__ == "__main__":
    main()
