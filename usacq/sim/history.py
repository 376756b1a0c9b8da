"""The simulator's ground-truth record: one row per servo step.

The robot appends the true TCP pose and the true contact wrench at every servo
step; the pose reports (100 Hz) and the F/T samples (83 Hz, delayed, noisy) are
generated from it lazily, vectorised, when a device is drained.  Each consumer
holds a cursor (the earliest time it may still ask for) and rows older than every
cursor are dropped, so memory stays bounded in long sessions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["StateHistory"]

_T, _P, _R, _W = 0, slice(1, 4), slice(4, 13), slice(13, 19)
_COLS = 19


class StateHistory:
    """Growable table of ``(t, tcp position, tcp rotation, contact wrench)`` rows.

    Row ``i`` holds servo step ``first_step + i``.

    Parameters
    ----------
    capacity : int
        Initial number of rows (grows by doubling).
    """

    #: Column of the time, and column slices of the position, rotation and wrench.
    TIME = _T
    POSITION = _P
    ROTATION = _R
    WRENCH = _W

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 2:
            raise ValueError(f"capacity: expected >= 2, got {capacity}")
        self._buf = np.zeros((capacity, _COLS))
        self._start = 0  # first valid row in _buf
        self._end = 0  # one past the last valid row
        self._first_step = 0  # servo step of row _start
        self._cursors: dict[int, float] = {}
        self._next_id = 0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def first_step(self) -> int:
        """Servo step index of the oldest row kept."""
        return self._first_step

    @property
    def last_step(self) -> int:
        """Servo step index of the newest row (``first_step - 1`` when empty)."""
        return self._first_step + len(self) - 1

    def append(
        self,
        t: float,
        position: NDArray[np.float64],
        rotation: NDArray[np.float64],
        wrench: NDArray[np.float64],
    ) -> None:
        """Add the next servo step.

        Parameters
        ----------
        t : float, s
        position : (3,) float, m, TCP in {base}
        rotation : (3, 3) float, ``tcp2base`` rotation
        wrench : (6,) float, contact wrench on the probe in {tcp} about the TCP, N and N m
        """
        if self._end == self._buf.shape[0]:
            self._grow()
        row = self._buf[self._end]
        row[0] = t
        row[1:4] = position
        row[4:13] = rotation.reshape(9)
        row[13:19] = wrench
        self._end += 1

    def _grow(self) -> None:
        n = len(self)
        if self._start > 0 and n <= self._buf.shape[0] // 2:
            self._buf[:n] = self._buf[self._start : self._end]
        else:
            new = np.zeros((max(2 * self._buf.shape[0], 16), _COLS))
            new[:n] = self._buf[self._start : self._end]
            self._buf = new
        self._start, self._end = 0, n

    # ---- views (read-only, valid until the next append)
    def _view(self, cols: int | slice) -> NDArray[np.float64]:
        v = self._buf[self._start : self._end, cols]
        v.setflags(write=False)
        return v

    @property
    def times(self) -> NDArray[np.float64]:
        """(n,) s."""
        return self._view(_T)

    @property
    def positions(self) -> NDArray[np.float64]:
        """(n, 3) m."""
        return self._view(_P)

    @property
    def rotations(self) -> NDArray[np.float64]:
        """(n, 9) row-major ``tcp2base`` rotations."""
        return self._view(_R)

    @property
    def wrenches(self) -> NDArray[np.float64]:
        """(n, 6) contact wrench in {tcp}, N and N m."""
        return self._view(_W)

    def rows(self, steps: NDArray[np.intp]) -> NDArray[np.float64]:
        """Full rows of given servo steps, (k, 19); raises if a step was dropped."""
        idx = np.asarray(steps, dtype=np.intp) - self._first_step
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(
                f"history holds steps {self._first_step}..{self.last_step}, asked for "
                f"{int(np.min(steps))}..{int(np.max(steps))}"
            )
        return self._buf[self._start + idx]

    def interpolate(self, t: NDArray[np.float64], cols: slice) -> NDArray[np.float64]:
        """Linear interpolation of columns at times (clamped at the ends), (k, ncols)."""
        times = self._buf[self._start : self._end, _T]
        data = self._buf[self._start : self._end, cols]
        out = np.empty((t.shape[0], data.shape[1]))
        for j in range(data.shape[1]):
            out[:, j] = np.interp(t, times, data[:, j])
        return out

    # ---- consumers and trimming
    def register(self, since: float = 0.0) -> int:
        """A new consumer that may ask for times ``>= since``; returns its id."""
        cid = self._next_id
        self._next_id += 1
        self._cursors[cid] = float(since)
        return cid

    def release(self, consumer: int, since: float) -> None:
        """Consumer ``consumer`` will not ask for times before ``since`` any more."""
        self._cursors[consumer] = max(self._cursors[consumer], float(since))

    def trim(self, margin: float = 1.0) -> None:
        """Drop rows older than every cursor minus ``margin`` seconds (keeps >= 2 rows)."""
        if not self._cursors or len(self) <= 2:
            return
        keep_from = min(self._cursors.values()) - margin
        times = self._buf[self._start : self._end, _T]
        k = int(np.searchsorted(times, keep_from, side="right")) - 1
        k = min(max(k, 0), len(self) - 2)
        self._start += k
        self._first_step += k
