"""Which frames of a sweep can be compounded, and where each one lies.

A frame is placed by ``image2reference = ... @ image2probe`` composed from the
transforms recorded with it.  :func:`resolve_chain` finds that composition among the
transform names of a sequence (PLUS names them ``<From>To<To>``: ``ImageToProbe``,
``ProbeToReference``, ``ProbeToTracker``, ``ReferenceToTracker``...), inverting where
needed, so a file written by PLUS with a tracker (``ProbeToTracker`` and
``ReferenceToTracker``) places its frames in ``Reference`` like one of ours.  A
constant calibration (``ImageToProbe`` from a PLUS configuration) can be supplied
when the file lacks it.

:func:`frame_pose` checks one frame: a frame whose image status, or the status of any
transform in the chain, is not ``OK`` is skipped with its reason, which the
reconstruction counts and reports (never silently).
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.io.sequence import TrackedFrame

__all__ = [
    "ChainError",
    "check_transform",
    "ChainStep",
    "FramePose",
    "TransformChain",
    "frame_pose",
    "resolve_chain",
]

_NAME_RE = re.compile(r"^([A-Za-z0-9]+?)To([A-Z][A-Za-z0-9]*)$")


class ChainError(ValueError):
    """No composition of the recorded transforms maps the image frame to the reference."""


@dataclass(frozen=True)
class ChainStep:
    """One factor of the chain: transform ``name``, inverted or not."""

    name: str
    inverted: bool = False

    def __str__(self) -> str:
        return f"inv({self.name})" if self.inverted else self.name


@dataclass(frozen=True)
class TransformChain:
    """How ``<image>To<reference>`` is composed from the recorded transforms.

    Attributes
    ----------
    source, target : str
        Frame names, e.g. ``"Image"`` and ``"Reference"``.
    steps : tuple of ChainStep
        Applied from the image side: ``image2reference = M[-1] @ ... @ M[0]``.
    constants : mapping of str to (4, 4) float, m
        Transforms supplied by the caller (e.g. ``ImageToProbe`` from a calibration),
        used for every frame whatever the file holds.
    """

    source: str
    target: str
    steps: tuple[ChainStep, ...]
    constants: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    def __str__(self) -> str:
        return " @ ".join(str(s) for s in reversed(self.steps))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.steps)


def _split(name: str) -> tuple[str, str] | None:
    m = _NAME_RE.match(name)
    return None if m is None else (m.group(1), m.group(2))


def check_transform(m: ArrayLike, name: str) -> NDArray[np.float64]:
    """``m`` as a (4, 4) float64 homogeneous transform, or :class:`ChainError` naming ``name``.

    The linear part may scale (PLUS keeps the mm/pixel scale of an image in
    ``ImageToProbe``) but must be invertible; the bottom row must be ``0 0 0 1``.
    """
    v = np.asarray(m, dtype=np.float64)
    if v.shape != (4, 4) or not np.all(np.isfinite(v)):
        raise ChainError(f"{name}: expected a finite (4, 4) transform")
    if not np.allclose(v[3], (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-9):
        raise ChainError(f"{name}: the bottom row is {v[3].tolist()}, not [0, 0, 0, 1]")
    sv = np.linalg.svd(v[:3, :3], compute_uv=False)
    if not sv[-1] > 1e-9 * sv[0]:
        raise ChainError(f"{name}: the rotation/scale part (upper 3 x 3) is singular")
    return v


def resolve_chain(
    names: Iterable[str],
    source: str = "Image",
    target: str = "Reference",
    *,
    constants: Mapping[str, ArrayLike] | None = None,
    explicit: Iterable[str] | None = None,
) -> TransformChain:
    """The composition of recorded transforms that maps ``source`` to ``target``.

    Parameters
    ----------
    names : iterable of str
        Transform names present in the sequence (``TrackedSequence.transform_names``).
    source, target : str
        Frame names (PLUS: ``Image`` and ``Reference``).
    constants : mapping of str to (4, 4) float, m, optional
        Extra transforms, the same for every frame (override recorded ones).
    explicit : iterable of str, optional
        The chain spelled out from the image side, e.g.
        ``["ImageToProbe", "ProbeToTracker", "inv(ReferenceToTracker)"]``
        (``inv(...)`` or a trailing ``^-1`` inverts); checked for continuity.

    Raises
    ------
    ChainError
        When no chain exists, naming the transforms available.
    """
    consts = {k: check_transform(v, k) for k, v in (constants or {}).items()}
    available = list(dict.fromkeys([*names, *consts]))
    if explicit is not None:
        steps: list[ChainStep] = []
        frame = source
        for raw in explicit:
            s = raw.strip()
            inv = False
            if s.startswith("inv(") and s.endswith(")"):
                s, inv = s[4:-1].strip(), True
            elif s.endswith("^-1"):
                s, inv = s[:-3].strip(), True
            parts = _split(s)
            if parts is None:
                raise ChainError(f"{raw!r}: not a <From>To<To> transform name")
            if s not in available:
                raise ChainError(f"{s!r}: not in the sequence (it has {sorted(available)})")
            a, b = (parts[1], parts[0]) if inv else parts
            if a != frame:
                raise ChainError(f"{raw!r} starts in {a!r}, but the chain is in {frame!r} there")
            steps.append(ChainStep(s, inv))
            frame = b
        if frame != target:
            raise ChainError(f"the chain ends in {frame!r}, not {target!r}")
        return TransformChain(source, target, tuple(steps), consts)

    edges: dict[str, list[tuple[str, ChainStep]]] = {}
    for name in available:
        parts = _split(name)
        if parts is None:
            continue
        a, b = parts
        edges.setdefault(a, []).append((b, ChainStep(name, False)))
        edges.setdefault(b, []).append((a, ChainStep(name, True)))
    prev: dict[str, tuple[str, ChainStep] | None] = {source: None}
    queue = deque([source])
    while queue:
        f = queue.popleft()
        if f == target:
            break
        for g, step in edges.get(f, []):
            if g not in prev:
                prev[g] = (f, step)
                queue.append(g)
    if target not in prev:
        raise ChainError(
            f"no chain of transforms from {source!r} to {target!r} "
            f"(the sequence has {sorted(available) or 'no transforms'}; give a calibration "
            f"for the missing link, e.g. {source}ToProbe)"
        )
    out: list[ChainStep] = []
    node = target
    while (p := prev[node]) is not None:
        node, step = p
        out.append(step)
    return TransformChain(source, target, tuple(reversed(out)), consts)


@dataclass(frozen=True)
class FramePose:
    """Where one frame lies, or why it cannot be used.

    Attributes
    ----------
    image2reference : (4, 4) float, m, or None
        Image frame (pixel ``(r, c)`` at ``(c sx, r sy, 0)``) to reference; None when
        the frame is skipped.
    reason : str or None
        Why it is skipped (``"ProbeToReference INVALID"``, ``"image INVALID"``...).
    """

    image2reference: NDArray[np.float64] | None
    reason: str | None = None


def frame_pose(frame: TrackedFrame, chain: TransformChain) -> FramePose:
    """Compose ``chain`` for one frame, or say why the frame cannot be placed."""
    if frame.image_status != "OK":
        return FramePose(None, f"image {frame.image_status}")
    m = np.eye(4)
    for step in chain.steps:
        t = chain.constants.get(step.name)
        if t is None:
            t = frame.transforms.get(step.name)
            if t is None:
                return FramePose(None, f"{step.name} missing")
            status = frame.transform_status.get(step.name, "OK")
            if status != "OK":
                return FramePose(None, f"{step.name} {status}")
        if step.inverted:
            try:
                t = np.asarray(np.linalg.inv(t), dtype=np.float64)
            except np.linalg.LinAlgError:
                return FramePose(None, f"{step.name} singular")
        m = t @ m
    if not np.all(np.isfinite(m)):
        return FramePose(None, "non-finite pose")
    return FramePose(m)
