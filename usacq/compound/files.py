"""Files of the ``compound`` and ``register`` commands: inputs checked, outputs replaced whole.

:func:`write_atomically` writes an output to a temporary file beside it and renames it
into place, so an interrupted write never leaves half a file under the output's name;
its errors name the output, never the temporary file.  :func:`same_file` tells an output
that is an input (through a link too), :func:`input_problem` and :func:`output_problem`
what is wrong with an input or an output path, and :func:`about` prefixes a message with
a path unless it already names it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

__all__ = ["about", "input_problem", "output_problem", "same_file", "write_atomically"]


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether ``a`` and ``b`` name the same file (also through a hard or symbolic link).

    Paths that do not both exist are compared once resolved.
    """
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def input_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be read as an input file (``"<path>: no such file"``...), or None."""
    p = Path(path)
    if p.is_dir():
        return f"{p}: is a directory, not a file"
    if not p.exists():
        return f"{p}: no such file"
    if not p.is_file():
        return f"{p}: not a regular file"
    return None


def output_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be written (its folder is missing or is no folder), or None."""
    p = Path(path)
    if p.is_dir():
        return f"{p}: is a directory, not a file"
    if not p.parent.is_dir():
        what = "is not a folder" if p.parent.exists() else "no such folder"
        return f"{p}: cannot write, {p.parent}: {what}"
    return None


def about(path: str | os.PathLike[str], exc: BaseException | str) -> str:
    """``"<path>: <message>"`` on one line, without repeating a path the message names."""
    msg = " ".join(str(exc).split("\n")).strip().removeprefix("compound: ")
    return msg if str(path) in msg else f"{path}: {msg}"


def write_atomically(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` for a temporary file beside ``path``, then rename it to ``path``.

    The temporary name keeps the extension (``.NAME.<pid>.tmp.<ext>``) for writers that
    choose the format from it.

    Raises
    ------
    FileNotFoundError
        ``path`` cannot be written (:func:`output_problem`).
    OSError
        The write failed: the message names ``path`` (the temporary file is removed).
    """
    p = Path(path)
    if (problem := output_problem(p)) is not None:
        raise FileNotFoundError(problem)
    dot = p.name.find(".", 1)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp{p.name[dot:] if dot > 0 else ''}")
    try:
        write(tmp)
        os.replace(tmp, p)
    except (OSError, RuntimeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc).replace(str(tmp), str(p))
        raise OSError(f"{p}: cannot write ({' '.join(reason.split())})") from exc
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
