"""B-mode rendering in worker processes, so that a served simulator keeps real time.

Rendering a frame takes tens of milliseconds of CPU in Python and numpy; done in the
process that steps the robot and streams the F/T samples, it competes with them for
the interpreter lock and (when done between two servo steps) stops them outright.
:class:`RenderPool` renders :class:`~usacq.sim.image_source.FrameRequest` records in
worker processes instead:

* each worker is started with the ``spawn`` method (the serving process has threads,
  which ``fork`` would copy in an undefined state), builds the simulator once from a
  :class:`~usacq.sim.image_source.RenderSpec` (the same scene, probe, configuration and
  seed, so the same images for the same poses) and optionally lowers its own
  scheduling priority (``os.nice``);
* at most one request per worker is being rendered; requests waiting beyond
  ``max_waiting`` are dropped, the oldest first, and counted: when rendering falls
  behind, images are dropped (the freshest kept), never anything else;
* :meth:`RenderPool.collect` returns the finished frames in request order (a frame
  that finished before an older one waits for it), each stamped with its acquisition
  time on the robot clock, as the in-process source stamps it.

:class:`PooledImageSource` is the ``ImageSource`` face of a pool: requests come in
through :meth:`PooledImageSource.request` (the simulation thread, between two servo
steps: cheap), frames go out through :meth:`PooledImageSource.drain` (the image
server's thread).
"""

from __future__ import annotations

import collections
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from usacq.devices.base import ImageFrame
from usacq.sim.image_source import FrameRequest, RenderSpec, SimImageSource, render_frame

__all__ = ["PooledImageSource", "RenderPool", "RenderPoolStats"]

logger = logging.getLogger(__name__)

# One renderer per worker process, built by the initializer.
_WORKER: dict[str, Any] = {}


def _exit_with_parent(sentinel: int) -> None:
    multiprocessing.connection.wait([sentinel])
    os._exit(0)  # the serving process is gone (killed): so is its renderer


def _init_worker(spec: RenderSpec, nice: int, threads: int, ground_truth: bool) -> None:
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(
            target=_exit_with_parent, args=(parent.sentinel,), name="render-watchdog", daemon=True
        ).start()
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        # started by a real-time server (a restarted worker inherits its policy):
        # rendering is normal work and must never hold up the servo loop
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if nice:
        try:
            os.nice(nice)
        except OSError:  # not permitted here: render at the normal priority
            pass
    try:
        import cv2

        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover - cv2 is a dependency of the renderer
        pass
    _WORKER["simulator"] = spec.build()
    _WORKER["latency"] = spec.latency
    _WORKER["ground_truth"] = ground_truth


def _ready() -> int:
    return os.getpid()


def _render(request: FrameRequest) -> ImageFrame:
    return render_frame(_WORKER["simulator"], request, _WORKER["latency"], _WORKER["ground_truth"])


@dataclass(frozen=True)
class RenderPoolStats:
    """Counters of a :class:`RenderPool` since :meth:`~RenderPool.start`.

    Attributes
    ----------
    requested : int
        Requests received.
    rendered : int
        Frames rendered and returned by :meth:`~RenderPool.collect`.
    dropped : int
        Requests dropped unrendered because rendering was behind.
    failed : int
        Requests whose rendering raised (logged).
    in_flight : int
        Being rendered now.
    waiting : int
        Queued for a free worker.
    """

    requested: int = 0
    rendered: int = 0
    dropped: int = 0
    failed: int = 0
    in_flight: int = 0
    waiting: int = 0


class RenderPool:
    """Worker processes rendering B-mode frames.

    Parameters
    ----------
    spec : RenderSpec
        What determines the images (``SimImageSource.spec()``).
    workers : int
        Worker processes (one renders a 20 Hz stream on a core of the development
        machine with time to spare).
    nice : int
        Added to the workers' niceness (lower priority than the servo loop's
        process); 0 leaves it.
    max_waiting : int
        Requests queued for a free worker; beyond it the oldest are dropped.
    threads : int
        OpenCV threads per worker.
    start_method : str
        ``"spawn"`` or ``"forkserver"`` (never ``"fork"``: the serving process has
        threads).
    ground_truth : bool
        Return the frames' ground truth in ``extras`` (as ``SimImageSource`` does);
        False returns ``true_tcp2base`` only, less to copy between processes.
    """

    def __init__(
        self,
        spec: RenderSpec,
        workers: int = 1,
        *,
        nice: int = 5,
        max_waiting: int = 1,
        threads: int = 1,
        start_method: str = "spawn",
        ground_truth: bool = True,
    ) -> None:
        if not isinstance(spec, RenderSpec):
            raise ValueError(f"spec: expected a RenderSpec, got {type(spec).__name__}")
        for name, value, low in (
            ("workers", workers, 1),
            ("max_waiting", max_waiting, 0),
            ("threads", threads, 1),
            ("nice", nice, 0),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(
                f"start_method: expected 'spawn' or 'forkserver', got {start_method!r}"
            )
        self.spec = spec
        self.workers = workers
        self.nice = nice
        self.max_waiting = max_waiting
        self.threads = threads
        self.start_method = start_method
        self.ground_truth = bool(ground_truth)
        # Reentrant: a future already done runs its callback inside _dispatch.
        self._lock = threading.RLock()
        self._executor: ProcessPoolExecutor | None = None
        self._waiting: collections.deque[FrameRequest] = collections.deque()
        self._in_flight: collections.deque[Future[ImageFrame]] = collections.deque()
        self._running = 0
        self._closed = False
        self._counts = dict.fromkeys(("requested", "rendered", "dropped", "failed"), 0)
        #: Why the pool stopped, when a worker died.
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ life cycle
    def start(self, timeout: float = 120.0) -> RenderPool:
        """Start the workers and wait until each has built its renderer.

        Raises
        ------
        RuntimeError
            Already started, or a worker did not get ready within ``timeout`` s.
        """
        if self._executor is not None or self._closed:
            raise RuntimeError("RenderPool: already started")
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout: expected > 0 s, got {timeout!r}")
        self._executor = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context(self.start_method),
            initializer=_init_worker,
            initargs=(self.spec, self.nice, self.threads, self.ground_truth),
        )
        ready = [self._executor.submit(_ready) for _ in range(self.workers)]
        done, pending = wait_futures(ready, timeout)
        if pending:
            self.close()
            raise RuntimeError(f"RenderPool: workers not ready within {timeout:g} s")
        try:
            for f in done:
                f.result()  # raises what a worker's initializer raised
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop the workers (frames being rendered are abandoned); idempotent."""
        with self._lock:
            self._closed = True
            self._waiting.clear()
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> RenderPool:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stats(self) -> RenderPoolStats:
        with self._lock:
            return RenderPoolStats(
                **self._counts, in_flight=self._running, waiting=len(self._waiting)
            )

    # ------------------------------------------------------------------ work
    def submit(self, requests: list[FrameRequest]) -> None:
        """Queue frames to render (cheap: never waits for a worker)."""
        if not requests:
            return
        with self._lock:
            if self._closed:
                return
            self._counts["requested"] += len(requests)
            self._waiting.extend(requests)
            self._dispatch()
            while len(self._waiting) > self.max_waiting:
                self._waiting.popleft()
                self._counts["dropped"] += 1

    def _dispatch(self) -> None:
        """Hand waiting requests to free workers (holding ``_lock``)."""
        executor = self._executor
        if executor is None:
            return
        while self._waiting and self._running < self.workers:
            request = self._waiting.popleft()
            try:
                future = executor.submit(_render, request)
            except RuntimeError as exc:  # broken pool or shutting down
                self.error = self.error or exc
                self._waiting.clear()
                return
            self._running += 1
            self._in_flight.append(future)
            future.add_done_callback(self._finished)

    def _finished(self, future: Future[ImageFrame]) -> None:
        with self._lock:
            self._running -= 1
            self._dispatch()

    def collect(self) -> list[ImageFrame]:
        """The frames finished since the last call, in request order.

        Raises
        ------
        RuntimeError
            The pool broke (a worker died); :attr:`error` says why.
        """
        frames: list[ImageFrame] = []
        with self._lock:
            while self._in_flight and self._in_flight[0].done():
                future = self._in_flight.popleft()
                if future.cancelled():
                    continue
                exc = future.exception()
                if exc is None:
                    frames.append(future.result())
                    self._counts["rendered"] += 1
                    continue
                self._counts["failed"] += 1
                if isinstance(exc, BrokenProcessPool):
                    self.error = exc
                else:
                    logger.error("RenderPool: rendering a frame failed: %r", exc)
            error = self.error
        if error is not None and not frames:
            raise RuntimeError(f"RenderPool: the render workers stopped: {error!r}")
        return frames


class PooledImageSource:
    """``ImageSource`` whose frames are rendered by a :class:`RenderPool`.

    Parameters
    ----------
    source : SimImageSource
        Says which frames are due and where the probe was (its own renderer is not
        used: build it with ``lazy=True``).
    pool : RenderPool
        Started by :meth:`start` unless already running.
    """

    def __init__(self, source: SimImageSource, pool: RenderPool) -> None:
        self.source = source
        self.pool = pool

    def start(self, timeout: float = 120.0) -> PooledImageSource:
        """Start the pool's workers (blocks until they are ready)."""
        self.pool.start(timeout)
        return self

    def close(self) -> None:
        self.pool.close()

    def request(self, t: float | None = None) -> None:
        """Queue the frames due by now (call between two servo steps; cheap).

        ``t`` (the robot time just reached, s) lets a step listener skip the world
        read when no frame is due yet.
        """
        if t is not None and t < self.source.next_time:
            return
        self.pool.submit(self.source.due())

    def drain(self) -> list[ImageFrame]:
        """The frames rendered since the last call, oldest first."""
        return self.pool.collect()
