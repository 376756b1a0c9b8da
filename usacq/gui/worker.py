"""The page's CPU-bound work (compounding, the bone annotation, lambda_c) in a process of
its own.

The acquisition's readers, the heartbeat to the robot and the safety monitor are threads
of the GUI's process: a long computation beside them takes the interpreter from them
(and on a loaded host, the CPU), so what the page computes runs in a spawned process,
its progress lines and bars sent back to the page as they come.
"""

from __future__ import annotations

import multiprocessing
import queue
from typing import Any

from usacq.progress import Progress

__all__ = ["TASKS", "run_in_process"]

#: What :func:`run_in_process` can run (names of :mod:`usacq.gui.evaluation` work).
TASKS = ("compound", "evaluate")


class _QueueProgress(Progress):
    """The worker's progress: every line and bar update goes to the parent."""

    def __init__(self, out: Any) -> None:
        super().__init__(enabled=True, bars=False)
        self._out = out

    def say(self, message: str) -> None:
        self._out.put(("say", str(message)))

    __call__ = say

    def on_bar(self, desc: str, done: int, total: int) -> None:
        self._out.put(("bar", desc, int(done), int(total)))


def _work(task: str, args: tuple[Any, ...], out: Any) -> None:
    from usacq.gui import evaluation

    progress = _QueueProgress(out)
    try:
        result: Any = None
        if task == "compound":
            vol = evaluation.compound_sweep(args[0], args[1], progress)
            result = evaluation.slice_images(vol.values)
        elif task == "evaluate":
            # one process for both: a second spawn costs its interpreter and imports again
            sweep, out_dir, tilt, truth = args
            if truth is not None:  # (scene, probe, seed): the bone from the simulated scene
                scene, probe, seed = truth
                evaluation.write_scene_ground_truth(sweep, scene, probe, seed, progress)
            progress.say("lambda_c of every frame (classical detector)")
            result = evaluation.evaluate_sweep(sweep, out_dir, tilt, progress)
        else:
            raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
        out.put(("done", result))
    except Exception as exc:  # noqa: BLE001 - sent to the parent, one line
        out.put(("error", f"{type(exc).__name__}: {exc}".splitlines()[0]))


def run_in_process(task: str, args: tuple[Any, ...], progress: Progress) -> Any:
    """Run ``task`` (one of :data:`TASKS`) with ``args`` in a spawned process; its
    progress goes to ``progress``; returns its result or raises ``RuntimeError`` with
    the worker's one-line error."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_work, args=(task, args, out), name=f"usacq-gui-{task}", daemon=True)
    proc.start()
    try:
        while True:
            try:
                msg = out.get(timeout=0.2)
            except queue.Empty:
                if not proc.is_alive():
                    raise RuntimeError(
                        f"{task}: the worker process ended (exit status {proc.exitcode})"
                    ) from None
                continue
            if msg[0] == "say":
                progress.say(msg[1])
            elif msg[0] == "bar":
                progress.on_bar(msg[1], msg[2], msg[3])
            elif msg[0] == "done":
                return msg[1]
            else:
                raise RuntimeError(f"{task}: {msg[1]}")
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
