"""Running a benchmark's independent cases on dask.distributed, with a progress bar, and
writing what the trial benchmarks report.

A LocalCluster of single-threaded worker processes unless ``scheduler`` names a cluster
(``tcp://host:8786``), as the alignment and registration benchmarks take it.
:func:`run_header` and :func:`write_results` are the record every trial benchmark keeps
(what ran, where, how long) and its three outputs (JSON with the trials beside the
markdown page, the summary as JSON on stdout).
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Callable
from datetime import date
from pathlib import Path
from typing import Any

__all__ = [
    "add_cluster_arguments",
    "run_header",
    "run_on_dask",
    "run_sentence",
    "run_timed",
    "write_results",
]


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


def add_cluster_arguments(parser: Any) -> None:
    """``--workers`` and ``--scheduler``, as every dask benchmark takes them."""
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    parser.add_argument(
        "--scheduler", default=None, help="dask scheduler address (default: local)"
    )


def run_timed(fn: Callable[[Any], Any], specs: list[Any], args: Any) -> tuple[list[Any], float]:
    """:func:`run_on_dask` with ``args.scheduler`` and ``args.workers``; the trials and the
    wall time, s."""
    import time

    t0 = time.perf_counter()
    trials = run_on_dask(fn, specs, args.scheduler, args.workers, "trials")
    return trials, time.perf_counter() - t0


def run_header(
    name: str, argv: list[str] | None, workers: int, scheduler: str | None, wall: float
) -> dict[str, Any]:
    """What ran (``python benchmarks/NAME.py ARGS``), when, on what, and for how long."""
    return {
        "benchmark": name,
        "date": date.today().isoformat(),
        "command": f"python benchmarks/{name}.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}",
        "workers": workers if not scheduler else scheduler,
        "wall_time_s": wall,
    }


def run_sentence(res: dict[str, Any], what: str) -> str:
    """The report's first sentence from :func:`run_header`'s fields: when, what command,
    on what, ``what`` ran (e.g. ``"40 trials, 0 failed"``), and how long."""
    return (
        f"Run on {res['date']} with `{res['command']}` ({res['machine']}; {what}, "
        f"{res['wall_time_s']:.0f} s wall time on {res['workers']} workers)."
    )


def write_results(
    out: str | Path, res: dict[str, Any], trials: list[Any], markdown: Callable[[Any], str]
) -> None:
    """``out`` (markdown of ``res``), ``out`` with ``.json`` (``res`` and every trial), and
    ``res`` as JSON on stdout."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".json").write_text(
        json.dumps({**res, "trials": trials}, indent=1, default=str)
    )
    path.write_text(markdown(res))
    print(json.dumps(res, indent=2, default=str))
