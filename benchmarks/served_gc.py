"""How long a full garbage collection holds the served simulator's interpreter lock.

Run::

    python benchmarks/served_gc.py [--scene forearm] [--repeats 5]

Starts a :class:`usacq.sim.serve.SimServer` in this process (the world, its meshes and
grids, the peers and their threads, as ``usacq sim serve`` has them), lets it run for a
second, then times full collections (``gc.collect()``): with the server's objects frozen
as ``SimServer.start`` leaves them (``gc.freeze()``), and with them given back to the
collector (``gc.unfreeze()``, as before the change), alternately, ``--repeats`` times
each.  While a collection runs it holds the interpreter lock: no thread of the server,
no stream, runs.  Prints JSON and writes ``docs/results/served_gc.md``.
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _collect_ms() -> float:
    t0 = time.perf_counter()
    gc.collect()
    return 1e3 * (time.perf_counter() - t0)


def measure(scene: str, repeats: int) -> dict[str, Any]:
    from usacq.sim.serve import SimServer

    server = SimServer(scene)
    server.start()
    try:
        time.sleep(1.0)
        frozen_objects = gc.get_freeze_count()
        frozen, unfrozen = [], []
        for _ in range(repeats):
            frozen.append(_collect_ms())
            gc.unfreeze()
            unfrozen.append(_collect_ms())
            gc.collect()
            gc.freeze()
        tracked = len(gc.get_objects()) + gc.get_freeze_count()
    finally:
        server.close()
    return {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "scene": scene,
        "repeats": repeats,
        "frozen_objects_at_start": frozen_objects,
        "tracked_objects": tracked,
        "full_collection_ms_frozen": [round(v, 3) for v in frozen],
        "full_collection_ms_unfrozen": [round(v, 3) for v in unfrozen],
        "median_ms_frozen": round(sorted(frozen)[len(frozen) // 2], 3),
        "median_ms_unfrozen": round(sorted(unfrozen)[len(unfrozen) // 2], 3),
    }


def write_report(path: Path, r: dict[str, Any], command: str) -> None:
    ratio = r["median_ms_unfrozen"] / max(r["median_ms_frozen"], 1e-9)
    lines = [
        "# A full garbage collection in the served simulator",
        "",
        f"Run on {r['date']} ({r['machine']}, Python {r['python']}) with `{command}`.",
        "",
        f"A `SimServer` for the `{r['scene']}` scene in the benchmark's process; "
        f"{r['frozen_objects_at_start']} objects frozen by `SimServer.start` "
        f"({r['tracked_objects']} tracked in all). Full collections (`gc.collect()`), "
        "frozen and unfrozen alternately; each holds the interpreter lock, so no thread "
        "of the server runs meanwhile.",
        "",
        "| objects | full collection, ms (median) | each run, ms |",
        "| --- | --- | --- |",
        f"| frozen at start (`gc.freeze()`, the default) | {r['median_ms_frozen']} | "
        f"{', '.join(str(v) for v in r['full_collection_ms_frozen'])} |",
        f"| given back to the collector (before) | {r['median_ms_unfrozen']} | "
        f"{', '.join(str(v) for v in r['full_collection_ms_unfrozen'])} |",
        "",
        f"Unfrozen, a full collection stalls the served streams {ratio:.0f} times longer "
        "(same process, same objects, alternating runs). The streams' gaps on a busy host: "
        "`docs/results/realtime_peers.md`.",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--scene", default="forearm")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "served_gc.md")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats: expected >= 1, got {args.repeats}")
    r = measure(args.scene, args.repeats)
    print(json.dumps(r, indent=2))
    command = "python benchmarks/served_gc.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    write_report(args.out, r, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
