"""Device backends found by name through the ``usacq.backends`` entry points."""

from __future__ import annotations

import importlib
import sys
import textwrap

import pytest

from usacq.acquisition import ConfigError, Session
from usacq.backends import ENTRY_POINT_GROUP, BackendError, available_backends, load_backend


def test_built_in_backends_are_registered_like_any_other():
    assert {"sim", "igtl", "netft"} <= set(available_backends())
    assert load_backend("igtl", "robot").roles == ("robot", "image_source")
    assert load_backend("netft", "force_sensor").roles == ("force_sensor",)
    with pytest.raises(BackendError, match=r"backend 'netft' does not serve robot"):
        load_backend("netft", "robot")
    with pytest.raises(BackendError, match=r"backend 'ros' is not installed \(installed: .*sim"):
        load_backend("ros")


def test_a_third_party_backend_is_found_by_name(tmp_path, monkeypatch):
    dist = tmp_path / "usacq_test_backend-0.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: usacq-test-backend\nVersion: 0.0\n"
    )
    (dist / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\nbench = usacq_test_backend:Bench\n"
    )
    (tmp_path / "usacq_test_backend.py").write_text(
        textwrap.dedent(
            """
            from usacq.sim.backend import SimBackend

            class Bench(SimBackend):
                name = "bench"
                opened = 0

                def open_all(self, config, *args, **kw):
                    type(self).opened += 1
                    return super().open_all(config, "phantom_0", *args[1:], **kw)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    lab = tmp_path / "lab.toml"
    lab.write_text(
        '[robot]\nbackend = "bench"\n[force_sensor]\nbackend = "bench"\n'
        '[image_source]\nbackend = "bench"\n[plugins]\nenabled = []\n'
    )
    try:
        with Session.from_config(lab) as s:
            assert s.extras["source"].startswith("sim:phantom_0")
        assert sys.modules["usacq_test_backend"].Bench.opened == 1
    finally:
        sys.modules.pop("usacq_test_backend", None)


@pytest.mark.parametrize(
    ("sections", "match"),
    [
        ('[robot]\nbackend = "netft"\n', r"lab.toml: backend 'netft' does not serve robot"),
        (
            '[robot]\nbackend = "sim"\n[force_sensor]\nbackend = "netft"\n',
            r"backend 'sim' drives robot, force_sensor and image_source together",
        ),
    ],
)
def test_backend_mistakes_are_one_line_config_errors(tmp_path, sections, match):
    lab = tmp_path / "lab.toml"
    lab.write_text(sections)
    with pytest.raises(ConfigError, match=match):
        Session.from_config(lab)


def test_acquisition_does_not_import_the_simulator():
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "usacq" / "acquisition"
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert not node.module.startswith("usacq.sim"), f"{path.name} imports {node.module}"
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("usacq.sim") for a in node.names), path.name
