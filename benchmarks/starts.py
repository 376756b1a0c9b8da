"""Random starts of alignment trials, as the alignment benchmarks draw them."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

__all__ = ["random_starts"]

PHANTOM_TILTS = (0, 5, 10, 15)


def random_starts(
    groups: Sequence[tuple[str, int]], rng_seed: int, first_seed: int
) -> Iterator[dict[str, Any]]:
    """One start per trial: ``group``, ``scene``, ``probe``, ``seed``, ``tilt_in`` and
    ``tilt_out`` (deg, uniform in +-8).

    ``groups``: ``(name, starts)`` in order; ``"phantoms"`` takes the phantoms (alpha_t 0,
    5, 10, 15 in turn, four with the linear probe then four with the convex one), any
    other name is a region scanned with the linear probe.  Seeds count up from
    ``first_seed + 1``; the tilts come from ``numpy.random.default_rng(rng_seed)``.
    """
    rng = np.random.default_rng(rng_seed)
    seed = first_seed
    for group, n in groups:
        for k in range(n):
            seed += 1
            ti, to = rng.uniform(-8, 8, 2)
            if group == "phantoms":
                scene = f"phantom_{PHANTOM_TILTS[k % 4]}"
                probe = ("linear", "convex")[k // 4 % 2]
            else:
                scene, probe = group, "linear"
            yield {"group": group, "scene": scene, "probe": probe, "seed": seed,
                   "tilt_in": float(ti), "tilt_out": float(to)}
