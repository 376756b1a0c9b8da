"""Fixtures for the OpenIGTLink tests: free ports and deadline-bounded polling."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Return a function giving a TCP port on 127.0.0.1 that was free a moment ago."""
    return _free_port


@pytest.fixture
def eventually() -> Callable[..., None]:
    """``eventually(predicate, timeout=5.0, what="...")``: poll until true, fail at the deadline."""

    def wait(predicate: Callable[[], bool], timeout: float = 5.0, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        tick = threading.Event()
        while not predicate():
            if time.monotonic() > deadline:
                pytest.fail(f"{what} not reached within {timeout} s")
            tick.wait(0.005)

    return wait


@pytest.fixture(autouse=True)
def no_leaked_igtl_threads(eventually: Callable[..., None]) -> Iterator[None]:
    """Every test must close what it starts: no ``igtl-*`` thread may outlive it."""
    yield
    eventually(
        lambda: not [t for t in threading.enumerate() if t.name.startswith("igtl-")],
        timeout=5.0,
        what="all igtl threads stopped",
    )
