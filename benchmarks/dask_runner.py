"""Running a benchmark's independent cases on dask.distributed, with a progress bar.

A LocalCluster of single-threaded worker processes unless ``scheduler`` names a cluster
(``tcp://host:8786``), as the alignment and registration benchmarks take it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

__all__ = ["run_on_dask"]


def run_on_dask(
    fn: Callable[[Any], Any], specs: list[Any], scheduler: str | None, workers: int, desc: str
) -> list[Any]:
    """``fn(spec)`` for every spec on the cluster, in completion order."""
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    try:
        futures = client.map(fn, specs, pure=False)
        return [
            fut.result()
            for fut in tqdm(as_completed(futures), total=len(futures), desc=desc, file=sys.stderr)
        ]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
