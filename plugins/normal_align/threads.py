"""BLAS thread limits for the estimators.

The estimators do many small matrix operations (3 x 3 rotations, a few-parameter
least squares, a PSO over 24 particles).  A multi-threaded BLAS spends more on waking
its threads than on the work, and on a machine with few cores shared with other
programs it oversubscribes them: the paper's chain took 15 to 34 s per call on two
busy cores with the default threading and 4 s with one thread.  Every public
estimator entry point runs under :func:`single_blas_thread` (threadpoolctl).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any, TypeVar, cast

__all__ = ["single_blas_thread"]

F = TypeVar("F", bound=Callable[..., Any])

_controller: Any = None
_state = threading.local()


def _get_controller() -> Any:
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController()
    return _controller


def single_blas_thread(fn: F) -> F:
    """Decorator: run ``fn`` with the BLAS thread pools limited to one thread.

    The libraries are inspected once per process (the controller is kept); nested
    calls do not limit again.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if getattr(_state, "depth", 0):
            return fn(*args, **kwargs)
        _state.depth = 1
        try:
            with _get_controller().limit(limits=1, user_api="blas"):
                return fn(*args, **kwargs)
        finally:
            _state.depth = 0

    return cast(F, wrapper)
