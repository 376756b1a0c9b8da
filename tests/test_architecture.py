"""Import structure: no module imports itself back (the layer contracts run in CI with
``lint-imports``; ``pyproject.toml``)."""

from __future__ import annotations

import sys
from pathlib import Path

import grimp


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Strongly connected groups of modules (Tarjan), modules only (packages excluded)."""
    mods = [m for m in graph.modules]
    adj = {m: set(graph.find_modules_directly_imported_by(m)) for m in mods}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in adj[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10000))
    try:
        for v in mods:
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def test_no_import_cycles():
    # bone_eval.report and bone_eval.tilt_study imported each other; the result records
    # live in bone_eval.results now
    graph = grimp.build_graph("usacq", "normal_align", "bone_eval")
    assert _cycles(graph) == []


def test_every_benchmark_is_named_in_the_architecture():
    """docs/architecture.md says where each benchmark lives and what it measures; a new
    one left out of it is found only by reading the folder."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "architecture.md").read_text()
    missing = sorted(p.name for p in (root / "benchmarks").glob("*.py") if p.name not in text)
    assert not missing, f"benchmarks not named in docs/architecture.md: {missing}"
