"""Progress of long commands: one line per step with the elapsed time, bars for long steps.

Every long ``usacq`` command reports through one :class:`Progress` on stderr, so that its
results on stdout (``--json``) stay clean::

    from usacq.progress import Progress

    progress = Progress()                      # stderr; Progress(enabled=False) is silent
    progress("loading the simulator")          # [   0.0 s] loading the simulator
    with progress.step("compound"):            # [   0.1 s] compound
        with progress.bar(211, "compound") as bar:
            for frame in frames:
                ...
                bar.update()                   # a tqdm bar while it runs
                                               # [   2.3 s] compound: done in 2.2 s

A :class:`Progress` is a ``Callable[[str], None]``, the ``on_progress`` callback the
library takes (``Session.sweep``, ``normal_align.procedure.align``), so one object carries
a command's messages from every layer.  An interface other than a terminal (the GUI)
subclasses it and overrides :meth:`Progress.write_line` and :meth:`Progress.on_bar`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any, TextIO

__all__ = ["Bar", "Progress", "ProgressCallback"]

#: What library functions take as ``on_progress``: one line of text per step.
ProgressCallback = Callable[[str], None]


class Bar:
    """A progress bar of ``total`` items (a tqdm bar on the stream when enabled).

    Use as a context manager; :meth:`update` after each item (or batch).
    """

    def __init__(self, owner: Progress, total: int, desc: str, unit: str = "frame") -> None:
        self.owner = owner
        self.total = int(total)
        self.desc = desc
        self.done = 0
        self._tqdm: Any = None
        if owner.enabled and owner.bars:
            from tqdm import tqdm

            tty = bool(getattr(owner.stream, "isatty", lambda: False)())
            self._tqdm = tqdm(
                total=self.total,
                desc=f"{'':11}{desc}",
                unit=unit,
                file=owner.stream,
                leave=False,
                mininterval=0.1 if tty else 2.0,
                dynamic_ncols=tty,
            )

    def update(self, n: int = 1) -> None:
        """``n`` more items done."""
        self.done += int(n)
        if self._tqdm is not None:
            self._tqdm.update(int(n))
        self.owner.on_bar(self.desc, self.done, self.total)

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None

    def __enter__(self) -> Bar:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Progress:
    """Progress lines (``[  12.3 s] message``) and bars on a stream, by default stderr.

    Parameters
    ----------
    stream : text stream, optional
        Default ``sys.stderr`` (looked up when writing, so pytest's capture sees it).
    enabled : bool
        False: nothing is written (the callbacks still work).
    bars : bool
        Draw bars (tqdm) for :meth:`bar`; lines are written either way.
    """

    def __init__(
        self, stream: TextIO | None = None, *, enabled: bool = True, bars: bool = True
    ) -> None:
        self._stream = stream
        self.enabled = enabled
        self.bars = bars
        self.start = time.perf_counter()

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    @property
    def elapsed(self) -> float:
        """Seconds since this object was made."""
        return time.perf_counter() - self.start

    def say(self, message: str) -> None:
        """One line, prefixed with the elapsed time."""
        if self.enabled:
            self.write_line(f"[{self.elapsed:6.1f} s] {message}")

    __call__ = say

    def write_line(self, line: str) -> None:
        """Write one finished line (override to show it elsewhere)."""
        print(line, file=self.stream, flush=True)

    def on_bar(self, desc: str, done: int, total: int) -> None:
        """Called on every bar update (override to draw the bar elsewhere)."""

    def bar(self, total: int, desc: str, unit: str = "frame") -> Bar:
        """A :class:`Bar` of ``total`` items."""
        return Bar(self, total, desc, unit)

    @contextmanager
    def step(self, title: str) -> Iterator[None]:
        """A line when the step starts and one when it ends (``done in``/``failed after``)."""
        t0 = time.perf_counter()
        self.say(title)
        try:
            yield
        except BaseException as exc:
            self.say(
                f"{title}: failed after {time.perf_counter() - t0:.1f} s "
                f"({type(exc).__name__}: {exc})"
            )
            raise
        self.say(f"{title}: done in {time.perf_counter() - t0:.1f} s")
