"""Shared fixtures."""

from __future__ import annotations

import importlib
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest


@pytest.fixture
def register_plugins(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Callable[[dict[str, str]], None]:
    """Register temporary ``usacq.plugins`` entry points.

    Call with ``{entry_point_name: module_source}``; each module defines ``Plugin``
    and is registered as ``<name> = <module>:Plugin`` in a throw-away distribution
    on ``sys.path``, found by ``importlib.metadata`` like any installed plugin.
    """
    created: list[str] = []

    def register(plugins: dict[str, str]) -> None:
        dist = tmp_path / "usacq_test_plugins-0.0.dist-info"
        dist.mkdir(exist_ok=True)
        (dist / "METADATA").write_text(
            "Metadata-Version: 2.1\nName: usacq-test-plugins\nVersion: 0.0\n"
        )
        lines = ["[usacq.plugins]"]
        for name, source in plugins.items():
            module = f"usacq_test_plugin_{name}"
            (tmp_path / f"{module}.py").write_text(textwrap.dedent(source))
            lines.append(f"{name} = {module}:Plugin")
            created.append(module)
        (dist / "entry_points.txt").write_text("\n".join(lines) + "\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        importlib.invalidate_caches()

    yield register
    for module in created:
        sys.modules.pop(module, None)
