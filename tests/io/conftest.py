"""Fixtures of the alignment-log tests: a synthetic log written once, and a copy of it
per test to edit with h5py."""

from __future__ import annotations

import pytest

from usacq.io.alignment_log import write_alignment_log
from usacq.sim.analytic import SyntheticLogConfig, synthesize_log


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    p = tmp_path_factory.mktemp("log") / "log.h5"
    write_alignment_log(p, synthesize_log(SyntheticLogConfig(), seed=3))
    return p


@pytest.fixture
def path(tmp_path, original):
    p = tmp_path / "edited.h5"
    p.write_bytes(original.read_bytes())
    return p
